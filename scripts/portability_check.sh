#!/usr/bin/env bash
# The test suite under the processor-kernel and thread variations listed in README ("Numerical
# portability"): every variation must pass. Each one changes which kernels or summation orders a
# library picks at run time, as another processor would:
#   OMP_NUM_THREADS             torch / MKL / OpenMP thread count (tests/conftest.py caps torch at 4)
#   OPENBLAS_CORETYPE           numpy's and scipy's bundled OpenBLAS (DYNAMIC_ARCH) kernel set
#   NPY_DISABLE_CPU_FEATURES    numpy's own SIMD loops (X86_V3: no AVX2 / FMA3 dispatch)
#   ATEN_CPU_CAPABILITY         torch's vectorised CPU kernels (reductions, softmax, norms): default = no AVX2
#   MKL_CBWR                    torch's BLAS (MKL): COMPATIBLE = the MKL code path for any x86 processor
#   ONEDNN_MAX_CPU_ISA          torch's convolutions (oneDNN): SSE41 instead of AVX2 / AVX-512
# A variation the processor cannot run (e.g. OpenBLAS SkylakeX kernels without AVX-512: SIGILL) is
# reported as such and not counted.
#
# usage: scripts/portability_check.sh [pytest arguments]    (default: -m "not slow")
#        PYTHON=.venv/bin/python VARIANTS="baseline,1 thread" scripts/portability_check.sh tests/test_parity.py
# Full pytest output of each variation: $LOGDIR/<n>.log (default: a new temporary folder).
set -u
cd "$(dirname "$0")/.."
PY=${PYTHON:-python}
if [ $# -eq 0 ]; then set -- -m "not slow"; fi

ALL=(
  "baseline|"
  "all generic, 1 thread|OMP_NUM_THREADS=1 OPENBLAS_CORETYPE=Prescott NPY_DISABLE_CPU_FEATURES=X86_V3 ATEN_CPU_CAPABILITY=default MKL_CBWR=COMPATIBLE ONEDNN_MAX_CPU_ISA=SSE41"
  "ATen default (no AVX2)|ATEN_CPU_CAPABILITY=default"
  "MKL COMPATIBLE|MKL_CBWR=COMPATIBLE"
  "oneDNN SSE41|ONEDNN_MAX_CPU_ISA=SSE41"
  "1 thread|OMP_NUM_THREADS=1"
  "4 threads|OMP_NUM_THREADS=4"
  "OpenBLAS Prescott|OPENBLAS_CORETYPE=Prescott"
  "OpenBLAS Nehalem|OPENBLAS_CORETYPE=Nehalem"
  "OpenBLAS Sandybridge|OPENBLAS_CORETYPE=Sandybridge"
  "OpenBLAS Haswell|OPENBLAS_CORETYPE=Haswell"
  "OpenBLAS Zen|OPENBLAS_CORETYPE=Zen"
  "OpenBLAS SkylakeX|OPENBLAS_CORETYPE=SkylakeX"
  "numpy without AVX2|NPY_DISABLE_CPU_FEATURES=X86_V3"
)
LOGDIR=${LOGDIR:-$(mktemp -d)}
mkdir -p "$LOGDIR"
echo "logs: $LOGDIR"
failed=0
n=0
for v in "${ALL[@]}"; do
  name=${v%%|*}
  envs=${v#*|}
  if [ -n "${VARIANTS:-}" ] && [[ ",$VARIANTS," != *",$name,"* ]]; then continue; fi
  # shellcheck disable=SC2086
  if ! env $envs "$PY" -c "import numpy as np, scipy.linalg, torch; a = np.random.rand(300, 300); a @ a; \
a.astype(np.float32) @ a.astype(np.float32); scipy.linalg.lu(a); torch.rand(64, 64) @ torch.rand(64, 64)" \
      >/dev/null 2>&1; then
    echo "$name [$envs]: cannot run on this processor (skipped)"
    continue
  fi
  n=$((n + 1))
  log="$LOGDIR/$n.log"
  start=$(date +%s)
  # shellcheck disable=SC2086
  env $envs "$PY" -m pytest -q -p no:cacheprovider "$@" >"$log" 2>&1
  summary=$(tail -n 1 "$log")
  echo "$name [$envs]: $summary ($(( $(date +%s) - start )) s)"
  grep -E "^(FAILED|ERROR) " "$log" | sed 's/^/    /'
  case "$summary" in *failed*|*error*|*rror*) failed=1 ;; *passed*) ;; *) failed=1 ;; esac
done
exit $failed

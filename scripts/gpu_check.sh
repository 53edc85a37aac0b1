#!/usr/bin/env bash
# One prepared GPU check for an H100/H200 machine without internet (PyTorch preinstalled):
# runs the vggt-1b preset on random weights at 518x392 for 100, 300 and 1000 frames (as many as fit
# in ~8 minutes), every variant including FP8 (auto: Transformer Engine if installed, else torch's
# scaled matmul on compute capability >= 8.9), and writes the JSON and plot into OUTDIR.
#
#   bash scripts/gpu_check.sh OUTDIR [extra args for litevggt.bench]
#   SECTIONS="memory compile" bash scripts/gpu_check.sh OUTDIR   # a subset: bench memory sp compile
# Each section has its own timeout (bench 8, memory 2 x 4, sp 7, compile 5 minutes): on a machine lent for
# 10 minutes per command, run the sections in separate calls.
set -euo pipefail
OUT="${1:?usage: scripts/gpu_check.sh OUTDIR}"
shift || true
cd "$(dirname "$0")/.."
mkdir -p "$OUT"
export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}"
python - <<'PY' > "$OUT/env.txt" 2>&1 || true
import torch, platform
print(platform.platform()); print("torch", torch.__version__, "cuda", torch.version.cuda)
if torch.cuda.is_available():
    print(torch.cuda.get_device_name(0), torch.cuda.get_device_capability(0))
PY
cat "$OUT/env.txt"
SECTIONS="${SECTIONS:-bench memory sp compile}"
want() { [[ " $SECTIONS " == *" $1 "* ]]; }
# Frame counts start small so that a budget overrun still leaves results; OOM is recorded per variant.
if want bench; then
timeout 480 python -m litevggt.bench --preset vggt-1b --device cuda --dtype bfloat16 \
  --frames 100 300 1000 --repeats 2 --warmup 1 --fp8 auto --time-budget 300 \
  --out "$OUT/bench_vggt1b_cuda.json" "$@" 2>&1 | tee "$OUT/bench.log" || echo "bench stopped (timeout or error)"
fi
# Low-memory inference (issue 14): peak allocated memory of VGGT-1B (bf16 weights, 518x392), normal forward
# vs low-memory with taps on the device (outputs to the host) and offloaded, next to the planner's predictions.
want memory && for S in 200 1000; do
  V="lite_low_host_outputs lite_low_offload"
  [ "$S" -le 200 ] && V="vggt_star lite $V"
  timeout 240 python scripts/bench_memory.py --preset vggt-1b --device cuda --dtype bfloat16 --size 392 518 --no-calibrate \
    --frames "$S" --scopes full --repeats 0 --variants $V --out "$OUT/memory_vggt1b_cuda_S$S.json" \
    2>&1 | tee "$OUT/memory_S$S.log" || echo "memory check at $S frames stopped (timeout or error)"
done
# Sequence-parallel inference (issue 17), only where several GPUs exist: NCCL, one process per GPU. Equality with
# one process (tiny model, float32), then VGGT-1B-architecture time and bytes per global layer at 200 frames.
NGPU=$(python -c "import torch; print(torch.cuda.device_count())" 2>/dev/null || echo 0)
if ! want sp; then
  :
elif [ "$NGPU" -ge 2 ]; then
  timeout 420 python -m torch.distributed.run --standalone --nproc-per-node "$NGPU" scripts/sp_check.py \
    --frames 200 --out "$OUT/sp_nccl_x$NGPU.json" 2>&1 | tee "$OUT/sp_nccl.log" \
    || echo "sequence-parallel check stopped (timeout or error)"
else
  echo "sequence-parallel (NCCL) check skipped: $NGPU GPU(s) here, it needs 2 or more"
fi
# torch.compile (issue 11): eager vs inductor aggregator forward, VGGT and LiteVGGT, on the GPU (float32).
if want compile; then
  timeout 300 python scripts/bench_compile.py --device cuda --preset vggt-1b --frames 32 100 --repeats 3 \
    --out "$OUT/compile_cuda.json" 2>&1 | tee "$OUT/compile.log" || echo "compile check stopped (timeout or error)"
fi

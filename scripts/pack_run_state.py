#!/usr/bin/env python
"""Pack a training run's newest checkpoint compactly for the repository, and unpack it again.

The exact training state (float32 weights + AdamW moments + RNG + data position: what ``litevggt train
--resume`` needs to continue bit for bit) of a micro run is ~50 MB, too big for the repository. ``pack``
writes, under ``DEST``:

- ``weights.fp16.safetensors``: the tensors that differ from the run's starting checkpoint, float16
  (tensors equal to it, e.g. frozen heads, are left out and come from that checkpoint);
- ``state.json``: the run's configuration, the step, the command chain, the base checkpoint and how to
  get it, and the sizes and SHA-256 of the full checkpoint's files (so that a rerun of the chain, which
  is deterministic on one machine and thread count, can be checked to reproduce it exactly).

``unpack DEST OUT.safetensors`` rebuilds float32 weights (base + float16 overlay) that load with
``VGGT.from_pretrained(OUT, config=VGGTConfig.micro())``. A run started from them is a new run (fresh
optimiser), not an exact resume; the exact resume is the ``--resume`` of the run folder itself.

    python scripts/pack_run_state.py pack runs/pilot-wide-geo-attn benchmarks/micro_v3_state --chain "..."
    python scripts/pack_run_state.py unpack benchmarks/micro_v3_state runs/micro-v3.safetensors
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from litevggt.train.state import latest_checkpoint


def sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def pack(run: Path, dest: Path, chain: list) -> None:
    ck = latest_checkpoint(run)
    if ck is None:
        raise SystemExit(f"no checkpoint in {run}")
    cfg = json.loads((ck / "train_config.json").read_text())
    base_path = Path(cfg["checkpoint"])
    base = load_file(str(base_path))
    sd = load_file(str(ck / "model.safetensors"))
    changed = {k: v.half().contiguous() for k, v in sd.items()
               if k not in base or base[k].shape != v.shape or not torch.equal(base[k].float(), v.float())}
    dest.mkdir(parents=True, exist_ok=True)
    save_file(changed, str(dest / "weights.fp16.safetensors"))
    files = {p.name: {"bytes": p.stat().st_size, "sha256": sha(p)} for p in sorted(ck.iterdir()) if p.is_file()}
    info = {
        "run": str(run), "checkpoint": ck.name, "step": int(ck.name.split("_")[-1]), "steps": cfg["steps"],
        "base_checkpoint": str(base_path), "base_sha256": sha(base_path),
        "tensors_changed": len(changed), "tensors_total": len(sd),
        "overlay_bytes": (dest / "weights.fp16.safetensors").stat().st_size,
        "full_state_bytes": sum(f["bytes"] for f in files.values()), "full_state_files": files,
        "command_chain": chain, "train_config": cfg,
    }
    (dest / "state.json").write_text(json.dumps(info, indent=1) + "\n")
    print(f"{dest}: {len(changed)} of {len(sd)} tensors, {info['overlay_bytes'] / 2**20:.2f} MiB overlay; "
          f"full exact state {info['full_state_bytes'] / 2**20:.1f} MiB (not packed)")


def unpack(dest: Path, out: Path) -> None:
    info = json.loads((dest / "state.json").read_text())
    base = load_file(info["base_checkpoint"])
    over = load_file(str(dest / "weights.fp16.safetensors"))
    sd = {k: v.float() for k, v in base.items()}
    sd.update({k: v.float() for k, v in over.items()})
    out.parent.mkdir(parents=True, exist_ok=True)
    save_file(sd, str(out))
    print(f"{out}: base {info['base_checkpoint']} + {len(over)} float16 tensors (step {info['step']})")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("pack")
    p.add_argument("run")
    p.add_argument("dest")
    p.add_argument("--chain", action="append", default=[], help="one command of the chain (repeatable, in order)")
    u = sub.add_parser("unpack")
    u.add_argument("dest")
    u.add_argument("out")
    a = ap.parse_args(argv)
    if a.cmd == "pack":
        pack(Path(a.run), Path(a.dest), a.chain)
    else:
        unpack(Path(a.dest), Path(a.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())

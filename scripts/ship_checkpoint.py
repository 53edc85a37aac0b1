#!/usr/bin/env python
"""Turn a training run's last checkpoint into a checkpoint shipped with the package.

Writes ``src/litevggt/weights/NAME.safetensors`` (float16: the shipped models are small and load into
float32) and ``NAME.json`` (the VGGTConfig, the merge configuration trained with, the training config,
the command and seed, the step, the git commit, the file's SHA-256, and any held-out metrics given).

    python scripts/ship_checkpoint.py runs/micro micro --command "litevggt train configs/train-micro.json --out runs/micro"
"""

from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import sys
from pathlib import Path

import torch

from litevggt.checkpoint import save_checkpoint
from litevggt.train.state import latest_checkpoint, load_trained
from litevggt.weights import SHIPPED

WEIGHTS = Path(__file__).resolve().parents[1] / "src" / "litevggt" / "weights"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", help="the training run's --out folder")
    ap.add_argument("name", choices=SHIPPED)
    ap.add_argument("--command", required=True, help="the exact command that trained it")
    ap.add_argument("--metrics", help="a JSON file of held-out metrics to record")
    args = ap.parse_args(argv)
    ckpt = latest_checkpoint(args.run)
    if ckpt is None:
        raise SystemExit(f"no checkpoint in {args.run}")
    model = load_trained(args.run)
    sd = {k: (v.half() if v.is_floating_point() else v) for k, v in model.state_dict().items()}
    out = WEIGHTS / f"{args.name}.safetensors"
    save_checkpoint(sd, out)
    train_cfg = json.loads((Path(args.run) / "train_config.json").read_text())
    merge = getattr(model, "merge_config", None)
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        commit = None
    info = {
        "name": args.name,
        "config": model.config.to_dict(),
        "trained_with_merge": None if merge is None else dict(merge.__dict__),
        "train_config": train_cfg,
        "command": args.command,
        "seed": train_cfg.get("seed"),
        "step": int(ckpt.name.split("_")[-1]),
        "git_commit": commit,
        "parameters": sum(v.numel() for v in sd.values()),
        "dtype": "float16",
        "sha256": hashlib.sha256(out.read_bytes()).hexdigest(),
        "torch": torch.__version__,
    }
    if args.metrics:
        info["held_out_metrics"] = json.loads(Path(args.metrics).read_text())
    (WEIGHTS / f"{args.name}.json").write_text(json.dumps(info, indent=1, default=list) + "\n")
    print(f"wrote {out} ({out.stat().st_size / 2**20:.1f} MiB, {info['parameters']} parameters, step {info['step']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())

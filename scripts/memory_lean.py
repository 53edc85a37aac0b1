#!/usr/bin/env python
"""Peak memory of the lean aggregator (VGGT*, keeps only the layers the heads read) versus
upstream's keep-all-layers mode, for the same input on CPU.

Each variant runs in a fresh subprocess; we report the process's peak RSS and its growth over the
RSS measured right before the forward pass (model built, inputs made). Writes JSON to benchmarks/.

    python scripts/memory_lean.py --frames 32 --size 224 --out benchmarks/memory_lean_cpu.json
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

CHILD = r"""
import json, resource, sys, time, torch
from litevggt import VGGT, VGGTConfig
args = json.loads(sys.argv[1])
torch.manual_seed(0)
torch.set_num_threads(args["threads"])
cfg = VGGTConfig.from_dict(args["config"])
model = VGGT(cfg).eval()
images = torch.rand(1, args["frames"], 3, args["size"], args["size"], generator=torch.Generator().manual_seed(0))
from litevggt.bench import proc_status_kib  # VmHWM: ru_maxrss is inherited over fork+exec on Linux
before = proc_status_kib("VmRSS")
t0 = time.perf_counter()
with torch.inference_mode():
    out = model(images, keep_all_layers=args["keep_all"])
dt = time.perf_counter() - t0
peak = proc_status_kib("VmHWM")
print(json.dumps({"peak_rss_mib": peak / 1024, "rss_before_forward_mib": before / 1024,
                  "forward_growth_mib": (peak - before) / 1024, "forward_s": dt,
                  "depth_checksum": float(out["depth"].double().sum())}))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=32)
    ap.add_argument("--size", type=int, default=224, help="square image side (multiple of 14)")
    ap.add_argument("--embed-dim", type=int, default=128)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default="benchmarks/memory_lean_cpu.json")
    a = ap.parse_args()
    from litevggt import VGGTConfig
    from litevggt.config import CameraHeadConfig, DinoConfig, DPTConfig
    from litevggt.io import atomic_write_json

    # VGGT-1B's depth (24 layer pairs, taps 4/11/17/23) at a CPU-sized width.
    cfg = VGGTConfig(embed_dim=a.embed_dim, num_heads=4, enable_track=False,
                     dino=DinoConfig(embed_dim=a.embed_dim, depth=2, num_heads=4),
                     camera=CameraHeadConfig(trunk_depth=1, num_heads=4),
                     dpt=DPTConfig(features=32, out_channels=(32, 64, 128, 128)))
    results = {}
    for name, keep_all in (("lean (VGGT*)", False), ("keep all layers (upstream)", True)):
        payload = json.dumps({"config": cfg.to_dict(), "frames": a.frames, "size": a.size,
                              "threads": a.threads, "keep_all": keep_all})
        proc = subprocess.run([sys.executable, "-c", CHILD, payload], capture_output=True, text=True, check=True)
        results[name] = json.loads(proc.stdout.strip().splitlines()[-1])
        print(name, results[name])
    lean, full = results["lean (VGGT*)"], results["keep all layers (upstream)"]
    assert lean["depth_checksum"] == full["depth_checksum"], "variants disagree"
    P = 5 + (a.size // 14) ** 2
    record = {
        "command": " ".join([Path(sys.executable).name] + sys.argv),
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "machine": {"platform": platform.platform(), "processor": platform.processor(), "threads": a.threads},
        "torch": __import__("torch").__version__,
        "dtype": "float32", "device": "cpu",
        "input": {"frames": a.frames, "size": a.size, "tokens_per_frame": P},
        "config": {"embed_dim": a.embed_dim, "depth": 24, "kept_layers_lean": list(cfg.kept_layers)},
        "expected_kept_bytes_mib": {
            "lean": len(cfg.kept_layers) * a.frames * P * 2 * a.embed_dim * 4 / 2**20,
            "all": 24 * a.frames * P * 2 * a.embed_dim * 4 / 2**20},
        "results": results,
        "forward_growth_ratio_all_over_lean": full["forward_growth_mib"] / lean["forward_growth_mib"],
    }
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(a.out, record)
    print(f"wrote {a.out}: growth lean {lean['forward_growth_mib']:.0f} MiB vs all {full['forward_growth_mib']:.0f} MiB")


if __name__ == "__main__":
    main()

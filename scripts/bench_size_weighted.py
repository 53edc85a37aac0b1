#!/usr/bin/env python
"""Cost of size-weighted (proportional) attention in one merged global attention call:
plain merged attention versus the log(size) bias as an attn_mask and as an extra head channel.
Same block, tokens and plan for all three, interleaved repeats, medians. Writes JSON to benchmarks/.

    python scripts/bench_size_weighted.py --frames 192
"""
import argparse
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

from litevggt.io import atomic_write_json
from litevggt.layers import Block, RotaryEmbedding2D, patch_positions
from litevggt.merge import merged_attention
from litevggt.merge import MergeConfig, build_partition, match


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=192)
    ap.add_argument("--grid", type=int, nargs=2, default=(8, 8))
    ap.add_argument("--dim", type=int, default=64)
    ap.add_argument("--heads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--out", default="benchmarks/size_weighted_cpu.json")
    a = ap.parse_args()
    dev = torch.device(a.device)
    g = torch.Generator().manual_seed(0)
    S, T, (h, w), C = a.frames, 5, a.grid, a.dim
    N = S * (T + h * w)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        blk = Block(C, a.heads, qk_norm=True, rope=RotaryEmbedding2D(100.0)).eval().to(dev)
    x = torch.randn(1, N, C, generator=g).to(dev)
    pos = patch_positions(S, (h, w), T, dev).reshape(1, -1, 2)
    cfg = MergeConfig()
    plan = match(build_partition(torch.rand(1, S, h, w, generator=g).to(dev), T, cfg), x, cfg)
    variants = {"plain": (False, "mask"), "mask": (True, "mask"), "channel": (True, "channel")}
    times: dict[str, list[float]] = {k: [] for k in variants}
    with torch.inference_mode():
        y = blk.norm1(x)
        for rep in range(a.repeats + 1):
            for k, (sw, mode) in variants.items():
                if dev.type == "cuda":
                    torch.cuda.synchronize()
                t0 = time.perf_counter()
                merged_attention(blk.attn, y, pos, plan, sw, mode)
                if dev.type == "cuda":
                    torch.cuda.synchronize()
                if rep:
                    times[k].append(time.perf_counter() - t0)
    med = {k: statistics.median(v) for k, v in times.items()}
    rec = {"command": " ".join(["python", *sys.argv]), "machine": platform.platform(), "device": str(dev),
           "torch": torch.__version__, "tokens": N, "kept": plan.num_slots, "dim": C, "heads": a.heads,
           "median_s": med, "relative_to_plain": {k: v / med["plain"] for k, v in med.items()}, "runs_s": times}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(a.out, rec)
    print({k: f"{v * 1000:.1f} ms ({rec['relative_to_plain'][k]:.2f}x)" for k, v in med.items()})


if __name__ == "__main__":
    main()

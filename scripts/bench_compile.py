#!/usr/bin/env python
"""Eager versus ``torch.compile`` (inductor) aggregator forward on CPU, vanilla VGGT and LiteVGGT.

The bench CPU preset (`litevggt.bench.cpu_preset`: 12 layers, width 64, 112x112) at 64 and 192
frames, in one run. For each (model, frames): a fresh static-shape compile (``torch._dynamo.reset()``,
``dynamic=False``; the first compiled call, compile included, is ``first_call_s``), one more compiled call,
one eager warm-up call, then ``--repeats`` rounds of (eager, compiled) interleaved so machine drift
hits both alike; medians. The largest abs difference between the eager and compiled outputs is
recorded too. Wall time and process CPU time are both kept (the second is steadier on a shared
machine). Writes JSON and prints the eager/compiled ratios.

    python scripts/bench_compile.py               # ~4 minutes on 2 idle cores, far more under load
    python scripts/bench_compile.py --threads 1   # on a busy machine: single-threaded CPU time is steady
"""
import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch
import torch._dynamo
from torch._dynamo.utils import counters

from litevggt import LiteVGGT, MergeConfig
from litevggt.bench import build_model, make_images


_SYNC = [lambda: None]  # replaced by torch.cuda.synchronize on CUDA


def _time(fn, cpu: list[float] | None = None) -> float:
    """Wall seconds of fn() (CUDA: synchronised); its process CPU seconds (all threads) appended to `cpu`."""
    _SYNC[0]()
    c0, t0 = time.process_time(), time.perf_counter()
    fn()
    _SYNC[0]()
    t = time.perf_counter() - t0
    if cpu is not None:
        cpu.append(time.process_time() - c0)
    return t


def _max_abs_diff(a: list, b: list) -> float:
    return max(float((x - y).abs().max()) for x, y in zip(a, b) if x is not None)


def bench_one(agg: torch.nn.Module, images: torch.Tensor, repeats: int) -> dict:
    torch._dynamo.reset()
    counters.clear()
    compiled = torch.compile(agg, backend="inductor", dynamic=False)  # static shapes: one frame count
    with torch.no_grad():
        out_c = None

        def run_compiled():
            nonlocal out_c
            out_c = compiled(images)[0]

        first = _time(run_compiled)
        second = _time(run_compiled)  # a recompile here (guards on per-call values) is part of the cost
        graphs_after_warmup = counters["stats"]["unique_graphs"]
        out_e = agg(images)[0]  # eager warm-up
        eager, comp, eager_cpu, comp_cpu = [], [], [], []
        for _ in range(repeats):
            eager.append(_time(lambda: agg(images), eager_cpu))
            comp.append(_time(run_compiled, comp_cpu))
        diff = _max_abs_diff(out_e, out_c)
    graphs = counters["stats"]["unique_graphs"]
    breaks = sum(counters["graph_break"].values())
    e, c = statistics.median(eager), statistics.median(comp)
    ec, cc = statistics.median(eager_cpu), statistics.median(comp_cpu)
    return {"eager_s": e, "compiled_s": c, "speedup": e / c, "eager_cpu_s": ec, "compiled_cpu_s": cc,
            "speedup_cpu_time": ec / cc, "first_call_s": first, "second_call_s": second,
            "eager_runs_s": eager, "compiled_runs_s": comp, "eager_runs_cpu_s": eager_cpu,
            "compiled_runs_cpu_s": comp_cpu, "unique_graphs": graphs,
            "graphs_added_after_warmup": graphs - graphs_after_warmup, "graph_breaks": breaks,
            "max_abs_diff": diff}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, nargs="+", default=(64, 192))
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=None,
                    help="intra-op threads (default: torch's). 1 makes the CPU-time ratio robust on a shared machine")
    ap.add_argument("--warm-cache", action="store_true",
                    help="use inductor's default on-disk cache (default: a fresh one, so compile times are cold)")
    ap.add_argument("--out", default="benchmarks/compile_cpu.json")
    ap.add_argument("--device", default="cpu", help="cpu | cuda (scripts/gpu_check.sh runs it there)")
    ap.add_argument("--preset", default="cpu", choices=["cpu", "vggt-1b"],
                    help="cpu: the bench CPU preset at 112x112; vggt-1b: VGGT-1B at 518x392 (GPU)")
    a = ap.parse_args()
    device = torch.device(a.device)
    if device.type == "cuda":
        _SYNC[0] = lambda: torch.cuda.synchronize(device)
    if not a.warm_cache:
        os.environ["TORCHINDUCTOR_CACHE_DIR"] = tempfile.mkdtemp(prefix="litevggt_inductor_")
    if a.threads:
        torch.set_num_threads(a.threads)
    t_start = time.perf_counter()
    load_start = os.getloadavg()
    from litevggt.bench import PRESETS

    make_cfg, hw, _ = PRESETS[a.preset]
    cfg = make_cfg()
    base = build_model(cfg, a.seed, device)
    models = {"vggt": base.aggregator, "lite": LiteVGGT.from_vggt(base, merge=MergeConfig()).aggregator}
    results = []
    for frames in a.frames:
        images = make_images(frames, hw, seed=a.seed, device=device)
        for name, agg in models.items():
            row = {"model": name, "frames": frames, **bench_one(agg, images, a.repeats)}
            results.append(row)
            print(f"{name:5s} S={frames:4d}: eager {row['eager_s']:.3f} s, compiled {row['compiled_s']:.3f} s "
                  f"(eager/compiled {row['speedup']:.2f}x wall, {row['speedup_cpu_time']:.2f}x CPU time), "
                  f"first compiled call {row['first_call_s']:.1f} s, "
                  f"{row['unique_graphs']} graphs, max |diff| {row['max_abs_diff']:.1e}", flush=True)
    rec = {
        "command": " ".join(["python", *sys.argv]), "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "machine": {"platform": platform.platform(), "cpu_count": os.cpu_count(), "threads": torch.get_num_threads(),
                    "loadavg_1_5_15_start": load_start, "loadavg_1_5_15_end": os.getloadavg()},
        "torch": torch.__version__, "backend": "inductor", "dynamic": False, "dtype": "float32", "preset": a.preset, "device": a.device, "image_hw": hw,
        "merge": "MergeConfig() (the paper's method)", "repeats": a.repeats, "cold_compile_cache": not a.warm_cache,
        "recompile_limit": torch._dynamo.config.recompile_limit,
        "notes": "eager_s/compiled_s: wall-time medians of interleaved runs, speedup = eager_s / compiled_s; "
                 "*_cpu_s: process CPU time (all threads) of the same runs, less sensitive to other load on a "
                 "shared machine (see loadavg); first_call_s includes compilation; unique_graphs counts dynamo "
                 "graphs (graph breaks split the forward); max_abs_diff: eager vs compiled outputs (LiteVGGT: a "
                 "near-tie in the matching can send a source to another absorber under reordered float sums)",
        "results": results, "total_s": time.perf_counter() - t_start,
    }
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(rec, indent=1))
    print("eager/compiled (wall):", {f"{r['model']}@{r['frames']}": round(r["speedup"], 2) for r in results})
    print("eager/compiled (CPU time):", {f"{r['model']}@{r['frames']}": round(r["speedup_cpu_time"], 2)
                                         for r in results}, f"total {rec['total_s']:.0f} s -> {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

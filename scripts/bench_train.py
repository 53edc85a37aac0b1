#!/usr/bin/env python
"""Training-step time and peak memory: merging on vs off, activation checkpointing on vs off.

The model is the ``cpu`` benchmark preset of :mod:`litevggt.bench` (a 12-layer VGGT of width 64 at
112x112: many frames of few tokens, so that global attention dominates as it does for VGGT-1B at many
frames on a GPU). Every variant trains on the same rendered synthetic batch (one scene of ``--frames``
frames) with the paper's fine-tuning recipe (patch embed, point head frozen; camera + depth loss), through
the real :class:`litevggt.train.Trainer` step (normalisation, forward, loss, backward, per-group clipping,
AdamW); only the data loading is replaced by the fixed batch.

- time: the median of ``--repeats`` steps per variant after ``--warmup`` steps, variants interleaved
  round-robin (so a change in machine load hits all of them alike);
- memory: the peak RSS growth (VmHWM minus VmRSS before the step) of one training step in a fresh
  subprocess per variant.

    python scripts/bench_train.py                      # 32 and 96 frames -> benchmarks/train_cpu.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

VARIANTS = {  # name: (merge preset, activation checkpointing)
    "vggt": ("none", False),
    "vggt_ckpt": ("none", True),
    "lite": ("paper", False),
    "lite_ckpt": ("paper", True),
}


def train_config(frames: int, merge: str, ckpt: bool):
    from litevggt.bench import cpu_preset
    from litevggt.train import DataConfig, OptimConfig, SourceConfig, TrainConfig

    return TrainConfig(
        model=cpu_preset().to_dict(), checkpoint=None, merge=merge,
        freeze=("aggregator.patch_embed.*", "point_head.*"), steps=1000, seed=0, amp="auto",
        gradient_checkpointing=ckpt, optim=OptimConfig(lr_start=1e-5, lr_peak=1e-5, lr_end=1e-5),
        data=DataConfig(sources=(SourceConfig(render_size=(112, 112)),), image_size=112, frames=(frames, frames),
                        images_per_batch=frames, aspects=(1.0, 1.0), augment=False),
        log_every=10 ** 6, checkpoint_every=10 ** 6)


def make_trainer(frames: int, variant: str, batch: dict, out: Path):
    from litevggt.train import Trainer

    merge, ckpt = VARIANTS[variant]
    tr = Trainer(train_config(frames, merge, ckpt), out, device="cpu", tensorboard=False)
    tr.loader.load = lambda plan: batch  # the fixed batch instead of rendering every step
    return tr


def child(args: dict) -> dict:
    torch.set_num_threads(args["threads"])
    from litevggt.bench import proc_status_kib

    batch = torch.load(args["batch"], weights_only=True)
    with tempfile.TemporaryDirectory() as tmp:
        tr = make_trainer(args["frames"], args["variant"], batch, Path(tmp) / "out")
        before = proc_status_kib("VmRSS")
        tr.train_step()
        peak = proc_status_kib("VmHWM")
    return {"rss_before_step_mib": before / 1024, "peak_rss_mib": peak / 1024, "step_growth_mib": (peak - before) / 1024}


def measure_memory(frames: int, variant: str, batch_file: Path, threads: int) -> dict:
    payload = json.dumps({"frames": frames, "variant": variant, "batch": str(batch_file), "threads": threads})
    env = dict(os.environ)
    env["PYTHONPATH"] = str(Path(__file__).resolve().parents[1] / "src") + os.pathsep + env.get("PYTHONPATH", "")
    code = ("import json, sys; sys.path.insert(0, %r); from bench_train import child; "
            "print('RESULT ' + json.dumps(child(json.loads(sys.argv[1]))))" % str(Path(__file__).resolve().parent))
    proc = subprocess.run([sys.executable, "-c", code, payload], capture_output=True, text=True, env=env)
    if proc.returncode != 0:
        raise RuntimeError(f"memory subprocess for {variant} failed: {proc.stderr.strip().splitlines()[-3:]}")
    return json.loads([ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")][-1][7:])


def bench_frames(frames: int, args, tmp: Path) -> dict:
    """All variants at one frame count: interleaved step times, then one memory subprocess each."""
    from litevggt.train import TrainDataset
    from litevggt.train.data import collate

    t0 = time.perf_counter()
    cfg = train_config(frames, "none", False)
    batch = collate([TrainDataset(cfg.data, seed=0)[(0, frames, 1.0)]])
    print(f"[{frames} frames] rendered the batch (1 x {frames} frames of 112x112) in {time.perf_counter() - t0:.1f}s",
          flush=True)
    run: dict = {"frames": frames, "batch": {"B": 1, "frames": frames, "tokens_per_frame": 69, "tokens": 69 * frames},
                 "variants": {}}
    trainers = {v: make_trainer(frames, v, batch, tmp / f"{v}_{frames}") for v in VARIANTS}
    times = {v: [] for v in VARIANTS}
    for r in range(args.warmup + args.repeats):
        for v, tr in trainers.items():
            m = tr.train_step()
            if r >= args.warmup:
                times[v].append(m["step_time_s"])
        print(f"[{frames} frames] round {r + 1}/{args.warmup + args.repeats}: " +
              ", ".join(f"{v} {times[v][-1]:.2f}s" for v in VARIANTS if times[v]), flush=True)
    for v, tr in trainers.items():
        stats = getattr(tr.model.aggregator, "last_merge_stats", None)
        merge, ckpt = VARIANTS[v]
        run["variants"][v] = {
            "merge": merge, "gradient_checkpointing": ckpt, "step_s": [round(x, 4) for x in times[v]],
            "median_step_s": round(statistics.median(times[v]), 4),
            "tokens_in_global_attention": (int(stats.tokens_per_layer.get(1, stats.total_tokens))
                                           if stats is not None else 69 * frames),
            "trainable_parameters": sum(p.numel() for p in tr.model.parameters() if p.requires_grad)}
    del trainers
    if not args.no_memory:
        batch_file = tmp / f"batch_{frames}.pt"
        torch.save(batch, batch_file)
        for v in VARIANTS:
            mem = measure_memory(frames, v, batch_file, args.threads)
            run["variants"][v].update({k: round(x, 1) for k, x in mem.items()})
            print(f"[{frames} frames] memory {v}: peak RSS growth of one step {mem['step_growth_mib']:.0f} MiB", flush=True)
    V = run["variants"]
    t = {v: V[v]["median_step_s"] for v in V}
    ratios = {"step_time_vggt_over_lite": t["vggt"] / t["lite"],
              "step_time_vggt_ckpt_over_lite_ckpt": t["vggt_ckpt"] / t["lite_ckpt"],
              "checkpointing_time_overhead_vggt": t["vggt_ckpt"] / t["vggt"],
              "checkpointing_time_overhead_lite": t["lite_ckpt"] / t["lite"]}
    if not args.no_memory:
        m = {v: V[v]["step_growth_mib"] for v in V}
        ratios.update({"memory_lite_over_vggt": m["lite"] / m["vggt"],
                       "memory_lite_ckpt_over_vggt_ckpt": m["lite_ckpt"] / m["vggt_ckpt"],
                       "memory_ckpt_over_no_ckpt_vggt": m["vggt_ckpt"] / m["vggt"],
                       "memory_ckpt_over_no_ckpt_lite": m["lite_ckpt"] / m["lite"],
                       "memory_lite_ckpt_over_vggt": m["lite_ckpt"] / m["vggt"]})
    run["ratios"] = {k: round(x, 3) for k, x in ratios.items()}
    return run


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", default="32,96", help="comma-separated frame counts (one scene per batch)")
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads (1: on a shared 2-core machine, 2 threads spin against other jobs)")
    ap.add_argument("--no-memory", action="store_true")
    ap.add_argument("--out", default="benchmarks/train_cpu.json")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    frame_counts = [int(x) for x in str(args.frames).split(",") if x.strip()]
    t_start = time.perf_counter()
    record: dict = {
        "command": "python scripts/bench_train.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "machine": {"platform": platform.platform(), "cpu_count": os.cpu_count(), "threads": args.threads,
                    "load_average_at_start": [round(x, 2) for x in os.getloadavg()] if hasattr(os, "getloadavg") else None},
        "torch": torch.__version__, "device": "cpu", "dtype": "float32",
        "preset": "cpu (litevggt.bench.cpu_preset: 12 layers, width 64, 2 heads) at 112x112",
        "recipe": "paper fine-tuning through litevggt.train.Trainer.train_step: patch embed + point head frozen; "
                  "camera (5.0, l1) + depth (grad, valid_range 0.98) loss; per-group clipping; AdamW; merge 'paper' "
                  "(GA, plans at global layers 0 and 6 of 12) or 'none'",
        "time": "median of --repeats steps after --warmup, variants interleaved round-robin",
        "memory": "peak RSS growth (VmHWM - VmRSS before the step) of one training step in a fresh subprocess",
        "runs": [],
    }
    with tempfile.TemporaryDirectory() as tmp:
        for frames in frame_counts:
            record["runs"].append(bench_frames(frames, args, Path(tmp)))
            print(json.dumps(record["runs"][-1]["ratios"]), flush=True)
    record["machine"]["load_average_at_end"] = [round(x, 2) for x in os.getloadavg()] if hasattr(os, "getloadavg") else None
    record["wall_s"] = round(time.perf_counter() - t_start, 1)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    from litevggt.io import atomic_write
    with atomic_write(out, "w") as f:
        f.write(json.dumps(record, indent=1) + "\n")
    print(f"wrote {out} in {record['wall_s']}s")
    return 0


if __name__ == "__main__":
    sys.exit(main())

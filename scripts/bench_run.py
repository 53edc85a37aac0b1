#!/usr/bin/env python
"""Where the time of one `litevggt reconstruct` run goes: model build, image loading, inference, export.

Runs the command line in this process on the bundled default scene (rendered, written as PNGs) and
reads the stage times from the run's summary.json. The default is the VGGT-1B architecture with
random weights (the field of view fixed, as for the demo model) at 518 px, 8 frames, on the CPU:
about 5 minutes on 2 cores. Writes JSON to benchmarks/ and prints the shares.

    python scripts/bench_run.py                                  # vggt-1b, 8 frames, CPU
    python scripts/bench_run.py --config tiny --frames 32 --resolution 140
"""
import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import torch

from litevggt.cli import main as cli_main
from litevggt.data.synthetic import render_scene, write_image_folder


def run(config: str, frames: int, resolution: int, colmap_format: str, extra: list) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        scene = render_scene(num_frames=frames, height=resolution * 3 // 4 // 14 * 14, width=resolution,
                             trajectory="orbit", seed=0)
        write_image_folder(scene, Path(tmp) / "scene")
        out = Path(tmp) / "rec"
        t0 = time.perf_counter()
        code = cli_main(["--quiet", "reconstruct", str(Path(tmp) / "scene" / "frame_*.png"), "--out", str(out),
                         "--config", config, "--resolution", str(resolution), "--device", "cpu",
                         "--colmap-format", colmap_format, *extra])
        wall = time.perf_counter() - t0
        if code != 0:
            raise SystemExit(f"reconstruct failed with exit code {code}")
        summary = json.loads((out / "summary.json").read_text())
        sizes = {p.relative_to(out).parts[0]: 0 for p in out.rglob("*") if p.is_file()}
        for p in out.rglob("*"):
            if p.is_file():
                sizes[p.relative_to(out).parts[0]] += p.stat().st_size
    t = summary["timing_s"]
    stages = {k: t[k] for k in ("model_s", "load_s", "inference_s", "export_s")}
    return {"colmap_format": colmap_format, "wall_s": wall, "stages_s": stages,
            "export_share_of_total": t["export_s"] / t["total_s"],
            "export_share_without_model_build": t["export_s"] / (t["total_s"] - t["model_s"]),
            "points": summary["points"], "bytes": sizes, "image_hw": summary["input"]["image_hw"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="vggt-1b")
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--resolution", type=int, default=518)
    ap.add_argument("--formats", default="bin,txt", help="COLMAP formats to compare")
    ap.add_argument("--out", default="benchmarks/run_stages_cpu.json")
    args = ap.parse_args()
    runs = [run(args.config, args.frames, args.resolution, f, []) for f in args.formats.split(",")]
    doc = {"machine": {"platform": platform.platform(), "processor": platform.machine(),
                       "threads": torch.get_num_threads(), "torch": torch.__version__, "python": sys.version.split()[0]},
           "command": " ".join(sys.argv), "config": args.config, "frames": args.frames,
           "resolution": args.resolution, "runs": runs}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(doc, indent=1) + "\n")
    print(f"{args.config}, {args.frames} frames at {runs[0]['image_hw']}, CPU ({torch.get_num_threads()} threads)")
    print("| COLMAP | model s | load s | inference s | export s | export / run | export / run without model build |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for r in runs:
        s = r["stages_s"]
        print(f"| {r['colmap_format']} | {s['model_s']:.1f} | {s['load_s']:.2f} | {s['inference_s']:.1f} | "
              f"{s['export_s']:.2f} | {100 * r['export_share_of_total']:.1f}% | "
              f"{100 * r['export_share_without_model_build']:.1f}% |")
    return 0


if __name__ == "__main__":
    sys.exit(main())

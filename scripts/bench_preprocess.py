#!/usr/bin/env python
"""Image loading and preprocessing for 1000 frames: upstream's path against ours, and the resamplers we dropped.

Variants, run interleaved (round-robin, --repeats rounds) on the same files, each timed as wall time for all
frames (decode + resize + tensor):

- ``upstream_serial``: upstream VGGT's algorithm as it runs there: one file after another, Pillow decode, RGBA
  onto white, ``convert("RGB")``, BICUBIC resize, / 255 (``load_and_preprocess_images(..., num_workers=1)``,
  which is upstream's tensor bit for bit; tests/test_preprocess_upstream.py);
- ``ours_threads_N``: the same pixels, decoded and resized in N threads (the default: min(8, CPUs));
- ``opencv_cubic`` and ``opencv_torch_antialias``: the two resamplers litevggt had before (OpenCV decode, then
  ``cv2.INTER_CUBIC`` or torch's antialiased bicubic), for the record: they are not upstream's pixels (mean and
  max difference to upstream's tensor are reported) and are no longer in the library.

Frames: --distinct synthetic photos (rendered room textures at --size, JPEG quality 90), listed --frames times
in all (the page cache holds them: decode and resize are what is measured). Writes JSON (and a bar plot when
matplotlib is installed).

    python scripts/bench_preprocess.py                           # 1000 frames of 1920x1080, ~4 minutes on 2 cores
    python scripts/bench_preprocess.py --frames 200 --repeats 1  # a quick look
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

from litevggt.utils.images import load_and_preprocess_images, resized_hw


def make_frames(folder: Path, distinct: int, size: tuple[int, int]) -> list[Path]:
    from litevggt.data.synthetic import render_scene

    w, h = size
    scene = render_scene(num_frames=distinct, height=h // 4, width=w // 4, seed=0)
    paths = []
    for i, im in enumerate((scene.images.permute(0, 2, 3, 1).numpy() * 255).round().astype(np.uint8)):
        big = Image.fromarray(im).resize((w, h), Image.Resampling.BICUBIC)
        noise = np.random.default_rng(i).normal(0, 6, (h, w, 3))  # sensor-like detail for the decoder
        big = Image.fromarray(np.clip(np.asarray(big) + noise, 0, 255).astype(np.uint8))
        p = folder / f"frame_{i:03d}.jpg"
        big.save(p, quality=90)
        paths.append(p)
    return paths


def opencv_path(paths: list[Path], antialias: bool, target: int = 518, patch: int = 14) -> torch.Tensor:
    """What litevggt did before (crop mode, same sizes): OpenCV decode, then one of its two resamplers."""
    out = []
    for p in paths:
        bgr = cv2.imread(str(p), cv2.IMREAD_COLOR)
        rgb = np.ascontiguousarray(bgr[:, :, ::-1])
        h, w = resized_hw(rgb.shape[:2], "crop", target, patch)
        if antialias:
            t = torch.from_numpy(rgb).permute(2, 0, 1)[None].float()
            t = F.interpolate(t, size=(h, w), mode="bicubic", align_corners=False, antialias=True)[0]
            t = t.round_().clamp_(0, 255) / 255
        else:
            t = torch.from_numpy(cv2.resize(rgb, (w, h), interpolation=cv2.INTER_CUBIC)).permute(2, 0, 1).float() / 255
        if h > target:
            top = (h - target) // 2
            t = t[:, top : top + target]
        out.append(t)
    return torch.stack(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--distinct", type=int, default=50)
    ap.add_argument("--size", type=int, nargs=2, default=(1920, 1080), metavar=("W", "H"))
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--threads", type=int, nargs="+", default=None, help="thread counts of ours (default: 2 and the default)")
    ap.add_argument("--out", default="benchmarks/preprocess_cpu.json")
    args = ap.parse_args()
    cpus = os.cpu_count() or 1
    threads = args.threads or sorted({2, min(8, cpus)})

    with tempfile.TemporaryDirectory() as tmp:
        distinct = make_frames(Path(tmp), args.distinct, tuple(args.size))
        paths = [distinct[i % len(distinct)] for i in range(args.frames)]
        variants = {"upstream_serial": lambda: load_and_preprocess_images(paths, num_workers=1)}
        for n in threads:
            variants[f"ours_threads_{n}"] = lambda n=n: load_and_preprocess_images(paths, num_workers=n)
        variants["opencv_cubic"] = lambda: opencv_path(paths, antialias=False)
        variants["opencv_torch_antialias"] = lambda: opencv_path(paths, antialias=True)
        times: dict[str, list[float]] = {k: [] for k in variants}
        reference = None
        diffs: dict[str, dict[str, float]] = {}
        for r in range(args.repeats):
            for name, fn in variants.items():
                t0 = time.perf_counter()
                x = fn()
                times[name].append(time.perf_counter() - t0)
                print(f"round {r} {name}: {times[name][-1]:.1f} s", flush=True)
                if reference is None:
                    reference = x
                if r == 0:
                    d = (x - reference).abs()
                    diffs[name] = {"equal_to_upstream": bool(torch.equal(x, reference)),
                                   "max_abs_diff_255": float(d.max()) * 255, "mean_abs_diff_255": float(d.mean()) * 255}
                del x
    base = statistics.median(times["upstream_serial"])
    rows = {k: {"median_s": statistics.median(v), "all_s": v, "ms_per_frame": 1e3 * statistics.median(v) / args.frames,
                "speedup_vs_upstream": base / statistics.median(v), **diffs[k]} for k, v in times.items()}
    record = {"what": "load + preprocess (crop, 518) of --frames JPEG files, wall time; see scripts/bench_preprocess.py",
              "frames": args.frames, "distinct_files": args.distinct, "size_wh": list(args.size), "repeats": args.repeats,
              "machine": {"cpus": cpus, "platform": platform.platform(), "python": sys.version.split()[0],
                          "torch": torch.__version__, "pillow": Image.__version__, "opencv": cv2.__version__},
              "variants": rows}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(record, indent=1) + "\n")
    for k, v in rows.items():
        print(f"{k:24s} {v['median_s']:7.1f} s  {v['ms_per_frame']:6.1f} ms/frame  x{v['speedup_vs_upstream']:.2f}  "
              f"upstream's pixels: {v['equal_to_upstream']} (max {v['max_abs_diff_255']:.0f}/255)")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not installed: no plot (pip install 'litevggt[plot]')")
        return
    fig, ax = plt.subplots(figsize=(7, 3))
    names = list(rows)
    ax.barh(names, [rows[k]["median_s"] for k in names], color=["C0" if rows[k]["equal_to_upstream"] else "C7" for k in names])
    ax.set_xlabel(f"seconds for {args.frames} frames of {args.size[0]}x{args.size[1]} JPEG ({cpus} CPUs)")
    ax.set_title("load + preprocess (blue: upstream's pixels, grey: not)")
    fig.tight_layout()
    fig.savefig(Path(args.out).with_suffix(".png"), dpi=120)


if __name__ == "__main__":
    main()

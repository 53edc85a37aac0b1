#!/usr/bin/env python
"""CPU cost of the file exports (litevggt.io) for S frames of random 518x392 predictions.

Stages, per S: points_from_depth with the default confidence threshold (50th percentile) -> the
dense cloud; write_ply of the dense cloud; points_from_depth with a per-frame budget -> the sparse
cloud; the COLMAP model of the sparse cloud as binary and as text; the COLMAP model of the dense
cloud (the old, unbounded behaviour) as text and as binary; write_cameras_json; write_depth (with
confidences). Medians over --repeats runs (the unbounded COLMAP models: one run). Writes JSON to
benchmarks/ and prints a table.

    python scripts/bench_export.py                  # S = 10 and 50, ~1 minute
    python scripts/bench_export.py --frames 10 --repeats 5
"""
import argparse
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable, Dict, List

import numpy as np
import torch

from litevggt.io import (
    atomic_write_json,
    colmap_image_names,
    points_from_depth,
    write_cameras_json,
    write_colmap_model,
    write_depth,
    write_ply,
)
from litevggt.utils.geometry import quat_to_mat

H, W = 392, 518


def _inputs(S: int, seed: int = 0) -> dict:
    """Random depth / conf / images and cameras looking roughly at the origin."""
    rng = np.random.default_rng(seed)
    R = quat_to_mat(rng.normal(size=(S, 4)))  # [S, 3, 3]
    t = np.tile([0.0, 0.0, 3.0], (S, 1)) + 0.1 * rng.normal(size=(S, 3))  # [S, 3]
    E = np.concatenate([R, t[:, :, None]], axis=2).astype(np.float32)  # [S, 3, 4]
    K = np.zeros((S, 3, 3), dtype=np.float32)
    K[:, 0, 0] = K[:, 1, 1] = 0.9 * W
    K[:, 0, 2], K[:, 1, 2], K[:, 2, 2] = W / 2, H / 2, 1.0
    return {
        "depth": rng.uniform(1.0, 5.0, (S, H, W)).astype(np.float32),
        "conf": rng.uniform(1.0, 10.0, (S, H, W)).astype(np.float32),
        "images": rng.integers(0, 256, (S, H, W, 3), dtype=np.uint8),
        "extrinsics": E,
        "intrinsics": K,
        "names": colmap_image_names([f"frame {i:04d}.png" for i in range(S)]),
    }


def _time(fn: Callable[[], object], repeats: int) -> tuple:
    runs: List[float] = []
    out = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        runs.append(time.perf_counter() - t0)
    return statistics.median(runs), runs, out


def _bytes(paths) -> int:
    return int(sum(os.path.getsize(p) for p in paths))


def bench(S: int, repeats: int, budget: int, root: Path) -> dict:
    x = _inputs(S)
    E, K, names, hw = x["extrinsics"], x["intrinsics"], x["names"], (H, W)
    sec: Dict[str, float] = {}
    runs: Dict[str, List[float]] = {}
    size: Dict[str, int] = {}

    def stage(key: str, fn: Callable[[], object], n: int = repeats):
        sec[key], runs[key], out = _time(fn, n)
        return out

    dense, dense_rgb = stage("points_from_depth_dense", lambda: points_from_depth(
        x["depth"], E, K, x["images"], conf=x["conf"], conf_threshold=50.0))
    stage("write_ply_dense", lambda: write_ply(root / "points.ply", dense, dense_rgb))
    size["ply_dense"] = _bytes([root / "points.ply"])

    sparse, sparse_rgb = stage("points_from_depth_sparse", lambda: points_from_depth(
        x["depth"], E, K, x["images"], conf=x["conf"], conf_threshold=50.0, max_points_per_frame=budget))
    for binary, ext in ((True, "bin"), (False, "txt")):
        folder = root / f"sparse_{ext}"
        stage(f"colmap_{ext}_sparse", lambda: write_colmap_model(folder, E, K, hw, names, sparse, sparse_rgb,
                                                                 binary=binary))
        size[f"colmap_{ext}_sparse"] = _bytes(folder.iterdir())
    for binary, ext in ((False, "txt"), (True, "bin")):  # the old, unbounded model: one run each
        folder = root / f"dense_{ext}"
        stage(f"colmap_{ext}_dense", lambda: write_colmap_model(folder, E, K, hw, names, dense, dense_rgb,
                                                                binary=binary), 1)
        size[f"colmap_{ext}_dense"] = _bytes(folder.iterdir())
        for p in folder.iterdir():
            p.unlink()  # keep the temporary disk use down

    stage("write_cameras_json", lambda: write_cameras_json(
        root / "cameras.json", E, K, [f"frame {i:04d}.png" for i in range(S)], hw,
        frame_extra=[{"original_name": f"frame {i:04d}.png", "colmap_name": names[i]} for i in range(S)]))
    size["cameras_json"] = _bytes([root / "cameras.json"])

    stage("write_depth", lambda: write_depth(root, names, x["depth"], x["conf"]))
    for kind, folder, suffix in (("depth_npy", "depth", ".npy"), ("depth_png", "depth", ".png"),
                                 ("depth_json", "depth", ".json"), ("conf_npy", "conf", ".npy")):
        size[kind] = _bytes(p for p in (root / folder).iterdir() if p.suffix == suffix)
    return {"frames": S, "image_hw": [H, W], "points": {"dense": int(dense.shape[0]), "sparse": int(sparse.shape[0])},
            "per_frame_budget": budget, "seconds": sec, "runs_s": runs, "bytes": size}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, nargs="+", default=[10, 50])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--budget", type=int, default=5000, help="max_points_per_frame of the sparse cloud")
    ap.add_argument("--out", default="benchmarks/export_cpu.json")
    a = ap.parse_args()

    results = []
    t_all = time.perf_counter()
    for S in a.frames:
        with tempfile.TemporaryDirectory(prefix="litevggt-bench-export-") as tmp:
            results.append(bench(S, a.repeats, a.budget, Path(tmp)))
    rec = {
        "command": " ".join(["python", *sys.argv]),
        "machine": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "repeats": a.repeats,
        "note": "seconds are medians over `repeats` runs (colmap_*_dense: one run); bytes per file kind; "
                "the sparse cloud is points_from_depth(conf_threshold=50, max_points_per_frame=budget)",
        "total_s": time.perf_counter() - t_all,
        "results": results,
    }
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out, rec)

    keys = list(results[0]["seconds"])
    print(f"{'stage':28s}" + "".join(f"{'S=' + str(r['frames']) + ' s':>12s}{'MB':>9s}" for r in results))
    size_key = {"write_ply_dense": "ply_dense", "write_cameras_json": "cameras_json"}
    for k in keys:
        row = f"{k:28s}"
        for r in results:
            sk = size_key.get(k, k.replace("write_", ""))
            mb = r["bytes"].get(sk)
            if k == "write_depth":
                mb = sum(v for kk, v in r["bytes"].items() if kk.startswith(("depth_", "conf_")))
            row += f"{r['seconds'][k]:12.3f}" + (f"{mb / 1e6:9.1f}" if mb is not None else f"{'':9s}")
        print(row)
    print("points: " + ", ".join(f"S={r['frames']}: dense {r['points']['dense']}, sparse {r['points']['sparse']}"
                                 for r in results))
    print(f"wrote {out} ({rec['total_s']:.1f} s in all)")


if __name__ == "__main__":
    main()

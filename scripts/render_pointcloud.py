#!/usr/bin/env python
"""Render a picture of a reconstruction folder written by `litevggt reconstruct` / `litevggt demo`:
the coloured point cloud (points.ply) and the camera centres (cameras.json), seen from above and
from the side. Needs matplotlib (pip install 'litevggt[plot]').

    python scripts/render_pointcloud.py demo_out --out docs/demo_reconstruction.png
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from litevggt.io import read_cameras_json, read_ply


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folder")
    ap.add_argument("--out", default=None, help="PNG path (default FOLDER/reconstruction.png)")
    ap.add_argument("--max-points", type=int, default=60000)
    ap.add_argument("--title", default=None)
    a = ap.parse_args()
    try:
        import matplotlib
    except ImportError:
        sys.exit("render_pointcloud.py needs matplotlib: pip install 'litevggt[plot]'")
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = Path(a.folder)
    pts, cols = read_ply(folder / "points.ply")
    cams = read_cameras_json(folder / "cameras.json")
    centres = cams["world_from_camera"][:, :3, 3]
    rng = np.random.default_rng(0)
    if len(pts) > a.max_points:
        keep = rng.choice(len(pts), a.max_points, replace=False)
        pts, cols = pts[keep], cols[keep]
    c = cols / 255.0 if cols is not None else None
    fig, axes = plt.subplots(1, 2, figsize=(11, 5))
    for ax, (i, j, name) in zip(axes, [(0, 2, "top view (x, z)"), (0, 1, "side view (x, y)")]):
        ax.scatter(pts[:, i], pts[:, j], c=c, s=0.3, linewidths=0)
        ax.plot(centres[:, i], centres[:, j], "r.-", ms=6, label="cameras")
        ax.set_title(name)
        ax.set_aspect("equal", adjustable="datalim")
        ax.invert_yaxis() if j == 1 else None
        ax.legend(loc="upper right")
    fig.suptitle(a.title or f"{folder.name}: {len(pts)} points, {len(centres)} cameras")
    fig.tight_layout()
    out = Path(a.out) if a.out else folder / "reconstruction.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()

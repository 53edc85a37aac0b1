"""Write a `SyntheticScene` in a benchmark's folder layout.

So that the readers of `litevggt.eval.datasets` and ``litevggt eval`` run end to end without the real
data sets:

- `write_scannet`: the processed ScanNet layout FastVGGT reads::

      ROOT/scene0000_00/color/<i>.jpg                 RGB (JPEG, as ScanNet's exports)
      ROOT/scene0000_00/depth/<i>.png                 uint16 millimetres (0 = invalid)
      ROOT/scene0000_00/pose/<i>.txt                  4x4 world-from-camera
      ROOT/scene0000_00/intrinsic/intrinsic_color.txt 4x4 (and intrinsic_depth.txt, the same)
      ROOT/scene0000_00/scene0000_00_vh_clean_2.ply   the reference cloud (vertices only)

- `write_7scenes`: the Microsoft 7-Scenes layout::

      ROOT/<scene>/seq-01/frame-000000.color.png      RGB (PNG)
      ROOT/<scene>/seq-01/frame-000000.depth.png      uint16 millimetres, 65535 = invalid
      ROOT/<scene>/seq-01/frame-000000.pose.txt       4x4 world-from-camera
      ROOT/<scene>/TestSplit.txt                      'sequence1' (the sequences written so far)

  7-Scenes ships no intrinsics: its protocol fixes ``fx = fy = 525, cx = 320, cy = 240`` at 640 x 480
  (scaled with the image size by the reader). The scene must therefore be rendered with those intrinsics:
  4:3 images with `SEVEN_SCENES_FOV_X` (see `render_for_7scenes`); other intrinsics are refused.

Every file is written under a temporary name and renamed into place.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Union

import cv2
import numpy as np
import torch

from ..io import atomic_write_bytes, write_ply
from .synthetic import SyntheticScene, render_scene

PathLike = Union[str, os.PathLike]

__all__ = ["write_scannet", "write_7scenes", "render_for_7scenes", "SEVEN_SCENES_FOV_X"]

#: Horizontal field of view (degrees) of the 7-Scenes protocol camera (525 px focal length at 640 px width).
SEVEN_SCENES_FOV_X = math.degrees(2.0 * math.atan(320.0 / 525.0))


def _rgb_u8(scene: SyntheticScene) -> np.ndarray:
    imgs = (scene.images.detach().float().clamp(0, 1) * 255.0).round().to(torch.uint8)  # [S, 3, H, W]
    return imgs.permute(0, 2, 3, 1).cpu().numpy()  # [S, H, W, 3]


def _depth_mm(depth: np.ndarray, invalid: int) -> np.ndarray:
    mm = np.round(depth * 1000.0)
    bad = ~np.isfinite(mm) | (mm <= 0) | (mm >= 65535)
    mm = np.where(bad, invalid, mm)
    return mm.astype(np.uint16)


def _encode(img: np.ndarray, ext: str, params=()) -> bytes:
    ok, enc = cv2.imencode(ext, img, list(params))
    if not ok:
        raise RuntimeError(f"OpenCV could not encode an image as {ext}")
    return enc.tobytes()


def _matrix_text(M: np.ndarray) -> bytes:
    return ("\n".join(" ".join(f"{v:.9g}" for v in row) for row in M) + "\n").encode()


def _world_from_camera(scene: SyntheticScene) -> np.ndarray:
    E = scene.extrinsics.detach().cpu().double().numpy()  # [S, 3, 4]
    R, t = E[:, :, :3], E[:, :, 3]
    P = np.tile(np.eye(4), (len(E), 1, 1))
    P[:, :3, :3] = np.swapaxes(R, 1, 2)
    P[:, :3, 3] = -np.einsum("sji,sj->si", R, t)
    return P


def write_scannet(scene: SyntheticScene, root: PathLike, name: str = "scene0000_00", jpeg_quality: int = 95) -> Path:
    """Write ``scene`` as ``ROOT/<name>/`` in the processed ScanNet layout; returns the scene folder."""
    if not isinstance(scene, SyntheticScene):
        raise TypeError(f"scene must be a SyntheticScene; got {type(scene).__name__}")
    d = Path(root) / name
    for sub in ("color", "depth", "pose", "intrinsic"):
        (d / sub).mkdir(parents=True, exist_ok=True)
    rgb = _rgb_u8(scene)
    depth = scene.depth.detach().cpu().double().numpy()
    P = _world_from_camera(scene)
    for i in range(scene.num_frames):
        atomic_write_bytes(d / "color" / f"{i}.jpg", _encode(cv2.cvtColor(rgb[i], cv2.COLOR_RGB2BGR), ".jpg",
                                                             (cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality))))
        atomic_write_bytes(d / "depth" / f"{i}.png", _encode(_depth_mm(depth[i], 0), ".png"))
        atomic_write_bytes(d / "pose" / f"{i}.txt", _matrix_text(P[i]))
    K = np.eye(4)
    K[:3, :3] = scene.intrinsics[0].detach().cpu().double().numpy()
    atomic_write_bytes(d / "intrinsic" / "intrinsic_color.txt", _matrix_text(K))
    atomic_write_bytes(d / "intrinsic" / "intrinsic_depth.txt", _matrix_text(K))
    write_ply(d / f"{name}_vh_clean_2.ply", scene.points.detach().cpu().double().numpy(),
              scene.colors.detach().cpu().float().clamp(0, 1).numpy())
    return d


def render_for_7scenes(num_frames: int = 8, height: int = 84, width: int = 112, trajectory: str = "handheld",
                       seed: int = 0, **kwargs) -> SyntheticScene:
    """`render_scene` with the 7-Scenes protocol camera (4:3 images required)."""
    if height * 4 != width * 3:
        raise ValueError(f"7-Scenes images are 4:3 (the protocol intrinsics are for 640x480); got {width}x{height}")
    return render_scene(num_frames, height, width, trajectory, seed, fov_x_degrees=SEVEN_SCENES_FOV_X, **kwargs)


def write_7scenes(scene: SyntheticScene, root: PathLike, scene_name: str = "synthetic", seq: int = 1) -> Path:
    """Write ``scene`` as ``ROOT/<scene_name>/seq-<seq>/`` in the 7-Scenes layout; returns the sequence folder.

    Raises:
        ValueError: when the scene's intrinsics are not the protocol's (``525 * W / 640``, centre ``W/2, H/2``).
    """
    if not isinstance(scene, SyntheticScene):
        raise TypeError(f"scene must be a SyntheticScene; got {type(scene).__name__}")
    H, W = scene.image_size
    K = scene.intrinsics.detach().cpu().double().numpy()
    want = np.array([[525.0 * W / 640, 0, 320.0 * W / 640], [0, 525.0 * H / 480, 240.0 * H / 480], [0, 0, 1]])
    if not np.allclose(K, want[None], rtol=1e-4, atol=1e-4):
        raise ValueError("7-Scenes has fixed intrinsics (fx = fy = 525, cx = 320, cy = 240 at 640x480, scaled to "
                         f"{W}x{H}: {want[0, 0]:.4g}, {want[1, 1]:.4g}, {want[0, 2]:.4g}, {want[1, 2]:.4g}); render the "
                         f"scene with render_for_7scenes(); got fx={K[0, 0, 0]:.4g} fy={K[0, 1, 1]:.4g} "
                         f"cx={K[0, 0, 2]:.4g} cy={K[0, 1, 2]:.4g}")
    if not 1 <= int(seq) <= 99:
        raise ValueError(f"seq must be in 1..99; got {seq!r}")
    d = Path(root) / scene_name / f"seq-{int(seq):02d}"
    d.mkdir(parents=True, exist_ok=True)
    rgb = _rgb_u8(scene)
    depth = scene.depth.detach().cpu().double().numpy()
    P = _world_from_camera(scene)
    for i in range(scene.num_frames):
        stem = f"frame-{i:06d}"
        atomic_write_bytes(d / f"{stem}.color.png", _encode(cv2.cvtColor(rgb[i], cv2.COLOR_RGB2BGR), ".png"))
        atomic_write_bytes(d / f"{stem}.depth.png", _encode(_depth_mm(depth[i], 65535), ".png"))
        atomic_write_bytes(d / f"{stem}.pose.txt", _matrix_text(P[i]))
    seqs = sorted(int(p.name[4:]) for p in d.parent.iterdir() if p.is_dir() and p.name.startswith("seq-")
                  and p.name[4:].isdigit())
    atomic_write_bytes(d.parent / "TestSplit.txt", "".join(f"sequence{s}\n" for s in seqs).encode())
    return d

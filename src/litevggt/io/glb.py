"""A GLB scene of a reconstruction: coloured points and camera frustums (``reconstruct --glb``).

One binary glTF file (``scene.glb``) that any glTF viewer opens (Blender, three.js editor, Windows 3D
Viewer, gltf-viewer, ...), built with trimesh (``pip install 'litevggt[glb]'``):

- ``points``: one point cloud (glTF ``POINTS`` primitive) with per-point RGBA colours, at most
  ``max_points`` points (a seeded uniform subset of the confidence-filtered points);
- ``camera_000``, ``camera_001``, ...: one frustum mesh per frame (a pyramid with its apex at the camera
  centre, the base ``frustum_scale`` in front of it with the image's aspect and field of view),
  coloured from blue (first frame) to red (last).

**Orientation.** glTF is right-handed with +Y up and cameras looking along -Z. litevggt's world is
VGGT's: the first camera's OpenCV frame (x right, y down, z forward). The scene is written in the
**first camera's frame with OpenGL axes**: ``X_glb = diag(1, -1, -1) (R_0 X + t_0)``, so that a
viewer opens it upright, looking from the first camera into the scene (upstream VGGT's GLB export
applies the same flip). `OPENCV_TO_GLTF` is that matrix; `glb_transform` the full 4x4.
"""

from __future__ import annotations

from typing import Any, Optional

import numpy as np

from ._common import PathLike, atomic_write_bytes

__all__ = ["OPENCV_TO_GLTF", "glb_transform", "frustum_mesh", "write_glb", "require_trimesh"]

OPENCV_TO_GLTF = np.diag([1.0, -1.0, -1.0])
"""Axes of an OpenCV camera frame (y down, z forward) -> glTF's (y up, camera along -z)."""


def require_trimesh():
    """Import trimesh, or raise ImportError with the install hint."""
    try:
        import trimesh
    except ImportError as e:
        raise ImportError("the GLB export needs trimesh: pip install 'litevggt[glb]'") from e
    return trimesh


def glb_transform(first_extrinsic: np.ndarray) -> np.ndarray:
    """``[4, 4]`` world -> GLB: into the first camera's frame, then OpenCV -> glTF axes."""
    T = np.eye(4)
    T[:3, :4] = np.asarray(first_extrinsic, dtype=np.float64)[:3, :4]
    G = np.eye(4)
    G[:3, :3] = OPENCV_TO_GLTF
    return G @ T


def frustum_mesh(K: np.ndarray, hw: tuple[int, int], scale: float) -> tuple[np.ndarray, np.ndarray]:
    """A camera pyramid in its own OpenCV frame: ``(vertices [5, 3], faces [8, 3])``; the apex at the
    origin, the base (the image's corners) at depth ``scale``; each side face in both windings so that
    viewers that cull back faces still show it."""
    H, W = hw
    corners = np.array([[0, 0], [W - 1, 0], [W - 1, H - 1], [0, H - 1]], dtype=np.float64)  # pixel (x, y)
    rays = np.concatenate([(corners - K[:2, 2]) / np.diag(K)[:2], np.ones((4, 1))], 1)  # [4, 3] at z = 1
    v = np.concatenate([np.zeros((1, 3)), rays * scale])  # [5, 3]
    sides = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 1]])
    return v, np.concatenate([sides, sides[:, ::-1]])


def write_glb(path: PathLike, points: Any, colors: Any, extrinsics: Any, intrinsics: Any, image_size_hw: Any,
              max_points: int = 500_000, frustum_scale: Optional[float] = None,
              generator: Optional[np.random.Generator] = None) -> dict:
    """Write the GLB scene (see the module docstring), atomically.

    Args:
        path: the ``.glb`` file.
        points: ``[M, 3]`` world points (already confidence-filtered); colors: ``[M, 3]`` uint8 or
            float in [0, 1].
        extrinsics: ``[S, 3, 4]`` camera-from-world (OpenCV axes); intrinsics: ``[S, 3, 3]``.
        image_size_hw: ``(H, W)`` of the images the intrinsics belong to.
        max_points: at most this many points (a uniform subset, drawn with ``generator``; default seed 0).
        frustum_scale: frustum depth in world units; default 5% of the points' extent (the 2nd to 98th
            percentile box's diagonal), or 0.1 without points.

    Returns:
        ``{"points": written point count, "cameras": S, "bytes": file size}``.
    """
    trimesh = require_trimesh()
    from ._common import check_cameras, colors_uint8, to_numpy

    E, K = check_cameras(extrinsics, intrinsics)
    pts = to_numpy(points, "points").astype(np.float64).reshape(-1, 3)
    col = colors_uint8(to_numpy(colors, "colors").reshape(-1, 3), "colors")
    if col.shape[0] != pts.shape[0]:
        raise ValueError(f"colors must be [{pts.shape[0]}, 3] (one per point); got {col.shape}")
    if not isinstance(max_points, int) or max_points < 1:
        raise ValueError(f"max_points must be an integer >= 1; got {max_points!r}")
    keep = np.isfinite(pts).all(1)
    pts, col = pts[keep], col[keep]
    if pts.shape[0] > max_points:
        rng = generator if generator is not None else np.random.default_rng(0)
        sel = np.sort(rng.choice(pts.shape[0], max_points, replace=False))
        pts, col = pts[sel], col[sel]
    hw = tuple(int(v) for v in np.asarray(image_size_hw).reshape(-1)[:2])
    if frustum_scale is None:
        if pts.shape[0]:
            lo, hi = np.percentile(pts, [2, 98], axis=0)
            frustum_scale = 0.05 * float(np.linalg.norm(hi - lo)) or 0.1
        else:
            frustum_scale = 0.1
    G = glb_transform(E[0])  # [4, 4]
    scene = trimesh.Scene()
    if pts.shape[0]:
        gp = pts @ G[:3, :3].T + G[:3, 3]  # [M, 3]
        rgba = np.concatenate([col, np.full((col.shape[0], 1), 255, np.uint8)], 1)
        scene.add_geometry(trimesh.PointCloud(gp, colors=rgba), geom_name="points", node_name="points")
    S = E.shape[0]
    for i in range(S):  # per camera
        v, f = frustum_mesh(K[i], hw, frustum_scale)
        R, t = E[i, :, :3], E[i, :, 3]
        world = (v - t) @ R  # [5, 3] camera -> world: R^T (v - t)
        gv = world @ G[:3, :3].T + G[:3, 3]
        c = np.array([255 * i / max(S - 1, 1), 60, 255 * (1 - i / max(S - 1, 1)), 255]).astype(np.uint8)
        mesh = trimesh.Trimesh(gv, f, process=False, face_colors=np.tile(c, (f.shape[0], 1)))
        scene.add_geometry(mesh, geom_name=f"camera_{i:03d}", node_name=f"camera_{i:03d}")
    data = scene.export(file_type="glb")
    atomic_write_bytes(path, data)
    return {"points": int(pts.shape[0]), "cameras": int(S), "bytes": len(data)}

"""Exports of VGGT predictions: cameras JSON, depth maps, world point clouds.

Conventions (shared by every writer in `litevggt.io`):

- Extrinsics are **camera-from-world** ``[R | t]`` (``X_cam = R X_world + t``) in OpenCV camera axes
  (x right, y down, z forward), ``[S, 3, 4]`` (a ``[S, 4, 4]`` input is accepted too).
- Intrinsics are pinhole ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``, ``[S, 3, 3]``, in pixels, with
  **pixel centres at integer coordinates** (pixel ``u`` is at ``u``), as VGGT and
  `litevggt.utils.geometry` use them. Only the COLMAP files shift this by half a pixel
  (see `litevggt.io.colmap`).
- Every file is written atomically (`litevggt.io.atomic_write`): a crash leaves either the
  previous file or none, never a truncated file under the final name.
- Inputs are numpy arrays; torch tensors on any device are accepted too and copied to numpy
  (duck-typed on ``.detach()`` / ``.cpu()``; float16/bfloat16 become float32).
"""

from __future__ import annotations

import json
import logging
import os
import re
from pathlib import Path, PurePosixPath
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import cv2
import numpy as np

from ..utils.geometry import closed_form_inverse_se3, unproject_depth_map_to_point_map
from ..validation import check_int
from ._common import (PathLike, atomic_write, atomic_write_json, check_cameras, check_names, colors_uint8,
                      image_sizes, to_numpy)

logger = logging.getLogger(__name__)

__all__ = [
    "unique_stems",
    "write_cameras_json",
    "read_cameras_json",
    "write_depth",
    "read_depth_preview",
    "points_from_depth",
    "write_input_images",
]

# A valid depth pixel is stored as 1..65535 in the preview PNG; 0 marks an invalid pixel.
_PNG_INVALID = 0
_PNG_LEVELS = 65534  # number of steps between the first (1) and the last (65535) valid value


def _squeeze_maps(x: Any, name: str, S: Optional[int] = None) -> np.ndarray:
    """``[S, H, W]`` or ``[S, H, W, 1]`` -> ``[S, H, W]``."""
    a = to_numpy(x, name)
    if a.ndim == 4 and a.shape[-1] == 1:
        a = a[..., 0]
    if a.ndim != 3 or (S is not None and a.shape[0] != S):
        want = "[S, H, W] or [S, H, W, 1]" + ("" if S is None else f" with S = {S}")
        raise ValueError(f"{name} must be {want}; got {tuple(a.shape)}")
    return a


_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")


def unique_stems(names: Sequence[str]) -> List[str]:
    """File-name-safe, unique stems for image names (one per name, order kept).

    The stem is the last path component without its extension (``"a/b/img.01.png" -> "img.01"``, both
    ``/`` and ``\\`` separate folders); characters other than ``A-Z a-z 0-9 . _ -`` become ``_``; an
    empty result becomes ``"frame"``. Stems are unique case-insensitively (so they are safe on macOS
    and Windows file systems): a repeated stem gets ``_1``, ``_2``, ... (the first keeps its stem).

    Args:
        names: image names or paths.

    Returns:
        A list of ``len(names)`` distinct stems.
    """
    if isinstance(names, (str, bytes)):
        raise TypeError(f"names must be a sequence of strings; got a single string {names!r}")
    stems: List[str] = []
    used: set = set()
    for name in names:  # one per frame, not per point
        stem = PurePosixPath(str(name).replace("\\", "/")).stem
        stem = _UNSAFE.sub("_", stem).strip("._") or "frame"
        candidate, k = stem, 0
        while candidate.lower() in used:
            k += 1
            candidate = f"{stem}_{k}"
        used.add(candidate.lower())
        stems.append(candidate)
    return stems


# ------------------------------------------------------------------------------------------------
# cameras JSON
# ------------------------------------------------------------------------------------------------
_FRAME_KEYS = ("name", "width", "height", "intrinsics", "camera_from_world", "world_from_camera")
_DOC_KEYS = ("convention", "frames")


def _json_default(x: Any) -> Any:
    """numpy arrays and scalars (and torch tensors) -> lists / Python numbers for ``json.dumps``."""
    if isinstance(x, np.ndarray) or (hasattr(x, "detach") and hasattr(x, "cpu")):
        return to_numpy(x, "value").tolist()
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, os.PathLike):
        return os.fspath(x)
    raise TypeError(f"{type(x).__name__} is not JSON serialisable")


def write_cameras_json(
    path: PathLike,
    extrinsics: Any,
    intrinsics: Any,
    names: Sequence[str],
    image_size_hw: Any,
    frame_extra: Optional[Sequence[Mapping[str, Any]]] = None,
    meta: Optional[Mapping[str, Any]] = None,
) -> None:
    """Write all cameras to one JSON file.

    Layout: ``{"convention": {...}, **meta, "frames": [{"name", "width", "height", "intrinsics" (3x3),
    "camera_from_world" (4x4), "world_from_camera" (4x4), **frame_extra[i]}, ...]}``; the numbers are
    written with Python's shortest round-trip ``repr``, so `read_cameras_json` gives them back
    exactly.

    Args:
        path: output file (its folder is created).
        extrinsics: ``[S, 3, 4]`` (or ``[S, 4, 4]``) camera-from-world, OpenCV axes.
        intrinsics: ``[S, 3, 3]``, pixel centres at integer coordinates.
        names: ``S`` image names, written as given.
        image_size_hw: ``(H, W)`` for all frames or ``[S, 2]`` per frame.
        frame_extra: ``S`` mappings (one per frame, e.g. ``{"original_name": ..., "colmap_name": ...,
            "model_region": ..., "model_intrinsics": ...}``) merged into each frame's record, or None.
            Their keys must be strings other than the six standard keys above. Values must be
            JSON-serialisable; numpy arrays / scalars and torch tensors are written as lists / numbers
            (and read back as such); non-finite floats are refused (JSON has no NaN).
        meta: a mapping merged into the top level (keys other than ``"convention"`` and ``"frames"``;
            values as for ``frame_extra``), or None.

    Raises:
        ValueError: wrong shapes; ``frame_extra`` not ``S`` mappings; a key that clashes with a
            standard key; a non-finite float in the extras.
        TypeError: a value that cannot be written as JSON.
    """
    E, K = check_cameras(extrinsics, intrinsics)
    S = E.shape[0]
    names = check_names(names, S)
    hw = image_sizes(image_size_hw, S)
    extras = _check_extras(frame_extra, S)
    top = _check_meta(meta)
    cam_from_world = np.zeros((S, 4, 4))
    cam_from_world[:, :3, :] = E
    cam_from_world[:, 3, 3] = 1.0
    world_from_cam = closed_form_inverse_se3(E)  # [S, 4, 4] float64
    doc: Dict[str, Any] = {
        "convention": {
            "camera_from_world": "X_cam = R @ X_world + t; OpenCV camera axes (x right, y down, z forward)",
            "intrinsics": "pinhole K in pixels; pixel centres at integer coordinates (pixel u is at u)",
        },
    }
    doc.update(top)
    doc["frames"] = [
        {
            "name": names[i],
            "width": int(hw[i, 1]),
            "height": int(hw[i, 0]),
            "intrinsics": K[i].tolist(),
            "camera_from_world": cam_from_world[i].tolist(),
            "world_from_camera": world_from_cam[i].tolist(),
            **extras[i],
        }
        for i in range(S)  # per frame
    ]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:  # atomic_write_json serialises before opening the file: a bad value leaves nothing behind
        atomic_write_json(path, doc, default=_json_default, allow_nan=False)
    except ValueError as e:
        raise ValueError(f"frame_extra / meta hold a non-finite float, which JSON cannot store: {e}") from None
    except TypeError as e:
        raise TypeError(f"frame_extra / meta hold a value that cannot be written as JSON: {e}") from None
    logger.debug("wrote %d cameras to %s", S, path)


def _check_extras(frame_extra: Optional[Sequence[Mapping[str, Any]]], S: int) -> List[Dict[str, Any]]:
    if frame_extra is None:
        return [{} for _ in range(S)]
    if isinstance(frame_extra, Mapping) or isinstance(frame_extra, (str, bytes)):
        raise TypeError(f"frame_extra must be a sequence of {S} mappings (one per frame); got a "
                        f"{type(frame_extra).__name__}")
    extras = list(frame_extra)
    if len(extras) != S or not all(isinstance(x, Mapping) for x in extras):
        raise ValueError(f"frame_extra must be {S} mappings (one per frame); got {len(extras)} items of types "
                         f"{sorted({type(x).__name__ for x in extras})}")
    for i, x in enumerate(extras):  # per frame
        bad = [k for k in x if not isinstance(k, str) or k in _FRAME_KEYS]
        if bad:
            raise ValueError(f"frame_extra[{i}] keys must be strings other than {list(_FRAME_KEYS)}; got {bad!r}")
    return [dict(x) for x in extras]


def _check_meta(meta: Optional[Mapping[str, Any]]) -> Dict[str, Any]:
    if meta is None:
        return {}
    if not isinstance(meta, Mapping):
        raise TypeError(f"meta must be a mapping or None; got {type(meta).__name__}")
    bad = [k for k in meta if not isinstance(k, str) or k in _DOC_KEYS]
    if bad:
        raise ValueError(f"meta keys must be strings other than {list(_DOC_KEYS)}; got {bad!r}")
    return dict(meta)


def read_cameras_json(path: PathLike) -> Dict[str, Any]:
    """Read a file written by `write_cameras_json`.

    Returns:
        ``{"names": list[str], "intrinsics": [S, 3, 3], "camera_from_world": [S, 4, 4],
        "world_from_camera": [S, 4, 4], "image_size_hw": int64 [S, 2], "frames_extra": list of S dicts
        (each frame's keys other than the standard six, i.e. what ``frame_extra`` wrote; empty dicts
        when none were written),
        "meta": dict (top-level keys other than ``convention`` and ``frames``)}`` (float64 arrays).
    """
    try:
        with open(path, encoding="utf-8") as f:
            doc = json.load(f)
    except (ValueError, UnicodeDecodeError) as e:  # not JSON (truncated, corrupt)
        raise ValueError(f"{path} is not valid JSON ({e}); it is not a cameras file written by write_cameras_json") from None
    try:
        frames = doc["frames"]
        return {
            "names": [fr["name"] for fr in frames],
            "intrinsics": np.array([fr["intrinsics"] for fr in frames], dtype=np.float64).reshape(-1, 3, 3),
            "camera_from_world": np.array([fr["camera_from_world"] for fr in frames], dtype=np.float64).reshape(-1, 4, 4),
            "world_from_camera": np.array([fr["world_from_camera"] for fr in frames], dtype=np.float64).reshape(-1, 4, 4),
            "image_size_hw": np.array([[fr["height"], fr["width"]] for fr in frames], dtype=np.int64).reshape(-1, 2),
            "frames_extra": [{k: v for k, v in fr.items() if k not in _FRAME_KEYS} for fr in frames],
            "meta": {k: v for k, v in doc.items() if k not in _DOC_KEYS},
        }
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise ValueError(f"{path} is not a cameras file written by write_cameras_json: {e!r}") from None


# ------------------------------------------------------------------------------------------------
# depth maps
# ------------------------------------------------------------------------------------------------
def _depth_preview(d: np.ndarray) -> Tuple[np.ndarray, Optional[float], Optional[float]]:
    """``d [H, W]`` -> (uint16 PNG image, min, max); valid pixels -> 1..65535, invalid -> 0."""
    valid = np.isfinite(d) & (d > 0)
    png = np.zeros(d.shape, dtype=np.uint16)
    if not valid.any():
        return png, None, None
    lo, hi = float(d[valid].min()), float(d[valid].max())
    scale = _PNG_LEVELS / (hi - lo) if hi > lo else 0.0
    png[valid] = 1 + np.rint((d[valid].astype(np.float64) - lo) * scale).astype(np.uint16)
    return png, lo, hi


def write_depth(
    folder: PathLike,
    names: Sequence[str],
    depth: Any,
    conf: Any = None,
) -> List[str]:
    """Write per-frame depth maps (and confidences) under ``folder``.

    Files, with ``STEM`` from `unique_stems` of ``names``:

    - ``depth/STEM.npy``: float32 ``[H, W]`` depth, as predicted.
    - ``depth/STEM.png``: 16-bit preview. Pixels with a finite depth ``> 0`` map linearly from the
      frame's ``[depth_min, depth_max]`` to ``1..65535``; ``0`` marks invalid pixels.
    - ``depth/STEM.json``: the preview's scale: ``{"image_name", "depth_min", "depth_max", ...}``;
      decode with ``depth = depth_min + (png - 1) / 65534 * (depth_max - depth_min)`` for ``png >= 1``
      (`read_depth_preview` does it).
    - ``conf/STEM.npy``: float32 ``[H, W]`` confidence, if ``conf`` is given.

    Args:
        folder: output root (created if missing).
        names: ``S`` image names.
        depth: ``[S, H, W]`` or ``[S, H, W, 1]``.
        conf: ``[S, H, W]`` or ``[S, H, W, 1]``, or None.

    Returns:
        The ``S`` stems used.
    """
    d_all = _squeeze_maps(depth, "depth")
    S = d_all.shape[0]
    names = check_names(names, S)
    c_all = None
    if conf is not None:
        c_all = _squeeze_maps(conf, "conf", S)
        if c_all.shape != d_all.shape:
            raise ValueError(f"conf must have depth's shape {tuple(d_all.shape)}; got {tuple(c_all.shape)}")
    stems = unique_stems(names)
    root = Path(folder)
    (root / "depth").mkdir(parents=True, exist_ok=True)
    if c_all is not None:
        (root / "conf").mkdir(parents=True, exist_ok=True)

    for i, stem in enumerate(stems):  # per frame
        d = d_all[i].astype(np.float32)
        with atomic_write(root / "depth" / f"{stem}.npy", "wb") as f:
            np.save(f, d)
        png, lo, hi = _depth_preview(d)
        ok, buf = cv2.imencode(".png", png)
        if not ok:
            raise RuntimeError(f"cv2.imencode failed for the depth preview of {names[i]!r}")
        with atomic_write(root / "depth" / f"{stem}.png", "wb") as f:
            f.write(buf.tobytes())
        meta = {
            "image_name": names[i],
            "png": f"{stem}.png",
            "npy": f"{stem}.npy",
            "depth_min": lo,
            "depth_max": hi,
            "invalid_value": _PNG_INVALID,
            "decode": "depth = depth_min + (png - 1) / 65534 * (depth_max - depth_min) where png >= 1; "
            "png == 0 marks pixels whose depth was not finite or <= 0",
        }
        atomic_write_json(root / "depth" / f"{stem}.json", meta)
        if c_all is not None:
            with atomic_write(root / "conf" / f"{stem}.npy", "wb") as f:
                np.save(f, c_all[i].astype(np.float32))
    logger.debug("wrote %d depth maps under %s", S, root)
    return stems


def read_depth_preview(png_path: PathLike) -> np.ndarray:
    """Decode a preview PNG written by `write_depth` with its JSON sidecar.

    Returns:
        float32 ``[H, W]`` depth quantised to 65534 levels per frame; NaN where the pixel was invalid.
    """
    png_path = Path(png_path)
    png = cv2.imread(str(png_path), cv2.IMREAD_UNCHANGED)
    if png is None or png.dtype != np.uint16 or png.ndim != 2:
        raise ValueError(f"{png_path} is not a single-channel 16-bit PNG")
    with open(png_path.with_suffix(".json"), encoding="utf-8") as f:
        meta = json.load(f)
    out = np.full(png.shape, np.nan, dtype=np.float32)
    valid = png != _PNG_INVALID
    if meta["depth_min"] is not None:
        lo, hi = float(meta["depth_min"]), float(meta["depth_max"])
        out[valid] = lo + (png[valid].astype(np.float64) - 1) / _PNG_LEVELS * (hi - lo)
    return out


# ------------------------------------------------------------------------------------------------
# point clouds
# ------------------------------------------------------------------------------------------------
def _images_hwc(images: Any, S: int, H: int, W: int) -> np.ndarray:
    """``[S, 3, H, W]`` or ``[S, H, W, 3]`` -> ``[S, H, W, 3]`` (a view, no conversion)."""
    a = to_numpy(images, "images")
    if a.ndim == 4 and a.shape == (S, H, W, 3):
        return a
    if a.ndim == 4 and a.shape == (S, 3, H, W):
        return a.transpose(0, 2, 3, 1)  # [S, H, W, 3]
    raise ValueError(f"images must be [S, 3, H, W] or [S, H, W, 3] with (S, H, W) = {(S, H, W)}; got {tuple(a.shape)}")


def _voxel_first(points: np.ndarray, voxel_size: float, priority: Optional[np.ndarray]) -> np.ndarray:
    """Indices (ascending) of one point per occupied voxel: the highest ``priority``, ties and no
    priority -> the first one.

    Args:
        points: ``[n, 3]`` finite float64.
        voxel_size: edge length ``> 0``.
        priority: ``[n]`` or None.
    """
    v = np.floor(points / voxel_size)  # [n, 3] voxel coordinates, still float
    if v.size and np.abs(v).max() >= 2.0 ** 52:
        raise ValueError(f"voxel_size = {voxel_size!r} is too small for points as far as {np.abs(points).max():.3g} "
                         f"from the origin (voxel coordinates beyond 2^52)")
    v = v.astype(np.int64)
    order = np.arange(points.shape[0]) if priority is None else np.argsort(-priority, kind="stable")  # [n]
    v = v[order]
    lo = v.min(axis=0) if v.size else np.zeros(3, np.int64)
    span = (v.max(axis=0) - lo + 1) if v.size else np.ones(3, np.int64)
    if int(span[0]) * int(span[1]) * int(span[2]) < 2 ** 63:  # one int64 key per voxel
        d = v - lo  # [n, 3] >= 0
        key = (d[:, 0] * span[1] + d[:, 1]) * span[2] + d[:, 2]  # [n]
        _, first = np.unique(key, return_index=True)
    else:  # a huge extent: compare the rows themselves (slower)
        _, first = np.unique(v, axis=0, return_index=True)
    return np.sort(order[first])


def points_from_depth(
    depth: Any,
    extrinsics: Any,
    intrinsics: Any,
    images: Any = None,
    conf: Any = None,
    conf_threshold: float = 0.0,
    max_points: Optional[int] = None,
    generator: Optional[np.random.Generator] = None,
    max_points_per_frame: Optional[int] = None,
    voxel_size: Optional[float] = None,
) -> Tuple[np.ndarray, Optional[np.ndarray]]:
    """World point cloud (with colours) from depth maps and cameras, vectorised over all pixels.

    ``x = (u - cx) z / fx``, ``y = (v - cy) z / fy`` with integer pixel indices ``u, v``, then
    ``X_world = R^T (X_cam - t)`` (via `litevggt.utils.geometry.unproject_depth_map_to_point_map`).

    Selection, in this order:

    1. pixels whose depth is not finite or ``<= 0`` (and, with ``conf``, whose confidence is not finite)
       are dropped;
    2. ``conf_threshold = P`` drops the lowest ``P`` percent of the remaining pixels' confidences
       (kept: ``conf >= np.percentile(conf, P)`` over those pixels, all frames together, as VGGT's demo);
    3. ``max_points_per_frame = n``: each frame keeps a uniform random subset of at most ``n`` of its
       remaining pixels (without replacement; frames with fewer keep all);
    4. ``voxel_size = v``: one point per occupied world voxel ``floor(X / v)`` (all frames together):
       the one with the highest confidence if ``conf`` is given (ties: the first in pixel order), else
       the first in pixel order;
    5. ``max_points`` keeps a uniform random subset of the rest, without replacement.

    Points are returned in pixel order (frame, row, column) whatever the selection. Steps 3 and 5 draw
    from ``generator`` (step 3 frame by frame, then step 5), so a given generator state gives one result.

    Args:
        depth: ``[S, H, W]`` or ``[S, H, W, 1]``.
        extrinsics: ``[S, 3, 4]`` (or ``[S, 4, 4]``) camera-from-world.
        intrinsics: ``[S, 3, 3]``, zero skew, pixel centres at integer coordinates.
        images: ``[S, 3, H, W]`` or ``[S, H, W, 3]``, uint8 or float in ``[0, 1]``; None for no colours.
        conf: ``[S, H, W]`` or ``[S, H, W, 1]`` confidence, or None.
        conf_threshold: percentile ``P`` in ``[0, 100)``; 0 keeps every valid pixel. Needs ``conf`` when > 0.
        max_points: cap on the total number of points, or None for no cap.
        generator: numpy Generator for the random subsets; None uses ``np.random.default_rng(0)`` (so the
            result is reproducible by default).
        max_points_per_frame: positive cap on the points of each frame, or None for no cap.
        voxel_size: positive finite voxel edge length in world units, or None for no voxel thinning.

    Returns:
        ``(points float32 [M, 3], colors uint8 [M, 3] or None)``.
    """
    d = _squeeze_maps(depth, "depth")
    S, H, W = d.shape
    E, K = check_cameras(extrinsics, intrinsics, S)
    if not (0.0 <= float(conf_threshold) < 100.0):
        raise ValueError(f"conf_threshold must be a percentile in [0, 100); got {conf_threshold!r}")
    if conf_threshold > 0 and conf is None:
        raise ValueError("conf_threshold > 0 needs conf")
    if max_points is not None and (isinstance(max_points, bool) or int(max_points) != max_points or max_points < 1):
        raise ValueError(f"max_points must be a positive integer or None; got {max_points!r}")
    per_frame = check_int(max_points_per_frame, "max_points_per_frame", allow_none=True)
    if voxel_size is not None:
        if (isinstance(voxel_size, (bool, np.bool_)) or not isinstance(voxel_size, (int, float, np.number))
                or not np.isfinite(voxel_size) or voxel_size <= 0):
            raise ValueError(f"voxel_size must be a positive finite number or None; got {voxel_size!r}")
        voxel_size = float(voxel_size)

    world = unproject_depth_map_to_point_map(d, E, K)  # [S, H, W, 3] float64
    valid = np.isfinite(d) & (d > 0) & np.isfinite(world).all(-1)  # [S, H, W]
    c = None
    if conf is not None:
        c = _squeeze_maps(conf, "conf", S)
        if c.shape != d.shape:
            raise ValueError(f"conf must have depth's shape {tuple(d.shape)}; got {tuple(c.shape)}")
        valid &= np.isfinite(c)
        if conf_threshold > 0 and valid.any():
            threshold = np.percentile(c[valid], conf_threshold)
            valid &= c >= threshold

    rng = np.random.default_rng(0) if generator is None else generator
    idx = np.flatnonzero(valid)  # [M] into S*H*W, ascending
    if per_frame is not None:
        bounds = np.searchsorted(idx, np.arange(S + 1) * (H * W))  # [S + 1] frame i owns idx[b_i:b_i+1]
        parts = []
        for i in range(S):  # per frame
            part = idx[bounds[i]: bounds[i + 1]]
            if part.size > per_frame:
                part = part[np.sort(rng.choice(part.size, size=per_frame, replace=False))]
            parts.append(part)
        idx = np.concatenate(parts) if parts else idx
    if voxel_size is not None and idx.size:
        priority = None if c is None else c.reshape(-1)[idx].astype(np.float64)
        idx = idx[_voxel_first(world.reshape(-1, 3)[idx], voxel_size, priority)]
    if max_points is not None and idx.size > max_points:
        idx = np.sort(rng.choice(idx, size=int(max_points), replace=False))
    points = world.reshape(-1, 3)[idx].astype(np.float32)  # [M, 3]
    colors = None
    if images is not None:
        img = _images_hwc(images, S, H, W)  # [S, H, W, 3], possibly a transposed view
        s, v, u = np.unravel_index(idx, (S, H, W))
        colors = colors_uint8(img[s, v, u], "images")  # [M, 3]
    logger.debug("points_from_depth: kept %d of %d pixels", idx.size, d.size)
    return points, colors


def write_input_images(folder: PathLike, names: Sequence[str], images: Any, quality: int = 90) -> List[str]:
    """``images/STEM.jpg``: the images the model saw (``[S, H, W, 3]`` RGB, uint8 or float in [0, 1]),
    named like ``depth/`` (`unique_stems`), so that viewers can colour the depth maps. Returns the stems."""
    imgs = colors_uint8(to_numpy(images, "images"), "images")  # [S, H, W, 3] uint8
    if imgs.ndim != 4 or imgs.shape[-1] != 3:
        raise ValueError(f"images must be [S, H, W, 3]; got {tuple(imgs.shape)}")
    stems = unique_stems(check_names(names, imgs.shape[0]))
    (Path(folder) / "images").mkdir(parents=True, exist_ok=True)
    for i, stem in enumerate(stems):  # per frame
        ok, enc = cv2.imencode(".jpg", cv2.cvtColor(imgs[i], cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
        if not ok:
            raise ValueError(f"OpenCV could not encode image {i} ({names[i]!r}) as JPEG")
        with atomic_write(Path(folder) / "images" / f"{stem}.jpg", "wb") as f:
            f.write(enc.tobytes())
    return stems

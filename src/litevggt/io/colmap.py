"""COLMAP sparse models in the text format (``cameras.txt``, ``images.txt``, ``points3D.txt``).

Two layers:

- :func:`write_colmap_text` / :func:`read_colmap_text` work on COLMAP's own records
  (:class:`ColmapCamera`, :class:`ColmapImage`, :class:`ColmapPoints3D`) with COLMAP's numbers as they
  stand in the files.
- :func:`write_colmap_model` / :func:`read_colmap_model` work on litevggt's arrays (extrinsics,
  intrinsics, point cloud) and do the conversions below.

Conventions of the array layer:

- One ``PINHOLE`` camera per image (``fx fy cx cy``), since VGGT predicts per-frame intrinsics.
  Camera ``i + 1`` belongs to image ``i + 1``; 3D point ``j + 1`` is ``points[j]``.
- Rotations: ``images.txt`` holds the **world-to-camera** rotation as a unit quaternion
  ``QW QX QY QZ`` (scalar first, COLMAP's order; standardised to ``QW >= 0``) and the translation ``t``
  of ``X_cam = R X_world + t`` -- exactly litevggt's camera-from-world ``[R | t]``.
- **Principal point / pixel centres.** litevggt (and VGGT, whose principal point is ``(W/2, H/2)``)
  puts pixel centres at integer coordinates: pixel ``u`` is at ``u``. COLMAP puts the centre of the
  top-left pixel at ``(0.5, 0.5)``. The writer therefore adds ``0.5`` to ``cx``, ``cy`` and to every 2D
  observation, and the reader subtracts it. The round trip is exact for VGGT's ``(W/2, H/2)`` and for
  any coordinate with a short binary fraction, and within one ulp otherwise.
- Numbers are written with Python's shortest round-trip ``repr``, so reading gives the written
  float64 values back exactly.
- Each file is written atomically; the three files of a model are not one transaction.

All per-point work (formatting and parsing of 2D observations, 3D points and tracks) is vectorised;
only per-camera and per-image records are handled one by one.
"""

from __future__ import annotations

import logging
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Iterable, Iterator, List, Mapping, NamedTuple, Optional, Sequence, Tuple, Union

import numpy as np

from ..utils.geometry import mat_to_quat, quat_to_mat
from .export import _check_cameras, _check_names, _colors_uint8, _image_sizes, _to_numpy, atomic_write

logger = logging.getLogger(__name__)

PathLike = Union[str, os.PathLike]

__all__ = [
    "ColmapCamera",
    "ColmapImage",
    "ColmapPoints3D",
    "ColmapTracks",
    "ColmapModel",
    "write_colmap_text",
    "read_colmap_text",
    "write_colmap_model",
    "read_colmap_model",
    "PIXEL_CENTER_OFFSET",
]

PIXEL_CENTER_OFFSET = 0.5
"""Added to litevggt pixel coordinates (``cx``, ``cy``, 2D points) to get COLMAP's."""

# Number of parameters of COLMAP's camera models; the first ones are the pinhole part:
# (f, cx, cy, ...) for the SIMPLE_* / RADIAL models, (fx, fy, cx, cy, ...) for the others.
_MODEL_PARAMS = {
    "SIMPLE_PINHOLE": 3, "PINHOLE": 4, "SIMPLE_RADIAL": 4, "RADIAL": 5, "OPENCV": 8, "OPENCV_FISHEYE": 8,
    "FULL_OPENCV": 12, "FOV": 5, "SIMPLE_RADIAL_FISHEYE": 4, "RADIAL_FISHEYE": 5, "THIN_PRISM_FISHEYE": 12,
}
_SINGLE_FOCAL = ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE")
_LINES_PER_CHUNK = 1 << 16
_COMMENT_LINES = re.compile(r"^[ \t]*#[^\n]*$", re.MULTILINE)


# ------------------------------------------------------------------------------------------------
# records
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class ColmapCamera:
    """One line of ``cameras.txt``.

    Args:
        camera_id: COLMAP camera id (positive).
        model: COLMAP model name, e.g. ``"PINHOLE"``.
        width: image width in pixels.
        height: image height in pixels.
        params: ``[n]`` model parameters in COLMAP's convention (pixel centres at ``+0.5``).
    """

    camera_id: int
    model: str
    width: int
    height: int
    params: np.ndarray

    def __post_init__(self) -> None:
        params = np.asarray(self.params, dtype=np.float64).reshape(-1)
        object.__setattr__(self, "params", params)
        n = _MODEL_PARAMS.get(self.model)
        if n is not None and params.size != n:
            raise ValueError(f"camera {self.camera_id}: model {self.model} needs {n} params; got {params.size}")
        if not np.isfinite(params).all():
            raise ValueError(f"camera {self.camera_id}: params must be finite; got {params.tolist()}")

    @property
    def colmap_K(self) -> np.ndarray:
        """``[3, 3]`` pinhole part in COLMAP's pixel convention (distortion ignored)."""
        if self.model not in _MODEL_PARAMS:
            raise ValueError(f"camera {self.camera_id}: unknown model {self.model!r}; no pinhole matrix")
        p = self.params
        fx, fy, cx, cy = (p[0], p[0], p[1], p[2]) if self.model in _SINGLE_FOCAL else (p[0], p[1], p[2], p[3])
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])

    @property
    def intrinsics(self) -> np.ndarray:
        """``[3, 3]`` pinhole part in litevggt's convention (``cx, cy`` minus 0.5; distortion ignored)."""
        K = self.colmap_K
        K[:2, 2] -= PIXEL_CENTER_OFFSET
        return K


@dataclass(frozen=True, eq=False)
class ColmapImage:
    """Two lines of ``images.txt``.

    Args:
        image_id: COLMAP image id (positive).
        qvec: ``[4]`` world-to-camera rotation ``(qw, qx, qy, qz)``.
        tvec: ``[3]`` translation of ``X_cam = R X_world + t``.
        camera_id: id of its camera.
        name: image file name (no whitespace).
        xys: ``[N, 2]`` 2D observations in COLMAP's pixel convention.
        point3d_ids: ``[N]`` ids of the observed 3D points, ``-1`` for none.
    """

    image_id: int
    qvec: np.ndarray
    tvec: np.ndarray
    camera_id: int
    name: str
    xys: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    point3d_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    def __post_init__(self) -> None:
        qvec = np.asarray(self.qvec, dtype=np.float64).reshape(-1)
        tvec = np.asarray(self.tvec, dtype=np.float64).reshape(-1)
        xys = np.asarray(self.xys, dtype=np.float64).reshape(-1, 2)
        ids = np.asarray(self.point3d_ids).reshape(-1)
        if qvec.shape != (4,) or tvec.shape != (3,):
            raise ValueError(f"image {self.image_id}: qvec must be [4] and tvec [3]; got {qvec.shape}, {tvec.shape}")
        if not (np.isfinite(qvec).all() and np.isfinite(tvec).all() and np.linalg.norm(qvec) > 0):
            raise ValueError(f"image {self.image_id}: qvec and tvec must be finite and qvec non-zero")
        if ids.shape[0] != xys.shape[0] or (ids.size and not np.issubdtype(ids.dtype, np.integer)):
            raise ValueError(
                f"image {self.image_id}: point3d_ids must be [N] integers with N = {xys.shape[0]}; got {ids.shape}"
            )
        if not isinstance(self.name, str) or not self.name or re.search(r"\s", self.name):
            raise ValueError(f"image {self.image_id}: name must be a non-empty string without whitespace; got {self.name!r}")
        object.__setattr__(self, "qvec", qvec)
        object.__setattr__(self, "tvec", tvec)
        object.__setattr__(self, "xys", xys)
        object.__setattr__(self, "point3d_ids", ids.astype(np.int64))

    @property
    def rotation(self) -> np.ndarray:
        """``[3, 3]`` world-to-camera rotation (the quaternion is normalised)."""
        wxyz = self.qvec
        return quat_to_mat(np.concatenate([wxyz[1:], wxyz[:1]]))  # geometry uses (x, y, z, w)

    @property
    def camera_from_world(self) -> np.ndarray:
        """``[3, 4]`` ``[R | t]`` with ``X_cam = R X_world + t`` (litevggt's extrinsics)."""
        return np.concatenate([self.rotation, self.tvec[:, None]], axis=1)


@dataclass(frozen=True, eq=False)
class ColmapPoints3D:
    """All lines of ``points3D.txt`` as arrays; tracks in compressed-row form.

    Point ``j``'s track is ``(track_image_ids[k], track_point2d_idx[k])`` for
    ``k in range(track_offsets[j], track_offsets[j + 1])``.

    Args:
        ids: ``[M]`` positive point ids.
        xyz: ``[M, 3]`` world coordinates.
        rgb: ``[M, 3]`` uint8 colours.
        error: ``[M]`` reprojection errors (COLMAP uses ``-1`` for unknown).
        track_offsets: ``[M + 1]`` non-decreasing, from 0 to K.
        track_image_ids: ``[K]`` image ids.
        track_point2d_idx: ``[K]`` zero-based index into that image's 2D points.
    """

    ids: np.ndarray
    xyz: np.ndarray
    rgb: np.ndarray
    error: np.ndarray
    track_offsets: np.ndarray
    track_image_ids: np.ndarray
    track_point2d_idx: np.ndarray

    def __post_init__(self) -> None:
        ids = np.asarray(self.ids).reshape(-1).astype(np.int64)
        M = ids.shape[0]
        xyz = np.asarray(self.xyz, dtype=np.float64).reshape(-1, 3) if M else np.zeros((0, 3))
        rgb = np.asarray(self.rgb).reshape(-1, 3) if M else np.zeros((0, 3), dtype=np.uint8)
        error = np.asarray(self.error, dtype=np.float64).reshape(-1)
        offsets = np.asarray(self.track_offsets).reshape(-1).astype(np.int64)
        img = np.asarray(self.track_image_ids).reshape(-1).astype(np.int64)
        p2d = np.asarray(self.track_point2d_idx).reshape(-1).astype(np.int64)
        if xyz.shape[0] != M or rgb.shape[0] != M or error.shape[0] != M:
            raise ValueError(f"points3D: ids, xyz, rgb and error must have M = {M} rows; got "
                             f"{xyz.shape}, {rgb.shape}, {error.shape}")
        if not np.isfinite(xyz).all():
            raise ValueError(f"points3D: {int((~np.isfinite(xyz).all(1)).sum())} points are not finite")
        if np.unique(ids).size != M or (M and ids.min() < 1):
            raise ValueError("points3D: ids must be unique positive integers")
        K = img.shape[0]
        if (offsets.shape != (M + 1,) or offsets[0] != 0 or offsets[-1] != K or (np.diff(offsets) < 0).any()
                or p2d.shape != (K,)):
            raise ValueError(f"points3D: track_offsets must be [M + 1] non-decreasing from 0 to K = {K}, "
                             f"and track_point2d_idx [K]; got {offsets.shape}, {p2d.shape}")
        object.__setattr__(self, "ids", ids)
        object.__setattr__(self, "xyz", xyz)
        object.__setattr__(self, "rgb", _colors_uint8(rgb, "points3D rgb"))
        object.__setattr__(self, "error", error)
        object.__setattr__(self, "track_offsets", offsets)
        object.__setattr__(self, "track_image_ids", img)
        object.__setattr__(self, "track_point2d_idx", p2d)

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    @property
    def track_lengths(self) -> np.ndarray:
        """``[M]`` number of observations per point."""
        return np.diff(self.track_offsets)

    @classmethod
    def empty(cls) -> "ColmapPoints3D":
        z = np.zeros(0, dtype=np.int64)
        return cls(z, np.zeros((0, 3)), np.zeros((0, 3), np.uint8), np.zeros(0), np.zeros(1, np.int64), z, z)


class ColmapTracks(NamedTuple):
    """2D observations of the 3D points, one row per observation (litevggt pixel convention).

    Fields:
        point_index: ``[K]`` zero-based index into ``points``.
        frame_index: ``[K]`` zero-based frame index.
        xy: ``[K, 2]`` pixel coordinates ``(u, v)``, pixel centres at integers.
    """

    point_index: np.ndarray
    frame_index: np.ndarray
    xy: np.ndarray


@dataclass(frozen=True, eq=False)
class ColmapModel:
    """A COLMAP model as litevggt arrays (see :func:`read_colmap_model`); frames sorted by image id."""

    extrinsics: np.ndarray  # [S, 3, 4] camera-from-world
    intrinsics: np.ndarray  # [S, 3, 3] litevggt pixel convention
    image_size_hw: np.ndarray  # [S, 2] int64 (H, W)
    names: List[str]
    points: np.ndarray  # [M, 3] float64
    colors: np.ndarray  # [M, 3] uint8
    tracks: ColmapTracks
    image_ids: np.ndarray  # [S]
    point_ids: np.ndarray  # [M]


# ------------------------------------------------------------------------------------------------
# vectorised text formatting
# ------------------------------------------------------------------------------------------------
def _as_objects(col: np.ndarray) -> np.ndarray:
    """Python scalars (float -> shortest-repr float, integer -> int) in an object array."""
    col = np.asarray(col)
    return (col.astype(np.float64) if np.issubdtype(col.dtype, np.floating) else col.astype(np.int64)).astype(object)


def _ragged_lines(
    head_fmt: str,
    head_cols: Sequence[np.ndarray],
    rep_fmt: str,
    rep_cols: Sequence[np.ndarray],
    offsets: np.ndarray,
    first_rep_fmt: Optional[str] = None,
) -> Iterator[str]:
    """Text of L lines ``head_fmt % head_i`` followed by ``rep_fmt % rep_k`` for each k of line i.

    Each chunk of lines is built with one ``%`` over a template assembled by numpy indexing, so no
    Python code runs per value. ``first_rep_fmt`` (default ``rep_fmt``) is used for the first
    repetition of a line (to avoid a leading separator when ``head_fmt`` is empty).

    Args:
        head_fmt: format of the fixed part of a line.
        head_cols: ``[L]`` arrays, one per field of ``head_fmt``.
        rep_fmt: format of one repetition.
        rep_cols: ``[K]`` arrays, one per field of ``rep_fmt``, grouped by line.
        offsets: ``[L + 1]``; line i owns repetitions ``offsets[i]:offsets[i + 1]``.
    """
    first_rep_fmt = rep_fmt if first_rep_fmt is None else first_rep_fmt
    pieces = np.array([head_fmt, first_rep_fmt, rep_fmt, "\n"], dtype=object)
    nh, nr = len(head_cols), len(rep_cols)
    L = offsets.shape[0] - 1
    for start in range(0, L, _LINES_PER_CHUNK):  # per chunk of lines
        stop = min(L, start + _LINES_PER_CHUNK)
        n = stop - start
        k0, k1 = int(offsets[start]), int(offsets[stop])
        counts = np.diff(offsets[start: stop + 1])  # [n]
        rel = offsets[start:stop] - k0  # [n] first repetition of each line, chunk-relative

        # template: line i -> head, first_rep, rep * (c_i - 1), newline
        kinds = np.full(2 * n + (k1 - k0), 2, dtype=np.int64)
        head_at = np.arange(n) * 2 + rel  # [n]
        kinds[head_at] = 0
        kinds[head_at[counts > 0] + 1] = 1
        kinds[head_at + counts + 1] = 3
        template = "".join(pieces[kinds])

        # values: line i -> nh head values, then nr values per repetition
        values = np.empty(n * nh + (k1 - k0) * nr, dtype=object)
        val_at = np.arange(n) * nh + rel * nr  # [n]
        for j, col in enumerate(head_cols):
            values[val_at + j] = _as_objects(col[start:stop])
        if k1 > k0:
            line_of = np.repeat(np.arange(n), counts)  # [k] line of each repetition
            rep_at = val_at[line_of] + nh + (np.arange(k1 - k0) - rel[line_of]) * nr  # [k]
            for j, col in enumerate(rep_cols):
                values[rep_at + j] = _as_objects(col[k0:k1])
        yield template % tuple(values)


# ------------------------------------------------------------------------------------------------
# low level: records <-> files
# ------------------------------------------------------------------------------------------------
def _records(x: Union[Mapping[int, Any], Iterable[Any], None]) -> List[Any]:
    if x is None:
        return []
    return list(x.values()) if isinstance(x, Mapping) else list(x)


def write_colmap_text(
    folder: PathLike,
    cameras: Union[Mapping[int, ColmapCamera], Iterable[ColmapCamera]],
    images: Union[Mapping[int, ColmapImage], Iterable[ColmapImage]],
    points3d: Optional[ColmapPoints3D] = None,
) -> None:
    """Write ``cameras.txt``, ``images.txt`` and ``points3D.txt`` with COLMAP's header comments.

    Numbers are written as given (COLMAP conventions). Records are written sorted by id. Every image
    gets its two lines; the second (2D points ``X Y POINT3D_ID ...``) is empty when it has none.

    Args:
        folder: output folder (created).
        cameras: :class:`ColmapCamera` records (a dict keyed by id or any iterable).
        images: :class:`ColmapImage` records; each ``camera_id`` must be among the cameras.
        points3d: :class:`ColmapPoints3D` or None for no points. Track image ids must be among the
            images and each ``POINT2D_IDX`` within that image's 2D points.

    Raises:
        ValueError: duplicate ids or dangling references.
    """
    cams = sorted(_records(cameras), key=lambda c: c.camera_id)
    imgs = sorted(_records(images), key=lambda i: i.image_id)
    pts = ColmapPoints3D.empty() if points3d is None else points3d
    cam_ids = [c.camera_id for c in cams]
    img_ids = np.array([i.image_id for i in imgs], dtype=np.int64)
    if len(set(cam_ids)) != len(cam_ids) or len(set(img_ids.tolist())) != len(img_ids):
        raise ValueError("camera ids and image ids must be unique")
    dangling = sorted({i.camera_id for i in imgs} - set(cam_ids))
    if dangling:
        raise ValueError(f"images refer to cameras {dangling[:5]} that are not in cameras")
    if len(pts.track_image_ids):
        pos = np.searchsorted(img_ids, pts.track_image_ids).clip(0, max(len(img_ids) - 1, 0))
        if not len(img_ids) or (img_ids[pos] != pts.track_image_ids).any():
            raise ValueError("points3d tracks refer to image ids that are not in images")
        n2d = np.array([i.xys.shape[0] for i in imgs], dtype=np.int64)
        if ((pts.track_point2d_idx < 0) | (pts.track_point2d_idx >= n2d[pos])).any():
            raise ValueError("points3d tracks have POINT2D_IDX outside their image's 2D points")

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)

    with atomic_write(folder / "cameras.txt", "w") as f:
        f.write("# Camera list with one line of data per camera:\n")
        f.write("#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n")
        f.write(f"# Number of cameras: {len(cams)}\n")
        for c in cams:  # per camera
            params = " ".join(repr(float(p)) for p in c.params)
            f.write(f"{int(c.camera_id)} {c.model} {int(c.width)} {int(c.height)} {params}\n")

    n_obs = sum(int(i.xys.shape[0]) for i in imgs)
    with atomic_write(folder / "images.txt", "w") as f:
        f.write("# Image list with two lines of data per image:\n")
        f.write("#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n")
        f.write("#   POINTS2D[] as (X, Y, POINT3D_ID)\n")
        mean_obs = n_obs / len(imgs) if imgs else 0.0
        f.write(f"# Number of images: {len(imgs)}, mean observations per image: {mean_obs!r}\n")
        for im in imgs:  # per image; its 2D points are formatted in one go
            q = " ".join(repr(float(v)) for v in im.qvec)
            t = " ".join(repr(float(v)) for v in im.tvec)
            f.write(f"{int(im.image_id)} {q} {t} {int(im.camera_id)} {im.name}\n")
            N = im.xys.shape[0]
            line = next(_ragged_lines("", [], " %r %r %d", [im.xys[:, 0], im.xys[:, 1], im.point3d_ids],
                                      np.array([0, N]), first_rep_fmt="%r %r %d"))
            f.write(line)

    M = len(pts)
    with atomic_write(folder / "points3D.txt", "w") as f:
        f.write("# 3D point list with one line of data per point:\n")
        f.write("#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n")
        mean_track = float(pts.track_lengths.mean()) if M else 0.0
        f.write(f"# Number of points: {M}, mean track length: {mean_track!r}\n")
        head = [pts.ids, pts.xyz[:, 0], pts.xyz[:, 1], pts.xyz[:, 2],
                pts.rgb[:, 0], pts.rgb[:, 1], pts.rgb[:, 2], pts.error]
        for chunk in _ragged_lines("%d %r %r %r %d %d %d %r", head, " %d %d",
                                   [pts.track_image_ids, pts.track_point2d_idx], pts.track_offsets):
            f.write(chunk)
    logger.debug("wrote COLMAP text model (%d cameras, %d images, %d points) to %s", len(cams), len(imgs), M, folder)


def _data_lines(path: Path) -> List[str]:
    """Lines of a COLMAP text file with comment lines removed (blank lines kept)."""
    with open(path, encoding="utf-8") as f:
        text = f.read()
    n_header = 0
    while text.startswith("#"):  # the usual leading comment block, cut without scanning the body
        cut = text.find("\n")
        text = "" if cut < 0 else text[cut + 1:]
        n_header += 1
    if "#" in text:  # comment lines further down (rare): one regex pass
        text = _COMMENT_LINES.sub("", text)
    return [""] * n_header + text.split("\n")


def _read_cameras(path: Path) -> Dict[int, ColmapCamera]:
    cameras: Dict[int, ColmapCamera] = {}
    for line in _data_lines(path):  # per camera
        w = line.split()
        if not w:
            continue
        try:
            cam = ColmapCamera(int(w[0]), w[1], int(w[2]), int(w[3]), np.array(w[4:], dtype=np.float64))
        except (IndexError, ValueError) as e:
            raise ValueError(f"{path}: bad camera line {line!r}: {e}") from None
        if cam.camera_id in cameras:
            raise ValueError(f"{path}: duplicate CAMERA_ID {cam.camera_id}")
        cameras[cam.camera_id] = cam
    return cameras


def _read_images(path: Path) -> Dict[int, ColmapImage]:
    images: Dict[int, ColmapImage] = {}
    lines = _data_lines(path)
    i = 0
    while i < len(lines):  # per image: a header line, then its (possibly empty) 2D points line
        w = lines[i].split()
        i += 1
        if not w:
            continue
        if len(w) < 10:
            raise ValueError(f"{path}: bad image line {lines[i - 1]!r}")
        pts = np.array(lines[i].split() if i < len(lines) else [], dtype=np.float64)
        i += 1
        if pts.size % 3:
            raise ValueError(f"{path}: 2D points line of image {w[0]} has {pts.size} numbers, not a multiple of 3")
        pts = pts.reshape(-1, 3)  # [N, 3] as (X, Y, POINT3D_ID)
        try:
            im = ColmapImage(int(w[0]), np.array(w[1:5], dtype=np.float64), np.array(w[5:8], dtype=np.float64),
                             int(w[8]), w[9], pts[:, :2], pts[:, 2].astype(np.int64))
        except ValueError as e:
            raise ValueError(f"{path}: bad image line {lines[i - 2]!r}: {e}") from None
        if im.image_id in images:
            raise ValueError(f"{path}: duplicate IMAGE_ID {im.image_id}")
        images[im.image_id] = im
    return images


def _read_points3d(path: Path) -> ColmapPoints3D:
    # Vectorised: count the tokens of every line (a C-level map, no Python code per line), then parse
    # all numbers of the file in one call and cut them into fixed heads and (IMAGE_ID, POINT2D_IDX) pairs.
    raw = _data_lines(path)
    counts = np.fromiter(map(len, map(str.split, raw)), dtype=np.int64, count=len(raw))
    counts = counts[counts > 0]  # blank lines hold no tokens
    if ((counts < 8) | ((counts - 8) % 2 != 0)).any():
        raise ValueError(f"{path}: every point line needs 8 fields plus (IMAGE_ID, POINT2D_IDX) pairs")
    values = np.array(" ".join(raw).split(), dtype=np.float64)  # [T]
    M = counts.shape[0]
    starts = np.cumsum(counts) - counts  # [M] first token of each line
    head = values[starts[:, None] + np.arange(8)]  # [M, 8]
    is_track = np.ones(values.shape[0], dtype=bool)
    is_track[(starts[:, None] + np.arange(8)).reshape(-1)] = False
    track = values[is_track].reshape(-1, 2)  # [K, 2] as (IMAGE_ID, POINT2D_IDX)
    offsets = np.concatenate([[0], np.cumsum((counts - 8) // 2)]).astype(np.int64)  # [M + 1]
    rgb = head[:, 4:7]
    if M and (rgb.min() < 0 or rgb.max() > 255):
        raise ValueError(f"{path}: colours must lie in 0..255")
    return ColmapPoints3D(head[:, 0].astype(np.int64), head[:, 1:4], rgb.astype(np.uint8), head[:, 7],
                          offsets, track[:, 0].astype(np.int64), track[:, 1].astype(np.int64))


def read_colmap_text(folder: PathLike) -> Tuple[Dict[int, ColmapCamera], Dict[int, ColmapImage], ColmapPoints3D]:
    """Read a COLMAP text model (``cameras.txt``, ``images.txt``, ``points3D.txt``).

    Numbers are returned as they stand in the files (COLMAP conventions); :class:`ColmapImage` exposes
    ``camera_from_world`` ``[3, 4]`` and :class:`ColmapCamera` ``intrinsics`` in litevggt's convention.

    Returns:
        ``(cameras {camera_id: ColmapCamera}, images {image_id: ColmapImage}, points3d ColmapPoints3D)``;
        a missing ``points3D.txt`` gives no points.
    """
    folder = Path(folder)
    for name in ("cameras.txt", "images.txt"):
        if not (folder / name).is_file():
            raise FileNotFoundError(f"{folder / name} not found: not a COLMAP text model folder")
    cameras = _read_cameras(folder / "cameras.txt")
    images = _read_images(folder / "images.txt")
    p3d = folder / "points3D.txt"
    points3d = _read_points3d(p3d) if p3d.is_file() else ColmapPoints3D.empty()
    return cameras, images, points3d


# ------------------------------------------------------------------------------------------------
# high level: litevggt arrays <-> model
# ------------------------------------------------------------------------------------------------
def _rotation_check(R: np.ndarray) -> None:
    err = np.abs(R @ np.swapaxes(R, -1, -2) - np.eye(3)).max(axis=(-1, -2))  # [S]
    det = np.linalg.det(R)
    bad = np.flatnonzero((err > 1e-3) | (det <= 0))
    if bad.size:
        raise ValueError(
            f"extrinsics[:, :3, :3] must be rotations; frames {bad[:5].tolist()} are not "
            f"(max |R R^T - I| = {err[bad].max():.3g})"
        )


def write_colmap_model(
    folder: PathLike,
    extrinsics: Any,
    intrinsics: Any,
    image_size_hw: Any,
    names: Sequence[str],
    points: Any,
    colors: Any,
    tracks: Optional[ColmapTracks] = None,
    errors: Any = None,
) -> None:
    """Write litevggt cameras and a point cloud as a COLMAP text model (see the module conventions).

    Args:
        folder: output folder (created).
        extrinsics: ``[S, 3, 4]`` (or ``[S, 4, 4]``) camera-from-world, OpenCV axes.
        intrinsics: ``[S, 3, 3]``, zero skew, litevggt pixel convention (``cx, cy`` get ``+0.5``).
        image_size_hw: ``(H, W)`` for all frames or ``[S, 2]`` per frame.
        names: ``S`` image file names (no whitespace; COLMAP cannot store it).
        points: ``[M, 3]`` finite world points.
        colors: ``[M, 3]`` uint8 or float in ``[0, 1]``.
        tracks: optional :class:`ColmapTracks` (observations of the points, litevggt pixel convention);
            without it every image's 2D points line is empty and every track is empty.
        errors: ``[M]`` reprojection errors, or None for COLMAP's "unknown" (``-1``).
    """
    E, K = _check_cameras(extrinsics, intrinsics)
    S = E.shape[0]
    names = _check_names(names, S)
    hw = _image_sizes(image_size_hw, S)
    if (K[:, 0, 1] != 0).any() or (K[:, 1, 0] != 0).any() or (K[:, 2] != [0.0, 0.0, 1.0]).any():
        raise ValueError("intrinsics must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (PINHOLE has no skew)")
    R = E[:, :, :3]
    _rotation_check(R)
    pts = _to_numpy(points, "points")
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must be [M, 3]; got {tuple(pts.shape)}")
    M = pts.shape[0]
    col = _to_numpy(colors, "colors")
    if col.shape != (M, 3):
        raise ValueError(f"colors must be [{M}, 3] (one per point); got {tuple(col.shape)}")
    err = np.full(M, -1.0) if errors is None else np.asarray(errors, dtype=np.float64).reshape(-1)
    if err.shape != (M,):
        raise ValueError(f"errors must be [{M}] (one per point); got {err.shape}")

    xyzw = mat_to_quat(R)  # [S, 4] (x, y, z, w), w >= 0
    wxyz = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1)  # [S, 4] COLMAP order
    wxyz /= np.linalg.norm(wxyz, axis=1, keepdims=True)

    cameras = [
        ColmapCamera(i + 1, "PINHOLE", int(hw[i, 1]), int(hw[i, 0]),
                     [K[i, 0, 0], K[i, 1, 1], K[i, 0, 2] + PIXEL_CENTER_OFFSET, K[i, 1, 2] + PIXEL_CENTER_OFFSET])
        for i in range(S)  # per frame
    ]

    # observations: per image, in the given order; per point, in the given order
    if tracks is None:
        p_idx = f_idx = np.zeros(0, dtype=np.int64)
        xy = np.zeros((0, 2))
    else:
        p_idx = np.asarray(tracks.point_index).reshape(-1)
        f_idx = np.asarray(tracks.frame_index).reshape(-1)
        xy = np.asarray(tracks.xy, dtype=np.float64).reshape(-1, 2)
        if not (p_idx.shape == f_idx.shape == xy.shape[:1]):
            raise ValueError(f"tracks fields must have one row per observation; got {p_idx.shape}, "
                             f"{f_idx.shape}, {xy.shape}")
        if p_idx.size and ((p_idx < 0).any() or (p_idx >= M).any() or (f_idx < 0).any() or (f_idx >= S).any()):
            raise ValueError(f"tracks: point_index must lie in [0, {M}) and frame_index in [0, {S})")
        if not np.isfinite(xy).all():
            raise ValueError("tracks.xy must be finite")
        p_idx, f_idx = p_idx.astype(np.int64), f_idx.astype(np.int64)
    K_obs = p_idx.shape[0]
    by_frame = np.argsort(f_idx, kind="stable")  # [K]
    frame_offsets = np.concatenate([[0], np.cumsum(np.bincount(f_idx, minlength=S))])  # [S + 1]
    point2d_idx = np.empty(K_obs, dtype=np.int64)
    point2d_idx[by_frame] = np.arange(K_obs) - frame_offsets[f_idx[by_frame]]  # rank within its image

    images = []
    for i in range(S):  # per frame
        sel = by_frame[frame_offsets[i]: frame_offsets[i + 1]]
        images.append(ColmapImage(i + 1, wxyz[i], E[i, :, 3], i + 1, names[i],
                                  xy[sel] + PIXEL_CENTER_OFFSET, p_idx[sel] + 1))

    by_point = np.argsort(p_idx, kind="stable")  # [K]
    track_offsets = np.concatenate([[0], np.cumsum(np.bincount(p_idx, minlength=M))])  # [M + 1]
    points3d = ColmapPoints3D(np.arange(1, M + 1), pts, _colors_uint8(col, "colors"), err,
                              track_offsets, f_idx[by_point] + 1, point2d_idx[by_point])
    write_colmap_text(folder, cameras, images, points3d)


def read_colmap_model(folder: PathLike) -> ColmapModel:
    """Read a COLMAP text model into litevggt arrays (inverse of :func:`write_colmap_model`).

    Frames are sorted by image id, points keep the file order. Intrinsics are the pinhole part of
    each image's camera with ``cx, cy`` shifted by ``-0.5``; distortion parameters are dropped.
    """
    cameras, images, p3d = read_colmap_text(folder)
    imgs = [images[k] for k in sorted(images)]
    missing = sorted({im.camera_id for im in imgs} - set(cameras))
    if missing:
        raise ValueError(f"{folder}: images refer to cameras {missing[:5]} not in cameras.txt")
    S = len(imgs)
    image_ids = np.array([im.image_id for im in imgs], dtype=np.int64)
    extrinsics = np.stack([im.camera_from_world for im in imgs]) if S else np.zeros((0, 3, 4))
    intrinsics = np.stack([cameras[im.camera_id].intrinsics for im in imgs]) if S else np.zeros((0, 3, 3))
    hw = np.array([[cameras[im.camera_id].height, cameras[im.camera_id].width] for im in imgs],
                  dtype=np.int64).reshape(-1, 2)

    # observations from the points' tracks (vectorised over all observations)
    n2d = np.array([im.xys.shape[0] for im in imgs], dtype=np.int64)
    xys = np.concatenate([im.xys for im in imgs]) if S else np.zeros((0, 2))  # [sum N, 2]
    first2d = np.cumsum(n2d) - n2d  # [S] first 2D point of each image in xys
    frame = np.searchsorted(image_ids, p3d.track_image_ids)  # [K]
    if p3d.track_image_ids.size and ((frame >= S) | (image_ids[frame.clip(0, S - 1)] != p3d.track_image_ids)).any():
        raise ValueError(f"{folder}: points3D tracks refer to images not in images.txt")
    if p3d.track_image_ids.size and ((p3d.track_point2d_idx < 0) | (p3d.track_point2d_idx >= n2d[frame])).any():
        raise ValueError(f"{folder}: points3D tracks have POINT2D_IDX outside their image's 2D points")
    point_index = np.repeat(np.arange(len(p3d)), p3d.track_lengths)  # [K]
    xy = xys[first2d[frame] + p3d.track_point2d_idx] - PIXEL_CENTER_OFFSET if frame.size else np.zeros((0, 2))
    return ColmapModel(
        extrinsics=extrinsics,
        intrinsics=intrinsics,
        image_size_hw=hw,
        names=[im.name for im in imgs],
        points=p3d.xyz,
        colors=p3d.rgb,
        tracks=ColmapTracks(point_index, frame.astype(np.int64), xy),
        image_ids=image_ids,
        point_ids=p3d.ids,
    )

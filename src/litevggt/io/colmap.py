"""COLMAP sparse models, binary (``cameras.bin``, ``images.bin``, ``points3D.bin``) and text (``*.txt``).

Two layers of writers (the package writes COLMAP models; pycolmap or COLMAP read them, and so do the
tests' readers in ``tests/colmap_reader.py``):

- `write_colmap_binary` and `write_colmap_text` work on COLMAP's own records
  (`ColmapCamera`, `ColmapImage`, `ColmapPoints3D`) with COLMAP's numbers as they
  stand in the files;
- `write_colmap_model` works on litevggt's arrays (extrinsics, intrinsics, point cloud) and does
  the conversions below. It writes the binary model by default (``binary=False``: text).

Conventions of the array layer:

- One ``PINHOLE`` camera per image (``fx fy cx cy``), since VGGT predicts per-frame intrinsics.
  Camera ``i + 1`` belongs to image ``i + 1``; 3D point ``j + 1`` is ``points[j]``.
- Rotations: the image records hold the **world-to-camera** rotation as a unit quaternion
  ``QW QX QY QZ`` (scalar first, COLMAP's order; standardised to ``QW >= 0``) and the translation ``t``
  of ``X_cam = R X_world + t`` -- exactly litevggt's camera-from-world ``[R | t]``.
- **Principal point / pixel centres.** litevggt (and VGGT, whose principal point is ``(W/2, H/2)``)
  puts pixel centres at integer coordinates: pixel ``u`` is at ``u``. COLMAP puts the centre of the
  top-left pixel at ``(0.5, 0.5)``. The writer therefore adds ``0.5`` to ``cx``, ``cy`` and to every 2D
  observation (a reader subtracts it). The round trip is exact for VGGT's ``(W/2, H/2)`` and for
  any coordinate with a short binary fraction, and within one ulp otherwise.
- **Names.** COLMAP needs unique, non-empty image names; ``images.txt`` cannot hold whitespace and
  ``images.bin`` cannot hold NUL. `write_colmap_model` refuses names with whitespace or control
  characters and duplicates (in both formats, so the two are interchangeable);
  `colmap_image_names` turns any names into storable, unique ones.
- Binary files hold float64 as is; text numbers are written with Python's shortest round-trip
  ``repr``. Either way reading gives the written float64 values back exactly.
- Each file is written atomically; the three files of a model are not one transaction. A writer
  touches only its own format's three files.

All per-point work (2D observations, 3D points and tracks: formatting and packing) is vectorised; only
per-camera and per-image records are handled one by one.
"""

from __future__ import annotations

import logging
import posixpath
import re
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Iterable, Iterator, List, Mapping, NamedTuple, Optional, Sequence, Tuple, Union

import numpy as np

from ..utils.geometry import mat_to_quat, quat_to_mat
from ._common import PathLike, atomic_write, check_cameras, check_names, colors_uint8, image_sizes, to_numpy

logger = logging.getLogger(__name__)


__all__ = [
    "ColmapCamera",
    "ColmapImage",
    "ColmapPoints3D",
    "ColmapTracks",
    "write_colmap_text",
    "write_colmap_binary",
    "write_colmap_model",
    "colmap_image_names",
    "PIXEL_CENTER_OFFSET",
]

PIXEL_CENTER_OFFSET = 0.5
"""Added to litevggt pixel coordinates (``cx``, ``cy``, 2D points) to get COLMAP's."""

# COLMAP's camera models: name -> (model id in cameras.bin, number of parameters). The first
# parameters are the pinhole part: (f, cx, cy, ...) for the single-focal models, (fx, fy, cx, cy, ...)
# for the others; EQUIRECTANGULAR has none.
_MODELS: Dict[str, Tuple[int, int]] = {
    "SIMPLE_PINHOLE": (0, 3), "PINHOLE": (1, 4), "SIMPLE_RADIAL": (2, 4), "RADIAL": (3, 5), "OPENCV": (4, 8),
    "OPENCV_FISHEYE": (5, 8), "FULL_OPENCV": (6, 12), "FOV": (7, 5), "SIMPLE_RADIAL_FISHEYE": (8, 4),
    "RADIAL_FISHEYE": (9, 5), "THIN_PRISM_FISHEYE": (10, 12), "RAD_TAN_THIN_PRISM_FISHEYE": (11, 16),
    "SIMPLE_DIVISION": (12, 4), "DIVISION": (13, 5), "SIMPLE_FISHEYE": (14, 3), "FISHEYE": (15, 4),
    "EUCM": (16, 6), "EQUIRECTANGULAR": (17, 2),
}
_MODEL_PARAMS = {name: n for name, (_, n) in _MODELS.items()}
_SINGLE_FOCAL = ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE",
                 "SIMPLE_DIVISION", "SIMPLE_FISHEYE")
_NO_PINHOLE = ("EQUIRECTANGULAR",)
_UINT32_MAX = 2 ** 32 - 1  # COLMAP's invalid camera / image id
_FILES = ("cameras", "images", "points3D")

# Binary records (little-endian, packed), as COLMAP's reconstruction_io_binary.cc reads them.
_CAMERA_HEAD = struct.Struct("<IiQQ")  # camera_id, model_id, width, height; then params as <f8
_IMAGE_HEAD = struct.Struct("<I7dI")  # image_id, qw qx qy qz, tx ty tz, camera_id; then name NUL
_U64 = struct.Struct("<Q")
_POINT2D = np.dtype([("xy", "<f8", (2,)), ("point3d_id", "<i8")])  # uint64 on disk: -1 <-> 2^64 - 1
_POINT3D_HEAD = np.dtype([("id", "<u8"), ("xyz", "<f8", (3,)), ("rgb", "u1", (3,)), ("error", "<f8"),
                          ("track_length", "<u8")])  # 51 bytes, then track_length _TRACK_ELEM
_TRACK_ELEM = np.dtype([("image_id", "<u4"), ("point2d_idx", "<u4")])

# Characters COLMAP cannot keep in an image name: whitespace (images.txt splits on it) and control
# characters (NUL ends a name in images.bin; the others break lines or terminals).
_BAD_NAME_CHARS = re.compile(r"[\s\x00-\x1f\x7f-\x9f]")
_LINES_PER_CHUNK = 1 << 16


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
        if self.model not in _MODEL_PARAMS or self.model in _NO_PINHOLE:
            raise ValueError(f"camera {self.camera_id}: model {self.model!r} has no pinhole matrix")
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
        name: image file name, non-empty, no NUL (the text format also refuses whitespace and
            control characters: see `colmap_image_names`).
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
        if not isinstance(self.name, str) or not self.name or "\0" in self.name:
            raise ValueError(f"image {self.image_id}: name must be a non-empty string without NUL; got {self.name!r}")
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
        increasing = bool((np.diff(ids) > 0).all())  # the usual case; unique without sorting
        if (not increasing and np.unique(ids).size != M) or (M and ids.min() < 1):
            raise ValueError("points3D: ids must be unique positive integers")
        K = img.shape[0]
        if (offsets.shape != (M + 1,) or offsets[0] != 0 or offsets[-1] != K or (np.diff(offsets) < 0).any()
                or p2d.shape != (K,)):
            raise ValueError(f"points3D: track_offsets must be [M + 1] non-decreasing from 0 to K = {K}, "
                             f"and track_point2d_idx [K]; got {offsets.shape}, {p2d.shape}")
        object.__setattr__(self, "ids", ids)
        object.__setattr__(self, "xyz", xyz)
        object.__setattr__(self, "rgb", colors_uint8(rgb, "points3D rgb"))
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


# ------------------------------------------------------------------------------------------------
# vectorised text formatting
# ------------------------------------------------------------------------------------------------
#: Records by id, or in any iterable (their own ids apply).
Cameras = Union[Mapping[int, ColmapCamera], Iterable[ColmapCamera]]
Images = Union[Mapping[int, ColmapImage], Iterable[ColmapImage]]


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


def _check_records(cameras: Cameras, images: Images, points3d: Optional[ColmapPoints3D]
                   ) -> Tuple[List[ColmapCamera], List[ColmapImage], ColmapPoints3D]:
    """Sort the records by id and check ids, names and references (shared by both writers)."""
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
    _check_unique_names([im.name for im in imgs], "images")
    if len(pts.track_image_ids):
        pos = np.searchsorted(img_ids, pts.track_image_ids).clip(0, max(len(img_ids) - 1, 0))
        if not len(img_ids) or (img_ids[pos] != pts.track_image_ids).any():
            raise ValueError("points3d tracks refer to image ids that are not in images")
        n2d = np.array([i.xys.shape[0] for i in imgs], dtype=np.int64)
        if ((pts.track_point2d_idx < 0) | (pts.track_point2d_idx >= n2d[pos])).any():
            raise ValueError("points3d tracks have POINT2D_IDX outside their image's 2D points")
    return cams, imgs, pts


def write_colmap_text(folder: PathLike, cameras: Cameras, images: Images, points3d: Optional[ColmapPoints3D] = None) -> None:
    """Write ``cameras.txt``, ``images.txt`` and ``points3D.txt`` with COLMAP's header comments.

    Numbers are written as given (COLMAP conventions). Records are written sorted by id. Every image
    gets its two lines; the second (2D points ``X Y POINT3D_ID ...``) is empty when it has none.
    Only these three files are written; other files in ``folder`` (a binary model too) are left alone.

    Args:
        folder: output folder (created).
        cameras: `ColmapCamera` records (a dict keyed by id or any iterable).
        images: `ColmapImage` records; each ``camera_id`` must be among the cameras; names unique
            and free of whitespace and control characters (``images.txt`` splits on whitespace).
        points3d: `ColmapPoints3D` or None for no points. Track image ids must be among the
            images and each ``POINT2D_IDX`` within that image's 2D points.

    Raises:
        ValueError: duplicate ids or names, dangling references, a name the text format cannot hold.
    """
    cams, imgs, pts = _check_records(cameras, images, points3d)
    for im in imgs:  # per image
        _check_name_chars(im.name, f"image {im.image_id} name")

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


# ------------------------------------------------------------------------------------------------
# binary model
# ------------------------------------------------------------------------------------------------
def _check_id_range(ids: Sequence[int], what: str) -> None:
    bad = [int(i) for i in ids if not (0 <= int(i) < _UINT32_MAX)]
    if bad:
        raise ValueError(f"{what} must lie in [0, 2^32 - 1) for the binary format; got {bad[:5]}")


def write_colmap_binary(folder: PathLike, cameras: Cameras, images: Images, points3d: Optional[ColmapPoints3D] = None) -> None:
    """Write ``cameras.bin``, ``images.bin`` and ``points3D.bin`` (COLMAP's binary model).

    The layout is COLMAP's (``reconstruction_io_binary.cc``, ``read_write_model.py``), little-endian
    and packed:

    - ``cameras.bin``: ``uint64 n``; per camera ``uint32 camera_id, int32 model_id, uint64 width,
      uint64 height, float64 params[num_params(model)]``.
    - ``images.bin``: ``uint64 n``; per image ``uint32 image_id, float64 qw qx qy qz tx ty tz,
      uint32 camera_id``, the UTF-8 name ending in NUL, ``uint64 num_points2D``, then per 2D point
      ``float64 x, y, uint64 point3D_id`` (``2^64 - 1`` for none; ``-1`` in `ColmapImage`).
    - ``points3D.bin``: ``uint64 n``; per point ``uint64 point3D_id, float64 x y z, uint8 r g b,
      float64 error, uint64 track_length``, then per track element ``uint32 image_id,
      uint32 point2D_idx``.

    Numbers are written as given (COLMAP conventions), records sorted by id (points in the given
    order). The 2D points of an image and all points and tracks are packed with numpy structured
    arrays (no Python code per point). Each file is written atomically; only these three files are
    written (other files in ``folder``, a text model too, are left alone).

    Args:
        folder: output folder (created).
        cameras: `ColmapCamera` records (a dict keyed by id or any iterable); models COLMAP knows.
        images: `ColmapImage` records; each ``camera_id`` must be among the cameras; names unique.
        points3d: `ColmapPoints3D` or None for no points (references as in `write_colmap_text`).

    Raises:
        ValueError: duplicate ids or names, dangling references, an unknown camera model, ids outside
            the ranges of the binary fields.
    """
    cams, imgs, pts = _check_records(cameras, images, points3d)
    unknown = sorted({c.model for c in cams} - set(_MODELS))
    if unknown:
        raise ValueError(f"cameras use models {unknown} that have no COLMAP model id; known: {sorted(_MODELS)}")
    _check_id_range([c.camera_id for c in cams], "camera ids")
    _check_id_range([im.image_id for im in imgs], "image ids")
    if any(c.width < 0 or c.height < 0 for c in cams):
        raise ValueError("camera width and height must be >= 0")
    bad_2d = [im.image_id for im in imgs if im.point3d_ids.size and im.point3d_ids.min() < -1]
    if bad_2d:
        raise ValueError(f"images {bad_2d[:5]} have POINT3D_IDs < -1 (-1 marks none)")
    if len(pts) and pts.track_point2d_idx.size and pts.track_point2d_idx.max() >= _UINT32_MAX:
        raise ValueError("points3d track POINT2D_IDX must be < 2^32 - 1 for the binary format")

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)

    with atomic_write(folder / "cameras.bin", "wb") as f:
        f.write(_U64.pack(len(cams)))
        for c in cams:  # per camera
            f.write(_CAMERA_HEAD.pack(int(c.camera_id), _MODELS[c.model][0], int(c.width), int(c.height)))
            f.write(c.params.astype("<f8").tobytes())

    with atomic_write(folder / "images.bin", "wb") as f:
        f.write(_U64.pack(len(imgs)))
        for im in imgs:  # per image; its 2D points in one structured array
            f.write(_IMAGE_HEAD.pack(int(im.image_id), *im.qvec.tolist(), *im.tvec.tolist(), int(im.camera_id)))
            f.write(im.name.encode("utf-8") + b"\0")
            p2d = np.empty(im.xys.shape[0], dtype=_POINT2D)  # [N]
            p2d["xy"] = im.xys
            p2d["point3d_id"] = im.point3d_ids
            f.write(_U64.pack(p2d.shape[0]))
            f.write(p2d.tobytes())

    M = len(pts)
    head = np.empty(M, dtype=_POINT3D_HEAD)  # [M] 51-byte records
    head["id"] = pts.ids
    head["xyz"] = pts.xyz
    head["rgb"] = pts.rgb
    head["error"] = pts.error
    head["track_length"] = pts.track_lengths
    track = np.empty(pts.track_image_ids.shape[0], dtype=_TRACK_ELEM)  # [K] 8-byte records
    track["image_id"] = pts.track_image_ids
    track["point2d_idx"] = pts.track_point2d_idx
    with atomic_write(folder / "points3D.bin", "wb") as f:
        f.write(_U64.pack(M))
        f.write(_interleave(head, track, pts.track_lengths))
    logger.debug("wrote COLMAP binary model (%d cameras, %d images, %d points) to %s", len(cams), len(imgs), M, folder)


def _head_mask(M: int, lengths: np.ndarray) -> np.ndarray:
    """``[M * 51 + 8 K]`` bool: True on the bytes of the point heads, False on their tracks."""
    runs = np.empty(2 * M, dtype=np.int64)  # head of point j, then its track
    runs[0::2] = _POINT3D_HEAD.itemsize
    runs[1::2] = lengths * _TRACK_ELEM.itemsize
    return np.repeat(np.tile(np.array([True, False]), M), runs)


def _interleave(head: np.ndarray, track: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """uint8 bytes of ``head[0], track[t_0], head[1], track[t_1], ...`` (point j owns ``lengths[j]`` elements)."""
    if track.shape[0] == 0:
        return head.view(np.uint8)
    body = np.empty(head.nbytes + track.nbytes, dtype=np.uint8)
    mask = _head_mask(head.shape[0], lengths)
    body[mask] = head.view(np.uint8)
    body[~mask] = track.view(np.uint8)
    return body


# ------------------------------------------------------------------------------------------------
# image names
# ------------------------------------------------------------------------------------------------
def _check_name_chars(name: str, what: str) -> None:
    bad = _BAD_NAME_CHARS.search(name)
    if bad:
        raise ValueError(f"{what} {name!r} contains {bad.group()!r} (whitespace or a control character), which "
                         f"COLMAP cannot store; use litevggt.io.colmap_image_names(names) for storable names")


def _check_unique_names(names: Sequence[str], what: str) -> None:
    seen: set = set()
    for name in names:  # per image
        if name in seen:
            raise ValueError(f"{what}: name {name!r} appears more than once; COLMAP needs unique image names; "
                             f"use litevggt.io.colmap_image_names(names) for unique names")
        seen.add(name)


def colmap_image_names(names: Sequence[str]) -> List[str]:
    """Deterministic, unique image names that both COLMAP formats can store (one per name, order kept).

    1. Every whitespace or control character (space, tab, newline, NUL, ``\\x7f``, Unicode spaces, ...)
       becomes ``_``; other characters, ``/`` included, are kept.
    2. Names are made unique: a name that needed no change keeps it (its first occurrence); then the
       first name to arrive at each cleaned name keeps that; every other one gets ``_2``, ``_3``, ...
       inserted before its extension (``IMG_0001.jpg`` -> ``IMG_0001_2.jpg``), skipping any result
       that equals an input name or a name already given out.

    So ``["a b.jpg", "a_b.jpg", "x.jpg", "x.jpg"]`` gives ``["a_b_2.jpg", "a_b.jpg", "x.jpg", "x_2.jpg"]``.
    Comparison is case-sensitive, as COLMAP's.

    Args:
        names: image names (e.g. file names; several may be equal).

    Returns:
        ``len(names)`` distinct names without whitespace or control characters.

    Raises:
        TypeError: ``names`` is a single string, or an item is not a string.
        ValueError: an empty name.
    """
    if isinstance(names, (str, bytes)):
        raise TypeError(f"names must be a sequence of strings; got a single string {names!r}")
    names = list(names)
    for i, n in enumerate(names):  # per image
        if not isinstance(n, str):
            raise TypeError(f"names[{i}] must be a string; got {type(n).__name__}")
        if not n:
            raise ValueError(f"names[{i}] is empty; COLMAP needs a non-empty image name")
    clean = [_BAD_NAME_CHARS.sub("_", n) for n in names]
    out: List[Optional[str]] = [None] * len(names)
    taken = set(names) | set(clean)  # no generated name may equal one of these
    owner: Dict[str, int] = {}
    for i, (n, c) in enumerate(zip(names, clean)):  # names already storable keep themselves
        if n == c and c not in owner:
            owner[c] = i
    for i, c in enumerate(clean):  # then the first arrival at each cleaned name
        if c not in owner:
            owner[c] = i
    for c, i in owner.items():
        out[i] = c
    for i, c in enumerate(clean):  # the rest: _2, _3, ... before the extension
        if out[i] is not None:
            continue
        stem, ext = posixpath.splitext(c)
        k = 2
        while f"{stem}_{k}{ext}" in taken:
            k += 1
        out[i] = f"{stem}_{k}{ext}"
        taken.add(out[i])
    return [str(n) for n in out]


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
    binary: bool = True,
    shared_camera: bool = False,
) -> None:
    """Write litevggt cameras and a point cloud as a COLMAP model (see the module conventions).

    Binary (``cameras.bin``, ``images.bin``, ``points3D.bin``; `write_colmap_binary`) by default,
    text (``*.txt``; `write_colmap_text`) with ``binary=False``. Only the three files of the
    chosen format are written: files of the other format already in ``folder`` are left as they are
    (a warning is logged, since COLMAP and pycolmap read ``.bin`` first), and so are
    ``rigs.*`` / ``frames.*`` of COLMAP >= 3.12 (also with a warning: COLMAP would pair them with the
    new model).

    Names are checked, never changed: each must be non-empty, free of whitespace and control
    characters, and unique. Pass ``colmap_image_names(names)`` to get such names from any names.

    Args:
        folder: output folder (created).
        extrinsics: ``[S, 3, 4]`` (or ``[S, 4, 4]``) camera-from-world, OpenCV axes.
        intrinsics: ``[S, 3, 3]``, zero skew, litevggt pixel convention (``cx, cy`` get ``+0.5``).
        image_size_hw: ``(H, W)`` for all frames or ``[S, 2]`` per frame.
        names: ``S`` unique image file names without whitespace or control characters.
        points: ``[M, 3]`` finite world points.
        colors: ``[M, 3]`` uint8 or float in ``[0, 1]``.
        tracks: optional `ColmapTracks` (observations of the points, litevggt pixel convention);
            without it every image has no 2D points and every track is empty.
        errors: ``[M]`` reprojection errors, or None for COLMAP's "unknown" (``-1``).
        binary: write the binary model (default) or, if False, the text model.
        shared_camera: write one camera (id 1) that every image uses, instead of one per image; the
            frames' intrinsics and sizes must then be equal (to 1e-9 relative).

    Raises:
        ValueError: wrong shapes, non-rotations, skewed intrinsics, bad tracks, a name with whitespace
            or a control character, duplicate names (the offending name is given).
    """
    E, K = check_cameras(extrinsics, intrinsics)
    S = E.shape[0]
    names = check_names(names, S)
    for i, name in enumerate(names):  # per frame
        if not name:
            raise ValueError(f"names[{i}] is empty; COLMAP needs a non-empty image name")
        _check_name_chars(name, f"names[{i}]")
    _check_unique_names(names, "names")
    hw = image_sizes(image_size_hw, S)
    if (K[:, 0, 1] != 0).any() or (K[:, 1, 0] != 0).any() or (K[:, 2] != [0.0, 0.0, 1.0]).any():
        raise ValueError("intrinsics must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (PINHOLE has no skew)")
    R = E[:, :, :3]
    _rotation_check(R)
    pts = to_numpy(points, "points")
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must be [M, 3]; got {tuple(pts.shape)}")
    M = pts.shape[0]
    col = to_numpy(colors, "colors")
    if col.shape != (M, 3):
        raise ValueError(f"colors must be [{M}, 3] (one per point); got {tuple(col.shape)}")
    err = np.full(M, -1.0) if errors is None else np.asarray(errors, dtype=np.float64).reshape(-1)
    if err.shape != (M,):
        raise ValueError(f"errors must be [{M}] (one per point); got {err.shape}")

    xyzw = mat_to_quat(R)  # [S, 4] (x, y, z, w), w >= 0
    wxyz = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1)  # [S, 4] COLMAP order
    wxyz /= np.linalg.norm(wxyz, axis=1, keepdims=True)

    if shared_camera and S and not (np.allclose(K, K[:1], rtol=1e-9, atol=0) and (hw == hw[:1]).all()):
        raise ValueError("shared_camera=True needs equal intrinsics and image sizes in every frame")
    cameras = [
        ColmapCamera(i + 1, "PINHOLE", int(hw[i, 1]), int(hw[i, 0]),
                     [K[i, 0, 0], K[i, 1, 1], K[i, 0, 2] + PIXEL_CENTER_OFFSET, K[i, 1, 2] + PIXEL_CENTER_OFFSET])
        for i in range(1 if shared_camera and S else S)  # per frame (or the one shared camera)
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
        images.append(ColmapImage(i + 1, wxyz[i], E[i, :, 3], 1 if shared_camera else i + 1, names[i],
                                  xy[sel] + PIXEL_CENTER_OFFSET, p_idx[sel] + 1))

    by_point = np.argsort(p_idx, kind="stable")  # [K]
    track_offsets = np.concatenate([[0], np.cumsum(np.bincount(p_idx, minlength=M))])  # [M + 1]
    points3d = ColmapPoints3D(np.arange(1, M + 1), pts, colors_uint8(col, "colors"), err,
                              track_offsets, f_idx[by_point] + 1, point2d_idx[by_point])
    folder = Path(folder)
    _warn_other_files(folder, "bin" if binary else "txt")
    (write_colmap_binary if binary else write_colmap_text)(folder, cameras, images, points3d)


def _warn_other_files(folder: Path, ext: str) -> None:
    """Log the model files in ``folder`` that writing the ``ext`` model leaves in place."""
    other = "txt" if ext == "bin" else "bin"
    names = [f"{n}.{other}" for n in _FILES] + [f"{n}.{e}" for n in ("rigs", "frames") for e in ("bin", "txt")]
    stale = [name for name in names if (folder / name).is_file()]
    if stale:
        logger.warning("%s already holds %s, which writing the %s model leaves in place; COLMAP and "
                       "pycolmap read .bin before .txt, and COLMAP pairs rigs/frames files with the model",
                       folder, stale, ext)



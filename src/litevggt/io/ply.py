"""PLY point clouds, through `plyfile <https://github.com/dranjan/python-plyfile>`_: a binary
little-endian writer (atomic) and a reader (binary and ASCII).

Written layout (one ``vertex`` element, properties in this order)::

    ply
    format binary_little_endian 1.0
    comment written by litevggt
    element vertex M
    property float x / y / z
    property float nx / ny / nz          (only with normals)
    property uchar red / green / blue    (only with colours)
    end_header
    <M packed records>

The records are one numpy structured array, handed to plyfile in one piece. Non-finite points are
rejected (the caller filters them, e.g. with :func:`litevggt.io.points_from_depth`), so the file never
holds NaN.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, List, Optional, Tuple

import numpy as np
import plyfile

from ._common import PathLike, atomic_write, colors_uint8, to_numpy

logger = logging.getLogger(__name__)

__all__ = ["write_ply", "read_ply", "read_ply_vertices"]

# Triangle meshes (a ScanNet reference mesh, ...) have a ``face`` element of 3-index lists after the
# vertices: telling plyfile the length lets it memory-map the faces instead of parsing them one by one
# in Python (about 50x faster); a file with other list lengths is read again without the hint.
_TRIANGLE_LISTS = {"face": {"vertex_indices": 3, "vertex_index": 3}}


def _check_xyz(x: Any, name: str, M: Optional[int] = None) -> np.ndarray:
    a = to_numpy(x, name)
    if a.ndim != 2 or a.shape[1] != 3 or (M is not None and a.shape[0] != M):
        want = "[M, 3]" if M is None else f"[{M}, 3] (one per point)"
        raise ValueError(f"{name} must be {want}; got {tuple(a.shape)}")
    if not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise TypeError(f"{name} must be a real-valued array; got dtype {a.dtype}")
    bad = int((~np.isfinite(a).all(axis=1)).sum())
    if bad:
        raise ValueError(
            f"{name} has {bad} of {a.shape[0]} rows with non-finite values; filter them before writing"
        )
    return a


def write_ply(
    path: PathLike,
    points: Any,
    colors: Any = None,
    normals: Any = None,
) -> None:
    """Write a point cloud as binary little-endian PLY (atomically).

    Args:
        path: output file (its folder is created).
        points: ``[M, 3]`` finite coordinates, stored as float32.
        colors: ``[M, 3]`` uint8, or float in ``[0, 1]`` (stored as ``round(255 c)``), or None.
        normals: ``[M, 3]`` finite normals, stored as float32, or None.

    Raises:
        ValueError: wrong shapes, non-finite points or normals (the count is given), colours out of range.
    """
    pts = _check_xyz(points, "points")
    M = pts.shape[0]
    fields: List[Tuple[str, str]] = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    nrm = None
    if normals is not None:
        nrm = _check_xyz(normals, "normals", M)
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    rgb = None
    if colors is not None:
        c = to_numpy(colors, "colors")
        if c.shape != (M, 3):
            raise ValueError(f"colors must be [{M}, 3] (one per point); got {tuple(c.shape)}")
        rgb = colors_uint8(c, "colors")
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]

    vertex = np.empty(M, dtype=np.dtype(fields))  # packed records, no padding
    with np.errstate(over="ignore"):
        for j, axis in enumerate("xyz"):
            vertex[axis] = pts[:, j]
            if nrm is not None:
                vertex["n" + axis] = nrm[:, j]
    overflow = int((~np.isfinite(vertex["x"]) | ~np.isfinite(vertex["y"]) | ~np.isfinite(vertex["z"])).sum())
    if overflow:
        raise ValueError(f"points has {overflow} rows beyond the float32 range; they cannot be stored in the PLY")
    if rgb is not None:
        for j, channel in enumerate(("red", "green", "blue")):
            vertex[channel] = rgb[:, j]

    ply = plyfile.PlyData([plyfile.PlyElement.describe(vertex, "vertex")], text=False, byte_order="<",
                          comments=["written by litevggt"])
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path, "wb") as f:
        ply.write(f)
    logger.debug("wrote %d points to %s", M, path)


# ------------------------------------------------------------------------------------------------
# reading
# ------------------------------------------------------------------------------------------------
def read_ply_vertices(path: PathLike) -> np.ndarray:
    """The ``vertex`` element of a PLY file as a numpy structured array (one field per property).

    Any PLY file plyfile reads (``binary_little_endian``, ``binary_big_endian``, ``ascii``; other
    elements, with or without list properties, before or after the vertices). The vertex element must
    have scalar properties only.

    Returns:
        ``[M]`` structured array in native byte order (a copy: the file is not kept open).

    Raises:
        ValueError: not a PLY file, a malformed or truncated one, no ``vertex`` element, or list
            properties in it.
    """
    path = Path(path)
    try:
        try:
            ply = plyfile.PlyData.read(str(path), known_list_len=_TRIANGLE_LISTS)
        except plyfile.PlyElementParseError as e:
            if "unexpected list length" not in str(e):
                raise
            ply = plyfile.PlyData.read(str(path), mmap=False)  # lists of other lengths: the general path
    except plyfile.PlyHeaderParseError as e:
        raise ValueError(f"{path} is not a PLY file, or its header is malformed ({e})") from None
    except plyfile.PlyParseError as e:
        raise ValueError(f"{path}: malformed or truncated PLY data ({e})") from None
    names = [el.name for el in ply.elements]
    if "vertex" not in names:
        raise ValueError(f"{path}: PLY file has no 'vertex' element (elements: {names})")
    el = ply["vertex"]
    if any(isinstance(p, plyfile.PlyListProperty) for p in el.properties):
        raise ValueError(f"{path}: list properties in the vertex element are not supported")
    data = el.data
    return np.array(data, dtype=data.dtype.newbyteorder("="))  # native order, and off the memory map


def read_ply(path: PathLike) -> Tuple[np.ndarray, Optional[np.ndarray]]:
    """Read points and colours of a PLY point cloud (binary or ASCII; see :func:`read_ply_vertices`).

    Returns:
        ``(points [M, 3], colors uint8 [M, 3] or None)``. Points keep the stored float type (float32 for
        files from :func:`write_ply`). Colours are the ``red, green, blue`` properties: integer values
        must lie in 0..255, float values in ``[0, 1]`` are scaled by 255. Other properties (normals,
        alpha, ...) are ignored; use :func:`read_ply_vertices` for them.
    """
    v = read_ply_vertices(path)
    fields = v.dtype.names or ()
    missing = [n for n in "xyz" if n not in fields]
    if missing:
        raise ValueError(f"{path}: PLY vertex element lacks properties {missing}")
    points = np.stack([v["x"], v["y"], v["z"]], axis=1)  # [M, 3]
    colors = None
    if all(n in fields for n in ("red", "green", "blue")):
        colors = colors_uint8(np.stack([v["red"], v["green"], v["blue"]], axis=1), f"{path} colours")
    return points, colors

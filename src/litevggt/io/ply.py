"""PLY point clouds: a binary little-endian writer and a small reader (binary and ASCII).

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

The records are one numpy structured array written in a single call. Non-finite points are rejected
(the caller filters them, e.g. with :func:`litevggt.io.points_from_depth`), so the file never holds NaN.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any, BinaryIO, List, Optional, Tuple, Union

import numpy as np

from .export import _colors_uint8, _to_numpy, atomic_write

logger = logging.getLogger(__name__)

PathLike = Union[str, os.PathLike]

__all__ = ["write_ply", "read_ply", "read_ply_vertices"]

# PLY scalar type names (both spellings of the spec) -> numpy type code without byte order.
_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_FORMATS = {"binary_little_endian": "<", "binary_big_endian": ">", "ascii": "<"}
_MAX_HEADER_BYTES = 1 << 20


def _check_xyz(x: Any, name: str, M: Optional[int] = None) -> np.ndarray:
    a = _to_numpy(x, name)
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
        c = _to_numpy(colors, "colors")
        if c.shape != (M, 3):
            raise ValueError(f"colors must be [{M}, 3] (one per point); got {tuple(c.shape)}")
        rgb = _colors_uint8(c, "colors")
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

    ply_type = {"<f4": "float", "u1": "uchar"}
    header = "".join(
        ["ply\n", "format binary_little_endian 1.0\n", "comment written by litevggt\n", f"element vertex {M}\n"]
        + [f"property {ply_type[t]} {n}\n" for n, t in fields]
        + ["end_header\n"]
    )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(vertex.data)
    logger.debug("wrote %d points to %s", M, path)


# ------------------------------------------------------------------------------------------------
# reading
# ------------------------------------------------------------------------------------------------
def _read_header(f: BinaryIO, path: Path) -> Tuple[str, List[Tuple[str, int, list]]]:
    """Parse the header; returns ``(format, [(element, count, [(prop, type or ('list', ct, it))])])``."""
    if f.readline().strip() != b"ply":
        raise ValueError(f"{path} is not a PLY file (no 'ply' magic line)")
    fmt: Optional[str] = None
    elements: List[Tuple[str, int, list]] = []
    read = 0
    while True:
        raw = f.readline()
        read += len(raw)
        if not raw or read > _MAX_HEADER_BYTES:
            raise ValueError(f"{path}: PLY header has no 'end_header' line")
        words = raw.decode("ascii", errors="replace").split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        key = words[0]
        if key == "end_header":
            break
        if key == "format":
            if len(words) != 3 or words[1] not in _FORMATS:
                raise ValueError(f"{path}: unsupported PLY format line {raw!r}")
            fmt = words[1]
        elif key == "element" and len(words) == 3:
            elements.append((words[1], int(words[2]), []))
        elif key == "property" and elements:
            if words[1] == "list" and len(words) == 5:
                elements[-1][2].append((words[4], ("list", words[2], words[3])))
            elif len(words) == 3 and words[1] in _PLY_TYPES:
                elements[-1][2].append((words[2], _PLY_TYPES[words[1]]))
            else:
                raise ValueError(f"{path}: unsupported PLY property line {raw!r}")
        else:
            raise ValueError(f"{path}: unexpected PLY header line {raw!r}")
    if fmt is None:
        raise ValueError(f"{path}: PLY header has no format line")
    return fmt, elements


def read_ply_vertices(path: PathLike) -> np.ndarray:
    """The ``vertex`` element of a PLY file as a numpy structured array (one field per property).

    Supports ``binary_little_endian``, ``binary_big_endian`` and ``ascii``. The vertex element must
    have scalar properties only; elements before it must have scalar properties only in binary files
    (they are skipped); elements after it are ignored.

    Returns:
        ``[M]`` structured array in native byte order.
    """
    path = Path(path)
    with open(path, "rb") as f:
        fmt, elements = _read_header(f, path)
        body = f.read()
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise ValueError(f"{path}: PLY file has no 'vertex' element")
    k = names.index("vertex")
    _, M, props = elements[k]
    if any(isinstance(t, tuple) for _, t in props):
        raise ValueError(f"{path}: list properties in the vertex element are not supported")
    order = _FORMATS[fmt]
    dtype = np.dtype([(n, order + t) for n, t in props])

    if fmt == "ascii":
        skip = sum(e[1] for e in elements[:k])
        lines = body.split(b"\n", skip + M)
        if len(lines) < skip + M:
            raise ValueError(f"{path}: truncated ASCII PLY: expected {M} vertex lines")
        values = np.array(b" ".join(lines[skip: skip + M]).split(), dtype=np.float64)  # [M * P]
        if values.size != M * len(props):
            raise ValueError(
                f"{path}: ASCII PLY vertex data has {values.size} numbers; expected {M} x {len(props)}"
            )
        values = values.reshape(M, len(props))
        out = np.empty(M, dtype=dtype.newbyteorder("="))
        for j, (n, _) in enumerate(props):
            out[n] = values[:, j]
        return out

    offset = 0
    for name, count, eprops in elements[:k]:
        if any(isinstance(t, tuple) for _, t in eprops):
            raise ValueError(f"{path}: cannot skip element {name!r} with list properties before 'vertex'")
        offset += count * np.dtype([(n, order + t) for n, t in eprops]).itemsize
    if len(body) < offset + M * dtype.itemsize:
        raise ValueError(f"{path}: truncated binary PLY: {len(body)} data bytes, need {offset + M * dtype.itemsize}")
    vertex = np.frombuffer(body, dtype=dtype, count=M, offset=offset)
    return vertex.astype(dtype.newbyteorder("="))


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
        colors = _colors_uint8(np.stack([v["red"], v["green"], v["blue"]], axis=1), f"{path} colours")
    return points, colors

"""PLY point clouds: a binary little-endian writer (atomic) and a reader (binary either byte order, and ASCII),
both our own (numpy; no GPL dependency in the core).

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

The records are one numpy structured array, written in one piece. Non-finite points are
rejected (the caller filters them, e.g. with `litevggt.io.points_from_depth`), so the file never
holds NaN. The reader reads the elements up to and including ``vertex``; elements before it with list
properties (a mesh's faces stored first) are skipped in one vectorised pass when every list has the same
length, else record by record.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, List, Optional, Tuple

import numpy as np

from ._common import PathLike, atomic_write, colors_uint8, to_numpy

logger = logging.getLogger(__name__)

__all__ = ["write_ply", "read_ply", "read_ply_vertices"]

#: PLY scalar types -> numpy (both the old and the sized names).
_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2", "ushort": "u2",
          "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4", "float": "f4", "float32": "f4",
          "double": "f8", "float64": "f8"}
_FORMATS = {"binary_little_endian": "<", "binary_big_endian": ">", "ascii": None}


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

    names = {"<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", "comment written by litevggt", f"element vertex {M}"]
    header += [f"property {names[t]} {n}" for n, t in fields]
    header.append("end_header")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(vertex.tobytes())
    logger.debug("wrote %d points to %s", M, path)


# ------------------------------------------------------------------------------------------------
# reading
# ------------------------------------------------------------------------------------------------
def _parse_header(data: bytes, path: Path) -> Tuple[Optional[str], list, int]:
    """``(byte order or None for ASCII, [(name, count, [(prop, type) or (prop, (count type, item type))]]),
    offset of the body)``."""
    if not data.startswith(b"ply"):
        raise ValueError(f"{path} is not a PLY file, or its header is malformed (no 'ply' magic)")
    end = data.find(b"end_header")
    if end < 0:
        raise ValueError(f"{path} is not a PLY file, or its header is malformed (no 'end_header')")
    body = data.find(b"\n", end) + 1
    if body == 0:
        raise ValueError(f"{path} is not a PLY file, or its header is malformed (nothing after 'end_header')")
    order: Optional[str] = None
    have_format = False
    elements: list = []
    for raw in data[:end].decode("ascii", errors="replace").splitlines()[1:]:
        words = raw.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        try:
            if words[0] == "format":
                if words[1] not in _FORMATS:
                    raise KeyError(words[1])
                order, have_format = _FORMATS[words[1]], True
            elif words[0] == "element":
                elements.append((words[1], int(words[2]), []))
            elif words[0] == "property" and words[1] == "list":
                elements[-1][2].append((words[4], (_TYPES[words[2]], _TYPES[words[3]])))
            elif words[0] == "property":
                elements[-1][2].append((words[2], _TYPES[words[1]]))
            else:
                raise KeyError(words[0])
        except (IndexError, KeyError, ValueError):
            raise ValueError(f"{path} is not a PLY file, or its header is malformed (line {raw!r})") from None
    if not have_format:
        raise ValueError(f"{path} is not a PLY file, or its header is malformed (no 'format' line)")
    return order, elements, body


def _skip_binary(data: bytes, pos: int, count: int, props: list, order: str, path: Path) -> int:
    """The offset after ``count`` binary records of ``props`` starting at ``pos`` (lists of any length)."""
    scalars = all(isinstance(t, str) for _, t in props)
    if scalars:
        return pos + count * np.dtype([(n, order + t) for n, t in props]).itemsize
    if count == 0:
        return pos
    # every list of the first record's length: one structured read, checked; else record by record
    try:
        guess, q = [], pos
        for _, t in props:
            if isinstance(t, str):
                guess.append(np.dtype(order + t))
                q += guess[-1].itemsize
            else:
                n = int(np.frombuffer(data, order + t[0], 1, q)[0])
                guess.append(np.dtype([("n", order + t[0]), ("v", order + t[1], (n,))]))
                q += guess[-1].itemsize
        rec = np.dtype([(f"f{i}", d) for i, d in enumerate(guess)])
        arr = np.frombuffer(data, rec, count, pos)
        if all(isinstance(t, str) or (arr[f"f{i}"]["n"] == guess[i]["v"].shape[0]).all() for i, (_, t) in enumerate(props)):
            return pos + count * rec.itemsize
        for _ in range(count):  # lists of different lengths
            for _, t in props:
                if isinstance(t, str):
                    pos += np.dtype(t).itemsize
                else:
                    n = int(np.frombuffer(data, order + t[0], 1, pos)[0])
                    pos += np.dtype(t[0]).itemsize + n * np.dtype(t[1]).itemsize
        return pos
    except ValueError:  # frombuffer past the end
        raise ValueError(f"{path}: malformed or truncated PLY data (an element before 'vertex' ends early)") from None


def read_ply_vertices(path: PathLike) -> np.ndarray:
    """The ``vertex`` element of a PLY file as a numpy structured array (one field per property).

    Any PLY file (``binary_little_endian``, ``binary_big_endian``, ``ascii``; other elements, with or without
    list properties, before or after the vertices). The vertex element must have scalar properties only.

    Returns:
        ``[M]`` structured array in native byte order (a copy: the file is not kept open).

    Raises:
        ValueError: not a PLY file, a malformed or truncated one, no ``vertex`` element, or list
            properties in it.
    """
    path = Path(path)
    data = path.read_bytes()
    order, elements, pos = _parse_header(data, path)
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise ValueError(f"{path}: PLY file has no 'vertex' element (elements: {names})")
    before = names.index("vertex")
    _, M, props = elements[before]
    if any(not isinstance(t, str) for _, t in props):
        raise ValueError(f"{path}: list properties in the vertex element are not supported")
    native = np.dtype([(n, "=" + t) for n, t in props])
    if order is None:  # ASCII: one line per record
        lines = data[pos:].decode("ascii", errors="replace").splitlines()
        start = sum(e[1] for e in elements[:before])
        rows = [ln.split() for ln in lines[start : start + M]]
        if len(rows) < M or any(len(r) < len(props) for r in rows):
            raise ValueError(f"{path}: malformed or truncated PLY data ({len(rows)} of {M} vertex lines)")
        out = np.empty(M, dtype=native)
        try:
            for j, (n, t) in enumerate(props):
                out[n] = np.array([r[j] for r in rows], dtype=np.float64 if t[0] == "f" else np.int64).astype(t)
        except ValueError as e:
            raise ValueError(f"{path}: malformed PLY data ({e})") from None
        return out
    for name, count, eprops in elements[:before]:
        pos = _skip_binary(data, pos, count, eprops, order, path)
    stored = np.dtype([(n, order + t) for n, t in props])
    if len(data) < pos + M * stored.itemsize:
        raise ValueError(f"{path}: malformed or truncated PLY data ({(len(data) - pos) // max(1, stored.itemsize)} of "
                         f"{M} vertex records)")
    return np.frombuffer(data, stored, M, pos).astype(native)


def read_ply(path: PathLike) -> Tuple[np.ndarray, Optional[np.ndarray]]:
    """Read points and colours of a PLY point cloud (binary or ASCII; see `read_ply_vertices`).

    Returns:
        ``(points [M, 3], colors uint8 [M, 3] or None)``. Points keep the stored float type (float32 for
        files from `write_ply`). Colours are the ``red, green, blue`` properties: integer values
        must lie in 0..255, float values in ``[0, 1]`` are scaled by 255. Other properties (normals,
        alpha, ...) are ignored; use `read_ply_vertices` for them.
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

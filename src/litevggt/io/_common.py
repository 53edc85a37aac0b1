"""What every writer and reader of `litevggt.io` shares: atomic writes and argument checks.

The module is private to the package (``_common``); its names are public within it, so
`export`, `colmap`, `ply` and the rest of
litevggt import them without reaching into another module's private names. ``atomic_write``,
``atomic_write_bytes`` and ``atomic_write_json`` are re-exported by `litevggt.io`.
"""

from __future__ import annotations

import contextlib
import json
import os
import uuid
from pathlib import Path
from typing import IO, Any, Callable, Dict, Iterator, List, Optional, Sequence, Tuple, Union

import numpy as np

PathLike = Union[str, os.PathLike]

__all__ = [
    "PathLike",
    "atomic_write",
    "atomic_write_bytes",
    "atomic_write_json",
    "to_numpy",
    "check_names",
    "check_cameras",
    "image_sizes",
    "colors_uint8",
]


# ------------------------------------------------------------------------------------------------
# atomic writes
# ------------------------------------------------------------------------------------------------
@contextlib.contextmanager
def atomic_write(path: PathLike, mode: str = "w", *, fsync: bool = False, encoding: str = "utf-8") -> Iterator[IO]:
    """Open a temporary file next to ``path``; on a clean exit move it onto ``path`` in one step.

    The temporary file is ``<path>.tmp-<pid>-<random>`` in the same folder (so ``os.replace`` is an
    atomic rename on the same file system). If the body raises, the temporary file is closed and
    removed and the exception propagates; an existing file at ``path`` is left untouched.

    An ``OSError`` while opening, writing, flushing or renaming (a full disk: ``ENOSPC``, a read-only
    folder: ``EACCES`` / ``EROFS``, ...) -- also one raised by ``f.write`` in the body -- is re-raised
    as ``OSError(errno, "cannot write <path>: <strerror>")`` naming the final path, with the same
    ``errno`` (so it is still e.g. a ``PermissionError``) and the original error as ``__cause__``;
    the temporary file is removed first.

    Args:
        path: final file name; its folder must exist.
        mode: ``"w"`` (text, UTF-8, ``"\\n"`` line ends on every platform) or ``"wb"``.
        fsync: flush the data to disk before the rename (slower; only matters for power loss).
        encoding: text encoding for ``mode="w"``.

    Yields:
        The open temporary file object.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"mode must be 'w' or 'wb'; got {mode!r}")
    path = Path(path)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    kwargs: Dict[str, Any] = {} if mode == "wb" else {"encoding": encoding, "newline": "\n"}
    try:
        f = open(tmp, mode.replace("w", "x"), **kwargs)
    except OSError as e:
        raise _write_error(path, e) from e
    try:
        yield f
        f.flush()
        if fsync:
            os.fsync(f.fileno())
        f.close()
        os.replace(tmp, path)
    except BaseException as e:
        with contextlib.suppress(OSError):  # closing flushes again, which fails again on a full disk
            f.close()
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(e, OSError):
            raise _write_error(path, e) from e
        raise


def _write_error(path: Path, e: OSError) -> OSError:
    """``OSError(errno, "cannot write <path>: <strerror>")``; ``OSError`` picks the errno's subclass."""
    if e.errno is None:
        return OSError(f"cannot write {path}: {e}")
    return OSError(e.errno, f"cannot write {path}: {e.strerror or os.strerror(e.errno)}")


def atomic_write_bytes(path: PathLike, data: Union[bytes, str]) -> None:
    """Write ``data`` (a ``str`` as UTF-8) to ``path`` through `atomic_write`."""
    if isinstance(data, str):
        data = data.encode("utf-8")
    with atomic_write(path, "wb") as f:
        f.write(data)


def atomic_write_json(path: PathLike, obj: Any, *, default: Optional[Callable[[Any], Any]] = None,
                      allow_nan: bool = True) -> None:
    """Write ``obj`` as JSON (``indent=1``, a final newline) to ``path`` through `atomic_write`.

    The text is made before the file is opened, so a value JSON cannot hold (``TypeError``; with
    ``allow_nan=False`` a non-finite float: ``ValueError``) raises and leaves nothing behind.

    Args:
        path: output file; its folder must exist.
        obj: what ``json.dumps`` accepts (with ``default`` for other values).
        default: ``json.dumps``'s ``default`` (e.g. ``str``), or None.
        allow_nan: False refuses NaN and infinities (they are not JSON).
    """
    text = json.dumps(obj, indent=1, default=default, allow_nan=allow_nan)
    with atomic_write(path, "w") as f:
        f.write(text)
        f.write("\n")


# ------------------------------------------------------------------------------------------------
# argument checks shared by the writers
# ------------------------------------------------------------------------------------------------
def to_numpy(x: Any, name: str) -> np.ndarray:
    """numpy view/copy of an array-like; torch tensors (any device, bf16/fp16 upcast) are duck-typed."""
    if x is None:
        raise TypeError(f"{name} must be an array; got None")
    if hasattr(x, "detach") and hasattr(x, "cpu"):
        t = x.detach().cpu()
        if t.is_floating_point() and t.element_size() < 4:
            t = t.float()
        return t.numpy()
    return np.asarray(x)


def check_names(names: Sequence[str], S: int, arg: str = "names") -> List[str]:
    """``S`` strings, one per frame, as a list (a single string is refused)."""
    if isinstance(names, (str, bytes)):
        raise TypeError(f"{arg} must be a sequence of {S} strings; got a single string {names!r}")
    names = list(names)
    if len(names) != S or not all(isinstance(n, str) for n in names):
        raise ValueError(f"{arg} must be {S} strings (one per frame); got {len(names)} items: {names[:4]!r}...")
    return names


def check_cameras(extrinsics: Any, intrinsics: Any, S: Optional[int] = None) -> Tuple[np.ndarray, np.ndarray]:
    """Validate ``extrinsics [S, 3|4, 4]`` and ``intrinsics [S, 3, 3]``; returns float64 ``[S, 3, 4]``,
    ``[S, 3, 3]``."""
    E = to_numpy(extrinsics, "extrinsics")
    K = to_numpy(intrinsics, "intrinsics")
    if E.ndim != 3 or E.shape[1:] not in ((3, 4), (4, 4)) or (S is not None and E.shape[0] != S):
        raise ValueError(
            f"extrinsics must be [S, 3, 4] (or [S, 4, 4]) camera-from-world"
            f"{'' if S is None else f' with S = {S}'}; got {tuple(E.shape)}"
        )
    if K.ndim != 3 or K.shape[1:] != (3, 3) or K.shape[0] != E.shape[0]:
        raise ValueError(f"intrinsics must be [S, 3, 3] with S = {E.shape[0]}; got {tuple(K.shape)}")
    E = E[:, :3, :].astype(np.float64)
    K = K.astype(np.float64)
    if not (np.isfinite(E).all() and np.isfinite(K).all()):
        raise ValueError("extrinsics and intrinsics must be finite")
    return E, K


def image_sizes(image_size_hw: Any, S: int) -> np.ndarray:
    """``(H, W)`` for all frames or ``[S, 2]`` per frame -> int64 ``[S, 2]`` as ``(H, W)``."""
    a = np.asarray(image_size_hw)
    if a.shape == (2,):
        a = np.broadcast_to(a, (S, 2))
    if a.shape != (S, 2) or not np.issubdtype(a.dtype, np.number) or not (a > 0).all() or (a != np.round(a)).any():
        raise ValueError(
            f"image_size_hw must be (H, W) or [S, 2] per-frame (H, W) positive integers with S = {S}; "
            f"got {np.asarray(image_size_hw).tolist()!r}"
        )
    return a.astype(np.int64)


def colors_uint8(x: np.ndarray, name: str) -> np.ndarray:
    """uint8 as is; other integers checked to lie in 0..255; floats in [0, 1] -> round(255 c)."""
    if x.dtype == np.uint8:
        return x
    if np.issubdtype(x.dtype, np.integer):
        if x.size and (x.min() < 0 or x.max() > 255):
            raise ValueError(f"{name}: integer colours must lie in 0..255; got range [{x.min()}, {x.max()}]")
        return x.astype(np.uint8)
    if np.issubdtype(x.dtype, np.floating):
        bad = ~np.isfinite(x) | (x < 0) | (x > 1)
        if bad.any():
            raise ValueError(
                f"{name}: float colours must be finite and in [0, 1]; {int(bad.sum())} values are not"
            )
        return np.rint(x * 255.0).astype(np.uint8)
    raise TypeError(f"{name} must be uint8 or float in [0, 1]; got dtype {x.dtype}")

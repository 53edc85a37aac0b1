"""Input checks shared by every public entry point: clear errors instead of deep torch tracebacks."""

from __future__ import annotations

import math
from typing import Any, Optional

import numpy as np
import torch
from torch import Tensor


def require(cond: bool, msg: str) -> None:
    """Raise ``ValueError(msg)`` unless ``cond`` (the configuration objects' field checks)."""
    if not cond:
        raise ValueError(msg)


def available_device(device: Any, what: str = "device") -> torch.device:
    """``device`` as a ``torch.device`` that this machine has (a ValueError naming it otherwise, instead of
    torch's bare AssertionError at the first CUDA call)."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as e:
        raise ValueError(f"{what} must be a torch device (cpu, cuda, cuda:N, mps, ...); got {device!r} ({e})") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"{what} {str(dev)!r}: torch sees no CUDA device (torch.cuda.is_available() is False)")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ValueError(f"{what} {str(dev)!r}: torch sees {torch.cuda.device_count()} CUDA device(s)")
    if dev.type == "mps" and not (getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()):
        raise ValueError(f"{what} {str(dev)!r}: MPS is not available (torch.backends.mps.is_available() is False)")
    return dev


def is_plain_int(x: Any) -> bool:
    """A Python int, not a bool (configuration values stay JSON-serialisable: no numpy integers)."""
    return isinstance(x, int) and not isinstance(x, bool)


def is_finite_real(x: Any) -> bool:
    """A finite Python int or float, not a bool."""
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def is_int(x: Any) -> bool:
    """A Python or numpy integer, not a bool."""
    return isinstance(x, (int, np.integer)) and not isinstance(x, bool)


def check_int(x: Any, name: str, low: int = 1, allow_none: bool = False) -> Optional[int]:
    """``x`` as an ``int`` when it is an integer >= ``low`` (or None, with ``allow_none``); else ValueError
    naming ``name``, the expectation and the value."""
    if x is None and allow_none:
        return None
    if not is_int(x) or x < low:
        raise ValueError(f"{name} must be an integer >= {low}{' or None' if allow_none else ''}; got {x!r}")
    return int(x)


def _float_tensor(x: object, expected: str, unbatched_dim: int) -> Tensor:
    """`x` as a floating-point tensor, with a batch dimension added when it has `unbatched_dim` dims."""
    if not isinstance(x, Tensor):
        raise TypeError(f"{expected}; got {type(x).__name__}")
    if not x.is_floating_point():
        raise TypeError(f"{expected} as a floating-point tensor; got dtype {x.dtype}")
    return x.unsqueeze(0) if x.dim() == unbatched_dim else x


def check_images(images: object, patch_size: int, name: str = "images", check_range: bool = True) -> Tensor:
    """Validate and return images as [B, S, 3, H, W] (a [S, 3, H, W] input gets B = 1).

    Raises TypeError/ValueError naming the argument, what was expected and what came.
    """
    expected = f"{name} must be [S,3,H,W] or [B,S,3,H,W] in [0,1] with H and W multiples of {patch_size}"
    images = _float_tensor(images, expected, unbatched_dim=4)
    if images.dim() != 5:
        raise ValueError(f"{expected}; got shape {tuple(images.shape)}")
    B, S, C, H, W = images.shape
    if B == 0 or S == 0:
        raise ValueError(f"{expected}; got an empty batch or sequence {tuple(images.shape)}")
    if C != 3:
        raise ValueError(f"{expected} (3 RGB channels); got {C} channels in shape {tuple(images.shape)}")
    if H % patch_size or W % patch_size or H == 0 or W == 0:
        raise ValueError(f"{expected}; got H={H}, W={W} in shape {tuple(images.shape)}")
    if check_range:
        # one host synchronisation: min and max together (NaN propagates to both, inf to one of them)
        lo, hi = torch.stack(torch.aminmax(images.detach().reshape(-1))).float().tolist()
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise ValueError(f"{name} contains NaN or inf values")
        if lo < -1e-3 or hi > 1 + 1e-3:
            raise ValueError(f"{name} must be RGB in [0, 1] (divide uint8 images by 255); got values in [{lo:.3g}, {hi:.3g}]")
    return images


def check_query_points(query_points: object, batch: int, name: str = "query_points") -> Tensor:
    """Validate pixel (x, y) queries: [N, 2] or [B, N, 2] -> [B, N, 2]."""
    expected = f"{name} must be [N,2] or [B,N,2] pixel (x, y) coordinates"
    query_points = _float_tensor(query_points, expected, unbatched_dim=2)
    if query_points.dim() != 3 or query_points.shape[-1] != 2:
        raise ValueError(f"{expected}; got shape {tuple(query_points.shape)}")
    if query_points.shape[0] != batch:
        raise ValueError(f"{name} has batch {query_points.shape[0]} but images have batch {batch}")
    if query_points.shape[1] == 0:
        raise ValueError(f"{expected}; got no points (shape {tuple(query_points.shape)})")
    if not torch.isfinite(query_points).all():
        raise ValueError(f"{name} contains NaN or inf values")
    return query_points

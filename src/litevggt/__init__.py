"""litevggt: a fast, checkpoint-compatible VGGT with geometry-aware cached token merging.

The public names below are imported on first use (PEP 562), so ``import litevggt`` -- and the
``litevggt`` command line, which must answer Ctrl-C and ``--help`` at once -- does not import torch
until something needs it. ``from litevggt import VGGT`` and ``litevggt.VGGT`` work as usual, and so
does attribute access to the subpackages (``litevggt.merge.METHODS``).
"""

from __future__ import annotations

import importlib as _importlib
from typing import TYPE_CHECKING, Any as _Any

__version__ = "0.1.0"

# public name -> the module that defines it
_EXPORTS = {
    "CheckpointError": ".checkpoint",
    "CameraHeadConfig": ".config",
    "DinoConfig": ".config",
    "DPTConfig": ".config",
    "TrackHeadConfig": ".config",
    "VGGTConfig": ".config",
    "Aggregator": ".models.aggregator",
    "VGGT": ".lite",
    "autocast_for": ".models.vggt",
    "MergeConfig": ".merge",
    "apply_fp8": ".quant",
    "available_backends": ".quant",
    "remove_fp8": ".quant",
    "is_patched": ".engine.patch",
    "merging_disabled": ".engine.patch",
    "patch": ".engine.patch",
    "set_merge_config": ".engine.patch",
    "unpatch": ".engine.patch",
    "ForwardStats": ".merge.plan",
    "LiteAggregator": ".lite",
    "LiteVGGT": ".lite",
    "load": ".lite",
    "LowMemoryConfig": ".lowmem",
}

__all__ = ["__version__", *_EXPORTS]

if TYPE_CHECKING:  # pragma: no cover - for type checkers and IDEs
    from .checkpoint import CheckpointError
    from .config import CameraHeadConfig, DinoConfig, DPTConfig, TrackHeadConfig, VGGTConfig
    from .lite import VGGT, LiteAggregator, LiteVGGT, load
    from .lowmem import LowMemoryConfig
    from .merge import MergeConfig
    from .engine.patch import is_patched, merging_disabled, patch, set_merge_config, unpatch
    from .merge.plan import ForwardStats
    from .models.aggregator import Aggregator
    from .models.vggt import autocast_for
    from .quant import apply_fp8, available_backends, remove_fp8


def __getattr__(name: str) -> _Any:
    if name in _EXPORTS:
        value = getattr(_importlib.import_module(_EXPORTS[name], __name__), name)
        globals()[name] = value  # later lookups skip this function
        return value
    try:  # a subpackage or module: litevggt.merge, litevggt.io, ...
        return _importlib.import_module(f".{name}", __name__)
    except ModuleNotFoundError as e:
        if e.name != f"{__name__}.{name}":
            raise
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


_SUBPACKAGES = ("checkpoint", "config", "engine", "eval", "io", "merge", "models", "quant", "train", "utils")


def __dir__() -> list[str]:
    """The public names and subpackages (not this module's own helpers or typing imports)."""
    return sorted(set(__all__) | set(_SUBPACKAGES))

"""litevggt: a fast, checkpoint-compatible VGGT with geometry-aware cached token merging."""

from .checkpoint import CheckpointError
from .config import CameraHeadConfig, DinoConfig, DPTConfig, TrackHeadConfig, VGGTConfig
from .models.aggregator import Aggregator
from .models.vggt import VGGT, autocast_for
from .merge import MergeConfig
from .quant import apply_fp8, available_backends, remove_fp8
from .merge.patch import is_patched, merging_disabled, patch, set_merge_config, unpatch
from .merge.plan import ForwardStats
from .lite import LiteAggregator, LiteVGGT
from .builder import load
from .lowmem import LowMemoryConfig

__version__ = "0.1.0"

__all__ = [
    "VGGT", "VGGTConfig", "DinoConfig", "CameraHeadConfig", "DPTConfig", "TrackHeadConfig", "Aggregator",
    "CheckpointError", "autocast_for", "__version__", "MergeConfig", "LiteAggregator", "LiteVGGT", "ForwardStats", "load",
    "apply_fp8", "available_backends", "remove_fp8", "patch", "unpatch", "merging_disabled", "is_patched", "set_merge_config",
    "LowMemoryConfig",
]

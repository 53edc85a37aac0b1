"""Training utilities: upstream VGGT's loss and ground-truth normalisation.

- `MultitaskLoss` (with `CameraLossConfig`, `DenseLossConfig`): upstream's
  ``training/loss.py`` loss, value for value.
- `normalize_camera_extrinsics_and_points_batch`: upstream's ground-truth normalisation, which the
  training loop applies to every batch *before* the loss (as upstream's trainer does).
"""

from .loss import CameraLossConfig, DenseLossConfig, MultitaskLoss
from .normalization import normalize_camera_extrinsics_and_points_batch

__all__ = [
    "MultitaskLoss",
    "CameraLossConfig",
    "DenseLossConfig",
    "normalize_camera_extrinsics_and_points_batch",
]

# The training loop (``litevggt train``): configuration, schedule, data, trainer, checkpoints.
from .config import ColorJitterConfig, DataConfig, OptimConfig, SourceConfig, TrainConfig
from .data import BatchPlan, DynamicBatchSampler, TrainDataset
from .local_group import run_local_group
from .schedule import WarmupCosine
from .state import ResumeError, latest_checkpoint, load_trained
from .trainer import OutputExists, Trainer, TrainingDiverged, TrainResult

__all__ += [
    "TrainConfig", "OptimConfig", "DataConfig", "SourceConfig", "ColorJitterConfig", "WarmupCosine",
    "TrainDataset", "DynamicBatchSampler", "BatchPlan", "Trainer", "TrainResult", "TrainingDiverged",
    "OutputExists", "ResumeError", "latest_checkpoint", "load_trained", "run_local_group",
]

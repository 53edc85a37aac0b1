"""Training utilities: upstream VGGT's loss and ground-truth normalisation.

- :class:`MultitaskLoss` (with :class:`CameraLossConfig`, :class:`DenseLossConfig`): upstream's
  ``training/loss.py`` loss, value for value.
- :func:`normalize_camera_extrinsics_and_points_batch`: upstream's ground-truth normalisation, which the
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

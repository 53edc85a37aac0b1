"""Prediction heads: camera (pose encoding), DPT (depth / world points) and tracking."""

from .camera import CameraHead
from .dpt import DPTHead
from .track import TrackHead

__all__ = ["CameraHead", "DPTHead", "TrackHead"]

"""Ground-truth scene normalisation for training, as upstream VGGT's trainer applies it.

Upstream normalises every batch in the *trainer* (``Trainer._process_batch`` calls
``normalize_camera_extrinsics_and_points_batch`` before the model runs), not inside the loss. So does
litevggt: `normalize_camera_extrinsics_and_points_batch` is a pure function the training loop calls
on the ground truth, and `litevggt.train.MultitaskLoss` takes the batch as it comes.

The scene is moved into the first camera's frame and, with ``scale_by_points``, divided by the mean
distance of the valid first-camera-frame points from the origin (all frames of a batch item together).
"""

from __future__ import annotations

import logging
from typing import Optional, Tuple

import torch

from ..utils.geometry import closed_form_inverse_se3, extrinsics_to_4x4

logger = logging.getLogger(__name__)

__all__ = ["normalize_camera_extrinsics_and_points_batch"]

_SCALE_FLOOR = 1e-6
_SCALE_CEIL = 1e6
_COUNT_EPS = 1e-3  # added to the valid-pixel count before dividing, as upstream


def zero_non_finite(x: torch.Tensor, name: str, hard_max: Optional[float] = 100.0) -> torch.Tensor:
    """Replace NaN and +-inf by 0, then clamp to ``[-hard_max, hard_max]`` (skipped for ``None``).

    Replaced entries get a zero gradient, clamped entries the gradient of ``clamp``. A warning naming
    ``name`` is logged when anything was replaced (while warnings are enabled this reads one bool back
    from the device, as upstream's check does).
    """
    bad = ~torch.isfinite(x)
    if logger.isEnabledFor(logging.WARNING) and bool(bad.any()):
        logger.warning("%s contains NaN or inf; those entries are replaced by 0", name)
    x = torch.where(bad, torch.zeros_like(x), x)
    if hard_max is not None:
        x = x.clamp(min=-hard_max, max=hard_max)
    return x


def _warn_non_finite(x: Optional[torch.Tensor], name: str) -> None:
    if x is not None and logger.isEnabledFor(logging.WARNING) and not bool(torch.isfinite(x).all()):
        logger.warning("%s contains NaN or inf", name)


def _check_shapes(
    extrinsics: torch.Tensor,
    cam_points: Optional[torch.Tensor],
    world_points: Optional[torch.Tensor],
    depths: Optional[torch.Tensor],
    point_masks: Optional[torch.Tensor],
    scale_by_points: bool,
) -> None:
    if not isinstance(extrinsics, torch.Tensor) or extrinsics.ndim != 4 or tuple(extrinsics.shape[-2:]) != (3, 4):
        got = tuple(extrinsics.shape) if isinstance(extrinsics, torch.Tensor) else type(extrinsics).__name__
        raise ValueError(f"extrinsics must be a [B, S, 3, 4] tensor (camera-from-world); got {got}")
    B, S = extrinsics.shape[:2]
    dense = None  # (H, W) of the first dense tensor seen
    for name, t, tail, text in (
        ("cam_points", cam_points, 1, "[B, S, H, W, 3]"),
        ("world_points", world_points, 1, "[B, S, H, W, 3]"),
        ("depths", depths, 0, "[B, S, H, W]"),
        ("point_masks", point_masks, 0, "bool [B, S, H, W]"),
    ):
        if t is None:
            continue
        ok = isinstance(t, torch.Tensor) and t.ndim == 4 + tail and tuple(t.shape[:2]) == (B, S)
        ok = ok and (tail == 0 or t.shape[-1] == 3) and (dense is None or tuple(t.shape[2:4]) == dense)
        if not ok:
            got = tuple(t.shape) if isinstance(t, torch.Tensor) else type(t).__name__
            where = f" with H, W = {dense}" if dense is not None else ""
            raise ValueError(f"{name} must be {text} with B, S = {(B, S)} (from extrinsics){where}; got {got}")
        dense = tuple(t.shape[2:4])
    if point_masks is not None and point_masks.dtype != torch.bool:
        raise TypeError(f"point_masks must be a bool tensor; got {point_masks.dtype}")
    if scale_by_points and (world_points is None or point_masks is None):
        raise ValueError("scale_by_points=True needs world_points and point_masks (the scale is their mean distance)")


def normalize_camera_extrinsics_and_points_batch(
    extrinsics: torch.Tensor,
    cam_points: Optional[torch.Tensor] = None,
    world_points: Optional[torch.Tensor] = None,
    depths: Optional[torch.Tensor] = None,
    scale_by_points: bool = True,
    point_masks: Optional[torch.Tensor] = None,
) -> Tuple[torch.Tensor, Optional[torch.Tensor], Optional[torch.Tensor], Optional[torch.Tensor]]:
    """Express a batch of scenes in its first camera's frame, optionally at unit mean point distance.

    Same arguments, results and numerics as upstream's function of the same name
    (``training/train_utils/normalization.py``):

    1. ``E'_s = E_s @ E_0^-1`` (4x4 homogeneous) for every frame ``s``, so frame 0 becomes ``[I | 0]``.
    2. ``X' = X @ R_0^T + t_0`` for the world points (the first camera's camera-from-world transform).
    3. With ``scale_by_points``: ``scale = clamp(sum(|X'| * mask) / (sum(mask) + 1e-3), 1e-6, 1e6)`` per
       batch item (over all frames and pixels); the world points, the extrinsics' translations, the
       camera points and the depths are divided by it, and NaN/inf in the four results become 0.
       Without it, the camera points and the depths are returned unchanged (the same objects) and
       nothing is sanitised, as upstream.

    Args:
        extrinsics: ``[B, S, 3, 4]`` ground-truth camera-from-world (OpenCV) matrices.
        cam_points: ``[B, S, H, W, 3]`` camera-frame points, or None.
        world_points: ``[B, S, H, W, 3]`` world-frame points, or None (required with ``scale_by_points``).
        depths: ``[B, S, H, W]`` depth maps, or None.
        scale_by_points: divide by the mean valid point distance (upstream's default, used in training).
        point_masks: bool ``[B, S, H, W]`` valid pixels (required with ``scale_by_points``).

    Returns:
        ``(extrinsics [B, S, 3, 4], cam_points, world_points, depths)``, each in its input's shape, device
        and dtype; None stays None.

    Raises:
        ValueError: a tensor of the wrong shape, or ``scale_by_points`` without world points or masks.
        TypeError: ``point_masks`` is not bool.
    """
    _check_shapes(extrinsics, cam_points, world_points, depths, point_masks, scale_by_points)
    for name, t in (("extrinsics", extrinsics), ("cam_points", cam_points), ("world_points", world_points),
                    ("depths", depths)):
        _warn_non_finite(t, name)

    E = extrinsics_to_4x4(extrinsics)  # [B, S, 4, 4]
    first_inv = closed_form_inverse_se3(E[:, 0])  # [B, 4, 4] world-from-first-camera
    new_E = E @ first_inv[:, None]  # [B, S, 4, 4]

    new_world = None
    if world_points is not None:
        R0 = extrinsics[:, 0, :, :3]  # [B, 3, 3]
        t0 = extrinsics[:, 0, :, 3]  # [B, 3]
        new_world = world_points @ R0.transpose(-1, -2)[:, None, None] + t0[:, None, None, None]  # [B, S, H, W, 3]

    if not scale_by_points:
        return new_E[:, :, :3], cam_points, new_world, depths

    dist = new_world.norm(dim=-1)  # [B, S, H, W]
    dist_sum = (dist * point_masks).sum(dim=(1, 2, 3))  # [B]
    count = point_masks.sum(dim=(1, 2, 3))  # [B]
    scale = (dist_sum / (count + _COUNT_EPS)).clamp(min=_SCALE_FLOOR, max=_SCALE_CEIL)  # [B]

    new_world = new_world / scale.view(-1, 1, 1, 1, 1)
    translation = new_E[:, :, :3, 3] / scale.view(-1, 1, 1)  # [B, S, 3]
    new_E = torch.cat((new_E[:, :, :3, :3], translation[..., None]), dim=-1)  # [B, S, 3, 4]
    new_depths = None if depths is None else depths / scale.view(-1, 1, 1, 1)
    new_cam = None if cam_points is None else cam_points / scale.view(-1, 1, 1, 1, 1)

    return (
        zero_non_finite(new_E, "normalised extrinsics", hard_max=None),
        None if new_cam is None else zero_non_finite(new_cam, "normalised cam_points", hard_max=None),
        zero_non_finite(new_world, "normalised world_points", hard_max=None),
        None if new_depths is None else zero_non_finite(new_depths, "normalised depths", hard_max=None),
    )

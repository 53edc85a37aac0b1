"""Prediction heads: camera (pose encoding), DPT (depth / world points) and tracking, and
`build_heads`, which builds them for a `VGGTConfig`."""

from __future__ import annotations

from torch import nn

from ..config import VGGTConfig
from .camera import CameraHead
from .dpt import DPTHead
from .track import TrackHead

__all__ = ["CameraHead", "DPTHead", "TrackHead", "build_heads"]


def build_heads(cfg: VGGTConfig, only: str | None = None) -> dict[str, nn.Module | None]:
    """The prediction heads of `cfg` by attribute name (None where disabled), in upstream's order.

    Args:
        only: build just this head (``"track_head"`` ...), whatever its ``enable_*`` flag says; used to
            check a disabled head's checkpoint keys without building the rest of the model.
    """
    dim_in = 2 * cfg.embed_dim
    taps = cfg.intermediate_layer_idx
    dpt = dict(patch_size=cfg.patch_size, features=cfg.dpt.features, out_channels=cfg.dpt.out_channels,
               intermediate_layer_idx=taps, pos_embed=cfg.dpt.pos_embed)
    t = cfg.track
    makers = {
        "camera_head": (cfg.enable_camera, lambda: CameraHead(dim_in, cfg.camera)),
        "point_head": (cfg.enable_point, lambda: DPTHead(dim_in, output_dim=4, activation="inv_log",
                                                         conf_activation="expp1", **dpt)),
        "depth_head": (cfg.enable_depth, lambda: DPTHead(dim_in, output_dim=2, activation="exp",
                                                         conf_activation="expp1", **dpt)),
        "track_head": (cfg.enable_track, lambda: TrackHead(
            dim_in, patch_size=cfg.patch_size, features=t.features, iters=t.iters, predict_conf=t.predict_conf,
            stride=t.stride, corr_levels=t.corr_levels, corr_radius=t.corr_radius, hidden_size=t.hidden_size,
            out_channels=t.out_channels, intermediate_layer_idx=taps)),
    }
    if only is not None:
        if only not in makers:
            raise ValueError(f"unknown head {only!r}; expected one of {sorted(makers)}")
        return {only: makers[only][1]()}
    return {name: make() if enabled else None for name, (enabled, make) in makers.items()}

"""VGGT: aggregator + camera / depth / point / track heads, checkpoint-compatible with facebook/VGGT-1B."""

from __future__ import annotations

import contextlib
from typing import Any, Callable

import torch
from torch import Tensor, nn

from ..config import VGGTConfig
from ..heads import build_heads
from ..validation import available_device, check_images, check_query_points
from .aggregator import Aggregator

def autocast_for(device: torch.device | str, dtype: torch.dtype | None = None) -> contextlib.AbstractContextManager:
    """The mixed-precision context upstream recommends for `device`.

    CUDA: bf16 autocast on compute capability >= 8 (Ampere and newer), fp16 below; other
    devices: no autocast (float32), unless `dtype` asks for one explicitly.
    """
    device = available_device(device, "autocast_for's device")
    if device.type == "cuda":
        if dtype is None:
            major, _ = torch.cuda.get_device_capability(device)
            dtype = torch.bfloat16 if major >= 8 else torch.float16
        return torch.autocast("cuda", dtype=dtype)
    if dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=dtype)


class VGGTModel(nn.Module):
    """Visual Geometry Grounded Transformer, the network: aggregator and heads (``config``: the architecture,
    VGGT-1B by default; disabled heads are None and have no keys). The public `litevggt.VGGT` adds
    loading and low-memory inference and documents the outputs."""

    def __init__(self, config: VGGTConfig | str | None = None) -> None:
        super().__init__()
        if isinstance(config, str):
            config = VGGTConfig.preset(config)  # "vggt-1b" | "tiny"; unknown names list the presets
        cfg = config or VGGTConfig()
        if not isinstance(cfg, VGGTConfig):
            raise TypeError(f"config must be a VGGTConfig or a preset name ('vggt-1b', 'tiny'); got {type(cfg).__name__}")
        self.config = cfg
        self.aggregator = Aggregator(cfg)
        for name, head in build_heads(cfg).items():  # camera, point, depth, track: upstream's key order
            setattr(self, name, head)

    # ------------------------------------------------------------------ forward
    def forward(self, images: Tensor, query_points: Tensor | None = None,
                keep_all_layers: bool | None = None) -> dict[str, Any]:
        """Args:
            images: [S, 3, H, W] or [B, S, 3, H, W] RGB in [0, 1]; H, W multiples of the patch size.
                Any floating dtype: images are cast to the model's parameter dtype (float64 -> float32); a
                16-bit model normalises float32 images in float32 before the cast.
            query_points: [N, 2] or [B, N, 2] pixel (x, y) in frame 0, for the track head.
            keep_all_layers: keep all aggregator outputs (upstream's memory use) for this call.

        The caller decides the grad mode (as in timm, nanoGPT and upstream): wrap inference in
        ``with torch.inference_mode():`` (the command line and the evaluation do), or leave
        autograd on to train or to differentiate through the model.
        """
        images, query_points, trunk_images = self.prepare_inputs(images, query_points)
        return self.forward_with(images, query_points, keep_all_layers, trunk_images)

    def prepare_inputs(self, images: Tensor, query_points: Tensor | None = None
                       ) -> tuple[Tensor, Tensor | None, Tensor]:
        """Checked inputs: (images for the heads [B, S, 3, H, W] in the model's dtype, query points
        [B, N, 2] or None, images for the aggregator). A 16-bit model given float32 (or float64) images
        has the aggregator normalise them in float32 and cast afterwards (as upstream under autocast and
        the official LiteVGGT code do; its merge plans read these images)."""
        images = check_images(images, self.config.patch_size)
        param = next(self.parameters(), None)
        trunk_images = images
        if param is not None and images.dtype != param.dtype:
            low = param.dtype in (torch.bfloat16, torch.float16) and images.dtype in (torch.float32, torch.float64)
            trunk_images = images.float() if low else images.to(param.dtype)
            images = images.to(param.dtype)  # e.g. float64 images for a float32 model: cast, not a torch error
        if query_points is not None:
            if self.track_head is None:
                raise ValueError("query_points given but the track head is disabled (enable_track=False)")
            query_points = check_query_points(query_points, images.shape[0])
        return images, query_points, trunk_images

    def forward_with(self, images: Tensor, query_points: Tensor | None, keep_all_layers: bool | None,
                     trunk_images: Tensor | None = None, runner: Callable[..., Any] | None = None,
                     frames: Any = None) -> dict[str, Any]:
        """The forward on checked inputs (`prepare_inputs`), with the aggregator's blocks run by
        ``runner`` (see `Aggregator.forward`; None: its default).

        ``frames``: for a call that holds only some frames of the scene (sequence parallel), the object
        that gathers a head's per-frame inputs of every frame (``all(t)``) and keeps this call's frames of
        its outputs (``own(t)``): the camera head and the tracker attend across frames. None: all frames.
        """
        tokens, psi = self.aggregator(images if trunk_images is None else trunk_images,
                                      keep_all_layers=keep_all_layers, runner=runner)
        lm = self.low_memory
        chunk = self.config.frames_chunk_size if lm is None or lm.head_chunk is None else lm.head_chunk
        out_dev = torch.device("cpu") if lm is not None and lm.offload_outputs else None
        # Low-memory taps go to the heads as stored (bf16 and/or on the host): the heads cast them per chunk.
        taps = _as_float(tokens) if lm is None else tokens
        out: dict[str, Any] = {}
        # The camera/depth/point heads run in float32 whatever autocast the caller chose (as upstream
        # does on CUDA, but on the device actually in use).
        with torch.autocast(images.device.type, enabled=False):
            if self.camera_head is not None:
                if frames is None:
                    pose_list = self.camera_head(taps)
                else:
                    last = taps[-1]
                    if last is None:
                        raise ValueError("camera head needs the last aggregator layer; it was not kept")
                    cam = frames.all(last[:, :, :1].to(images.device).float(), "camera_tokens")  # [B, S, 1, 2C]
                    pose_list = [frames.own(p) for p in self.camera_head([cam])]
                if out_dev is not None:
                    pose_list = [p.to(out_dev) for p in pose_list]
                out["pose_enc"] = pose_list[-1]
                out["pose_enc_list"] = pose_list
            if self.depth_head is not None:
                out["depth"], out["depth_conf"] = self.depth_head(taps, images, psi, frames_chunk_size=chunk,
                                                                  output_device=out_dev)
            if self.point_head is not None:
                out["world_points"], out["world_points_conf"] = self.point_head(taps, images, psi,
                                                                                frames_chunk_size=chunk,
                                                                                output_device=out_dev)
        if query_points is not None and self.track_head is not None:
            gather = None if frames is None else (lambda f: frames.all(f, "track_features"))
            tracks, vis, conf = self.track_head(tokens, images, psi, query_points, frames_chunk_size=chunk,
                                                gather_frames=gather)
            if frames is not None:
                tracks, vis = [frames.own(t) for t in tracks], frames.own(vis)
                conf = None if conf is None else frames.own(conf)
            out["track"], out["vis"] = tracks[-1], vis
            if conf is not None:
                out["conf"] = conf
        if not self.training:
            out["images"] = images
        return out

    @property
    def low_memory(self) -> Any:
        """The low-memory configuration in use (a `litevggt.lowmem.LowMemoryConfig`), or None."""
        return getattr(self.aggregator, "low_memory", None)


def _as_float(tokens: list[Tensor | None]) -> list[Tensor | None]:
    """Aggregated tokens in float32 for the heads (they stay float32 under autocast anyway)."""
    return [t if t is None or t.dtype == torch.float32 else t.float() for t in tokens]

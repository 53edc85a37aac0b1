"""DPT head: dense per-pixel predictions (depth, world points) or feature maps from aggregator taps.

Four aggregator layers are read. Each is normed (one shared LayerNorm), turned into a
channels-first patch map, projected by a 1x1 conv and brought to 4x, 2x, 1x and 1/2x the patch
grid. A RefineNet-style fusion decoder merges the four maps coarse-to-fine, and the result is
resized to the input resolution (divided by ``down_ratio``). State-dict keys are those of the
upstream VGGT ``DPTHead``.

Quirks kept for checkpoint-exact outputs:
- The residual conv unit adds ``relu(x)``, not ``x``, as its skip (upstream applies an in-place
  ReLU to its input before the skip).
- Bilinear resizes use ``align_corners=True``.
- The sin/cos position embedding is built on a float32 uv grid and evaluated in float64.
"""

from __future__ import annotations

import math
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["DPTHead", "activate_head", "create_uv_grid", "position_grid_to_embed"]

_ACTIVATIONS = ("exp", "inv_log", "xy_inv_log", "norm_exp", "norm", "relu", "sigmoid", "linear")
_CONF_ACTIVATIONS = ("expp1", "expp0", "sigmoid")
# Above this many output elements F.interpolate can overflow 32-bit indexing; split the batch.
_INTERP_MAX_NUMEL = 1_610_612_736
_HEAD_FEATURES_2 = 32  # width of the hidden conv in output_conv2 (fixed upstream)


# --------------------------------------------------------------------------------------------
# Pure helpers
# --------------------------------------------------------------------------------------------

def interpolate_bilinear(x: Tensor, size: tuple[int, int]) -> Tensor:
    """Bilinear resize with ``align_corners=True``, split over the batch for huge outputs.

    Args:
        x: [N, C, h, w].
        size: (H', W') output size.

    Returns:
        [N, C, H', W'].
    """
    n, c = x.shape[:2]
    numel = n * c * size[0] * size[1]
    if numel <= _INTERP_MAX_NUMEL or n == 1:
        return F.interpolate(x, size=size, mode="bilinear", align_corners=True)
    per_chunk = max(1, _INTERP_MAX_NUMEL // (c * size[0] * size[1]))
    return torch.cat([F.interpolate(part, size=size, mode="bilinear", align_corners=True)
                      for part in x.split(per_chunk)], dim=0)


def create_uv_grid(width: int, height: int, aspect_ratio: float, dtype: torch.dtype,
                   device: torch.device) -> Tensor:
    """Normalised (x, y) grid whose diagonal spans the unit circle, at pixel centres.

    Returns:
        [height, width, 2] grid of (x, y) in ``dtype``.
    """
    diag = math.sqrt(aspect_ratio ** 2 + 1.0)
    span_x = aspect_ratio / diag
    span_y = 1.0 / diag
    half_x = span_x * (width - 1) / width
    half_y = span_y * (height - 1) / height
    xs = torch.linspace(-half_x, half_x, steps=width, dtype=dtype, device=device)
    ys = torch.linspace(-half_y, half_y, steps=height, dtype=dtype, device=device)
    uu, vv = torch.meshgrid(xs, ys, indexing="xy")  # each [height, width]
    return torch.stack((uu, vv), dim=-1)  # [height, width, 2]


def _sincos_1d(pos: Tensor, dim: int, base: float) -> Tensor:
    """[sin(pos*w), cos(pos*w)] with w_j = base^(-j/(dim/2)), evaluated in float64.

    Args:
        pos: [M] positions (any float dtype).
        dim: output channels (even).
        base: frequency base.

    Returns:
        [M, dim] float32.
    """
    device = pos.device
    wdtype = torch.float32 if device.type == "mps" else torch.float64
    omega = torch.arange(dim // 2, dtype=wdtype, device=device) / (dim / 2.0)
    omega = 1.0 / base ** omega  # [dim/2]
    angles = pos.reshape(-1, 1).to(wdtype) * omega  # [M, dim/2]
    return torch.cat([angles.sin(), angles.cos()], dim=1).float()  # [M, dim]


def position_grid_to_embed(grid: Tensor, dim: int, base: float = 100.0) -> Tensor:
    """Sin/cos embedding of a 2D grid: first ``dim/2`` channels encode x, the rest y.

    Args:
        grid: [h, w, 2] (x, y) positions.
        dim: embedding channels, divisible by 4.
        base: frequency base.

    Returns:
        [h, w, dim] float32.
    """
    h, w, _ = grid.shape
    flat = grid.reshape(-1, 2)  # [h*w, 2]
    emb = torch.cat([_sincos_1d(flat[:, 0], dim // 2, base), _sincos_1d(flat[:, 1], dim // 2, base)], dim=-1)
    return emb.view(h, w, dim)


def activate_head(out: Tensor, activation: str, conf_activation: str) -> tuple[Tensor, Tensor]:
    """Split a dense prediction into activated values and confidence.

    Args:
        out: [N, D, H, W] raw prediction; the last channel is the confidence.

    Returns:
        values [N, H, W, D-1] and conf [N, H, W].
    """
    fmap = out.permute(0, 2, 3, 1)  # [N, H, W, D]
    xyz, conf = fmap[..., :-1], fmap[..., -1]
    if activation == "exp":
        values = torch.exp(xyz)
    elif activation == "inv_log":
        values = torch.sign(xyz) * torch.expm1(xyz.abs())
    elif activation == "xy_inv_log":
        xy, z = xyz.split([2, 1], dim=-1)
        z = torch.sign(z) * torch.expm1(z.abs())
        values = torch.cat([xy * z, z], dim=-1)
    elif activation == "norm_exp":
        d = xyz.norm(dim=-1, keepdim=True).clamp(min=1e-8)
        values = xyz / d * torch.expm1(d)
    elif activation == "norm":
        values = xyz / xyz.norm(dim=-1, keepdim=True)
    elif activation == "relu":
        values = F.relu(xyz)
    elif activation == "sigmoid":
        values = torch.sigmoid(xyz)
    else:  # "linear"
        values = xyz

    if conf_activation == "expp1":
        conf = 1 + conf.exp()
    elif conf_activation == "expp0":
        conf = conf.exp()
    else:  # "sigmoid"
        conf = torch.sigmoid(conf)
    return values, conf


# --------------------------------------------------------------------------------------------
# Decoder modules
# --------------------------------------------------------------------------------------------

class ResidualConvUnit(nn.Module):
    """conv2(relu(conv1(relu(x)))) + relu(x).

    The skip adds ``relu(x)``: upstream's in-place ReLU rewrites its input before the skip. The
    ReLU here is in place too (the inputs are the decoder's own intermediate maps).
    """

    def __init__(self, features: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, kernel_size=3, stride=1, padding=1, bias=True)
        self.conv2 = nn.Conv2d(features, features, kernel_size=3, stride=1, padding=1, bias=True)

    def forward(self, x: Tensor) -> Tensor:
        """Args:
            x: [N, F, h, w]; overwritten with relu(x).
        """
        x = F.relu(x, inplace=True)
        return self.conv2(F.relu(self.conv1(x), inplace=True)) + x


class FeatureFusionBlock(nn.Module):
    """(x [+ RCU1(skip)]) -> RCU2 -> bilinear resize (to ``size`` or 2x) -> 1x1 out_conv."""

    def __init__(self, features: int, has_residual: bool = True) -> None:
        super().__init__()
        self.has_residual = has_residual
        self.out_conv = nn.Conv2d(features, features, kernel_size=1, stride=1, padding=0, bias=True)  # first, as upstream orders keys
        if has_residual:
            self.resConfUnit1 = ResidualConvUnit(features)
        self.resConfUnit2 = ResidualConvUnit(features)

    def forward(self, x: Tensor, skip: Tensor | None = None, size: tuple[int, int] | None = None) -> Tensor:
        """Args:
            x: [N, F, h, w] coarser path.
            skip: [N, F, h, w] lateral map (required iff the block has a residual unit).
            size: output (h', w'); default (2h, 2w).

        Returns:
            [N, F, h', w'].
        """
        if self.has_residual:
            x = x + self.resConfUnit1(skip)
        x = self.resConfUnit2(x)
        if size is None:
            size = (int(x.shape[-2] * 2), int(x.shape[-1] * 2))
        x = interpolate_bilinear(x, size)
        return self.out_conv(x)


class _Scratch(nn.Module):
    """Container matching upstream's ``scratch`` namespace (layer{k}_rn, refinenet{k}, output convs)."""

    def __init__(self, out_channels: Sequence[int], features: int, feature_only: bool, output_dim: int) -> None:
        super().__init__()
        self.layer1_rn = nn.Conv2d(out_channels[0], features, kernel_size=3, stride=1, padding=1, bias=False)
        self.layer2_rn = nn.Conv2d(out_channels[1], features, kernel_size=3, stride=1, padding=1, bias=False)
        self.layer3_rn = nn.Conv2d(out_channels[2], features, kernel_size=3, stride=1, padding=1, bias=False)
        self.layer4_rn = nn.Conv2d(out_channels[3], features, kernel_size=3, stride=1, padding=1, bias=False)
        self.refinenet1 = FeatureFusionBlock(features)
        self.refinenet2 = FeatureFusionBlock(features)
        self.refinenet3 = FeatureFusionBlock(features)
        self.refinenet4 = FeatureFusionBlock(features, has_residual=False)
        if feature_only:
            self.output_conv1 = nn.Conv2d(features, features, kernel_size=3, stride=1, padding=1)
            self.output_conv2 = None
        else:
            self.output_conv1 = nn.Conv2d(features, features // 2, kernel_size=3, stride=1, padding=1)
            self.output_conv2 = nn.Sequential(
                nn.Conv2d(features // 2, _HEAD_FEATURES_2, kernel_size=3, stride=1, padding=1),
                nn.ReLU(inplace=True),
                nn.Conv2d(_HEAD_FEATURES_2, output_dim, kernel_size=1, stride=1, padding=0),
            )

    def forward(self, maps: Sequence[Tensor]) -> Tensor:
        """Fuse the four tap maps coarse-to-fine.

        Args:
            maps: [N, out_channels[k], h_k, w_k] for k = 0..3 (4x, 2x, 1x, 1/2x the patch grid).

        Returns:
            [N, features or features/2, 2*h_0, 2*w_0] (after output_conv1).
        """
        r1 = self.layer1_rn(maps[0])
        r2 = self.layer2_rn(maps[1])
        r3 = self.layer3_rn(maps[2])
        r4 = self.layer4_rn(maps[3])
        out = self.refinenet4(r4, size=tuple(r3.shape[-2:]))
        out = self.refinenet3(out, r3, size=tuple(r2.shape[-2:]))
        out = self.refinenet2(out, r2, size=tuple(r1.shape[-2:]))
        out = self.refinenet1(out, r1)
        return self.output_conv1(out)


# --------------------------------------------------------------------------------------------
# DPTHead
# --------------------------------------------------------------------------------------------

class DPTHead(nn.Module):
    """Dense prediction head over four aggregator layers.

    Args:
        dim_in: channels of the aggregator tokens (2 * embed_dim).
        patch_size: ViT patch size in pixels.
        output_dim: predicted channels including the confidence (2 for depth, 4 for points).
        activation: activation of the first ``output_dim - 1`` channels.
        conf_activation: activation of the confidence channel.
        features: decoder width.
        out_channels: channels of the four projected tap maps.
        intermediate_layer_idx: aggregator layers read, from fine (x4) to coarse (x1/2).
        pos_embed: add the sin/cos position embedding after the projections and the final resize.
        feature_only: return the decoder features instead of activated predictions.
        down_ratio: output resolution is the input resolution divided by this.
    """

    def __init__(self, dim_in: int, patch_size: int = 14, output_dim: int = 4, activation: str = "inv_log",
                 conf_activation: str = "expp1", features: int = 256,
                 out_channels: Sequence[int] = (256, 512, 1024, 1024),
                 intermediate_layer_idx: Sequence[int] = (4, 11, 17, 23), pos_embed: bool = True,
                 feature_only: bool = False, down_ratio: int = 1) -> None:
        super().__init__()
        out_channels = tuple(int(c) for c in out_channels)
        intermediate_layer_idx = tuple(int(i) for i in intermediate_layer_idx)
        if len(out_channels) != 4:
            raise ValueError(f"out_channels must have 4 entries; got {out_channels}")
        if len(intermediate_layer_idx) != 4:
            raise ValueError(f"intermediate_layer_idx must have 4 entries; got {intermediate_layer_idx}")
        if activation not in _ACTIVATIONS:
            raise ValueError(f"activation must be one of {_ACTIVATIONS}; got {activation!r}")
        if conf_activation not in _CONF_ACTIVATIONS:
            raise ValueError(f"conf_activation must be one of {_CONF_ACTIVATIONS}; got {conf_activation!r}")
        if not feature_only and output_dim < 2:
            raise ValueError(f"output_dim must be >= 2 (values + confidence); got {output_dim}")
        if pos_embed:
            post_channels = features if feature_only else features // 2
            bad = [c for c in (*out_channels, post_channels) if c % 4]
            if bad:
                raise ValueError(f"pos_embed needs channel counts divisible by 4; got {bad}")

        self.patch_size = patch_size
        self.activation = activation
        self.conf_activation = conf_activation
        self.pos_embed = pos_embed
        self.feature_only = feature_only
        self.down_ratio = down_ratio
        self.intermediate_layer_idx = intermediate_layer_idx

        self.norm = nn.LayerNorm(dim_in)
        self.projects = nn.ModuleList(
            [nn.Conv2d(dim_in, c, kernel_size=1, stride=1, padding=0) for c in out_channels])
        self.resize_layers = nn.ModuleList([
            nn.ConvTranspose2d(out_channels[0], out_channels[0], kernel_size=4, stride=4, padding=0),
            nn.ConvTranspose2d(out_channels[1], out_channels[1], kernel_size=2, stride=2, padding=0),
            nn.Identity(),
            nn.Conv2d(out_channels[3], out_channels[3], kernel_size=3, stride=2, padding=1),
        ])
        self.scratch = _Scratch(out_channels, features, feature_only, output_dim)

    # ------------------------------------------------------------------------------------
    def _add_pos_embed(self, x: Tensor, aspect_ratio: float, cache: dict, ratio: float = 0.1) -> Tensor:
        """x + ratio * sin/cos embedding of its own grid. x: [N, Ch, h, w].

        The float32 embedding promotes the sum (as upstream, e.g. under autocast); it is then cast
        to the head's parameter dtype, a no-op unless the head itself is half precision.
        ``cache`` holds the embeddings of one forward call (reused across frame chunks).
        """
        ch, h, w = x.shape[1:]
        key = (ch, h, w, x.dtype)
        if key not in cache:
            grid = create_uv_grid(w, h, aspect_ratio=aspect_ratio, dtype=x.dtype, device=x.device)  # [h, w, 2]
            emb = position_grid_to_embed(grid, ch) * ratio  # [h, w, Ch]
            cache[key] = emb.permute(2, 0, 1)[None]  # [1, Ch, h, w]
        return (x + cache[key]).to(self.norm.weight.dtype)  # [N, Ch, h, w]

    def _check_inputs(self, aggregated_tokens_list: Sequence[Tensor | None], images: Tensor,
                      patch_start_idx: int, frames_chunk_size: int | None) -> list[Tensor]:
        if images.dim() != 5 or images.shape[2] != 3:
            raise ValueError(f"images must be [B,S,3,H,W]; got {tuple(images.shape)}")
        B, S, _, H, W = images.shape
        h, w = H // self.patch_size, W // self.patch_size
        if h == 0 or w == 0:
            raise ValueError(f"images must be at least {self.patch_size} pixels in H and W; got {H}x{W}")
        if frames_chunk_size is not None and (not isinstance(frames_chunk_size, int) or frames_chunk_size <= 0):
            raise ValueError(f"frames_chunk_size must be a positive int or None; got {frames_chunk_size!r}")
        taps = []
        for layer in self.intermediate_layer_idx:
            try:
                t = aggregated_tokens_list[layer]
            except (IndexError, KeyError):
                t = None
            if t is None:
                raise ValueError(f"aggregated_tokens_list[{layer}] is required by this DPT head (intermediate_"
                                 f"layer_idx={list(self.intermediate_layer_idx)}) but is missing or None")
            if t.dim() != 4 or t.shape[0] != B or t.shape[1] != S or t.shape[2] != patch_start_idx + h * w \
                    or t.shape[3] != self.norm.normalized_shape[0]:
                raise ValueError(f"aggregated_tokens_list[{layer}] must be [B={B}, S={S}, "
                                 f"{patch_start_idx}+{h}*{w}, {self.norm.normalized_shape[0]}] for images "
                                 f"{tuple(images.shape)}; got {tuple(t.shape)}")
            taps.append(t)
        return taps

    def forward(self, aggregated_tokens_list: Sequence[Tensor | None], images: Tensor, patch_start_idx: int,
                frames_chunk_size: int | None = 8,
                output_device: torch.device | str | None = None) -> tuple[Tensor, Tensor] | Tensor:
        """Args:
            aggregated_tokens_list: indexable by layer index (list or dict); entries [B, S, P, dim_in]
                with P = patch_start_idx + (H/p)*(W/p). Entries other than ``intermediate_layer_idx``
                are not read and may be None.
            images: [B, S, 3, H, W]; only its shape is used.
            patch_start_idx: number of special tokens before the patch tokens.
            frames_chunk_size: frames decoded at once (bounds peak memory); None = all.
            output_device: where the outputs are assembled (e.g. ``"cpu"`` to keep them off the GPU);
                None = the head's device. Chunks are written into preallocated outputs (no concatenation).

        Returns:
            (values [B, S, H, W, output_dim-1], conf [B, S, H, W]), or with ``feature_only`` the
            features [B, S, features, H/down_ratio, W/down_ratio].
        """
        taps = self._check_inputs(aggregated_tokens_list, images, patch_start_idx, frames_chunk_size)
        S = images.shape[1]
        pe_cache: dict = {}
        step = S if frames_chunk_size is None else min(frames_chunk_size, S)
        if step >= S and output_device is None:
            return self._forward_frames(taps, images.shape, patch_start_idx, 0, S, pe_cache)
        outs: list[Tensor] | None = None
        for s0 in range(0, S, step):
            s1 = min(s0 + step, S)
            res = self._forward_frames(taps, images.shape, patch_start_idx, s0, s1, pe_cache)
            parts = [res] if self.feature_only else list(res)
            if outs is None:  # [B, S, ...] on the output device, filled chunk by chunk
                dev = parts[0].device if output_device is None else torch.device(output_device)
                outs = [torch.empty(p.shape[0], S, *p.shape[2:], dtype=p.dtype, device=dev) for p in parts]
            for o, p in zip(outs, parts):
                o[:, s0:s1].copy_(p)
            del res, parts
        assert outs is not None
        return outs[0] if self.feature_only else (outs[0], outs[1])

    def _forward_frames(self, taps: Sequence[Tensor], image_shape: torch.Size, patch_start_idx: int,
                        s0: int, s1: int, pe_cache: dict) -> tuple[Tensor, Tensor] | Tensor:
        """Decode frames [s0, s1) of every scene. taps: 4 x [B, S, P, dim_in]."""
        B, _, _, H, W = image_shape
        Sc = s1 - s0
        h, w = H // self.patch_size, W // self.patch_size
        aspect = W / H

        maps = []
        for k, tokens in enumerate(taps):
            # Taps kept in another dtype or offloaded to host memory (low-memory mode) come to the head's.
            x = tokens[:, s0:s1, patch_start_idx:].to(device=self.norm.weight.device,
                                                      dtype=self.norm.weight.dtype)  # [B, Sc, h*w, C]
            x = self.norm(x.reshape(B * Sc, h * w, x.shape[-1]))  # [B*Sc, h*w, C]
            x = x.permute(0, 2, 1).reshape(B * Sc, x.shape[-1], h, w)  # [B*Sc, C, h, w]
            x = self.projects[k](x)  # [B*Sc, out_channels[k], h, w]
            if self.pos_embed:
                x = self._add_pos_embed(x, aspect, pe_cache)
            maps.append(self.resize_layers[k](x))  # [B*Sc, out_channels[k], h_k, w_k]

        out = self.scratch(maps)  # [B*Sc, Ch, 8h, 8w]
        size = (int(h * self.patch_size / self.down_ratio), int(w * self.patch_size / self.down_ratio))
        out = interpolate_bilinear(out, size)  # [B*Sc, Ch, H', W']
        if self.pos_embed:
            out = self._add_pos_embed(out, aspect, pe_cache)
        if self.feature_only:
            return out.view(B, Sc, *out.shape[1:])  # [B, Sc, features, H', W']

        out = self.scratch.output_conv2(out)  # [B*Sc, output_dim, H, W]
        values, conf = activate_head(out, self.activation, self.conf_activation)
        return values.view(B, Sc, *values.shape[1:]), conf.view(B, Sc, *conf.shape[1:])

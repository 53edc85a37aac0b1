"""DINOv2 ViT with register tokens, as used for VGGT's patch embedding (no xFormers, no masking)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..config import DinoConfig
from ..layers import Block


class PatchEmbed(nn.Module):
    def __init__(self, patch_size: int, in_chans: int, embed_dim: int) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: Tensor) -> Tensor:
        x = self.proj(x)  # [N, C, h, w]
        return x.flatten(2).transpose(1, 2)  # [N, h*w, C]


class DinoVisionTransformer(nn.Module):
    """The encoder at ``aggregator.patch_embed``; returns the final-normed patch tokens."""

    def __init__(self, cfg: DinoConfig, patch_size: int) -> None:
        super().__init__()
        self.cfg = cfg
        self.patch_size = patch_size
        C = cfg.embed_dim
        grid = cfg.img_size // patch_size
        self.num_register_tokens = cfg.num_register_tokens
        self.patch_embed = PatchEmbed(patch_size, 3, C)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, C))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + grid * grid, C))
        self.register_tokens = nn.Parameter(torch.zeros(1, cfg.num_register_tokens, C))
        self.mask_token = nn.Parameter(torch.zeros(1, C), requires_grad=False)  # unused at inference
        self.blocks = nn.ModuleList(
            Block(C, cfg.num_heads, cfg.mlp_ratio, init_values=cfg.init_values, norm_eps=cfg.norm_eps)
            for _ in range(cfg.depth))
        self.norm = nn.LayerNorm(C, eps=cfg.norm_eps)

    def interpolate_pos_embed(self, h: int, w: int, dtype: torch.dtype) -> Tensor:
        """Positional embedding for an h x w patch grid: [1, 1 + h*w, C] (cls entry first)."""
        pos = self.pos_embed
        n_stored = pos.shape[1] - 1
        G = int(round(n_stored ** 0.5))
        if h * w == n_stored and h == w:
            return pos.to(dtype)
        cls_pos, grid_pos = pos[:, :1], pos[:, 1:].float()
        grid_pos = grid_pos.reshape(1, G, G, -1).permute(0, 3, 1, 2)  # [1, C, G, G]
        off = self.cfg.interpolate_offset
        if off:
            kw = dict(scale_factor=((h + off) / G, (w + off) / G))
        else:
            kw = dict(size=(h, w))
        grid_pos = F.interpolate(grid_pos, mode="bicubic", antialias=self.cfg.interpolate_antialias,
                                 align_corners=False, **kw)
        grid_pos = grid_pos.permute(0, 2, 3, 1).reshape(1, h * w, -1)  # [1, h*w, C]
        return torch.cat([cls_pos.float(), grid_pos], dim=1).to(dtype)

    def forward(self, x: Tensor) -> Tensor:
        """x [N, 3, H, W] (normalised) -> normed patch tokens [N, h*w, C]."""
        N, _, H, W = x.shape
        h, w = H // self.patch_size, W // self.patch_size
        t = self.patch_embed(x)  # [N, h*w, C]
        t = torch.cat([self.cls_token.expand(N, -1, -1), t], dim=1)  # [N, 1 + h*w, C]
        t = t + self.interpolate_pos_embed(h, w, t.dtype)
        t = torch.cat([t[:, :1], self.register_tokens.expand(N, -1, -1), t[:, 1:]], dim=1)  # [N, 1+R+h*w, C]
        for blk in self.blocks:
            t = blk(t)
        t = self.norm(t)
        return t[:, 1 + self.num_register_tokens:]

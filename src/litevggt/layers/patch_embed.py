"""The plain convolutional patch embed (upstream's ``patch_embed="conv"`` aggregator option)."""

from __future__ import annotations

from torch import Tensor, nn


class ConvPatchEmbed(nn.Module):
    """Non-overlapping p x p patches projected to C channels by one strided Conv2d.

    The alternative to the DINOv2 encoder at ``aggregator.patch_embed``: no class or register
    tokens, no position embedding, no blocks and no final norm. State-dict keys (under
    ``aggregator.patch_embed.``) are upstream's: ``proj.weight`` [C, in_chans, p, p] and
    ``proj.bias`` [C].

    Args:
        patch_size: p, pixels per patch side (kernel and stride).
        embed_dim: C, output channels.
        in_chans: input channels (3 for RGB).
    """

    def __init__(self, patch_size: int, embed_dim: int, in_chans: int = 3) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: Tensor) -> Tensor:
        """x [N, in_chans, H, W] (normalised images, H and W multiples of p) -> tokens [N, h*w, C],
        row-major over the h x w patch grid."""
        _, _, H, W = x.shape
        p = self.patch_size
        if H % p or W % p:
            raise ValueError(f"x must be [N, C, H, W] with H and W multiples of {p}; got {tuple(x.shape)}")
        x = self.proj(x)  # [N, C, h, w]
        return x.flatten(2).transpose(1, 2)  # [N, h*w, C]

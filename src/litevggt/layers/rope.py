"""2D rotary position embedding (rotate-half convention) and the patch-position grid."""

from __future__ import annotations

import torch
from torch import Tensor, nn


def patch_positions(num_frames: int, grid_hw: tuple[int, int], num_special: int, device: torch.device) -> Tensor:
    """Integer (row, col) positions of every token of a frame, repeated for `num_frames` frames.

    Patch (r, c) gets (r + 1, c + 1); the `num_special` leading tokens get (0, 0), so RoPE leaves
    them unrotated. Returns int64 [num_frames, num_special + h*w, 2] with column 0 = row (y).
    """
    h, w = grid_hw
    rows = torch.arange(1, h + 1, device=device).view(h, 1).expand(h, w)
    cols = torch.arange(1, w + 1, device=device).view(1, w).expand(h, w)
    grid = torch.stack([rows, cols], dim=-1).reshape(h * w, 2)  # [h*w, 2]
    special = torch.zeros(num_special, 2, dtype=grid.dtype, device=device)
    pos = torch.cat([special, grid], dim=0)  # [P, 2]
    return pos.unsqueeze(0).expand(num_frames, -1, -1)  # [num_frames, P, 2]


class RotaryEmbedding2D(nn.Module):
    """2D RoPE: the first half of each head vector rotates with the row, the second with the column.

    Within a half of size D: inv_freq_j = 1 / base^(2j/D), angles duplicated to length D, and
    y = x*cos + rotate_half(x)*sin with rotate_half(x) = [-x[D/2:], x[:D/2]]. Parameter-free;
    the cos/sin table is built per call (it is tiny), so no state is kept between calls.
    """

    def __init__(self, base: float = 100.0) -> None:
        super().__init__()
        self.base = float(base)

    def tables(self, pos: Tensor, dim: int) -> tuple[Tensor, Tensor]:
        """cos/sin lookup tables [max_pos + 1, dim] in float32 for one axis of size `dim`."""
        inv_freq = 1.0 / (self.base ** (torch.arange(0, dim, 2, device=pos.device).float() / dim))
        max_pos = int(pos.max()) + 1
        angles = torch.outer(torch.arange(max_pos, device=pos.device).float(), inv_freq)  # [M, dim/2]
        angles = torch.cat([angles, angles], dim=-1)  # [M, dim]
        return angles.cos(), angles.sin()

    def forward(self, x: Tensor, pos: Tensor, tokens_first: bool = False) -> Tensor:
        """Rotate q or k.

        Args:
            x: [B, heads, L, d] (or [B, L, heads, d] with ``tokens_first``), d divisible by 4.
            pos: int64 [B, L, 2] (row, col).
        """
        d = x.shape[-1]
        if d % 4:
            raise ValueError(f"2D RoPE needs a head dim divisible by 4; got {d}")
        axis, half = d // 2, d // 4
        compiling = torch.compiler.is_compiling()
        if compiling:  # no host sync (table size), no out= ops: the same values, traceable
            inv_freq = 1.0 / (self.base ** (torch.arange(0, axis, 2, device=pos.device).float() / axis))  # [half]
        else:
            cos_t, sin_t = self.tables(pos, axis)
            cos_t, sin_t = cos_t[:, :half].to(x.dtype), sin_t[:, :half].to(x.dtype)  # angles are duplicated
        differentiable = compiling or (torch.is_grad_enabled() and x.requires_grad)  # out= ops: no autograd
        out = None if differentiable else torch.empty_like(x)
        tmp = None if differentiable else torch.empty_like(x[..., :half])
        parts = []
        for a in range(2):  # axis 0: rows (first half of d), axis 1: columns
            p = pos[..., a]  # [B, L]
            if compiling:
                ang = p.float()[..., None] * inv_freq  # [B, L, half]: the table's entries, per token
                cos, sin = ang.cos().to(x.dtype), ang.sin().to(x.dtype)
            else:
                cos = nn.functional.embedding(p, cos_t)  # [B, L, half]
                sin = nn.functional.embedding(p, sin_t)
            cos, sin = (cos[:, :, None], sin[:, :, None]) if tokens_first else (cos[:, None], sin[:, None])
            lo = a * axis
            x1, x2 = x[..., lo:lo + half], x[..., lo + half:lo + axis]
            # rotate-half: y = x * cos + [-x2, x1] * sin (the same roundings either way)
            if differentiable:
                parts += [x1 * cos - x2 * sin, x2 * cos + x1 * sin]
                continue
            o1, o2 = out[..., lo:lo + half], out[..., lo + half:lo + axis]  # written in place
            torch.mul(x1, cos, out=o1)
            torch.mul(x2, sin, out=tmp)
            torch.sub(o1, tmp, out=o1)
            torch.mul(x2, cos, out=o2)
            torch.mul(x1, sin, out=tmp)
            torch.add(o2, tmp, out=o2)
        return torch.cat(parts, dim=-1) if differentiable else out

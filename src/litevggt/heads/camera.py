"""Camera head: iterative adaLN-modulated refinement of the "absT_quaR_FoV" pose encoding."""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor, nn

from ..config import CameraHeadConfig
from ..layers import Block, Mlp

POSE_ENC_DIM = 9  # [t_x, t_y, t_z, q_x, q_y, q_z, q_w, fov_h, fov_w]


def apply_activation(x: Tensor, kind: str) -> Tensor:
    if kind == "linear":
        return x
    if kind == "relu":
        return torch.relu(x)
    if kind == "exp":
        return torch.exp(x)
    if kind == "inv_log":
        return torch.sign(x) * torch.expm1(x.abs())
    raise ValueError(f"unknown activation {kind!r}")


class CameraHead(nn.Module):
    """Predicts the pose encoding from the camera token of the last aggregator layer.

    Args:
        dim_in: channels of the aggregated tokens (2 * embed_dim).
        cfg: trunk depth, heads, activations and refinement iterations.
    """

    def __init__(self, dim_in: int, cfg: CameraHeadConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.trunk = nn.Sequential(*(Block(dim_in, cfg.num_heads, cfg.mlp_ratio, init_values=cfg.init_values)
                                     for _ in range(cfg.trunk_depth)))
        self.token_norm = nn.LayerNorm(dim_in)
        self.trunk_norm = nn.LayerNorm(dim_in)
        self.empty_pose_tokens = nn.Parameter(torch.zeros(1, 1, POSE_ENC_DIM))
        self.embed_pose = nn.Linear(POSE_ENC_DIM, dim_in)
        self.poseLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim_in, 3 * dim_in))
        self.adaln_norm = nn.LayerNorm(dim_in, elementwise_affine=False, eps=1e-6)
        self.pose_branch = Mlp(dim_in, dim_in // 2, POSE_ENC_DIM)

    def activate(self, e: Tensor) -> Tensor:
        c = self.cfg
        return torch.cat([apply_activation(e[..., :3], c.trans_act), apply_activation(e[..., 3:7], c.quat_act),
                          apply_activation(e[..., 7:], c.fl_act)], dim=-1)

    def forward(self, aggregated_tokens_list: Sequence[Tensor | None], num_iterations: int | None = None) -> list[Tensor]:
        """aggregated_tokens_list[-1]: [B, S, P, dim_in] -> list of `num_iterations` encodings [B, S, 9]."""
        last = aggregated_tokens_list[-1]
        if last is None:
            raise ValueError("camera head needs the last aggregator layer; it was not kept")
        iters = self.cfg.num_iterations if num_iterations is None else num_iterations
        w = self.token_norm.weight
        t = self.token_norm(last[:, :, 0].to(device=w.device, dtype=w.dtype))  # [B, S, dim_in] (taps may be offloaded)
        B, S, _ = t.shape
        raw: Tensor | None = None
        out: list[Tensor] = []
        for _ in range(iters):
            if raw is None:
                m = self.embed_pose(self.empty_pose_tokens.expand(B, S, -1))
            else:
                m = self.embed_pose(raw.detach())
            shift, scale, gate = self.poseLN_modulation(m).chunk(3, dim=-1)
            u = gate * (self.adaln_norm(t) * (1 + scale) + shift) + t
            u = self.trunk(u)  # attends across the S frames
            delta = self.pose_branch(self.trunk_norm(u))  # [B, S, 9]
            raw = delta if raw is None else raw + delta
            out.append(self.activate(raw))
        return out

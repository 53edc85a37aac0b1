"""Auxiliary training signals (not upstream's): a correspondence loss on global attention.

`AttentionCorrespondence` supervises the attention logits of chosen heads of one global block
with **exact correspondences**: for every patch of frame ``j >= 1`` whose centre pixel's ground-truth
3D point is visible in frame 0 (in front of it, inside it, and not occluded: its depth agrees with
frame 0's depth map within 3%), the patch of frame 0 it lands in is the target of a cross-entropy over
the logits ``q_(j, p) . k_(0, m) / sqrt(d)`` against frame 0's patch keys ``m``. The ground truth is the
normalised batch the trainer already has (world points live in the first camera's frame, so projecting
them with frame 0's intrinsics gives the track into frame 0). It makes global attention match what two
views share, the signal a camera head needs to measure a relative rotation; it adds no parameters.

Configured by ``TrainConfig.aux = {"attention_correspondence": {"weight": w, "layer": l, "heads": [..]}}``;
merging and activation checkpointing are refused with it (the hook reads the plain global attention's
q and k in the forward).
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass
from typing import Any, Dict, Mapping, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["AttentionCorrespondenceConfig", "AttentionCorrespondence", "AUX_KINDS", "build_aux",
           "patch_correspondences"]

AUX_KINDS = ("attention_correspondence",)


@dataclass(frozen=True)
class AttentionCorrespondenceConfig:
    """weight: multiplies the loss in the objective; layer: the global block; heads: supervised heads;
    depth_tol: relative depth agreement that counts as visible in frame 0."""

    weight: float = 0.3
    layer: int = 2
    heads: Tuple[int, ...] = (0,)
    depth_tol: float = 0.03

    def __post_init__(self) -> None:
        if not (isinstance(self.weight, (int, float)) and math.isfinite(self.weight) and self.weight >= 0):
            raise ValueError(f"aux.attention_correspondence.weight must be a finite number >= 0; got {self.weight!r}")
        if not (isinstance(self.layer, int) and self.layer >= 0):
            raise ValueError(f"aux.attention_correspondence.layer must be an int >= 0; got {self.layer!r}")
        h = self.heads
        if not (isinstance(h, (list, tuple)) and h and all(isinstance(x, int) and x >= 0 for x in h)):
            raise ValueError(f"aux.attention_correspondence.heads must be a non-empty list of head indices; got {h!r}")
        object.__setattr__(self, "heads", tuple(int(x) for x in h))
        if not (isinstance(self.depth_tol, (int, float)) and 0 < self.depth_tol < 1):
            raise ValueError(f"aux.attention_correspondence.depth_tol must be in (0, 1); got {self.depth_tol!r}")


def patch_correspondences(world_points: Tensor, point_masks: Tensor, depths: Tensor, intrinsics: Tensor,
                          patch: int, depth_tol: float = 0.03) -> Tuple[Tensor, Tensor]:
    """For every patch of every frame, the patch of frame 0 its centre pixel's 3D point lands in.

    Args:
        world_points: ``[B, S, H, W, 3]`` in the first camera's frame (the normalised ground truth);
            point_masks ``[B, S, H, W]``; depths ``[B, S, H, W]`` (same scale); intrinsics ``[B, S, 3, 3]``.
        patch: the patch size (H, W multiples of it).

    Returns:
        ``target [B, S, Np]`` int64 (index into frame 0's ``Np = (H / patch) * (W / patch)`` patches, row
        major) and ``visible [B, S, Np]`` bool (frame 0's own patches map to themselves).
    """
    B, S, H, W, _ = world_points.shape
    hp, wp = H // patch, W // patch
    cy = torch.arange(hp, device=world_points.device) * patch + patch // 2
    cx = torch.arange(wp, device=world_points.device) * patch + patch // 2
    X = world_points[:, :, cy][:, :, :, cx]  # [B, S, hp, wp, 3]
    ok = point_masks[:, :, cy][:, :, :, cx]
    X = X.reshape(B, S, hp * wp, 3).double()
    ok = ok.reshape(B, S, hp * wp)
    K0 = intrinsics[:, 0].double()  # [B, 3, 3]
    z = X[..., 2]
    zs = z.clamp_min(1e-9)
    u = K0[:, None, None, 0, 0] * X[..., 0] / zs + K0[:, None, None, 0, 2]
    v = K0[:, None, None, 1, 1] * X[..., 1] / zs + K0[:, None, None, 1, 2]
    inside = (z > 1e-6) & (u > -0.5) & (u < W - 0.5) & (v > -0.5) & (v < H - 0.5)
    ui = u.round().long().clamp(0, W - 1)
    vi = v.round().long().clamp(0, H - 1)
    d0 = depths[:, 0].double()  # [B, H, W]
    b = torch.arange(B, device=X.device)[:, None, None]
    seen = d0[b, vi, ui]
    visible = ok & inside & (seen > 0) & ((seen - z).abs() <= depth_tol * z)
    target = (vi // patch).clamp(max=hp - 1) * wp + (ui // patch).clamp(max=wp - 1)
    return target, visible


class AttentionCorrespondence:
    """The loss of `AttentionCorrespondenceConfig` (module docstring)."""

    key = "loss_attn_corr"

    def __init__(self, cfg: AttentionCorrespondenceConfig, model: nn.Module) -> None:
        self.cfg = cfg
        agg = model.aggregator
        if cfg.layer >= len(agg.global_blocks):
            raise ValueError(f"aux.attention_correspondence.layer {cfg.layer} is beyond the {len(agg.global_blocks)} "
                             "global blocks")
        attn = agg.global_blocks[cfg.layer].attn
        if max(cfg.heads) >= attn.num_heads:
            raise ValueError(f"aux.attention_correspondence.heads {list(cfg.heads)}: the block has {attn.num_heads} heads")
        self.attn = attn
        self.patch = model.config.patch_size
        self._store: Dict[str, Tensor] = {}

    @contextlib.contextmanager
    def capturing(self):
        """While active, the block's q and k (after RoPE) of its last call are kept."""
        attn, store = self.attn, self._store
        original = attn.qkv_heads

        def qkv_heads(x: Tensor, pos: Optional[Tensor]):
            q, k, v = original(x, pos)
            store["q"], store["k"] = q, k
            return q, k, v

        attn.qkv_heads = qkv_heads
        try:
            yield
        finally:
            del attn.qkv_heads  # back to the class's method
            store.clear()

    def __call__(self, batch: Mapping[str, Any], psi: int) -> Tensor:
        q, k = self._store.get("q"), self._store.get("k")
        if q is None or k is None:
            raise RuntimeError("attention correspondence: the global block did not run under capturing()")
        images = batch["images"]
        B, S, _, H, W = images.shape
        heads = list(self.cfg.heads)
        d = q.shape[-1]
        P = q.shape[2] // S
        q = q[:, heads].float().reshape(B, len(heads), S, P, d)[:, :, 1:, psi:]  # [B, h, S-1, Np, d]
        k0 = k[:, heads].float().reshape(B, len(heads), S, P, d)[:, :, 0, psi:]  # [B, h, Np, d]
        with torch.no_grad():
            target, visible = patch_correspondences(batch["world_points"], batch["point_masks"], batch["depths"],
                                                    batch["intrinsics"], self.patch, self.cfg.depth_tol)
        target, visible = target[:, 1:], visible[:, 1:]  # [B, S-1, Np]
        if S < 2 or not bool(visible.any()):
            return (q.sum() * 0.0).reshape(())
        logits = torch.einsum("bhsnd,bhmd->bhsnm", q, k0) / math.sqrt(d)  # [B, h, S-1, Np, Np]
        Np = logits.shape[-1]
        tgt = target[:, None].expand(-1, len(heads), -1, -1)
        ce = F.cross_entropy(logits.reshape(-1, Np), tgt.reshape(-1), reduction="none").reshape(tgt.shape)
        m = visible[:, None].expand_as(ce).float()
        return (ce * m).sum() / m.sum()


def build_aux(spec: Optional[Mapping[str, Any]], model: nn.Module):
    """The auxiliary losses of ``TrainConfig.aux`` (None or ``{kind: {options}}``) as ``{key: (loss, weight)}``."""
    out = {}
    for kind, opts in (spec or {}).items():
        if kind == "attention_correspondence":
            cfg = AttentionCorrespondenceConfig(**dict(opts or {}))
            out[AttentionCorrespondence.key] = (AttentionCorrespondence(cfg, model), cfg.weight)
        else:
            raise ValueError(f"unknown aux loss {kind!r}; accepted: {', '.join(AUX_KINDS)}")
    return out

"""Confidence-guided token merging (Co-Me, CVPR 2026): a small distilled predictor ranks each frame's patch
tokens by the confidence the model will give them; the least confident groups are averaged into one token
inside every attention and MLP of the aggregator, and copied back after each (the residual stream keeps
every token).

What is taken from the authors' public code (co-me-tokens/CoMe) and paper, not their code itself:

- **Groups**: ``group_size`` (4) consecutive patch tokens in raster order; a group's confidence is the
  mean of its members'; in each frame the ``merge_fraction`` (0.5) of groups with the lowest confidence
  become one token each (their mean; positions the truncated mean of the members'); special tokens are
  never merged. One mask per forward, shared by every block.
- **Where**: the attention and the MLP of every frame and global block after the predictor (the authors
  also merge the DINO blocks after their probe; here the predictor reads the DINO output, so the patch
  embedding runs unmerged).
- **Attention bias**: ``log(group_size)`` on the keys of merged tokens (a merged token stands for
  ``group_size`` keys: the size-weighted attention of ToMe).
- **Predictor** (`ConfidencePredictor`): a linear projection to a small width (32), one
  single-head transformer block over every frame's patch tokens jointly (MLP ratio 2), and two 3x3
  convolutions with reflect padding to one score per patch; trained with the pairwise logistic ranking
  loss (`ranking_loss`) against the frozen model's ``depth_conf`` averaged per patch
  (``scripts/distill_come.py``; the authors: learning rate 1e-3, 2000 steps of 32-frame sequences).

Differences, on purpose: the predictor reads the DINO output, not DINO block 15 of 24 (our micro models
have 3 DINO blocks); ties in the confidence ranking are broken by group index (a stable sort) so plans
are reproducible. Patch grids whose size is not a multiple of ``group_size``, or with a side of one patch
(no reflect padding), are refused by name.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..layers import Block
from ..validation import check_int, is_finite_real, require

__all__ = ["CoMe", "CoMeConfig", "ConfidencePredictor", "GroupPlan", "group_plan", "ranking_loss", "come_block"]


@dataclass(frozen=True)
class CoMeConfig:
    """Co-Me's settings; the defaults are the authors' evaluation settings (``grp_size=4``, ``bot-p 0.5``, bias on).

    Args:
        group_size: consecutive patch tokens (raster order) per group.
        merge_fraction: the fraction of each frame's groups (lowest predicted confidence) merged into one token.
        attention_bias: add ``log(group_size)`` to the attention logits of merged keys.
        frame_blocks: merge inside the frame blocks.
        global_blocks: merge inside the global blocks.
        mlp: merge inside the MLPs too (else only inside attention).
        hidden_dim: the predictor's width.
    """

    group_size: int = 4
    merge_fraction: float = 0.5
    attention_bias: bool = True
    frame_blocks: bool = True
    global_blocks: bool = True
    mlp: bool = True
    hidden_dim: int = 32

    def __post_init__(self) -> None:
        check_int(self.group_size, "CoMeConfig.group_size", 1)
        check_int(self.hidden_dim, "CoMeConfig.hidden_dim", 1)
        require(
            is_finite_real(self.merge_fraction) and 0 <= self.merge_fraction <= 1,
            f"CoMeConfig.merge_fraction must be in [0, 1]; got {self.merge_fraction!r}",
        )
        for name in ("attention_bias", "frame_blocks", "global_blocks", "mlp"):
            require(isinstance(getattr(self, name), bool), f"CoMeConfig.{name} must be a bool")

    def merged_groups(self, num_patches: int) -> int:
        """Groups merged per frame (``int(groups * merge_fraction)``, as the authors' ``bot-p``)."""
        return int(num_patches // self.group_size * self.merge_fraction)

    def rows_per_frame(self, num_special: int, num_patches: int) -> int:
        """Tokens per frame inside a merged block: specials, kept groups' tokens, one per merged group."""
        m = self.merged_groups(num_patches)
        return num_special + num_patches - m * (self.group_size - 1)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class ConfidencePredictor(nn.Module):
    """Per-patch confidence scores from the patch tokens of every frame of a scene (see the module docstring).

    Args:
        embed_dim: width of the tokens it reads (the aggregator's).
        hidden_dim: its own width.
    """

    def __init__(self, embed_dim: int, hidden_dim: int = 32) -> None:
        super().__init__()
        self.proj = nn.Linear(embed_dim, hidden_dim)
        self.block = Block(hidden_dim, num_heads=1, mlp_ratio=2.0)
        self.head = nn.Sequential(
            nn.Conv2d(hidden_dim, hidden_dim, 3, padding=1, padding_mode="reflect"),
            nn.GELU(),
            nn.Conv2d(hidden_dim, 1, 3, padding=1, padding_mode="reflect"),
        )

    def forward(self, patch: Tensor, grid: tuple[int, int]) -> Tensor:
        """patch [B, S, Hp*Wp, C] -> scores [B, S, Hp*Wp] (higher: more confident)."""
        B, S, L, _ = patch.shape
        Hp, Wp = grid
        require(L == Hp * Wp, f"patch tokens [B, S, {L}, C] do not fill a {Hp}x{Wp} grid")
        require(Hp >= 2 and Wp >= 2, f"the confidence predictor needs a patch grid of at least 2x2; got {Hp}x{Wp}")
        t = self.block(self.proj(patch).reshape(B, S * L, -1))  # every frame's tokens attend to each other
        t = t.reshape(B * S, Hp, Wp, -1).permute(0, 3, 1, 2)
        return self.head(t).reshape(B, S, L)


def ranking_loss(pred: Tensor, target: Tensor, pairs: int, generator: torch.Generator | None = None) -> Tensor:
    """Pairwise logistic ranking loss ``mean log(1 + exp(pred_j - pred_i))`` over ``pairs`` random pairs per
    frame with ``target_i > target_j`` (pairs with equal targets are dropped); pred, target [F, L]."""
    Fn, L = pred.shape
    i = torch.randint(0, L, (Fn, pairs), generator=generator).to(pred.device)
    j = torch.randint(0, L, (Fn, pairs), generator=generator).to(pred.device)
    ti, tj = target.gather(1, i), target.gather(1, j)
    hi, lo = torch.where(ti > tj, i, j), torch.where(ti > tj, j, i)
    valid = (ti != tj).to(pred.dtype)
    loss = F.softplus(pred.gather(1, lo) - pred.gather(1, hi))
    return (loss * valid).sum() / valid.sum().clamp_min(1)


@dataclass(frozen=True)
class GroupPlan:
    """Where each token of every frame goes inside a merged block.

    Attributes:
        index: [F, P] long, each token's row in its frame's merged sequence (F = B * S frames).
        sizes: [F, R] tokens per row (1, or ``group_size`` for a merged group).
        merged: [F, L // G] bool, each patch group merged or not (for inspection and statistics).
        flat_index: [F * P] long, each token's row among all frames' rows (``index`` offset by ``f * R``): what
            merge and split read, computed once per forward.
    """

    index: Tensor
    sizes: Tensor
    merged: Tensor
    flat_index: Tensor

    @property
    def rows(self) -> int:
        return self.sizes.shape[1]

    def merge(self, x: Tensor) -> Tensor:
        """x [F, P, ...] -> [F, R, ...]: the mean of each row's tokens (accumulated in at least float32)."""
        Fn, P = self.index.shape
        acc = torch.promote_types(x.dtype, torch.float32)
        flat = x.reshape(Fn * P, -1).to(acc)
        out = torch.zeros(Fn * self.rows, flat.shape[1], dtype=acc, device=x.device).index_add_(0, self.flat_index, flat)
        out = out / self.sizes.reshape(-1, 1).to(acc)
        return out.to(x.dtype).view(Fn, self.rows, *x.shape[2:])

    def split(self, y: Tensor) -> Tensor:
        """y [F, R, ...] -> [F, P, ...]: every token gets its row's value."""
        Fn, P = self.index.shape
        return y.reshape(Fn * self.rows, -1).index_select(0, self.flat_index).view(Fn, P, *y.shape[2:])

    def bias(self, dtype: torch.dtype) -> Tensor:
        """[F, R] log(tokens per row): the attention-logit bias of each row as a key."""
        return self.sizes.to(dtype).log()  # in the block's dtype (float64 is not on every device)


def group_plan(confidence: Tensor, num_special: int, cfg: CoMeConfig) -> GroupPlan:
    """The plan of one forward from per-patch scores confidence [F, L] (L patch tokens per frame)."""
    Fn, L = confidence.shape
    G, T = cfg.group_size, num_special
    require(
        L % G == 0,
        f"Co-Me groups {G} consecutive patch tokens: the {L} patches per frame must be a multiple "
        f"of group_size (choose an image size whose patch count is)",
    )
    ng, m = L // G, cfg.merged_groups(L)
    order = torch.sort(confidence.reshape(Fn, ng, G).float().mean(-1), dim=1, stable=True).indices  # low first
    merged = torch.zeros(Fn, ng, dtype=torch.bool, device=confidence.device)
    merged.scatter_(1, order[:, :m], True)
    length = torch.where(merged, 1, G)  # rows each group takes
    start = T + torch.cumsum(length, 1) - length  # [F, ng]
    offset = torch.arange(G, device=confidence.device).view(1, 1, G) * (~merged).unsqueeze(-1)
    patch_rows = (start.unsqueeze(-1) + offset).reshape(Fn, L)
    special = torch.arange(T, device=confidence.device).expand(Fn, T)
    index = torch.cat([special, patch_rows], dim=1)
    R = cfg.rows_per_frame(T, L)
    sizes = torch.zeros(Fn, R, device=confidence.device).scatter_add_(1, index, torch.ones(index.shape, device=index.device))
    flat_index = (index + torch.arange(Fn, device=index.device).unsqueeze(1) * R).reshape(-1)
    return GroupPlan(index, sizes, merged, flat_index)


def _attention(attn: Any, y: Tensor, pos: Tensor | None, bias: Tensor | None) -> Tensor:
    """attn's attention over y [n, L, C] with an additive key bias [n, L] (or None) -> [n, L, C]."""
    from ..layers import Attention

    n, L, C = y.shape
    q, k, v = Attention.qkv_heads(attn, y, pos)  # [n, h, L, d]
    mask = None if bias is None else bias.to(q.dtype).view(n, 1, 1, L)
    o = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
    return attn.proj(o.transpose(1, 2).reshape(n, L, C))


def come_block(block: Any, x: Tensor, plan: GroupPlan, pos: Tensor | None, cfg: CoMeConfig, scenes: int | None) -> Tensor:
    """A pre-norm block with Co-Me: x [F, P, C] (frames) -> [F, P, C]; attention (and the MLP) over the plan's
    rows, the whole scene at once when ``scenes`` (B) is given (a global block), else per frame.

    Args:
        pos: [F, R, 2] the rows' positions (``merged_positions``) or None.
    """
    Fn, P, C = x.shape
    R = plan.rows
    bias = plan.bias(x.dtype) if cfg.attention_bias else None
    y = plan.merge(block.norm1(x))  # [F, R, C]
    if scenes is not None:  # one sequence per scene: [B, S*R, C]
        y = y.reshape(scenes, -1, C)
        pos = None if pos is None else pos.reshape(scenes, -1, 2)
        bias = None if bias is None else bias.reshape(scenes, -1)
    a = _attention(block.attn, y, pos, bias).reshape(Fn, R, C)
    x = x + block.ls1(plan.split(a))
    if cfg.mlp:
        return x + block.ls2(plan.split(block.mlp(plan.merge(block.norm2(x)))))
    return x + block.ls2(block.mlp(block.norm2(x)))


class CoMe:
    """Co-Me for a model: its settings and its distilled predictor (an ``nn.Module`` of its own, not part of
    the model's state dict: move it with `to`). Hand it to `litevggt.engine.set_global_attention`.

    Args:
        predictor: a trained `ConfidencePredictor` (``CoMe.load``), matching the model's width.
        config: the settings (default: the authors').
    """

    def __init__(self, predictor: ConfidencePredictor, config: CoMeConfig | None = None) -> None:
        if not isinstance(predictor, ConfidencePredictor):
            raise TypeError(f"predictor must be a ConfidencePredictor; got {type(predictor).__name__}")
        self.predictor = predictor.eval()
        self.config = config or CoMeConfig()

    name = "Co-Me"  # how errors name the method

    def applies_at(self, layer: int) -> bool:
        """Whether global block ``layer`` merges (the same mask in every block)."""
        return self.config.global_blocks

    def to(self, *args: Any, **kwargs: Any) -> "CoMe":
        self.predictor.to(*args, **kwargs)
        return self

    @torch.no_grad()
    def plan(self, patch: Tensor, grid: tuple[int, int], num_special: int) -> GroupPlan:
        """The plan of one forward from the patch-embed output patch [B, S, Hp*Wp, C]."""
        p = next(self.predictor.parameters())
        if p.device != patch.device:
            raise ValueError(
                f"the Co-Me predictor is on {p.device} but the images are on {patch.device}: call come.to(device) first"
            )
        scores = self.predictor(patch.to(p.dtype), grid)  # [B, S, L]
        return group_plan(scores.reshape(-1, scores.shape[-1]), num_special, self.config)

    def save(self, path: Any) -> None:
        from safetensors.torch import save_file

        meta = {k: str(v) for k, v in self.config.to_dict().items()}
        meta["embed_dim"] = str(self.predictor.proj.in_features)
        save_file({k: v.contiguous() for k, v in self.predictor.state_dict().items()}, str(path), metadata=meta)

    @classmethod
    def load(cls, path: Any, config: CoMeConfig | None = None) -> "CoMe":
        """A predictor saved by `save` (safetensors; the settings stored with it unless `config` is given),
        or the name of one shipped with the package (``"micro"``: distilled from the shipped ``micro`` model by
        ``scripts/distill_come.py``)."""
        from pathlib import Path

        from safetensors import safe_open

        shipped = Path(__file__).parents[1] / "weights" / f"come-{path}.safetensors"
        if isinstance(path, str) and not Path(path).exists() and shipped.is_file():
            path = shipped
        if not Path(path).is_file():
            raise ValueError(f"no Co-Me predictor at {str(path)!r} (a file saved by CoMe.save, or a shipped name: 'micro')")

        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            sd = {k: f.get_tensor(k) for k in f.keys()}
        if "embed_dim" not in meta:
            raise ValueError(f"{path} is not a Co-Me predictor saved by CoMe.save (no embed_dim in its metadata)")
        kinds = {"group_size": int, "hidden_dim": int, "merge_fraction": float}
        stored = CoMeConfig(
            **{k: (kinds[k](v) if k in kinds else v == "True") for k, v in meta.items() if k in CoMeConfig.__dataclass_fields__}
        )
        predictor = ConfidencePredictor(int(meta["embed_dim"]), stored.hidden_dim)
        predictor.load_state_dict(sd, strict=True)
        return cls(predictor, config or stored)


def merged_positions(plan: GroupPlan, pos: Tensor | None) -> Tensor | None:
    """[F, R, 2] the rows' positions: each merged group at the truncated mean of its members' (pos [F, P, 2])."""
    return None if pos is None else plan.merge(pos.float()).long()

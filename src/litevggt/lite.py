"""LiteVGGT: geometry-aware cached token merging wired into VGGT's global attention.

The merging math lives in :mod:`litevggt.merge` (pure functions over a plan). This module is the
adapter, in the spirit of ToMe/tomesd: it swaps the ``__class__`` of an aggregator and of its
global blocks for subclasses that remember their parent, so that

* ``LiteAggregator`` is our :class:`~litevggt.models.aggregator.Aggregator` with merging;
* ``patch(model)`` does the same in place to *any* module with the VGGT aggregator's structure
  (``global_blocks`` of pre-norm blocks with ``attn.qkv/q_norm/k_norm/rope/proj``), found by
  structure, without importing upstream code; ``unpatch(model)`` restores the original classes.

What a patched global block changes (and nothing else): when the current forward's merge plan
covers its layer, q, k and v (after the q/k norms and RoPE) are mean-merged into the plan's
slots, attention and the output projection run on the merged sequence, and the result is copied
back to every source position (unmerge) before the residual, LayerScale and the MLP. Frame blocks,
the MLPs and the heads see the full token layout. Patching adds no parameters or buffers.

The plan of a forward lives in a :class:`MergeContext` made by the aggregator's forward and
handed to the blocks for that call only; nothing is cached on a module between calls. After a
forward, ``last_merge_stats`` on the aggregator reports what merging did.
"""

from __future__ import annotations

import contextlib
import os
import time
from dataclasses import dataclass, field
from typing import Any, Iterator, Mapping

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .config import VGGTConfig
from .layers import Attention, RotaryEmbedding2D
from .merge import MergeConfig
from .merge import ga as ga_mod
from .merge import plan as plan_mod
from .models.aggregator import Aggregator
from .models.vggt import VGGT

_CTX_ATTR = "_litevggt_ctx"
_LAYER_ATTR = "_litevggt_layer"
_MERGE_ATTR = "_litevggt_merge"


# ---------------------------------------------------------------------------------------- context
@dataclass
class MergeReport:
    """What merging did in one forward pass (for benchmarks and notebooks)."""

    total_tokens: int = 0  # S*P per scene
    tokens_per_layer: dict[int, int] = field(default_factory=dict)  # global layer -> tokens entering attention
    plan_layers: list[int] = field(default_factory=list)  # layers that built a plan
    plan_time_s: float = 0.0  # host wall time of GA map + partition + matching (on CUDA: up to the
    # plan's own host synchronisations, so asynchronous kernels may be undercounted)
    plan_stats: dict[int, dict[str, float]] = field(default_factory=dict)  # per plan layer

    @property
    def plan_computations(self) -> int:
        return len(self.plan_layers)

    def kept_fraction(self, layer: int) -> float:
        return self.tokens_per_layer.get(layer, self.total_tokens) / max(1, self.total_tokens)

    def to_dict(self) -> dict[str, Any]:
        return {"total_tokens": self.total_tokens, "tokens_per_layer": dict(self.tokens_per_layer),
                "plan_layers": list(self.plan_layers), "plan_computations": self.plan_computations,
                "plan_time_s": self.plan_time_s, "plan_stats": dict(self.plan_stats)}


class MergeContext:
    """Per-forward state: the GA map (computed once, at the first merged layer: the Sobel part from
    the images, the variance part from that layer's normalised patch tokens), the partition (fixed for
    ``ga``; redrawn at every plan for ``naive``), the current plan, and stats.

    Args:
        cfg: the merge configuration.
        images: [B, S, 3, H, W] in [0, 1], the aggregator's input.
        patch_size: patch size of the model.
        num_special: special tokens per frame (camera + registers).
    """

    def __init__(self, cfg: MergeConfig, images: Tensor, patch_size: int, num_special: int) -> None:
        B, S, _, H, W = images.shape
        self.cfg = cfg
        self.images = images
        self.patch_size = patch_size
        self.num_special = num_special
        self.grid = (H // patch_size, W // patch_size)
        self.S = S
        self.scores: Tensor | None = None
        self.partition: Any = None
        self.plan: Any = None
        self.plans: dict[int, Any] = {}  # global layer -> the plan it used in this forward
        self.generator = torch.Generator(device="cpu").manual_seed(cfg.seed)
        self.stats = MergeReport(total_tokens=S * (num_special + self.grid[0] * self.grid[1]))

    def plan_for(self, layer: int, metric: Tensor) -> Any:
        """The plan for global layer `layer` (built or reused), or None if it does not merge.

        Args:
            metric: [B, N, C] the block's normalised input; matching uses cosine similarity on it.
        """
        cfg = self.cfg
        if not cfg.merges_at(layer):
            return None
        if layer in self.plans:  # activation checkpointing recomputes a block: the very same plan
            return self.plans[layer]
        if self.plan is None or cfg.recompute_at(layer):
            with torch.no_grad():  # a plan is discrete (indices, counts): no gradient flows through it
                self._build(layer, metric)
        self.stats.tokens_per_layer[layer] = int(self.plan.kept_len.max())
        self.plans[layer] = self.plan
        return self.plan

    def _build(self, layer: int, metric: Tensor) -> None:
        cfg = self.cfg
        t0 = time.perf_counter()
        B, N, C = metric.shape
        h, w = self.grid
        if cfg.uses_scores and self.scores is None:  # once per forward
            patch = metric.view(B, self.S, -1, C)[:, :, self.num_special:]  # [B, S, h*w, C]
            proj = None
            if cfg.var_proj_dim and cfg.var_proj_dim < C:
                proj = ga_mod.make_projection(C, cfg.var_proj_dim, cfg.seed, metric.device, metric.dtype)
            self.scores = ga_mod.ga_map(self.images, patch, cfg, proj, patch_size=self.patch_size)
        if self.partition is None or not cfg.uses_scores:  # naive draws new anchors per plan
            self.partition = plan_mod.build_partition(self.scores, self.num_special, cfg, self.generator,
                                                      shape=(B, self.S, h, w), device=metric.device)
        self.plan = plan_mod.match(self.partition, metric, cfg, self.generator)
        self.stats.plan_time_s += time.perf_counter() - t0
        self.stats.plan_layers.append(layer)
        self.stats.plan_stats[layer] = self.plan.stats().as_dict()


# ---------------------------------------------------------------------------------------- merged attention
def merged_attention(attn: nn.Module, x: Tensor, pos: Tensor | None, plan: Any, size_weighted: bool,
                     mode: str = "auto") -> Tensor:
    """Global attention over merged tokens, returned unmerged.

    q, k, v are mean-merged after the q/k norms and RoPE; attention and the output projection run
    on the K merged tokens; the result is copied back to all N positions. With our RoPE (or none),
    everything stays in the token-major layout of the qkv projection ([B, N, h, d]), so merging
    needs no transposes; a foreign RoPE falls back to the head-major layout.

    Args:
        attn: an attention module with ``qkv, q_norm, k_norm, rope, proj, num_heads``.
        x: [B, N, C] normalised block input; pos: int64 [B, N, 2] or None.
        plan: the merge plan (K <= N slots per scene).
        size_weighted: add log(slot size) to each key's logit (proportional attention).
        mode: how that bias is applied (``MergeConfig.size_weighted_mode``).
    Returns: [B, N, C], equal to ``attn(x, pos)`` when every slot holds one token.
    """
    B, N, C = x.shape
    h = attn.num_heads
    d = C // h
    rope = getattr(attn, "rope", None)
    if rope is None or pos is None or isinstance(rope, RotaryEmbedding2D):
        qkv = attn.qkv(x).view(B, N, 3, h, d)  # [B, N, 3, h, d]
        q, k = attn.q_norm(qkv[:, :, 0]), attn.k_norm(qkv[:, :, 1])  # [B, N, h, d]
        v = qkv[:, :, 2]
        if rope is not None and pos is not None:
            q, k = rope(q, pos, tokens_first=True), rope(k, pos, tokens_first=True)
        qm, km, vm = (plan_mod.merge(plan, t).transpose(1, 2) for t in (q, k, v))  # each [B, h, K, d]
    else:  # a foreign RoPE module: use the head-major layout it expects
        q, k, v = Attention.qkv_heads(attn, x, pos)  # each [B, h, N, d]
        qm, km, vm = (plan_mod.merge(plan, t.transpose(1, 2)).transpose(1, 2) for t in (q, k, v))
    K = qm.shape[2]
    bias = plan_mod.attention_bias(plan, torch.float32, size_weighted=size_weighted)  # [B, 1, 1, K] or None
    if mode == "auto":
        mode = "channel" if x.device.type == "cuda" else "mask"
    if bias is None:
        out = F.scaled_dot_product_attention(qm, km, vm)  # [B, h, K, d]
    elif mode == "mask":
        out = F.scaled_dot_product_attention(qm, km, vm, attn_mask=bias.to(qm.dtype))  # [B, h, K, d]
    else:  # the bias as one extra head channel: q.k + 1 * b*sqrt(d), scaled by 1/sqrt(d)
        out = _attention_with_bias_channel(qm, km, vm, bias.view(B, 1, K))
    out = attn.proj(out.transpose(1, 2).reshape(B, K, C))  # [B, K, C]
    return plan_mod.unmerge(plan, out)  # [B, N, C]


def _attention_with_bias_channel(q: Tensor, k: Tensor, v: Tensor, bias: Tensor) -> Tensor:
    """softmax(q k^T / sqrt(d) + bias) v without an attn_mask, so flash kernels stay usable.

    Args:
        q, k, v: [B, h, K, d]; bias: [B, 1, K] per key (-inf on padding: clamped to -1e4).
    """
    B, h, K, d = q.shape
    extra = 8  # keeps the head dim a multiple of 8
    b = bias.clamp_min(-1e4) * d ** 0.5  # [B, 1, K]
    q_ext = q.new_zeros(B, h, K, extra)
    q_ext[..., 0] = 1
    k_ext = k.new_zeros(B, h, K, extra)
    k_ext[..., 0] = b.to(k.dtype)
    q2 = torch.cat([q, q_ext], dim=-1)  # [B, h, K, d + 8]
    k2 = torch.cat([k, k_ext], dim=-1)
    v2 = torch.cat([v, v.new_zeros(B, h, K, extra)], dim=-1)
    return F.scaled_dot_product_attention(q2, k2, v2, scale=d ** -0.5)[..., :d]  # [B, h, K, d]


# ---------------------------------------------------------------------------------------- patched classes
class MergingBlockMixin:
    """Global block with merged attention; see the module docstring for the exact change."""

    def forward(self, x: Tensor, pos: Tensor | None = None, *args: Any, **kwargs: Any) -> Tensor:
        ctx: MergeContext | None = getattr(self, _CTX_ATTR, None)
        layer = getattr(self, _LAYER_ATTR, 0)
        if ctx is None:
            # Activation checkpointing (torch.utils.checkpoint, non-reentrant: upstream's aggregator and
            # ours) calls the block again in backward, after the aggregator's forward has dropped the
            # context: the input tensor it passes is the one of the forward, which finds its context.
            ctx = _recompute_context(self, x)
        elif torch.is_grad_enabled():
            _remember_context(self, x, ctx)
        if ctx is None or args or kwargs or not ctx.cfg.merges_at(layer):
            return super().forward(x, pos, *args, **kwargs)  # type: ignore[misc]
        y = self.norm1(x)  # [B, N, C]
        plan = ctx.plan_for(layer, y)
        x = x + self.ls1(merged_attention(self.attn, y, pos, plan, ctx.cfg.size_weighted, ctx.cfg.size_weighted_mode))
        return x + self.ls2(self.mlp(self.norm2(x)))


_RECOMPUTE_ATTR = "_litevggt_recompute"


def _remember_context(block: nn.Module, x: Tensor, ctx: "MergeContext") -> None:
    """Map the block's input tensor (weakly: nothing is kept alive) to the forward's context."""
    from torch.utils.weak import WeakTensorKeyDictionary

    table = block.__dict__.get(_RECOMPUTE_ATTR)
    if table is None:
        table = WeakTensorKeyDictionary()
        block.__dict__[_RECOMPUTE_ATTR] = table
    table[x] = ctx


def _recompute_context(block: nn.Module, x: Tensor) -> "MergeContext | None":
    table = block.__dict__.get(_RECOMPUTE_ATTR)
    return None if table is None else table.get(x)


class MergingAggregatorMixin:
    """Aggregator whose forward runs its global blocks with a fresh per-forward MergeContext."""

    def forward(self, images: Tensor, *args: Any, **kwargs: Any):
        cfg: MergeConfig | None = getattr(self, _MERGE_ATTR, None)
        if cfg is None or not cfg.enabled:
            self.last_merge_stats = None
            return super().forward(images, *args, **kwargs)  # type: ignore[misc]
        ctx = MergeContext(cfg, images, _patch_size(self), int(self.patch_start_idx))
        blocks = list(self.global_blocks)
        for blk in blocks:
            setattr(blk, _CTX_ATTR, ctx)
        try:
            return super().forward(images, *args, **kwargs)  # type: ignore[misc]
        finally:
            for blk in blocks:
                if _CTX_ATTR in blk.__dict__:
                    delattr(blk, _CTX_ATTR)
            self.last_merge_stats = ctx.stats


def _patch_size(agg: nn.Module) -> int:
    ps = getattr(agg, "patch_size", None)
    if isinstance(ps, int):
        return ps
    proj = getattr(getattr(getattr(agg, "patch_embed", None), "patch_embed", None), "proj", None)
    if isinstance(proj, nn.Conv2d):
        return int(proj.kernel_size[0])
    raise ValueError("cannot tell the patch size of this aggregator (no int `patch_size` and no patch_embed.patch_embed.proj)")


_SUBCLASSES: dict[tuple[type, type], type] = {}


def _merging_class(mixin: type, base: type) -> type:
    """The (memoised) subclass of `base` with `mixin`; remembers its parent in ``_litevggt_parent``."""
    if getattr(base, "_litevggt_parent", None) is not None:
        return base
    key = (mixin, base)
    if key not in _SUBCLASSES:
        _SUBCLASSES[key] = type(f"Merging{base.__name__}", (mixin, base), {"_litevggt_parent": base})
    return _SUBCLASSES[key]


def _is_aggregator(m: nn.Module) -> bool:
    blocks = getattr(m, "global_blocks", None)
    if not isinstance(blocks, nn.ModuleList) or len(blocks) == 0 or not hasattr(m, "patch_start_idx"):
        return False
    b = blocks[0]
    attn = getattr(b, "attn", None)
    return all(hasattr(b, n) for n in ("norm1", "ls1", "norm2", "mlp", "ls2")) and attn is not None and \
        all(hasattr(attn, n) for n in ("qkv", "q_norm", "k_norm", "proj", "num_heads", "head_dim"))


def _find_aggregators(model: nn.Module) -> list[nn.Module]:
    found = [m for m in model.modules() if _is_aggregator(m)]
    if not found:
        raise ValueError(f"{type(model).__name__} contains no module with the VGGT aggregator's structure "
                         "(global_blocks of blocks with norm1/attn(qkv, q_norm, k_norm, proj)/ls1/norm2/mlp/ls2, "
                         "and patch_start_idx)")
    return found


def patch(model: nn.Module, merge: MergeConfig | None = None) -> nn.Module:
    """Enable token merging in place on any VGGT-structured model (idempotent; adds no parameters).

    Args:
        model: a VGGT, an aggregator, or any module containing one (upstream's classes included).
        merge: the merge configuration (the paper's method by default). Patching again replaces it.
    """
    merge = MergeConfig() if merge is None else merge
    if not isinstance(merge, MergeConfig):
        raise TypeError(f"merge must be a MergeConfig; got {type(merge).__name__}")
    for agg in _find_aggregators(model):
        agg.__class__ = _merging_class(MergingAggregatorMixin, type(agg))
        setattr(agg, _MERGE_ATTR, merge)
        for i, blk in enumerate(agg.global_blocks):
            blk.__class__ = _merging_class(MergingBlockMixin, type(blk))
            setattr(blk, _LAYER_ATTR, i)
    return model


def unpatch(model: nn.Module) -> nn.Module:
    """Undo :func:`patch` in place: original classes back, merge attributes removed."""
    for m in model.modules():
        parent = getattr(type(m), "_litevggt_parent", None)
        if parent is not None:
            m.__class__ = parent
        for attr in (_MERGE_ATTR, _LAYER_ATTR, _CTX_ATTR, _RECOMPUTE_ATTR, "last_merge_stats"):
            if attr in m.__dict__:
                delattr(m, attr)
    return model


def is_patched(model: nn.Module) -> bool:
    return any(getattr(type(m), "_litevggt_parent", None) is not None for m in model.modules())


@contextlib.contextmanager
def merging_disabled(model: nn.Module) -> Iterator[nn.Module]:
    """Temporarily run a patched model without merging (vanilla global attention)."""
    saved = [(m, m.__dict__[_MERGE_ATTR]) for m in model.modules() if _MERGE_ATTR in m.__dict__]
    try:
        for m, _ in saved:
            setattr(m, _MERGE_ATTR, None)
        yield model
    finally:
        for m, cfg in saved:
            setattr(m, _MERGE_ATTR, cfg)


def set_merge_config(model: nn.Module, merge: MergeConfig) -> None:
    """Change the merge configuration of a patched model."""
    aggs = [m for m in model.modules() if _MERGE_ATTR in m.__dict__]
    if not aggs:
        raise ValueError("model is not patched; call litevggt.patch(model, merge) first")
    for m in aggs:
        setattr(m, _MERGE_ATTR, merge)


# ---------------------------------------------------------------------------------------- our classes
class LiteAggregator(MergingAggregatorMixin, Aggregator):
    """Drop-in replacement of :class:`Aggregator` (same inputs, outputs and state-dict keys) whose
    global blocks attend over merged tokens.

    Args:
        cfg: the VGGT architecture.
        merge: the merge configuration (the paper's method by default).
    """

    _litevggt_parent = Aggregator

    def __init__(self, cfg: VGGTConfig, merge: MergeConfig | None = None) -> None:
        super().__init__(cfg)
        setattr(self, _MERGE_ATTR, MergeConfig() if merge is None else merge)
        for i, blk in enumerate(self.global_blocks):
            blk.__class__ = _merging_class(MergingBlockMixin, type(blk))
            setattr(blk, _LAYER_ATTR, i)

    @property
    def merge_config(self) -> MergeConfig | None:
        return getattr(self, _MERGE_ATTR)


_SUBCLASSES[(MergingAggregatorMixin, Aggregator)] = LiteAggregator


class LiteVGGT(VGGT):
    """VGGT with geometry-aware cached token merging in the aggregator's global attention.

    Same state dict as :class:`VGGT` (it loads the official checkpoint strictly).

    Args:
        config: the architecture (VGGT-1B by default).
        merge: the merge configuration (the paper's method by default).
    """

    def __init__(self, config: VGGTConfig | None = None, merge: MergeConfig | None = None) -> None:
        super().__init__(config)
        patch(self, MergeConfig() if merge is None else merge)

    @property
    def merge_config(self) -> MergeConfig:
        return getattr(self.aggregator, _MERGE_ATTR)

    @merge_config.setter
    def merge_config(self, merge: MergeConfig) -> None:
        set_merge_config(self, merge)

    @property
    def last_merge_stats(self) -> MergeReport | None:
        return getattr(self.aggregator, "last_merge_stats", None)

    @classmethod
    def from_vggt(cls, source: VGGT | str | os.PathLike | Mapping[str, Tensor], merge: MergeConfig | None = None,
                  config: VGGTConfig | None = None, strict: bool = True, device: str | torch.device | None = None,
                  fp8: str | None = None) -> "LiteVGGT":
        """Build a LiteVGGT.

        Args:
            source: a :class:`VGGT` (its weights are shared, not copied; the original model is
                left unpatched), a checkpoint path / Hugging Face repo id, or a state dict.
            merge: the merge configuration (the paper's method by default).
            config: the architecture for a path or state dict of a non-default model.
            device: move the model there.
            fp8: FP8 backend (``"auto" | "te" | "torch" | "emulate" | "off"``); None means
                ``"auto"`` on CUDA, ``"off"`` elsewhere. Only the aggregator is quantized.
        """
        from .models.vggt import finalize

        if isinstance(source, VGGT):
            if config is not None and config != source.config:
                raise ValueError("config differs from the given model's config; omit it when passing a VGGT")
            with torch.device("meta"):
                lite = cls(source.config, merge)
            _share_tensors(lite, source)
            lite.train(source.training)
            return finalize(lite, device, fp8)
        from .checkpoint import load_into

        lite = cls(config, merge)
        load_into(lite, source, strict=strict)
        return finalize(lite, device, fp8)


def _share_tensors(dst: nn.Module, src: nn.Module) -> None:
    """Point every parameter and buffer of `dst` at the same tensor of the identically built `src`."""
    src_modules = dict(src.named_modules())
    for name, mod in dst.named_modules():
        other = src_modules[name]
        for key in list(mod._parameters):
            mod._parameters[key] = other._parameters[key]
        for key in list(mod._buffers):
            mod._buffers[key] = other._buffers[key]

"""The adapter: token merging wired into any VGGT-structured aggregator, in place (ToMe/tomesd style).

``patch(model, merge)`` swaps the ``__class__`` of every aggregator found *by structure* (no upstream
import: ``global_blocks`` of pre-norm blocks with ``attn.qkv/q_norm/k_norm/rope/proj`` and a
``patch_start_idx``) and of its global blocks for memoised subclasses that remember their parent;
``unpatch`` restores the original classes; patching adds no parameters or buffers, so state dicts
are unchanged. `litevggt.LiteVGGT` is our VGGT patched at construction.

The plans of a forward live in a `ForwardPlans` that the aggregator's
forward makes for that call. Our aggregator's one block loop gets them inside a
`Runner` (with its low-memory setting, if any); a foreign aggregator
(upstream's) runs its own loop, so its patched global blocks find the plans the patched forward
parks on them for that call. After the forward, ``last_merge_stats`` reports what merging did.
"""

from __future__ import annotations

import contextlib
from typing import Any, Iterator

import torch
from torch import Tensor, nn

from ..merge.config import MergeConfig
from ..merge.methods import make_plans
from ..merge.plan import ForwardPlans
from ..models.aggregator import Aggregator
from .runner import Runner, merged_block, runner_factory

_CTX_ATTR = "_litevggt_ctx"
_LAYER_ATTR = "_litevggt_layer"
_MERGE_ATTR = "_litevggt_merge"
_RECOMPUTE_ATTR = "_litevggt_recompute"


def _remember_context(block: Any, x: Tensor, ctx: "ForwardPlans") -> None:
    """Map the block's input tensor (weakly: nothing is kept alive) to the forward's context."""
    from torch.utils.weak import WeakTensorKeyDictionary

    table = block.__dict__.get(_RECOMPUTE_ATTR)
    if table is None:
        table = WeakTensorKeyDictionary()
        block.__dict__[_RECOMPUTE_ATTR] = table
    table[x] = ctx


def _recompute_context(block: Any, x: Tensor) -> "ForwardPlans | None":
    table = block.__dict__.get(_RECOMPUTE_ATTR)
    return None if table is None else table.get(x)


@torch.compiler.disable
def block_plan(block: Any, ctx: ForwardPlans, metric: Tensor):
    """The plan of a global block in this forward (None where its layer does not merge).

    The block's layer index is read here, outside any compiled graph: compiled code never sees it, so
    every global block shares one graph (a layer index read in the block's forward is a guard, and the
    forward recompiled once per layer, past dynamo's recompile limit at 8 layers).
    """
    layer = getattr(block, _LAYER_ATTR, 0)
    return ctx.plan_for(layer, metric) if ctx.cfg.merges_at(layer) else None


class MergingBlockMixin:
    """A global block whose attention runs over merged tokens.

    Modifications (and nothing else): when the current forward's plans cover this block's layer, q,
    k and v (after the q/k norms and RoPE) are mean-merged into the plan's slots, attention and the
    output projection run on the merged sequence, and the result is copied back to every source
    position (unmerge) before LayerScale and the residual; the MLP sees all tokens. The plan is
    built from this block's normalised input (``norm1(x)``) at plan layers and reused in between.
    Without plans (outside a merged aggregator forward, or where the layer does not merge) it is the
    parent block, unchanged. Our aggregator's runner hands the plan in (``merge_plan=(plan, cfg)``), so
    the block's module hooks run as usual; a foreign aggregator's patched blocks find the plans the
    patched forward parks on them for the call.
    """

    def forward(self, x: Tensor, pos: Tensor | None = None, *args: Any, merge_plan: Any = None, **kwargs: Any) -> Tensor:
        if merge_plan is not None:  # our loop's runner hands the plan in: (plan, merge configuration, slot attention)
            return merged_block(self, x, pos, *merge_plan)
        ctx: ForwardPlans | None = getattr(self, _CTX_ATTR, None)
        if ctx is None:
            # Activation checkpointing (torch.utils.checkpoint, non-reentrant: upstream's aggregator and
            # ours) calls the block again in backward, after the aggregator's forward has dropped the
            # context: the input tensor it passes is the one of the forward, which finds its context.
            ctx = _recompute_context(self, x)
        elif torch.is_grad_enabled():
            _remember_context(self, x, ctx)
        if ctx is None or args or kwargs:
            return super().forward(x, pos, *args, **kwargs)  # type: ignore[misc]
        plan = block_plan(self, ctx, self.norm1(x))  # [B, N, C] the plan's metric
        if plan is None:  # this layer attends over all tokens (before start_layer)
            return super().forward(x, pos)  # type: ignore[misc]
        return merged_block(self, x, pos, plan, ctx.cfg)


class MergingAggregatorMixin:
    """An aggregator whose forward builds a fresh `ForwardPlans` per call.

    Modifications: our aggregator runs its loop with a `Runner` holding the plans; a foreign
    one gets the plans object on each global block for this call (removed afterwards).
    ``last_merge_stats`` is set to what merging did (None when merging is off). Everything else is the
    parent's forward.
    """

    def forward(self, images: Tensor, *args: Any, **kwargs: Any):
        cfg: MergeConfig | None = getattr(self, _MERGE_ATTR, None)
        if kwargs.get("runner") is not None:  # a runner handed in (sequence parallel) brings its own plans
            return super().forward(images, *args, **kwargs)  # type: ignore[misc]
        if cfg is None or not cfg.enabled:
            self.last_merge_stats = None
            return super().forward(images, *args, **kwargs)  # type: ignore[misc]
        ctx = make_plans(cfg, images, _patch_size(self), int(self.patch_start_idx))
        if isinstance(self, Aggregator):  # our one block loop: the plans go in the runner
            lm = self.low_memory

            def runner(agg: nn.Module, imgs: Tensor, kept: set[int]) -> Runner:
                return Runner(agg, imgs, kept, plans=ctx, low_memory=lm, attention=getattr(self, "attention", None))

            kwargs["runner"] = runner
            try:
                return super().forward(images, *args, **kwargs)  # type: ignore[misc]
            finally:
                ctx.stats.num_layers = len(self.global_blocks)
                self.last_merge_stats = ctx.stats
        blocks = list(self.global_blocks)
        for blk in blocks:
            setattr(blk, _CTX_ATTR, ctx)
        try:
            return super().forward(images, *args, **kwargs)  # type: ignore[misc]
        finally:
            for blk in blocks:
                if _CTX_ATTR in blk.__dict__:
                    delattr(blk, _CTX_ATTR)
            ctx.stats.num_layers = len(blocks)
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


class MergeStatsMixin:
    """Gives a patched model (upstream's VGGT, ours) ``last_merge_stats``, as `litevggt.LiteVGGT` has: the
    statistics of its aggregator's last forward (None before one, or with merging off)."""

    @property
    def last_merge_stats(self) -> Any:
        aggs = [m for m in self.modules() if _MERGE_ATTR in m.__dict__]  # type: ignore[attr-defined]
        if len(aggs) != 1:
            raise AttributeError(
                f"last_merge_stats: the model holds {len(aggs)} patched aggregators; read each one's last_merge_stats"
            )
        return getattr(aggs[0], "last_merge_stats", None)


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
    return (
        all(hasattr(b, n) for n in ("norm1", "ls1", "norm2", "mlp", "ls2"))
        and attn is not None
        and all(hasattr(attn, n) for n in ("qkv", "q_norm", "k_norm", "proj", "num_heads", "head_dim"))
    )


def _find_aggregators(model: nn.Module) -> list[nn.Module]:
    found = [m for m in model.modules() if _is_aggregator(m)]
    if not found:
        raise ValueError(
            f"{type(model).__name__} contains no module with the VGGT aggregator's structure "
            "(global_blocks of blocks with norm1/attn(qkv, q_norm, k_norm, proj)/ls1/norm2/mlp/ls2, "
            "and patch_start_idx)"
        )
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
    if not _is_aggregator(model) and not hasattr(type(model), "last_merge_stats"):  # model.last_merge_stats
        model.__class__ = _merging_class(MergeStatsMixin, type(model))
    return model


def unpatch(model: nn.Module) -> nn.Module:
    """Undo `patch` in place: original classes back, merge attributes removed."""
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
    """Change the merge configuration of a patched model.

    Raises:
        TypeError: ``merge`` is not a MergeConfig (a method name is not one: ``MergeConfig(method="ga")``).
        ValueError: the model is not patched.
    """
    if not isinstance(merge, MergeConfig):
        raise TypeError(
            f"merge must be a litevggt.MergeConfig (e.g. MergeConfig(), MergeConfig.none()); got {type(merge).__name__} {merge!r}"
        )
    aggs = [m for m in model.modules() if _MERGE_ATTR in m.__dict__]
    if not aggs:
        raise ValueError("model is not patched; call litevggt.patch(model, merge) first")
    for m in aggs:
        setattr(m, _MERGE_ATTR, merge)


def set_global_attention(model: nn.Module, attention: Any = None) -> nn.Module:
    """Switch our aggregator's global attention to a training-free method, in place (``None``: dense again).

    Args:
        model: a litevggt VGGT / LiteVGGT (or its aggregator). Token merging composes with block-sparse
            attention only; Co-Me runs with neither merging nor low memory (each refused by name).
        attention: an `litevggt.merge.attention_method.AttentionMethod` (a global attention of its own:
            ``BlockSparseConfig``, ``AVGGTConfig``, ``HTTMConfig``), `litevggt.merge.come.CoMe`
            (confidence-guided merging in every block), or None.

    Returns:
        the model.
    """

    from ..merge.attention_method import AttentionMethod
    from ..merge.come import CoMe

    if attention is not None and not isinstance(attention, (AttentionMethod, CoMe)):
        raise TypeError(
            "attention must be an AttentionMethod (BlockSparseConfig, AVGGTConfig, HTTMConfig), a CoMe or None; "
            f"got {type(attention).__name__}"
        )
    aggs = [m for m in model.modules() if isinstance(m, Aggregator)]
    if not aggs:
        raise TypeError(
            f"set_global_attention needs litevggt's aggregator; {type(model).__name__} has none (an upstream VGGT: "
            "load its checkpoint into litevggt's, litevggt.load(path), which is key for key the same)"
        )
    for agg in aggs:
        merge = getattr(agg, _MERGE_ATTR, None)
        if isinstance(attention, CoMe) and merge is not None and merge.enabled:
            raise ValueError(
                f"{attention.name} with token merging ({merge.method!r}) is not supported yet: "
                "set the merge configuration to MergeConfig.none() first"
            )
        method = attention
        if isinstance(attention, AttentionMethod):
            attention.check_composes_with(merge)
            method = attention.at_depth(agg.cfg.depth)
        if isinstance(attention, CoMe) and agg.low_memory is not None:
            raise ValueError(f"{attention.name} does not run in low-memory mode (yet): call disable_low_memory() first")
        agg.attention = method
        agg.runner = runner_factory(agg.low_memory, method)
    return model

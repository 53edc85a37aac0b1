"""LiteVGGT: VGGT whose aggregator's global attention runs over merged tokens.

The method lives in :mod:`litevggt.merge` (configuration, GA map, plans, merged attention, and the
adapter :mod:`litevggt.merge.patch`); this module holds the two public classes built on it.
"""

from __future__ import annotations

import os
from typing import Mapping

import torch
from torch import Tensor

from .config import VGGTConfig
from .merge import MergeConfig
from .merge.patch import (_LAYER_ATTR, _MERGE_ATTR, _SUBCLASSES, MergingAggregatorMixin,
                          MergingBlockMixin, _merging_class, forward_plans, patch, set_merge_config)
from .merge.plan import ForwardStats
from .models.aggregator import Aggregator
from .models.vggt import VGGT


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

    def embed(self, images: Tensor) -> tuple[Tensor, Tensor | None, tuple[int, int]]:
        """:meth:`Aggregator.embed`, which also hands the patch-embed tokens to this forward's plans
        (official-compatible plans build their GA map from them; the others ignore them)."""
        tokens, pos, grid = super().embed(images)
        ctx = forward_plans(self)
        if ctx is not None:
            ctx.offer_patch_tokens(tokens[:, self.patch_start_idx:])  # [B*S, h*w, C]
        return tokens, pos, grid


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
    def last_merge_stats(self) -> ForwardStats | None:
        return getattr(self.aggregator, "last_merge_stats", None)

    @classmethod
    def from_vggt(cls, source: "VGGT | torch.nn.Module | str | os.PathLike | Mapping[str, Tensor]",
                  merge: MergeConfig | None = None, config: VGGTConfig | str | None = None, strict: bool = True,
                  device: str | torch.device | None = None, fp8: str | None = "off") -> "LiteVGGT":
        """Build a LiteVGGT (a thin call into :func:`litevggt.load`).

        Args:
            source: a :class:`VGGT` or any VGGT-structured module, upstream's included (its tensors
                are shared, not copied; the source is left unpatched), a checkpoint path / folder /
                Hugging Face repo id, or a state dict.
            merge: the merge configuration (the paper's method by default).
            config: the architecture for a checkpoint of a non-default model (or a foreign module
                that matches no preset).
            device: move the model there.
            fp8: ``"off"`` (default) or an FP8 backend (``"auto" | "te" | "torch" | "emulate"``);
                only the aggregator is quantized. Never on implicitly.
        """
        from .builder import load

        model = load(source, merge=MergeConfig() if merge is None else merge, config=config, strict=strict,
                     device=device, fp8=fp8)
        assert isinstance(model, LiteVGGT)  # load builds the class its merge argument selects
        return model

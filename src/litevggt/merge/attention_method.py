"""The plug-in interface of a training-free global-attention method (issue 25).

A method that changes *which keys a global layer's queries see* (block-sparse attention, AVGGT's frame
attention and K/V subsampling, HTTM's head-wise merging) is a frozen config that subclasses
`AttentionMethod`: the engine computes a global block's q, k and v as usual (norm, q/k norms,
RoPE) and hands them to the callable that `AttentionMethod.attention_at` returns for that layer;
the projection, residual and MLP stay the block's own. Nothing outside the method's module knows what
it does: the runner, `litevggt.engine.set_global_attention`, the cost model and the benchmarks
only call these methods.
"""

from __future__ import annotations

from typing import Any, Callable, ClassVar

from torch import Tensor

__all__ = ["AttentionMethod", "LayerAttention"]

#: ``fn(q, k, v, num_frames, num_special, grid) -> out``: q, k, v [B, h, N, d] of every token of the global
#: sequence (frame order; each frame's first ``num_special`` tokens special, then its ``grid = (Hp, Wp)``
#: patches in raster order), out [B, h, N, d]
LayerAttention = Callable[[Tensor, Tensor, Tensor, int, int, tuple[int, int]], Tensor]


class AttentionMethod:
    """Base of a training-free global-attention method (see the module). Subclasses are frozen dataclasses."""

    name: ClassVar[str] = "a global-attention method"  # how errors name the method

    def attention_at(self, layer: int) -> LayerAttention | None:
        """The attention of global ``layer`` (0-based), or None where the layer stays dense: usually the
        method itself (`__call__`), or another function for layers of another kind."""
        raise NotImplementedError

    def __call__(self, q: Tensor, k: Tensor, v: Tensor, num_frames: int, num_special: int, grid: tuple[int, int]) -> Tensor:
        """The method's attention (a `LayerAttention`)."""
        raise NotImplementedError

    def attention_flops(
        self, batch: int, frames: int, num_special: int, grid: tuple[int, int], dim: int, layer: int
    ) -> float | None:
        """Attention FLOPs of global ``layer`` over ``frames`` of ``num_special`` + ``grid = (Hp, Wp)`` tokens
        (None: dense, the cost model's own count)."""
        raise NotImplementedError

    def at_depth(self, depth: int) -> "AttentionMethod":
        """The method on a model of ``depth`` global layers (settings given per depth resolved; default: itself)."""
        return self

    def is_frame_local(self, layer: int) -> bool:
        """Whether ``layer``'s attention sees only each query's own frame (a sharded forward then sends
        nothing for it; otherwise every rank gathers q, k and v and keeps its own frames' outputs)."""
        return False

    def sharded(
        self,
        attend: LayerAttention,
        q: Tensor,
        k: Tensor,
        v: Tensor,
        shard: Any,
        layer: int,
        num_special: int,
        grid: tuple[int, int],
    ) -> Tensor:
        """``attend`` for this rank's queries in a sharded forward (q, k, v [B, h, Nr, d] of its frames;
        ``shard``: the forward's `ShardComm`). Default: every rank
        gathers q, k and v of all frames, runs the whole attention and keeps its own frames' outputs
        (correct for any method; the attention itself is not split), unless `sharded_attention` gives
        the method's own."""
        own = self.sharded_attention(attend)
        if own is not None:
            return own(q, k, v, shard, layer, num_special, grid)
        P = num_special + grid[0] * grid[1]
        k, v = shard.gather_kv(k, v, layer)  # [B, h, N, d]
        q = shard.gather_tokens(q.transpose(1, 2), "q", layer).transpose(1, 2)
        o = attend(q, k, v, q.shape[2] // P, num_special, grid)
        return o[:, :, shard.frames.start * P : shard.frames.stop * P]

    def sharded_attention(self, attend: LayerAttention) -> Any:
        """A sharded form of ``attend``, ``fn(q, k, v, shard, layer, num_special, grid)`` over this rank's
        queries, that decides itself what travels; None: `sharded`'s default."""
        return None

    def check_composes_with(self, merge: Any) -> None:
        """Refuse, by name, a merge configuration this method cannot run with (default: any merging)."""
        if merge is not None and merge.enabled:
            raise ValueError(
                f"{self.name} with token merging ({merge.method!r}) is not supported: "
                "set the merge configuration to MergeConfig.none() first"
            )

    @property
    def composes_with_merging(self) -> bool:
        """Whether the method runs over a merge plan's slots (GA merging composed with it)."""
        return False

    def slot_attention_at(self, layer: int, plan: Any, num_special: int, tokens_per_frame: int) -> Any:
        """``fn(q, k, v) -> out`` over ``plan``'s slots at ``layer`` (methods that compose with merging), or None."""
        return None

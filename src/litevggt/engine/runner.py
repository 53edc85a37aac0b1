"""The engine: how the aggregator's one block loop runs when tokens are merged, chunked or sharded.

`litevggt.models.aggregator.Aggregator.forward` runs one schedule of frame and global steps
through a runner. `Runner` is the one that every forward beyond the plain one uses; what it
is handed decides where tokens live and how a global step gathers keys and values:

* ``plans`` (a `ForwardPlans`): global layers that merge attend over the
  plan's slots (`litevggt.merge.attention`, the one merged attention); the plans are values this
  runner holds for one forward and asks at each global layer, nothing is parked on modules;
* ``low_memory`` (a `LowMemoryConfig`): the patch embedding and frame blocks
  run over frame chunks and the global blocks over token and query chunks, updating the residual
  stream in place; the taps live in a `TapStore` (inference only);
* ``shard`` (`litevggt.distributed.forward.ShardComm`): this process holds some frames; an
  unmerged global layer all-gathers keys and values, a merged one exchanges slot sums
  (`litevggt.distributed.plan.shard_layout`); the plans are built from gathered scores and
  metric, so every process has the single-process plan (inference only).

Any combination works; with none of them the aggregator's own `DenseRunner` runs.
"""

from __future__ import annotations

import time
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from ..layers import patch_positions
from ..lowmem import LowMemoryConfig, TapStore
from ..merge.attention import (
    SlotLayout,
    accumulate,
    attend_merged,
    local_layout,
    merged_attention,
    qkv_tokens,
    slot_sums,
    unmerge_rows,
)
from ..merge.come import CoMe, GroupPlan, come_block, merged_positions
from ..merge.plan import ForwardPlans, MergePlan
from ..merge.attention_method import AttentionMethod, LayerAttention
from ..models.aggregator import DenseRunner


def runner_factory(low_memory: LowMemoryConfig | None, attention: Any) -> Any:
    """The aggregator's default runner for its low-memory setting and training-free method (None: dense)."""
    import functools

    if low_memory is None and attention is None:
        return None
    return functools.partial(Runner, low_memory=low_memory, attention=attention)


def _chunks(n: int, size: int):
    for a in range(0, n, size):
        yield a, min(a + size, n)


def method_block(
    block: Any, x: Tensor, pos: Tensor | None, attend: LayerAttention, num_frames: int, num_special: int, grid: tuple[int, int]
) -> Tensor:
    """A pre-norm block whose attention is a training-free method's (`litevggt.merge.attention_method`); x [B, N, C]."""
    from ..layers import Attention

    B, N, C = x.shape
    q, k, v = Attention.qkv_heads(block.attn, block.norm1(x), pos)  # [B, h, N, d]
    o = attend(q, k, v, num_frames, num_special, grid)
    x = x + block.ls1(block.attn.proj(o.transpose(1, 2).reshape(B, N, C)))
    return x + block.ls2(block.mlp(block.norm2(x)))


def merged_block(block: Any, x: Tensor, pos: Tensor | None, plan: MergePlan, cfg: Any, slot_attention: Any = None) -> Tensor:
    """A pre-norm block whose attention runs over the plan's slots (x [B, N, C] -> [B, N, C]); the MLP
    sees every token. ``slot_attention``: another attention over the slots (block-sparse), or None (dense)."""
    y = block.norm1(x)
    a = merged_attention(block.attn, y, pos, plan, cfg.size_weighted, cfg.size_weighted_mode, slot_attention=slot_attention)
    x = x + block.ls1(a)
    return x + block.ls2(block.mlp(block.norm2(x)))


class Runner(DenseRunner):
    """The blocks of one forward with merging, low-memory chunks and/or sharded frames (see the module).

    Args:
        agg: our aggregator (``embed``, ``embed_frames``, ``frame_blocks``, ``global_blocks``).
        images: [B, S, 3, H, W] the held frames.
        kept: layers whose outputs are returned.
        plans: the merge plans of this forward, or None (no merging).
        low_memory: chunk sizes and tap storage, or None (every block over all held tokens).
        shard: this process's frames and communicator, or None (one process).
        attention: a training-free method (an `AttentionMethod`: a global
            attention of its own, e.g. block-sparse; `CoMe`: confidence-guided merging in
            every block), or None. An AttentionMethod runs in every mode but low memory over merged slots; Co-Me in
            the normal forward only (refused by name elsewhere).
    """

    def __init__(
        self,
        agg: Any,
        images: Tensor,
        kept: set[int],
        *,
        plans: ForwardPlans | None = None,
        low_memory: LowMemoryConfig | None = None,
        shard: Any = None,
        attention: AttentionMethod | CoMe | None = None,
    ) -> None:
        super().__init__(agg, images, kept)
        method = isinstance(attention, AttentionMethod)
        what = None  # the mode this method does not run in
        if attention is not None and low_memory is not None and (not method or plans is not None):
            what = "low-memory mode" + (" over merged slots" if method else "")  # methods: q, k, v kept whole
        elif attention is not None and shard is not None and not method:
            what = "sequence-parallel inference"
        elif (
            plans is not None
            and attention is not None
            and not (isinstance(attention, AttentionMethod) and attention.composes_with_merging)
        ):
            what = "token merging"
        if what is not None:
            assert attention is not None
            raise ValueError(f"{attention.name} does not run with {what} (yet): disable one of them")
        self.attention = attention
        self.come = attention if isinstance(attention, CoMe) else None
        if isinstance(attention, AttentionMethod) and plans is not None:
            attention.check_composes_with(plans.cfg)
        if (low_memory is not None or shard is not None) and torch.is_grad_enabled():
            what = "low-memory mode" if shard is None else "sequence-parallel inference"
            raise RuntimeError(
                f"{what} is for inference only: run the model under torch.inference_mode() "
                "(or torch.no_grad())" + (", or call model.disable_low_memory() to train" if shard is None else "")
            )
        self.plans, self.lm, self.shard = plans, low_memory, shard
        self.store: TapStore | None = None
        self.layer = -1  # the global layer being run (set by prepare)
        self._layouts: dict[int, tuple[MergePlan, SlotLayout]] = {}
        self.groups: GroupPlan | None = None  # Co-Me's plan of this forward (set by embed)
        self.group_pos: Tensor | None = None  # its rows' positions [B*S, R, 2]
        self.grid = (0, 0)  # the patch grid of this forward (set by embed)

    # ------------------------------------------------------------------ embedding and taps
    def embed(self, images: Tensor) -> Tensor:
        agg, lm = self.agg, self.lm
        B, S, _, H, W = images.shape
        T = agg.patch_start_idx
        first = 0 if self.shard is None else self.shard.frames.start
        self.grid = (H // agg.patch_size, W // agg.patch_size)
        if lm is None and first == 0:
            x = super().embed(images)
        else:
            x = self._embed_chunks(images, first) if lm is not None else agg.embed_frames(images, first)
            if agg.rope is not None:
                pos = patch_positions(S, (H // agg.patch_size, W // agg.patch_size), T, images.device)  # [S, P, 2]
                self.pos = pos.repeat(B, 1, 1)  # [B*S, P, 2]
                self.pos_global = pos.reshape(1, -1, 2).expand(B, -1, 2)  # [B, S*P, 2]
        if self.plans is not None:  # official-compatible plans build their GA map from the patch-embed tokens
            patch = x[:, :, T:]
            self.plans.offer_patch_tokens(patch.clone() if lm is not None else patch)  # chunks update x in place
        if self.come is not None:  # one plan for every block, from the patch-embed output
            self.groups = self.come.plan(x[:, :, T:], self.grid, T)
            self.group_pos = merged_positions(self.groups, self.pos)
        return x

    def _embed_chunks(self, images: Tensor, first: int) -> Tensor:
        """Patch embedding in frame chunks, written into the residual stream x [B, S, P, C], which lives in
        the last tap's global half when dtype and device allow (no copy at the end)."""
        agg, lm = self.agg, self.lm
        assert lm is not None
        cfg = agg.cfg
        B, S = images.shape[:2]
        device = images.device
        x: Tensor | None = None
        for s0, s1 in _chunks(S, lm.frame_chunk):
            tok = agg.embed_frames(images[:, s0:s1], first + s0)  # [B, Sc, P, C]
            if x is None:
                P, C = tok.shape[2], tok.shape[3]
                tap_dtype = lm.tap_dtype or tok.dtype
                tap_device = device if lm.taps == "device" else torch.device("cpu")
                self.store = TapStore(self.kept, (B, S, P, C), tap_dtype, tap_device, lm.pin_memory and device.type == "cuda")
                last = cfg.depth - 1
                if last in self.kept and cfg.aa_order[-1] == "global" and tap_dtype == tok.dtype and tap_device == device:
                    x = self.store.tap(last)[..., C:]  # the stream ends as the last global output
                else:
                    x = torch.empty(B, S, P, C, dtype=tok.dtype, device=device)
            x[:, s0:s1] = tok
            del tok
        assert x is not None
        return x

    def keep(self, layer: int, half: int, x: Tensor) -> None:
        if self.store is None:
            return super().keep(layer, half, x)
        self.store.write(layer, half, x)

    def result(self) -> list[Tensor | None]:
        if self.store is None:
            return super().result()
        self.store.wait()
        return [self.store.taps.get(i) for i in range(self.agg.cfg.depth)]

    # ------------------------------------------------------------------ blocks
    def frame(self, block: Any, x: Tensor) -> Tensor:
        if self.come is not None and self.groups is not None and self.come.config.frame_blocks:
            B, S, P, C = x.shape
            plan, cfg = self.groups, self.come.config
            fn = lambda u, pos: come_block(block, u, plan, pos, cfg, None)  # noqa: E731
            return self.run(fn, x.reshape(B * S, P, C), self.group_pos).view(B, S, P, C)
        if self.lm is None:
            return super().frame(block, x)
        B, S, P, C = x.shape
        for s0, s1 in _chunks(S, self.lm.frame_chunk):  # in place, frame_chunk frames of every scene per call
            pc = None if self.pos is None else self.pos.view(B, S, P, 2)[:, s0:s1].reshape(-1, P, 2)
            x[:, s0:s1] = block(x[:, s0:s1].reshape(B * (s1 - s0), P, C), pc).view(B, s1 - s0, P, C)
        return x

    @torch.compiler.disable
    def prepare(self, block: Any, x: Tensor, layer: int) -> Any:
        """What global ``layer`` needs in this forward: its merge plan (built from ``norm1(x)`` at plan layers),
        the attention method where one applies, ``(plan, slot attention)`` where both do (block-sparse attention
        over the plan's slots), or None. Outside compiled graphs: host-side bookkeeping, timers and
        data-dependent sizes, and the only place the layer index is read, so every global block
        shares one compiled graph (per plan / no plan)."""
        self.layer = layer  # for the in-place steps' communication log and timings (never read in compiled code)
        attention = self.attention
        method: Any = None
        if isinstance(attention, AttentionMethod):
            method = attention.attention_at(layer)
        elif attention is not None and attention.applies_at(layer):
            method = attention
        plans = self.plans
        if plans is None or not plans.cfg.merges_at(layer):
            return method
        B, S, P, C = x.shape
        metric = self._normed(block, x.view(B, S * P, C)) if plans.needs_metric(layer) else None
        plan = plans.plan_for(layer, metric)  # only plan layers read the metric
        if isinstance(attention, AttentionMethod):  # composed: the method's attention over the plan's slots
            slots = attention.slot_attention_at(layer, plan, self.agg.patch_start_idx, P)
            return plan if slots is None else (plan, slots)
        return plan

    def global_(self, block: Any, x: Tensor, prepared: Any = None) -> Tensor:
        """One global step with the plan `prepare` returned (None: attention over every token)."""
        slots = None  # another attention over the plan's slots
        if isinstance(prepared, tuple):
            prepared, slots = prepared
        plan: MergePlan | None = prepared
        B, S, P, C = x.shape
        if isinstance(prepared, CoMe):
            groups, come = self.groups, prepared.config
            assert groups is not None
            fn = lambda u, pos: come_block(block, u, groups, pos, come, B)  # noqa: E731
            return self.run(fn, x.reshape(B * S, P, C), self.group_pos).view(B, S, P, C)
        if callable(prepared) and self.lm is None and self.shard is None:  # an AttentionMethod's attention of this layer
            attend, T, grid = prepared, self.agg.patch_start_idx, self.grid
            t = x.reshape(B, S * P, C)
            fn = lambda u, pos: method_block(block, u, pos, attend, S, T, grid)  # noqa: E731
            return self.run(fn, t, self.pos_global).view(B, S, P, C)
        if self.lm is None and self.shard is None:  # every token at once, one process
            if plan is None:
                return super().global_(block, x)
            assert self.plans is not None
            cfg = self.plans.cfg
            t = x.reshape(B, S * P, C)
            if getattr(type(block), "_litevggt_parent", None) is not None:  # a patched block: its hooks run
                return self.run(block, t, self.pos_global, merge_plan=(plan, cfg, slots)).view(B, S, P, C)
            fn = lambda u, pos: merged_block(block, u, pos, plan, cfg, slots)  # noqa: E731
            return self.run(fn, t, self.pos_global).view(B, S, P, C)
        t0 = time.perf_counter()
        if self.lm is None:  # the frame block's output is kept as this layer's frame half: update a copy
            x = x.clone()
        layer = self.layer
        attend = prepared if callable(prepared) else None  # an AttentionMethod's (it replaces merging here)
        self._global_in_place(block, x.view(B, S * P, C), layer, plan if attend is None else None, attend)
        timings = getattr(self.shard, "layer_time_s", None)
        if timings is not None:
            timings[layer] = time.perf_counter() - t0
        return x

    def _normed(self, block: Any, x: Tensor) -> Tensor:
        """norm1 of every held token, [B, Nl, C] (the plan's metric), in token chunks."""
        if self.lm is None:
            return block.norm1(x)
        B, N, C = x.shape
        y: Tensor | None = None
        for a, b in _chunks(N, self.lm.token_chunk):
            yc = block.norm1(x[:, a:b])
            if y is None:  # the norm's dtype (autocast may give float32 for a half stream)
                y = torch.empty(B, N, C, dtype=yc.dtype, device=yc.device)
            y[:, a:b] = yc
        assert y is not None
        return y

    def layout(self, plan: MergePlan) -> SlotLayout:
        """Where the plan's slots live for the held tokens (computed once per plan)."""
        key = id(plan)
        if key not in self._layouts:
            if self.shard is None:
                layout = local_layout(plan)
            else:
                from ..distributed.plan import shard_layout

                layout = shard_layout(plan, self.shard.frames, self.shard.P)
            self._layouts[key] = (plan, layout)
        return self._layouts[key][1]

    def _global_in_place(self, block: Any, x: Tensor, layer: int, plan: MergePlan | None, attend: Any = None) -> None:
        """One global block over the held tokens x [B, Nl, C], in place: q, k, v in token chunks, attention
        in query chunks (merged: over the plan's slots; ``attend``: an AttentionMethod's, over all of them),
        then the attention residual and the MLP per chunk."""
        B, N, C = x.shape
        attn = block.attn
        tc = N if self.lm is None else self.lm.token_chunk
        qc = None if self.lm is None else self.lm.queries
        pos = self.pos_global
        comm = None if self.shard is None else self.shard.comm
        if plan is not None:
            assert self.plans is not None
            cfg = self.plans.cfg
            layout = self.layout(plan)
            sums: Tensor | None = None
            dtype = x.dtype
            for a, b in _chunks(N, tc):
                q, k, v = qkv_tokens(attn, block.norm1(x[:, a:b]), None if pos is None else pos[:, a:b])
                if sums is None:
                    dtype = q.dtype
                    sums = slot_sums(layout, plan, C, dtype, x.device)
                sums = accumulate(sums, layout, q, k, v, a, N)
                del q, k, v
            assert sums is not None
            table = attend_merged(attn, sums, plan, layout, dtype, cfg.size_weighted, cfg.size_weighted_mode, comm, layer, qc)
            del sums
            for a, b in _chunks(N, tc):
                x[:, a:b] = x[:, a:b] + block.ls1(unmerge_rows(table, layout, a, b - a, N))
            del table
        else:
            self._attention_in_place(block, x, layer, tc, qc, attend)
        for a, b in _chunks(N, tc):
            xc = x[:, a:b]
            x[:, a:b] = xc + block.ls2(block.mlp(block.norm2(xc)))

    def _attention_in_place(self, block: Any, x: Tensor, layer: int, tc: int, qc: int | None, attend: Any = None) -> None:
        """Global attention over every token (all ranks' keys and values when sharded), plus its residual;
        ``attend``: an AttentionMethod's attention of this layer over q, k, v whole (one process)."""
        from ..layers import Attention

        B, N, C = x.shape
        attn = block.attn
        pos = self.pos_global
        q: Any = None
        k: Any = None
        v: Any = None
        for a, b in _chunks(N, tc):
            qc_, kc, vc = Attention.qkv_heads(attn, block.norm1(x[:, a:b]), None if pos is None else pos[:, a:b])
            if q is None:
                q, k, v = (torch.empty(B, t.shape[1], N, t.shape[-1], dtype=t.dtype, device=t.device) for t in (qc_, kc, vc))
            q[:, :, a:b], k[:, :, a:b], v[:, :, a:b] = qc_, kc, vc
            del qc_, kc, vc
        if attend is not None:  # an AttentionMethod's attention; its output takes q's place
            method, T, grid = self.attention, self.agg.patch_start_idx, self.grid
            assert isinstance(method, AttentionMethod)
            if self.shard is None or method.is_frame_local(layer):
                q = attend(q, k, v, N // (T + grid[0] * grid[1]), T, grid)
            else:  # the method decides what travels
                q = method.sharded(attend, q, k, v, self.shard, layer, T, grid)
            del k, v
        elif self.shard is not None:
            k, v = self.shard.gather_kv(k, v, layer)  # [B, h, N_all, d]
        for a, b in _chunks(N, qc or N):
            o = q[:, :, a:b] if attend is not None else F.scaled_dot_product_attention(q[:, :, a:b], k, v)  # [B, h, c, d]
            x[:, a:b] = x[:, a:b] + block.ls1(attn.proj(o.transpose(1, 2).reshape(B, b - a, C)))

"""Global attention over the merged tokens of a plan, returned unmerged: the one merged attention.

Every forward uses these functions (the normal one, the low-memory one in token chunks and the
sequence-parallel one across processes): q, k and v of a block's tokens, after the q/k norms and
RoPE, are summed into the plan's slots (`accumulate`, in at least float32), divided by the slot
sizes, attended over the K slots (`attend_merged`, with the plan's key bias), projected, and
copied back to every token (`unmerge_rows`). What differs between forwards is only which
tokens a call holds and where their slots live, a `SlotLayout`: one process holds every slot
(`local_layout`); a process holding some frames owns the slots of its kept tokens and sends
partial sums of the others to their owners (``litevggt.distributed.plan.shard_layout``), through a
communicator handed in (``exchange_rows`` / ``gather_rows``), which this module never imports.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from . import plan as plan_mod


@dataclass(frozen=True, eq=False)
class SlotLayout:
    """Where the slots of one plan live for the tokens a call holds (``Nl`` of each item's N).

    Rows of the slot table: first the slots this process owns, then (sharded only) the remote slots
    its tokens feed, grouped by owner rank.

    Attributes:
        row_of_token: [B*Nl] long, the row of each held token's slot (item-major).
        extra_token, extra_row: [E] long or None: further (held token, row) pairs that merging adds
            (official-compatible plans: a protected destination also feeds its destination's slot).
        own_slots: [Ko] long, the flat slot (``b * K + slot``) of each owned row; None when the call
            holds every slot in plan order (one process).
        num_remote: remote rows after the owned ones.
        send_counts, recv_counts: remote rows sent to / partial sums received from each rank.
        recv_rows: [sum(recv_counts)] long, the owned row each received partial sum adds to.
        gather_counts: owned rows per rank; gathered_slots: [B*K] long, the flat slot of each row of
            the all-gathered merged keys and values (rank order).
        query_rows, query_valid: [B, Kq] the owned row of each query of item b (padding: False).
    """

    row_of_token: Tensor
    extra_token: Tensor | None = None
    extra_row: Tensor | None = None
    own_slots: Tensor | None = None
    num_remote: int = 0
    send_counts: tuple[int, ...] = ()
    recv_counts: tuple[int, ...] = ()
    recv_rows: Tensor | None = None
    gather_counts: tuple[int, ...] = ()
    gathered_slots: Tensor | None = None
    query_rows: Tensor | None = None
    query_valid: Tensor | None = None

    @property
    def num_own(self) -> int:
        return -1 if self.own_slots is None else int(self.own_slots.shape[0])


def local_layout(plan: Any) -> SlotLayout:
    """The layout of a call that holds every token and slot of ``plan`` (one process)."""
    return SlotLayout(plan.flat_assign, plan.extra_pos, plan.extra_slot)


def qkv_tokens(attn: Any, y: Tensor, pos: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
    """q, k, v [B, L, h, d] of ``attn`` (projection, q/k norms, RoPE) for any VGGT-style attention.

    With our RoPE (or none) everything stays token-major, as the qkv projection lays it out; a
    foreign RoPE module gets the head-major layout it expects."""
    from ..layers import Attention, RotaryEmbedding2D

    B, L, C = y.shape
    h = attn.num_heads
    rope = getattr(attn, "rope", None)
    if rope is None or pos is None or isinstance(rope, RotaryEmbedding2D):
        qkv = attn.qkv(y).view(B, L, 3, h, C // h)  # [B, L, 3, h, d]
        q, k = attn.q_norm(qkv[:, :, 0]), attn.k_norm(qkv[:, :, 1])
        v = qkv[:, :, 2]
        if rope is not None and pos is not None:
            q, k = rope(q, pos, tokens_first=True), rope(k, pos, tokens_first=True)
        return q, k, v
    q, k, v = Attention.qkv_heads(attn, y, pos)  # [B, h, L, d]
    return q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2)


def slot_sums(layout: SlotLayout, plan: Any, channels: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    """Zeroed slot sums [rows, 3C] (q | k | v) in the accumulation dtype of ``dtype``."""
    rows = plan.batch_size * plan.num_slots if layout.own_slots is None else layout.num_own + layout.num_remote
    return torch.zeros(rows, 3 * channels, dtype=plan_mod.accumulation_dtype(dtype), device=device)


def accumulate(sums: Tensor, layout: SlotLayout, q: Tensor, k: Tensor, v: Tensor, start: int, held: int) -> Tensor:
    """Add the q, k, v [B, c, h, d] of held tokens ``start .. start+c-1`` (of each item) into ``sums``.

    Returns the sums (in place when they need no autograd, else a new tensor)."""
    B, c = q.shape[:2]
    rows = torch.stack([q, k, v], dim=2).reshape(B * c, -1).to(sums.dtype)  # [B*c, 3C]
    whole = start == 0 and c == held
    idx = layout.row_of_token if whole else layout.row_of_token.view(B, held)[:, start : start + c].reshape(-1)
    add = torch.Tensor.index_add if rows.requires_grad else torch.Tensor.index_add_
    sums = add(sums, 0, idx, rows)
    if layout.extra_token is not None and layout.extra_row is not None:
        if whole:
            extra = rows.index_select(0, layout.extra_token)
        else:  # a chunk: extra tokens outside it add zeros (a boolean mask would read the device)
            item, n = layout.extra_token // held, layout.extra_token % held
            inside = (n >= start) & (n < start + c)
            src = (item * c + (n - start)).clamp(0, B * c - 1)  # rows of this chunk
            extra = torch.where(inside[:, None], rows.index_select(0, src), 0)
        sums = add(sums, 0, layout.extra_row, extra)
    return sums


def attend_merged(
    attn: Any,
    sums: Tensor,
    plan: Any,
    layout: SlotLayout,
    dtype: torch.dtype,
    size_weighted: bool = True,
    mode: str = "auto",
    comm: Any = None,
    layer: int | None = None,
    query_chunk: int | None = None,
    slot_attention: Any = None,
) -> Tensor:
    """Slot means, attention over the K slots, output projection: the table that unmerge reads.

    Args:
        sums: [rows, 3C] from `accumulate`.
        dtype: the dtype the means are cast back to (that of q, k and v).
        size_weighted: add log(slot size) to each key's logit (proportional attention).
        mode: how that bias is applied (``MergeConfig.size_weighted_mode``, see `attend_slots`).
        comm: the communicator of a sharded layout (``exchange_rows``, ``gather_rows``); None otherwise.
        query_chunk: queries per attention call (None: all at once).
        slot_attention: ``fn(q, k, v) -> out`` over the slot means instead of dense attention (the slots held at
            once, no bias: block-sparse attention over slots, `litevggt.merge.sparse.sparse_slot_attention`).

    Returns:
        [rows, C]: the projected attention output of every row of the layout.
    """
    B, K = plan.batch_size, plan.num_slots
    C = sums.shape[1] // 3
    h = attn.num_heads
    d = C // h
    sizes = plan.sizes.reshape(B * K)
    if layout.own_slots is None:
        means = (sums / sizes.clamp_min(1).to(sums.dtype)[:, None]).to(dtype).view(B, K, 3, h, d)
        qm, km, vm = (means[:, :, i].transpose(1, 2) for i in range(3))  # each [B, h, K, d]
    else:
        assert layout.recv_rows is not None and layout.query_rows is not None and layout.gathered_slots is not None
        own = sums[: layout.num_own]
        recv = comm.exchange_rows(sums[layout.num_own :], layout.send_counts, layout.recv_counts, layer, "merge_partials")
        own = own.index_add_(0, layout.recv_rows, recv)  # sums over every rank's tokens
        means = (own / sizes[layout.own_slots].clamp_min(1).to(own.dtype)[:, None]).to(dtype)  # [Ko, 3C]
        kv = comm.gather_rows(means[:, C:], layout.gather_counts, layer, "merged_kv")  # [B*K, 2C] rank order
        kv = kv.new_empty(B * K, 2 * C).index_copy_(0, layout.gathered_slots, kv).view(B, K, 2, h, d)
        km, vm = kv[:, :, 0].transpose(1, 2), kv[:, :, 1].transpose(1, 2)  # [B, h, K, d]
        qm = means[:, :C].index_select(0, layout.query_rows.reshape(-1)).view(B, -1, h, d).transpose(1, 2)
    bias = plan_mod.attention_bias(plan, torch.float32, size_weighted=size_weighted)  # [B, 1, 1, K] or None
    Kq = qm.shape[2]
    if slot_attention is not None:
        if bias is not None or layout.own_slots is not None:
            raise ValueError("attention over merged slots by another method takes no size-weighted bias and no sharding")
        return attn.proj(slot_attention(qm, km, vm).transpose(1, 2).reshape(B, Kq, C)).reshape(B * K, C)
    if query_chunk is None or query_chunk >= Kq:
        out = attn.proj(attend_slots(qm, km, vm, bias, mode).transpose(1, 2).reshape(B, Kq, C))
    else:
        out = qm.new_empty(B, Kq, C)
        for a in range(0, Kq, query_chunk):
            b = min(a + query_chunk, Kq)
            o = attend_slots(qm[:, :, a:b], km, vm, bias, mode)  # [B, h, c, d]
            out[:, a:b] = attn.proj(o.transpose(1, 2).reshape(B, b - a, C))
    if layout.own_slots is None:
        return out.reshape(B * K, C)
    valid, rows = layout.query_valid, layout.query_rows
    assert valid is not None and rows is not None and layout.recv_rows is not None
    own_out = out.new_empty(layout.num_own, C)
    own_out[rows[valid]] = out[valid]
    back = comm.exchange_rows(
        own_out.index_select(0, layout.recv_rows), layout.recv_counts, layout.send_counts, layer, "merged_out"
    )  # the remote rows this rank's tokens read
    return torch.cat([own_out, back], dim=0)


def unmerge_rows(table: Tensor, layout: SlotLayout, start: int, count: int, held: int) -> Tensor:
    """The attention output [B, count, C] of held tokens ``start .. start+count-1``: their slots' rows."""
    B = layout.row_of_token.shape[0] // held
    idx = layout.row_of_token if count == held else layout.row_of_token.view(B, held)[:, start : start + count].reshape(-1)
    return table.index_select(0, idx).view(B, count, table.shape[1])


def merged_attention(
    attn: Any,
    x: Tensor,
    pos: Tensor | None,
    plan: Any,
    size_weighted: bool = True,
    mode: str = "auto",
    *,
    layout: SlotLayout | None = None,
    comm: Any = None,
    layer: int | None = None,
    slot_attention: Any = None,
) -> Tensor:
    """Global attention over merged tokens, returned unmerged, for tokens held at once.

    q, k, v are mean-merged after the q/k norms and RoPE; attention and the output projection run
    on the K merged tokens; the result is copied back to all positions.

    Args:
        attn: an attention module with ``qkv, q_norm, k_norm, rope, proj, num_heads``.
        x: [B, L, C] normalised block input (L = N with one process); pos: int64 [B, L, 2] or None.
        plan: the merge plan (K <= N slots per scene).
        size_weighted, mode: the key bias (``MergeConfig.size_weighted``, ``size_weighted_mode``).
        layout: where the slots live (None: `local_layout`); comm, layer, slot_attention: see
            `attend_merged`.
    Returns: [B, L, C], equal to ``attn(x, pos)`` when every slot holds one token.
    """
    B, L, C = x.shape
    layout = local_layout(plan) if layout is None else layout
    q, k, v = qkv_tokens(attn, x, pos)  # [B, L, h, d]
    sums = accumulate(slot_sums(layout, plan, C, q.dtype, x.device), layout, q, k, v, 0, L)
    table = attend_merged(attn, sums, plan, layout, q.dtype, size_weighted, mode, comm, layer, None, slot_attention)
    return unmerge_rows(table, layout, 0, L, L)


def attend_slots(q: Tensor, k: Tensor, v: Tensor, bias: Tensor | None, mode: str = "auto") -> Tensor:
    """Attention of (a chunk of) merged queries over the K merged keys, with the plan's key bias.

    The one place the bias mode is applied (the merged layer, the low-memory and the sharded forwards).

    Args:
        q: [B, h, Kq, d] (all K slots or a chunk of them); k, v: [B, h, K, d].
        bias: [B, 1, 1, K] from `litevggt.merge.plan.attention_bias`, or None (no bias: plain SDPA).
        mode: ``"mask"`` (SDPA ``attn_mask``), ``"channel"`` (the bias as an extra head channel, which
            keeps mask-free flash kernels usable) or ``"auto"`` (channel on CUDA, mask elsewhere).

    Returns:
        [B, h, Kq, d].
    """
    if bias is None:
        return F.scaled_dot_product_attention(q, k, v)
    if mode == "auto":
        mode = "channel" if k.device.type == "cuda" else "mask"
    if mode == "mask":
        return F.scaled_dot_product_attention(q, k, v, attn_mask=bias.to(q.dtype))
    # the bias as one extra head channel: q.k + 1 * b*sqrt(d), scaled by 1/sqrt(d)
    return _attention_with_bias_channel(q, k, v, bias.view(bias.shape[0], 1, -1))


def _attention_with_bias_channel(q: Tensor, k: Tensor, v: Tensor, bias: Tensor) -> Tensor:
    """softmax(q k^T / sqrt(d) + bias) v without an attn_mask, so flash kernels stay usable.

    Args:
        q: [B, h, Kq, d] (all K slots, or a chunk of them); k, v: [B, h, K, d]; bias: [B, 1, K] per key
            (-inf on padding: clamped to -1e4).
    """
    B, h, Kq, d = q.shape
    K = k.shape[2]
    extra = 8  # keeps the head dim a multiple of 8
    b = bias.clamp_min(-1e4) * d**0.5  # [B, 1, K]
    q_ext = q.new_zeros(B, h, Kq, extra)
    q_ext[..., 0] = 1
    k_ext = k.new_zeros(B, h, K, extra)
    k_ext[..., 0] = b.to(k.dtype)
    q2 = torch.cat([q, q_ext], dim=-1)  # [B, h, K, d + 8]
    k2 = torch.cat([k, k_ext], dim=-1)
    v2 = torch.cat([v, v.new_zeros(B, h, K, extra)], dim=-1)
    return F.scaled_dot_product_attention(q2, k2, v2, scale=d**-0.5)[..., :d]  # [B, h, K, d]

"""Global attention over the merged tokens of a plan, returned unmerged (LiteVGGT's merged layer)."""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from . import plan as plan_mod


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
    from ..layers import Attention, RotaryEmbedding2D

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
    bias = plan_mod.attention_bias(plan, torch.float32, size_weighted=size_weighted)  # [B, 1, 1, K] or None
    out = attend_slots(qm, km, vm, bias, mode)  # [B, h, K, d]
    out = attn.proj(out.transpose(1, 2).reshape(B, -1, C))  # [B, K, C]
    return plan_mod.unmerge(plan, out)  # [B, N, C]


def attend_slots(q: Tensor, k: Tensor, v: Tensor, bias: Tensor | None, mode: str = "auto") -> Tensor:
    """Attention of (a chunk of) merged queries over the K merged keys, with the plan's key bias.

    The one place the bias mode is applied (the merged layer, the low-memory and the sharded forwards).

    Args:
        q: [B, h, Kq, d] (all K slots or a chunk of them); k, v: [B, h, K, d].
        bias: [B, 1, 1, K] from :func:`litevggt.merge.plan.attention_bias`, or None (no bias: plain SDPA).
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
    b = bias.clamp_min(-1e4) * d ** 0.5  # [B, 1, K]
    q_ext = q.new_zeros(B, h, Kq, extra)
    q_ext[..., 0] = 1
    k_ext = k.new_zeros(B, h, K, extra)
    k_ext[..., 0] = b.to(k.dtype)
    q2 = torch.cat([q, q_ext], dim=-1)  # [B, h, K, d + 8]
    k2 = torch.cat([k, k_ext], dim=-1)
    v2 = torch.cat([v, v.new_zeros(B, h, K, extra)], dim=-1)
    return F.scaled_dot_product_attention(q2, k2, v2, scale=d ** -0.5)[..., :d]  # [B, h, K, d]

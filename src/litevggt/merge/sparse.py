"""Block-sparse global attention (training-free; Wang et al., "Faster VGGT with Block-Sparse Global
Attention", arXiv 2509.07120), the first of the peers' methods on the engine (issue 25).

What it does, as its paper and public code describe it (no code copied): in a global layer, the
special tokens (camera and registers) of every frame attend densely and are attended by every query;
the patch tokens of all frames, in frame order, are cut into query blocks (``query_block`` tokens) and
key blocks (``key_block`` tokens). Each block's q and k are average-pooled, the pooled scores
``softmax(q_blk k_blk^T / sqrt(d))`` over key blocks rank the key blocks of every query block (per
head), and each query block attends only to its selected key blocks plus all special tokens. The
selection keeps at least ``round_down(n_k * (1 - sparse_ratio))`` blocks (``sparse_ratio``) and the
fewest top blocks whose pooled probabilities add up to ``cdf_threshold`` (``cdf_threshold``); with both,
the larger count. The defaults are the example of the authors' README (``sparse_ratio=0.1``,
``cdf_threshold=0.97``, blocks of 128 queries and 64 keys).

Here attention over the selected blocks is computed exactly (float, no int8 quantisation as in the
authors' SpargeAttn kernels), in one of two ways (``impl``): ``"gather"`` copies each query block's
selected key blocks next to it (any device; on a CPU a reference of the method's outputs, not a measure
of its speed, see ``docs/performance.md``), ``"flex"`` hands the selection to PyTorch's FlexAttention as
a block mask (the GPU path: block-sparse kernels without custom CUDA). ``"auto"``: flex on CUDA.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
import torch.nn.functional as F
from torch import Tensor

from ..validation import is_plain_int
from .attention_method import AttentionMethod, LayerAttention


@dataclass(frozen=True)
class BlockSparseConfig(AttentionMethod):
    """Block-sparse global attention; the defaults are the authors' README example.

    Attributes:
        query_block: patch queries per block (their code: 128).
        key_block: patch keys per block (their code: 64).
        sparse_ratio: keep at least ``floor(n_k * (1 - sparse_ratio))`` key blocks per query block
            (None: no lower bound from the ratio).
        cdf_threshold: keep the fewest top key blocks whose pooled attention probability adds up to this
            (None: the ratio alone decides).
        start_layer: global layers before this one attend densely.
        impl: ``"gather"``, ``"flex"`` (``torch.nn.attention.flex_attention``) or ``"auto"`` (flex on CUDA).
    """

    query_block: int = 128
    key_block: int = 64
    sparse_ratio: float | None = 0.1
    cdf_threshold: float | None = 0.97
    start_layer: int = 0
    impl: str = "auto"

    def __post_init__(self) -> None:
        if self.impl not in ("auto", "gather", "flex"):
            raise ValueError(f"BlockSparseConfig.impl must be 'auto', 'gather' or 'flex'; got {self.impl!r}")
        for name in ("query_block", "key_block"):
            v = getattr(self, name)
            if not is_plain_int(v) or v < 1:
                raise ValueError(f"BlockSparseConfig.{name} must be an int >= 1; got {v!r}")
        if not is_plain_int(self.start_layer) or self.start_layer < 0:
            raise ValueError(f"BlockSparseConfig.start_layer must be an int >= 0; got {self.start_layer!r}")
        if self.sparse_ratio is None and self.cdf_threshold is None:
            raise ValueError("BlockSparseConfig needs sparse_ratio, cdf_threshold or both; got neither")
        for name in ("sparse_ratio", "cdf_threshold"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v <= 1):
                raise ValueError(f"BlockSparseConfig.{name} must be None or a number in [0, 1]; got {v!r}")

    name: ClassVar[str] = "block-sparse attention"  # how errors name the method

    def attention_at(self, layer: int) -> LayerAttention | None:
        return None if layer < self.start_layer else self

    def __call__(self, q: Tensor, k: Tensor, v: Tensor, num_frames: int, num_special: int, grid: tuple[int, int]) -> Tensor:
        return block_sparse_attention(q, k, v, num_frames, num_special, self)

    def sharded_attention(self, attend: LayerAttention) -> Any:
        """Sharded, each rank attends only the query blocks of its own frames (`sharded_block_sparse_attention`)."""
        return functools.partial(sharded_block_sparse_attention, cfg=self) if attend is self else None

    def attention_flops(
        self, batch: int, frames: int, num_special: int, grid: tuple[int, int], dim: int, layer: int
    ) -> float | None:
        """At the fewest kept blocks, ``floor(n_k (1 - sparse_ratio))`` (the cumulative-probability rule can
        only add blocks, so this is a lower bound): special queries over every key, patch queries over the
        kept patch keys and every special key, plus the pooled block scores."""
        if layer < self.start_layer:
            return None
        Lp, ST = frames * grid[0] * grid[1], frames * num_special
        n_q, n_k = -(-Lp // self.query_block), -(-Lp // self.key_block)
        kept_blocks = int(n_k * (1 - self.sparse_ratio)) if self.sparse_ratio is not None else 0
        kept = min(Lp, kept_blocks * self.key_block)
        return 4.0 * batch * dim * (ST * (Lp + ST) + Lp * (kept + ST)) + 2.0 * batch * dim * n_q * n_k

    @property
    def composes_with_merging(self) -> bool:
        return True

    def check_composes_with(self, merge: Any) -> None:
        """Refuse, by name, merge configurations that block-sparse attention over merged slots cannot take."""
        if merge is not None and merge.enabled and merge.size_weighted:
            raise ValueError(
                "block-sparse attention over merged slots takes no size-weighted bias (yet): "
                "use MergeConfig(size_weighted=False) with it"
            )

    def slot_attention_at(self, layer: int, plan: Any, num_special: int, tokens_per_frame: int) -> Any:
        """Block-sparse attention over ``plan``'s slots at ``layer`` (see `sparse_slot_attention`), or None."""
        return None if layer < self.start_layer else sparse_slot_attention(self, plan, num_special, tokens_per_frame)


def _block_means(t: Tensor, block: int) -> Tensor:
    """[B, h, L, d] -> [B, h, ceil(L / block), d]: the mean of every block (the last one over its own tokens)."""
    B, h, L, d = t.shape
    n = math.ceil(L / block)
    padded = F.pad(t, (0, 0, 0, n * block - L)).view(B, h, n, block, d)
    counts = torch.full((n,), float(block), device=t.device)
    counts[-1] = L - (n - 1) * block
    return padded.sum(3) / counts.to(t.dtype)[:, None]


def block_selection(q: Tensor, k: Tensor, cfg: BlockSparseConfig, min_blocks: int = 0) -> Tensor:
    """Which key blocks each query block attends to.

    Args:
        q, k: [B, h, Lp, d] the patch queries and keys of every frame (frame order).
        min_blocks: the fewest key blocks per query block (0, as the authors': the special tokens are always
            attended, so a query block may attend to them alone).

    Returns:
        [B, h, n_q, n_k] bool.
    """
    pq, pk = _block_means(q.float(), cfg.query_block), _block_means(k.float(), cfg.key_block)
    prob = torch.softmax(pq @ pk.transpose(-1, -2) / math.sqrt(q.shape[-1]), dim=-1)  # [B, h, n_q, n_k]
    n_k = prob.shape[-1]
    order = prob.sort(dim=-1, descending=True)
    count = torch.zeros(prob.shape[:-1], dtype=torch.long, device=prob.device)
    if cfg.cdf_threshold is not None:
        cdf = order.values.cumsum(-1)
        thr = torch.full((*prob.shape[:-1], 1), cfg.cdf_threshold + 1e-5, device=prob.device)
        count = torch.searchsorted(cdf.contiguous(), thr, right=True).squeeze(-1)
    if cfg.sparse_ratio is not None:
        count = count.clamp_min(int(n_k * (1 - cfg.sparse_ratio)))
    count = count.clamp_min(min_blocks)
    rank = torch.arange(n_k, device=prob.device)
    keep_sorted = rank < count.clamp_max(n_k)[..., None]  # [B, h, n_q, n_k] in sorted order
    return torch.zeros_like(keep_sorted).scatter(-1, order.indices, keep_sorted)


def block_sparse_attention(
    q: Tensor, k: Tensor, v: Tensor, num_frames: int, num_special: int, cfg: BlockSparseConfig, special: Tensor | None = None
) -> Tensor:
    """Block-sparse attention of every token over the global sequence (see the module docstring).

    Args:
        q, k, v: [B, h, N, d] after the q/k norms and RoPE; N = num_frames * P, each frame's first
            ``num_special`` tokens special.
        special: [N] bool, which tokens are special, for sequences of another layout (merged slots: see
            `sparse_slot_attention`); then ``num_frames`` and ``num_special`` are not read.

    Returns:
        [B, h, N, d].
    """
    B, h, N, d = q.shape
    if special is None:
        S, T = num_frames, num_special
        P = N // S
        if S * P != N or not 0 <= T < P:
            raise ValueError(f"q [B, h, N={N}, d] does not split into {S} frames of {T} special + patch tokens")
        sp_idx, pa_idx = _frame_split(S, T, P, q.device)  # by arithmetic: no host synchronisation
    else:
        sp_idx, pa_idx = special.nonzero().squeeze(1), (~special).nonzero().squeeze(1)
    return _split_attention(q, k, v, sp_idx, pa_idx, cfg)


def _frame_split(num_frames: int, num_special: int, P: int, device: torch.device) -> tuple[Tensor, Tensor]:
    """The positions of the special and the patch tokens of ``num_frames`` frames of ``P`` tokens, by arithmetic."""
    start = torch.arange(num_frames, device=device)[:, None] * P
    special, patches = torch.arange(num_special, device=device), torch.arange(num_special, P, device=device)
    return (start + special).reshape(-1), (start + patches).reshape(-1)


def _impl(cfg: BlockSparseConfig, device: torch.device) -> str:
    return cfg.impl if cfg.impl != "auto" else ("flex" if device.type == "cuda" else "gather")


def sharded_block_sparse_attention(
    q: Tensor, k: Tensor, v: Tensor, shard: Any, layer: int, num_special: int, grid: tuple[int, int], cfg: BlockSparseConfig
) -> Tensor:
    """`block_sparse_attention` for this rank's queries in a sharded forward (q, k, v [B, h, Nr, d] of its
    frames -> [B, h, Nr, d]). Every rank gathers q, k and v (a query block's selection pools all its queries,
    and a block may cross a rank's boundary), but attends only its own special queries and the query blocks
    that hold its own patch queries: the attention is split across the ranks, not repeated on each."""
    B, h, _, d = q.shape
    T, HW = num_special, grid[0] * grid[1]
    P, Sr = T + HW, q.shape[2] // (T + HW)
    own = q.view(B, h, Sr, P, d)
    k, v = shard.gather_kv(k, v, layer)  # [B, h, N, d]
    q = shard.gather_tokens(q.transpose(1, 2), "q", layer).transpose(1, 2)
    S, f0, f1 = q.shape[2] // P, shard.frames.start, shard.frames.stop
    if _impl(cfg, q.device) == "flex":  # one block mask over the whole sequence; this rank keeps its frames' rows
        return block_sparse_attention(q, k, v, S, T, cfg)[:, :, f0 * P : f1 * P]
    sp_idx, pa_idx = _frame_split(S, T, P, q.device)
    special = F.scaled_dot_product_attention(own[:, :, :, :T].reshape(B, h, Sr * T, d), k, v)  # dense
    qb, Lp = cfg.query_block, S * HW
    lo, hi = f0 * HW // qb, -(-f1 * HW // qb)  # the query blocks that hold this rank's patch queries
    qp = q[:, :, pa_idx[lo * qb : min(hi * qb, Lp)]]
    patches = _attend_selected(qp, *_patch_inputs(qp, k, v, sp_idx, pa_idx, cfg), cfg)
    patches = patches[:, :, f0 * HW - lo * qb : f1 * HW - lo * qb]
    return torch.cat([special.view(B, h, Sr, T, d), patches.reshape(B, h, Sr, HW, d)], dim=3).view(B, h, Sr * P, d)


def _split_attention(q: Tensor, k: Tensor, v: Tensor, sp_idx: Tensor, pa_idx: Tensor, cfg: BlockSparseConfig) -> Tensor:
    """`block_sparse_attention` given the positions of the special (``sp_idx``) and patch tokens."""
    qp = q[:, :, pa_idx]  # [B, h, Lp, d]
    if _impl(cfg, q.device) == "flex":
        sel = block_selection(qp, k[:, :, pa_idx], cfg, min_blocks=0 if sp_idx.numel() else 1)
        special = torch.zeros(q.shape[2], dtype=torch.bool, device=q.device).index_fill_(0, sp_idx, True)
        return _flex(q, k, v, special, sel, cfg)
    out = torch.empty_like(q)
    out[:, :, sp_idx] = F.scaled_dot_product_attention(q[:, :, sp_idx], k, v)  # specials: dense
    out[:, :, pa_idx] = _attend_selected(qp, *_patch_inputs(qp, k, v, sp_idx, pa_idx, cfg), cfg)
    return out


def _patch_inputs(
    qp: Tensor, k: Tensor, v: Tensor, sp_idx: Tensor, pa_idx: Tensor, cfg: BlockSparseConfig
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """What `_attend_selected` needs for the patch queries ``qp`` [B, h, Lq, d] (all, or a run of whole
    query blocks): the patch keys and values, the special ones and the selection (called beside it, not
    around it: its host read stays one frame deep under ``torch.compile``)."""
    kp, vp = k[:, :, pa_idx], v[:, :, pa_idx]  # [B, h, Lp, d]
    ks, vs = k[:, :, sp_idx], v[:, :, sp_idx]  # [B, h, specials, d], attended by every query
    sel = block_selection(qp, kp, cfg, min_blocks=0 if sp_idx.numel() else 1)  # [B, h, n_q, n_k]; no specials: >= 1 block
    return kp, vp, ks, vs, sel


def _flex(q: Tensor, k: Tensor, v: Tensor, special: Tensor, sel: Tensor, cfg: BlockSparseConfig) -> Tensor:
    """The same attention through FlexAttention: a token may attend to a key when either is special or the
    key's patch block is selected for the query's patch block."""
    from torch.nn.attention.flex_attention import create_block_mask, flex_attention

    B, h, N, _ = q.shape
    patch_rank = torch.cumsum((~special).long(), 0) - 1  # index among the patch tokens (specials: unused)
    qblk = (patch_rank // cfg.query_block).clamp_min(0)
    kblk = (patch_rank // cfg.key_block).clamp_min(0)

    def allowed(b, hh, qi, kj):
        return special[qi] | special[kj] | sel[b, hh, qblk[qi], kblk[kj]]

    mask = create_block_mask(allowed, B, h, N, N, device=q.device)
    return flex_attention(q, k, v, block_mask=mask)


def _attend_selected(qp: Tensor, kp: Tensor, vp: Tensor, ks: Tensor, vs: Tensor, sel: Tensor, cfg: BlockSparseConfig) -> Tensor:
    """Each query block over its selected key blocks plus the special keys: [B, h, Lq, d] (the patch queries
    ``qp`` [B, h, Lq, d] may be a run of whole query blocks of the patch keys ``kp`` [B, h, Lp, d])."""
    B, h, Lq, d = qp.shape
    Lp = kp.shape[2]
    qb, kb = cfg.query_block, cfg.key_block
    n_q, n_k = sel.shape[-2:]
    M = max(int(sel.sum(-1).max()), 1)  # the most blocks any query block attends to
    blocks = torch.sort((~sel).to(torch.uint8), dim=-1, stable=True).indices[..., :M]  # selected first
    valid = torch.gather(sel, -1, blocks)  # [B, h, n_q, M]
    pad = n_k * kb - Lp
    kpb = F.pad(kp, (0, 0, 0, pad)).view(B, h, n_k, kb, d)
    vpb = F.pad(vp, (0, 0, 0, pad)).view(B, h, n_k, kb, d)
    idx = blocks[..., None, None].expand(B, h, n_q, M, kb, d)
    ksel = torch.gather(kpb[:, :, None].expand(B, h, n_q, n_k, kb, d), 3, idx).reshape(B, h, n_q, M * kb, d)
    vsel = torch.gather(vpb[:, :, None].expand(B, h, n_q, n_k, kb, d), 3, idx).reshape(B, h, n_q, M * kb, d)
    in_seq = (blocks[..., None] * kb + torch.arange(kb, device=qp.device)) < Lp  # [B, h, n_q, M, kb]
    allowed = (valid[..., None] & in_seq).reshape(B, h, n_q, 1, M * kb)
    n_sp = ks.shape[2]
    keys = torch.cat([ksel, ks[:, :, None].expand(B, h, n_q, n_sp, d)], dim=3)
    values = torch.cat([vsel, vs[:, :, None].expand(B, h, n_q, n_sp, d)], dim=3)
    mask = torch.cat([allowed, allowed.new_ones(B, h, n_q, 1, n_sp)], dim=-1)  # [B, h, n_q, 1, M*kb + S*T]
    qblk = F.pad(qp, (0, 0, 0, n_q * qb - Lq)).view(B, h, n_q, qb, d)
    o = F.scaled_dot_product_attention(qblk, keys, values, attn_mask=mask)  # [B, h, n_q, qb, d]
    return o.reshape(B, h, n_q * qb, d)[:, :, :Lq]


def sparse_slot_attention(cfg: BlockSparseConfig, plan: Any, num_special: int, tokens_per_frame: int) -> Any:
    """Block-sparse attention over a merge plan's slots (GA merging composed with block-sparse attention):
    ``fn(q, k, v) -> out``, all [B, h, K, d] slot means; blocks of consecutive slots (in the plan's slot
    order), the slots of special tokens dense; each item over its own kept slots (padding slots: zeros).
    Built where the plan is (outside the block): the kept counts are read to the host once per plan layer."""
    lengths = [int(n) for n in plan.kept_len.tolist()]
    special = [(plan.kept_idx[b, :n] % tokens_per_frame) < num_special for b, n in enumerate(lengths)]
    split = [(m.nonzero().squeeze(1), (~m).nonzero().squeeze(1)) for m in special]  # per item: specials, patches

    def attend(q: Tensor, k: Tensor, v: Tensor) -> Tensor:
        out = torch.zeros_like(q)
        for b, n in enumerate(lengths):
            qb, kb, vb = (t[b : b + 1, :, :n] for t in (q, k, v))
            out[b : b + 1, :, :n] = _split_attention(qb, kb, vb, *split[b], cfg)
        return out

    return attend

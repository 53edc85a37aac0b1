"""HTTM-style head-wise temporal token merging (Wang et al., "HTTM: Head-wise Temporal Token Merging for
Faster VGGT", arXiv 2511.21317, CVPR 2026), training-free, on the engine's plug-in interface (issue 25).

What is taken from the paper's text (the authors released no code, and none is copied):

- **Head-wise**: in each head, the queries and the keys are merged independently, ToMeSD-style. The
  tokens are split into sources and destinations, each source finds its most cosine-similar
  destination, and the ``r`` sources with the highest similarity are averaged into their destinations.
  The values follow the keys' merges. Attention runs per head over the merged queries and keys. Every
  token then takes a copy of its merged query's output, so the unmerge follows the query merges alone.
- **Temporal blocks**: tokens are matched only within merging blocks. A block is a spatial run of
  ``spatial_block`` tokens (``n_s``) at the same positions in ``temporal_frames`` consecutive frames
  (``n_t``), so similar tokens of neighbouring frames fall in one block. The paper's defaults are
  ``n_s = 128`` and ``n_t = 30`` (blocks of 3840).
- **Ratios**: 90% of the queries are merged and 10% are filtered back out as outliers, so 20% remain;
  70% of the keys and values are merged, so 30% remain. Merging runs in every global layer.
- **Adaptive outlier filtering** (queries only): the L2 distance from every query to its merged token
  is measured. The top ``query_outliers`` fraction of tokens by distance, counted across all heads, are
  taken out of their merged tokens and stay alone.
- ToMeSD's split has 25% destinations (``dst_fraction``). There is no size bias on merged keys.

Where the paper is silent, our reading:

- **Which tokens are destinations**: in each block, the destination count is the smaller of
  ``dst_fraction`` of the block and the number of tokens that remain after merging. Below 25%
  remaining, as for the queries at 90%, every source merges. The destinations are spread evenly over
  the block's tokens (frame-major order).
- **Counts**: ``r = round(ratio * tokens)`` per block; the outlier count is ``floor(query_outliers * h *
  patch tokens)`` per scene. Only tokens that were merged with others can be outliers.
- **Small blocks**: a block of a few tokens (a frame's last run of patches, a grid smaller than a block)
  whose kept count ``tokens - r`` rounds to zero keeps one merged token: all its tokens merge into its one
  destination. Every block thus keeps at least one, the more it is asked to merge the fewer it keeps (never
  the whole block back, as leaving it unmerged would), and no merged token is shared by two blocks or by a
  patch and a special token.
- **Compilation**: the outlier count per head is data dependent (a host read, then the merged-token count as a
  size), so under ``torch.compile`` a new input whose largest per-head outlier count differs compiles once more;
  with ``query_outliers=0`` new inputs reuse the graphs.
- **Special tokens** (camera, registers) are never merged.
- **Grid remainders**: each frame's raster patch order is cut into runs of ``n_s`` and the frames into
  groups of ``n_t``. The last run and the last group may be shorter.
- The optional first-frame anchoring of the paper (HTTM*) is not built.

Computation: the matching is per block, in chunks of ``block_chunk`` blocks. Merging, the attention
(``scaled_dot_product_attention`` over per-head merged sequences, padded to the longest head) and the
unmerge are gathers and scatters. This is exact and runs on any device; it is not the authors' CUDA
kernel.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor

from ..validation import is_plain_int
from .attention_method import AttentionMethod, LayerAttention

__all__ = [
    "HTTMConfig",
    "HeadMerge",
    "block_layout",
    "head_wise_merge",
    "filter_outliers",
    "httm_attention",
    "sharded_httm_attention",
]


@dataclass(frozen=True)
class HTTMConfig(AttentionMethod):
    """HTTM-style head-wise temporal merging; the defaults are the paper's headline settings (see the module).

    Attributes:
        spatial_block: ``n_s``, consecutive patch tokens of a frame per merging block.
        temporal_frames: ``n_t``, consecutive frames per merging block.
        query_merge: the fraction of each block's queries merged away (before outlier filtering); a block
            keeps at least one merged query (a block of a few tokens merges into one, see the module).
        query_outliers: the fraction of queries (all heads) taken back out of their merged tokens.
        kv_merge: the fraction of each block's keys (and values) merged away; at least one kept per block.
        dst_fraction: the destinations' share of a block (ToMeSD: 25%), capped by the tokens that remain.
        start_layer: global layers before this one attend densely (the paper: 0, every layer).
        block_chunk: blocks per similarity chunk (memory only, not results).
    """

    spatial_block: int = 128
    temporal_frames: int = 30
    query_merge: float = 0.9
    query_outliers: float = 0.1
    kv_merge: float = 0.7
    dst_fraction: float = 0.25
    start_layer: int = 0
    block_chunk: int = 8

    name: ClassVar[str] = "HTTM"  # how errors name the method

    def __post_init__(self) -> None:
        for name, low in (("spatial_block", 1), ("temporal_frames", 1), ("start_layer", 0), ("block_chunk", 1)):
            v = getattr(self, name)
            if not is_plain_int(v) or v < low:
                raise ValueError(f"HTTMConfig.{name} must be an int >= {low}; got {v!r}")
        for name in ("query_merge", "query_outliers", "kv_merge", "dst_fraction"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v < 1 or (name == "dst_fraction" and v == 0):
                raise ValueError(
                    f"HTTMConfig.{name} must be a number in {'(0, 1)' if name == 'dst_fraction' else '[0, 1)'}; got {v!r}"
                )

    def attention_at(self, layer: int) -> LayerAttention | None:
        return None if layer < self.start_layer else self

    def __call__(self, q: Tensor, k: Tensor, v: Tensor, num_frames: int, num_special: int, grid: tuple[int, int]) -> Tensor:
        return httm_attention(q, k, v, num_frames, num_special, grid, self)

    def sharded_attention(self, attend: LayerAttention) -> Any:
        """Sharded, each rank attends only its tokens' merged queries (`sharded_httm_attention`)."""
        return functools.partial(sharded_httm_attention, cfg=self) if attend is self else None

    def attention_flops(
        self, batch: int, frames: int, num_special: int, grid: tuple[int, int], dim: int, layer: int
    ) -> float | None:
        """Attention over the merged queries and keys, plus the per-block matching of both (cosine
        scores of sources against destinations) and the outliers' distances. Per head: its merged
        queries count ``floor(query_outliers * patches)`` outliers, at most the tokens surely in merged
        queries (each block's merged sources and one destination; only those can be outliers)."""
        if layer < self.start_layer:
            return None
        sizes = block_layout(frames, grid, self).sizes
        kept_q = kept_k = match = merged_q = 0
        for n in sizes:
            for ratio, is_q in ((self.query_merge, True), (self.kv_merge, False)):
                keep, n_dst = _block_counts(n, ratio, self.dst_fraction)
                match += (n - n_dst) * n_dst
                if is_q:
                    kept_q += keep
                    merged_q += n - keep + (n > keep)  # tokens surely in merged queries: the sources, a destination
                else:
                    kept_k += keep
        patches = frames * grid[0] * grid[1]
        Mq = kept_q + min(math.floor(self.query_outliers * patches), merged_q) + frames * num_special
        Mk = kept_k + frames * num_special
        return 4.0 * batch * dim * Mq * Mk + 2.0 * batch * dim * match + 3.0 * batch * dim * patches


def _block_counts(n: int, ratio: float, dst_fraction: float) -> tuple[int, int]:
    """(tokens kept, destinations) of a block of ``n`` tokens merged at ``ratio``: ``n - round(ratio * n)``
    kept, but at least one (a block whose kept count rounds to zero merges into one token, see the module)."""
    keep = max(n - round(ratio * n), 1) if n else 0
    return keep, min(math.ceil(dst_fraction * n), keep)


class BlockLayout(NamedTuple):
    """Where the patch tokens go in the merging blocks: ``patches`` [nblk, n_b] the flat patch index
    (``frame * Hp*Wp + p``) of each block position (-1: padding), ``sizes`` the real tokens of each block
    (host integers: the counts that follow from them need no device synchronisation)."""

    patches: Tensor
    sizes: tuple[int, ...]


def block_layout(num_frames: int, grid: tuple[int, int], cfg: HTTMConfig, device: torch.device | str = "cpu") -> BlockLayout:
    """The temporal merging blocks: runs of ``spatial_block`` raster patches of ``temporal_frames``
    consecutive frames, frame-major inside a block; blocks ordered by frame group, then run."""
    HW = grid[0] * grid[1]
    ns, nt = min(cfg.spatial_block, HW), min(cfg.temporal_frames, num_frames)
    runs, groups = -(-HW // ns), -(-num_frames // nt)
    f = torch.arange(groups * nt, device=device).view(groups, 1, nt, 1)
    p = torch.arange(runs * ns, device=device).view(1, runs, 1, ns)
    valid = (f < num_frames) & (p < HW)
    index = torch.where(valid, f * HW + p, torch.full_like(f * p, -1)).reshape(groups * runs, nt * ns)
    sizes = tuple(min(nt, num_frames - g * nt) * min(ns, HW - r * ns) for g in range(groups) for r in range(runs))
    return BlockLayout(index, sizes)


class HeadMerge(NamedTuple):
    """A head-wise merge of one sequence: ``slot`` [B, h, N] the merged token of every token (special
    tokens last, their own), ``num_slots`` the merged tokens per head (equal in every head and item)."""

    slot: Tensor
    num_slots: int


def head_wise_merge(
    x: Tensor,
    num_frames: int,
    num_special: int,
    grid: tuple[int, int],
    ratio: float,
    cfg: HTTMConfig,
    layout: BlockLayout | None = None,
) -> HeadMerge:
    """ToMeSD-style merging in every head and temporal block (see the module): x [B, h, N, d], q or k
    (``layout``: `block_layout` of this sequence, when the caller has it)."""
    B, h, N, d = x.shape
    T, HW = num_special, grid[0] * grid[1]
    P = T + HW
    layout = layout or block_layout(num_frames, grid, cfg, x.device)
    index, sizes = layout.patches, layout.sizes
    nblk, nb = index.shape
    keeps, dsts = zip(*(_block_counts(n, ratio, cfg.dst_fraction) for n in sizes))
    D, Sr = max(dsts), max(n - d for n, d in zip(sizes, dsts))  # host counts: no synchronisation
    keep, n_dst = torch.tensor(keeps, device=x.device), torch.tensor(dsts, device=x.device)
    n = torch.tensor(sizes, device=x.device)[:, None]
    valid = index >= 0
    rank = torch.cumsum(valid.long(), 1) - 1  # rank among the block's real tokens
    is_dst = valid & ((rank * n_dst[:, None]) % n.clamp_min(1) < n_dst[:, None])  # n_dst evenly spread tokens
    is_src = valid & ~is_dst
    dst_pos = torch.sort((~is_dst).to(torch.uint8), dim=1, stable=True).indices[:, :D]  # [nblk, D] block positions
    src_pos = torch.sort((~is_src).to(torch.uint8), dim=1, stable=True).indices[:, :Sr]
    # a block with fewer destinations repeats its first one (the same position, whichever index wins)
    dst_pos = torch.where(torch.gather(is_dst, 1, dst_pos), dst_pos, dst_pos[:, :1])
    src_ok = torch.gather(is_src, 1, src_pos)
    patch = x.view(B, h, num_frames, P, d)[:, :, :, T:].reshape(B, h, num_frames * HW, d)
    xn = F.normalize(patch.float(), dim=-1)
    best = torch.empty(B, h, nblk, Sr, dtype=torch.long, device=x.device)  # each source's destination (index into D)
    score = torch.empty(B, h, nblk, Sr, device=x.device)
    for a in range(0, nblk, cfg.block_chunk):
        b = min(a + cfg.block_chunk, nblk)
        take = lambda pos: xn[:, :, index[a:b].gather(1, pos[a:b]).clamp_min(0)]  # noqa: E731  [B, h, c, *, d]
        sim = take(src_pos) @ take(dst_pos).transpose(-1, -2)  # [B, h, c, Sr, D]
        s, best[:, :, a:b] = sim.max(-1)
        score[:, :, a:b] = s.masked_fill(~src_ok[a:b], float("-inf"))
    r = n - keep[:, None]  # [nblk, 1] sources merged per block
    order = torch.sort(score, dim=-1, descending=True, stable=True).indices
    merged = torch.zeros_like(src_ok.expand(B, h, nblk, Sr)).scatter(
        -1, order, torch.arange(Sr, device=x.device).expand_as(order) < r
    )
    # destinations and unmerged sources own a merged token (src_pos pads with non-source positions: False there)
    merged_at = torch.zeros(B, h, nblk, nb, dtype=torch.bool, device=x.device).scatter(
        -1, src_pos.expand(B, h, nblk, Sr), merged & src_ok
    )
    owner = valid & ~merged_at
    in_block = torch.cumsum(owner.long(), -1) - 1  # [B, h, nblk, nb]
    offset = torch.cumsum(keep, 0) - keep  # [nblk] first merged token of each block
    slot_at = in_block + offset[:, None]
    src_dst = torch.gather(dst_pos.expand(B, h, nblk, D), -1, best)  # [B, h, nblk, Sr] block position of the destination
    src_slot = torch.gather(slot_at, -1, src_dst)
    slot_at = slot_at.scatter(
        -1,
        src_pos.expand(B, h, nblk, Sr),
        torch.where(merged, src_slot, torch.gather(slot_at, -1, src_pos.expand(B, h, nblk, Sr))),
    )
    num_patch_slots = sum(keeps)
    L = num_frames * HW
    to = torch.where(valid, index, L).reshape(1, 1, -1).expand(B, h, -1)  # block positions -> patch index (padding: L)
    patch_slot = slot_at.new_empty(B, h, L + 1).scatter_(-1, to, slot_at.reshape(B, h, -1))[..., :L]
    special = num_patch_slots + torch.arange(num_frames * T, device=x.device).view(num_frames, T)
    slot = torch.cat([special.expand(B, h, num_frames, T), patch_slot.view(B, h, num_frames, HW)], dim=-1)
    return HeadMerge(slot.reshape(B, h, N), num_patch_slots + num_frames * T)


def _means(x: Tensor, slot: Tensor, num_slots: int) -> Tensor:
    """[B, h, N, d] -> [B, h, num_slots, d]: the mean of every merged token's members (empty: zeros)."""
    B, h, N, d = x.shape
    sums = torch.zeros(B, h, num_slots, d, dtype=torch.float32, device=x.device)
    sums.scatter_add_(2, slot[..., None].expand(B, h, N, d), x.float())
    size = torch.zeros(B, h, num_slots, device=x.device).scatter_add_(2, slot, torch.ones_like(slot, dtype=torch.float32))
    return sums / size.clamp_min(1)[..., None]


def filter_outliers(q: Tensor, merge: HeadMerge, num_frames: int, grid: tuple[int, int], fraction: float) -> HeadMerge:
    """Take the queries farthest (L2) from their merged tokens, the top ``fraction`` of each scene's patch
    queries over all heads, out of their merged tokens: each becomes a merged token of its own, numbered
    after the others in token order per head (heads with fewer outliers: empty merged tokens at the end)."""
    B, h, N, d = q.shape
    slot, M = merge
    n_out = math.floor(fraction * h * num_frames * grid[0] * grid[1])
    if n_out == 0:
        return merge
    size = torch.zeros(B, h, M, device=q.device).scatter_add_(2, slot, torch.ones_like(slot, dtype=torch.float32))
    dev = (q.float() - torch.gather(_means(q, slot, M), 2, slot[..., None].expand(B, h, N, d))).norm(dim=-1)
    dev = dev.masked_fill(torch.gather(size, 2, slot) < 2, -1.0)  # tokens alone are never outliers
    order = torch.sort(dev.reshape(B, h * N), dim=-1, descending=True, stable=True).indices[:, :n_out]
    out = torch.zeros(B, h * N, dtype=torch.bool, device=q.device).scatter(1, order, True)
    out = (out & (dev.reshape(B, h * N) >= 0)).view(B, h, N)
    rank = torch.cumsum(out.long(), -1) - 1
    extra = int(out.sum(-1).max())
    return HeadMerge(torch.where(out, M + rank, slot), M + extra)


def httm_attention(
    q: Tensor, k: Tensor, v: Tensor, num_frames: int, num_special: int, grid: tuple[int, int], cfg: HTTMConfig
) -> Tensor:
    """Head-wise merged attention (see the module): q, k, v [B, h, N, d] -> [B, h, N, d]."""
    B, h, N, d = q.shape
    mq, mk = _merges(q, k, num_frames, num_special, grid, cfg)
    mq = filter_outliers(q, mq, num_frames, grid, cfg.query_outliers)  # (its count is a graph break: kept shallow)
    o = F.scaled_dot_product_attention(*_merged(q, k, v, mq, mk))  # [B, h, Mq, d]
    return torch.gather(o, 2, mq.slot[..., None].expand(B, h, N, d))


def _merges(
    q: Tensor, k: Tensor, num_frames: int, num_special: int, grid: tuple[int, int], cfg: HTTMConfig
) -> tuple[HeadMerge, HeadMerge]:
    """The head-wise merges of the queries (before outlier filtering) and of the keys."""
    if num_frames * (num_special + grid[0] * grid[1]) != q.shape[2]:
        raise ValueError(
            f"q [B, h, N={q.shape[2]}, d] does not split into {num_frames} frames of {num_special} special + "
            f"{grid[0]}x{grid[1]} patch tokens"
        )
    layout = block_layout(num_frames, grid, cfg, q.device)  # one for the queries' and the keys' merges
    mq = head_wise_merge(q, num_frames, num_special, grid, cfg.query_merge, cfg, layout)
    return mq, head_wise_merge(k, num_frames, num_special, grid, cfg.kv_merge, cfg, layout)


def _merged(q: Tensor, k: Tensor, v: Tensor, mq: HeadMerge, mk: HeadMerge) -> tuple[Tensor, Tensor, Tensor]:
    """The merged queries, keys and values [B, h, M*, d] (means of their members)."""
    return _means(q, *mq).to(q.dtype), _means(k, *mk).to(k.dtype), _means(v, *mk).to(v.dtype)


def sharded_httm_attention(
    q: Tensor, k: Tensor, v: Tensor, shard: Any, layer: int, num_special: int, grid: tuple[int, int], cfg: HTTMConfig
) -> Tensor:
    """`httm_attention` for this rank's queries in a sharded forward (q, k, v [B, h, Nr, d] of its frames
    -> [B, h, Nr, d]). Every rank gathers q, k and v and merges them whole (its merging blocks span 30 frames
    and its outliers are ranked over the scene), but attends only the merged queries its own tokens use:
    the attention, HTTM's cost at scale, is split across the ranks."""
    B, h, Nr, d = q.shape
    P = num_special + grid[0] * grid[1]
    k, v = shard.gather_kv(k, v, layer)  # [B, h, N, d]
    q = shard.gather_tokens(q.transpose(1, 2), "q", layer).transpose(1, 2)
    S = q.shape[2] // P
    mq, mk = _merges(q, k, S, num_special, grid, cfg)
    mq = filter_outliers(q, mq, S, grid, cfg.query_outliers)
    qm, km, vm = _merged(q, k, v, mq, mk)
    mine = mq.slot[:, :, shard.frames.start * P : shard.frames.stop * P]  # [B, h, Nr] their merged queries
    used = torch.zeros(B, h, mq.num_slots, dtype=torch.bool, device=q.device).scatter_(-1, mine, True)
    n = int(used.sum(-1).max())  # the most merged queries a head of this rank attends (a host read)
    take = torch.sort((~used).to(torch.uint8), dim=-1, stable=True).indices[..., :n]  # [B, h, n], used first
    o = F.scaled_dot_product_attention(torch.gather(qm, 2, take[..., None].expand(B, h, n, d)), km, vm)
    rows = torch.arange(n, device=q.device).expand(B, h, n)
    column = torch.zeros(B, h, mq.num_slots, dtype=torch.long, device=q.device).scatter_(-1, take, rows)  # -> row of o
    return torch.gather(o, 2, torch.gather(column, -1, mine)[..., None].expand(B, h, Nr, d))

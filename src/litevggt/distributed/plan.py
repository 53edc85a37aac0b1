"""Frame shards and the sharded merge plan: the single-process plan, split over ranks by frames.

Frames are split into contiguous shards in rank order (:func:`shard_counts`: the first ``S % R``
ranks get one frame more), so frame 0 is on rank 0 and token positions ``[s0*P, s1*P)`` of every
scene live on the rank holding frames ``[s0, s1)``.

**The plan equals the single-process plan.** The GA map is per frame, so each rank computes it on
its own frames; the scores are then all-gathered (4 bytes per patch, once per forward) and every
rank builds the *whole* :class:`~litevggt.merge.plan.Partition` with the very function a single
process uses (:func:`~litevggt.merge.plan.build_partition`; naive's random anchors draw the same
stream from the same seeded generator). That is O(N) integer work per rank, negligible next to a
global layer, and makes protection, anchors, slot numbering and padding identical by construction.
Matching is split: each rank scores its own sources against *all* absorbers, whose normalised
metric rows are all-gathered (O(A*C), A = absorbers ~ K); absorbers are concatenated in rank
order, which is the single process's slot order, so the first maximum (ties to the lowest slot)
is the same one. Random matching draws the single process's [B, M] uniforms and reads its columns.

**Slot layout.** Rank r owns the slots of the kept tokens in its frames: the single-process slots
``[off_r(b), off_r(b) + K_r(b))`` of item b. It stores them as a block of ``K_r = max_b K_r(b)``
rows (padding rows of items with fewer kept tokens have size 0 and are masked), so the sharded
("SP") slot of single-process slot g of item b is ``sum_{r'<r} K_r' + g - off_r(b)``; without
padding (``protection="anchors_first"``, the default) the two numberings coincide.

**Per merged layer** (:func:`litevggt.distributed.forward`): each rank sums q, k, v of its tokens
into its own slot block plus the rows of *remote* slots its sources chose (the set X_r, fixed per
plan); the partial sums of X_r go to their owners (all-to-all, O(|X_r|*3C)); each owner divides by
the slot sizes, all-gathers the merged k and v of all K slots (O(K*C)), attends for its own slots'
queries (attention split by slots: K/R queries per rank), projects, and sends the output rows of X_r
back (all-to-all, O(|X_r|*C)); each rank unmerges its own tokens.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch
import torch.nn.functional as F

from ..merge.config import MergeConfig
from ..merge.plan import Partition, TokenRole, match_chunk_size
from .comm import Comm


def shard_counts(num_frames: int, world_size: int) -> tuple[int, ...]:
    """Frames per rank: contiguous shards in rank order, the first ``S % R`` ranks one frame more."""
    if not (isinstance(num_frames, int) and isinstance(world_size, int)) or world_size < 1 or num_frames < 0:
        raise ValueError(f"need num_frames >= 0 and world_size >= 1; got {num_frames!r}, {world_size!r}")
    base, extra = divmod(num_frames, world_size)
    return tuple(base + (r < extra) for r in range(world_size))


def frame_range(num_frames: int, rank: int, world_size: int) -> tuple[int, int]:
    """(start, stop) of the frames rank ``rank`` holds among ``num_frames`` (see :func:`shard_counts`)."""
    if not 0 <= rank < world_size:
        raise ValueError(f"rank must be in [0, world_size={world_size}); got {rank!r}")
    counts = shard_counts(num_frames, world_size)
    start = sum(counts[:rank])
    return start, start + counts[rank]


@dataclass(frozen=True)
class FrameShard:
    """The frames of one rank within a scene of ``sum(counts)`` frames.

    Attributes:
        rank, world_size: this process in its group.
        counts: frames per rank, in rank order (every entry >= 1).
    """

    rank: int
    world_size: int
    counts: tuple[int, ...]

    @property
    def num_frames(self) -> int:
        return sum(self.counts)

    @property
    def starts(self) -> tuple[int, ...]:
        """R + 1 frame boundaries."""
        out = [0]
        for c in self.counts:
            out.append(out[-1] + c)
        return tuple(out)

    @property
    def start(self) -> int:
        return self.starts[self.rank]

    @property
    def stop(self) -> int:
        return self.starts[self.rank + 1]

    @property
    def local_frames(self) -> int:
        return self.counts[self.rank]


@dataclass(frozen=True, eq=False)
class ShardPlan:
    """One rank's part of a merge plan (see the module docstring for the layout).

    Attributes:
        partition: the whole scene's partition (every rank holds the same).
        local_slot: [B, Nr] long, the SP slot of every local token (its own for kept tokens, its
            absorber's for sources).
        slot_counts: rows of each rank's slot block (``K_r``); ``K_sp = sum(slot_counts)``.
        sizes: [B, K_sp] long, tokens per SP slot over all ranks (0: padding).
        global_slot: [B, K_sp] long, the single-process slot of every SP slot (-1: padding).
        row_of_token: [B*Nr] long, the row of each local token in ``[own block (B*K_me rows) | remote rows]``.
        send_counts: remote rows per owner rank (owner-major order of the remote rows).
        recv_counts: rows of this rank's slots that every rank sends.
        recv_rows: [sum(recv_counts)] long, own-block row of each received row.
        bias: [B, 1, 1, K_sp] float32 additive key bias (log size and/or -inf on padding), or None.
    """

    partition: Partition
    local_slot: torch.Tensor
    slot_counts: tuple[int, ...]
    sizes: torch.Tensor
    global_slot: torch.Tensor
    row_of_token: torch.Tensor
    send_counts: tuple[int, ...]
    recv_counts: tuple[int, ...]
    recv_rows: torch.Tensor
    bias: torch.Tensor | None
    rank: int

    @property
    def num_slots(self) -> int:
        """K of the single-process plan."""
        return self.partition.num_slots

    @property
    def own_slots(self) -> int:
        return self.slot_counts[self.rank]

    @property
    def slot_offset(self) -> int:
        return sum(self.slot_counts[:self.rank])

    @property
    def num_remote(self) -> int:
        return sum(self.send_counts)

    def local_assign(self) -> torch.Tensor:
        """[B, Nr] the single-process slot of every local token: the rank's columns of ``MergePlan.assign``."""
        return self.global_slot.gather(1, self.local_slot)


def build_shard_plan(part: Partition, metric: torch.Tensor, shard: FrameShard, cfg: MergeConfig,
                     generator: torch.Generator | None, comm: Comm, layer: int) -> ShardPlan:
    """Match this rank's sources against all absorbers and lay out the slots (a collective).

    Args:
        part: the whole scene's partition (the same on every rank).
        metric: [B, Nr, C] this rank's block inputs after norm1 (the single process's metric).
        shard: this rank's frames.
        cfg: the merge configuration (matching, frame_window, match_chunk_size, size_weighted).
        generator: the forward's generator (random matching), consumed as a single process does.
        comm: the collectives (logged under ``layer``).
    """
    B, K = part.batch_size, part.num_slots
    S, P = part.num_frames, part.tokens_per_frame
    R, me = shard.world_size, shard.rank
    starts = shard.starts
    n0, n1 = starts[me] * P, starts[me + 1] * P
    Nr, C = n1 - n0, metric.shape[-1]
    if metric.shape[:2] != (B, Nr):
        raise ValueError(f"metric must be [B={B}, Nr={Nr}, C]; got {tuple(metric.shape)}")
    dev = part.role.device
    src = int(TokenRole.SOURCE)
    ar = torch.arange

    # ---- the slot layout, from the partition alone (no communication)
    frame_rank = torch.repeat_interleave(ar(R, device=dev), torch.tensor(shard.counts, device=dev))  # [S]
    kept = part.role != src  # [B, N]
    per_frame = kept.view(B, S, P).sum(2)  # [B, S]
    per_rank = torch.zeros(B, R, dtype=torch.long, device=dev).index_add_(1, frame_rank, per_frame)  # [B, R]
    slot_counts = tuple(int(v) for v in per_rank.max(0).values.tolist())
    rank_off = torch.tensor([0, *torch.tensor(slot_counts).cumsum(0).tolist()], device=dev)  # [R+1]
    K_sp = int(rank_off[-1])
    item_off = per_rank.cumsum(1) - per_rank  # [B, R], first single-process slot of each rank
    owner = frame_rank[part.kept_idx // P]  # [B, K]
    sp_of_slot = rank_off[owner] + ar(K, device=dev) - item_off.gather(1, owner)  # [B, K]
    sp_of_slot = torch.where(part.kept_mask, sp_of_slot, K_sp)  # padding -> a dump column
    global_slot = torch.full((B, K_sp + 1), -1, dtype=torch.long, device=dev)
    global_slot.scatter_(1, sp_of_slot, ar(K, device=dev).expand(B, K).contiguous())
    global_slot = global_slot[:, :K_sp].contiguous()  # [B, K_sp]

    # ---- the absorbers, in slot order (= position order = rank order), as the single process lists them
    n_abs = part.is_absorber.sum(1)  # [B]
    A = part.max_absorbers if part.uniform else int(n_abs.max())
    abs_slots = torch.sort((~part.is_absorber).to(torch.uint8), dim=1, stable=True).indices[:, :A]  # [B, A]
    abs_sp = sp_of_slot.gather(1, abs_slots)  # [B, A]
    abs_pos = part.kept_idx.gather(1, abs_slots)  # [B, A]
    abs_valid = part.is_absorber.gather(1, abs_slots)  # [B, A]
    abs_owner = frame_rank[abs_pos // P]  # [B, A]
    abs_rank = torch.zeros(B, R, dtype=torch.long, device=dev).scatter_add_(1, abs_owner, abs_valid.long())  # [B, R]
    abs_start = abs_rank.cumsum(1) - abs_rank  # [B, R]
    A_max = [int(v) for v in abs_rank.max(0).values.tolist()]

    # ---- this rank's sources
    role_l = part.role[:, n0:n1]  # [B, Nr]
    is_src = role_l == src
    src_len = is_src.sum(1)  # [B]
    M_l = int(src_len.max()) if Nr else 0
    src_idx = torch.argsort((~is_src).to(torch.int8), dim=1, stable=True)[:, :M_l].contiguous()  # [B, M_l] local
    src_mask = ar(M_l, device=dev) < src_len[:, None]  # [B, M_l]

    if cfg.matching == "random":  # the single process's draw over all its sources, read at this rank's columns
        g = generator if generator is not None else torch.Generator().manual_seed(cfg.seed)
        M = part.src_idx.shape[1]
        u = torch.rand(B, M, generator=g).to(dev)  # [B, M]
        best_all = (u * n_abs[:, None]).long().clamp_max(n_abs[:, None] - 1)  # [B, M] index into abs_slots
        before = (part.role[:, :n0] == src).sum(1)  # [B] sources of earlier ranks
        cols = (before[:, None] + ar(M_l, device=dev)).clamp_max(max(M - 1, 0))  # [B, M_l]
        best_sp = abs_sp.gather(1, best_all.gather(1, cols)) if M_l else src_idx
    else:
        # gather the absorbers' normalised metric: rank blocks of A_max[r] rows, [A_max, B, C] each
        j = ar(A_max[me], device=dev)
        mine = (abs_start[:, me:me + 1] + j).clamp_max(max(A - 1, 0))  # [B, A_me]
        pos_l = (abs_pos.gather(1, mine) - n0).clamp(0, max(Nr - 1, 0))  # [B, A_me]
        rows = F.normalize(metric.gather(1, pos_l[..., None].expand(B, A_max[me], C)), dim=-1)  # [B, A_me, C]
        blocks = comm.gather_padded(rows.transpose(0, 1), max(A_max), layer, "plan_absorbers")
        abs_feat = torch.cat([b[:a] for b, a in zip(blocks, A_max)], dim=0).permute(1, 2, 0)  # [B, C, A_sp]
        col_r = torch.repeat_interleave(ar(R, device=dev), torch.tensor(A_max, device=dev))  # [A_sp]
        col_j = torch.cat([ar(a, device=dev) for a in A_max])  # [A_sp]
        col_valid = col_j[None] < abs_rank[:, col_r]  # [B, A_sp]
        col_src = (abs_start[:, col_r] + col_j[None]).clamp_max(max(A - 1, 0))  # [B, A_sp] index into abs_slots
        col_sp = abs_sp.gather(1, col_src)  # [B, A_sp]
        col_frame = abs_pos.gather(1, col_src) // P  # [B, A_sp]
        need_mask = cfg.frame_window is not None or not bool(col_valid.all())
        first = (col_frame == 0)[:, None, :]  # [B, 1, A_sp]
        best_sp = torch.empty(B, M_l, dtype=torch.long, device=dev)
        chunk = match_chunk_size(cfg, B, A)
        for a in range(0, M_l, chunk):
            idx = src_idx[:, a:a + chunk]  # [B, c]
            c = idx.shape[1]
            feats = F.normalize(metric.gather(1, idx[..., None].expand(B, c, C)), dim=-1)  # [B, c, C]
            sim = torch.bmm(feats, abs_feat)  # [B, c, A_sp]
            if need_mask:
                allowed = col_valid[:, None, :]
                if cfg.frame_window is not None:
                    near = (((idx + n0) // P)[:, :, None] - col_frame[:, None, :]).abs() <= cfg.frame_window
                    allowed = allowed & (near | first)
                sim = sim.masked_fill(~allowed, -math.inf)
            best_sp[:, a:a + c] = col_sp.gather(1, sim.max(dim=-1).indices)  # first maximum = lowest slot

    own_sp = sp_of_slot.gather(1, part.slot_of[:, n0:n1].clamp_min(0))  # [B, Nr] (meaningful for kept)
    values = torch.where(src_mask, best_sp, own_sp.gather(1, src_idx))  # [B, M_l]
    local_slot = own_sp.scatter(1, src_idx, values)  # [B, Nr]

    # ---- slot sizes over all ranks (per plan)
    flat = (local_slot + ar(B, device=dev)[:, None] * K_sp).reshape(-1)  # [B*Nr]
    sizes = torch.bincount(flat, minlength=B * K_sp)
    sizes = comm.all_reduce_sum(sizes, layer, "plan_sizes").view(B, K_sp)  # [B, K_sp]

    # ---- remote slots (X_r) and the row table
    lo, K_me = int(rank_off[me]), slot_counts[me]
    is_own = (local_slot >= lo) & (local_slot < lo + K_me)  # [B, Nr]
    tok_owner = torch.searchsorted(rank_off[1:], local_slot, right=True)  # [B, Nr]
    key = tok_owner * (B * K_sp) + flat.view(B, Nr)  # owner-major, then item, then slot
    remote_keys = torch.unique(key[~is_own])  # sorted
    rem_owner = remote_keys // (B * K_sp)
    rem_flat = remote_keys % (B * K_sp)
    rem_b, rem_sp = rem_flat // K_sp, rem_flat % K_sp
    send_counts = tuple(int(v) for v in torch.bincount(rem_owner, minlength=R).tolist())
    own_row = ar(B, device=dev)[:, None] * K_me + (local_slot - lo)  # [B, Nr]
    rem_row = B * K_me + torch.searchsorted(remote_keys, key)  # [B, Nr]
    row_of_token = torch.where(is_own, own_row, rem_row).reshape(-1)  # [B*Nr]
    counts_t = torch.tensor(slot_counts, device=dev)
    ids = rem_b * counts_t[rem_owner] + (rem_sp - rank_off[rem_owner])  # row in the owner's block
    recv_counts = tuple(comm.exchange_counts(send_counts, dev))
    recv_rows = comm.exchange_rows(ids, send_counts, recv_counts, layer, "plan_ids")

    bias = None
    padded = bool((sizes == 0).any())
    if cfg.size_weighted:
        bias = sizes.to(torch.float32).log().view(B, 1, 1, K_sp)  # -inf on padding
    elif padded:
        zero = torch.zeros((), dtype=torch.float32, device=dev)
        bias = torch.where(sizes > 0, zero, -math.inf).view(B, 1, 1, K_sp)
    return ShardPlan(partition=part, local_slot=local_slot, slot_counts=slot_counts, sizes=sizes,
                     global_slot=global_slot, row_of_token=row_of_token, send_counts=send_counts,
                     recv_counts=recv_counts, recv_rows=recv_rows, bias=bias, rank=me)


def gather_frames_dim(t: torch.Tensor, counts: Sequence[int], comm: Comm, layer: int | None, purpose: str,
                      dim: int = 1) -> torch.Tensor:
    """All-gather ``t`` along its frame dimension ``dim`` (counts[r] frames per rank), in rank order."""
    moved = t.movedim(dim, 0)  # [Sr, ...]
    full = comm.gather_rows(moved, counts, layer, purpose)  # [S, ...]
    return full.movedim(0, dim)

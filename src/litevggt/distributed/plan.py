"""Frame shards and where a merge plan's slots live when the frames are split over ranks.

Frames are split into contiguous shards in rank order (`shard_counts`: the first ``S % R``
ranks get one frame more), so frame 0 is on rank 0 and token positions ``[s0*P, s1*P)`` of every
scene live on the rank holding frames ``[s0, s1)``.

**The plan is the single-process plan.** The plans of a sharded forward are built by the one plan
pipeline, `ForwardPlans`, handed a communicator: the GA map is per
frame, so each rank computes it on its own frames and the scores are all-gathered (once per
forward); at plan layers the normalised metric is all-gathered (``N C`` elements) and every rank
builds the whole plan with the single process's functions and generator stream, for every method
(official plans included). That is O(N) integer work per rank and makes protection, anchors, slot
numbering, padding and ties identical by construction.

**Slot layout** (`shard_layout`). Rank r owns the slots whose kept token is in its frames.
Per merged layer (`litevggt.merge.attention.attend_merged`) each rank sums q, k, v of its
tokens into its owned slots plus the rows of *remote* slots its tokens feed (fixed per plan); the
partial sums of those go to their owners (all-to-all, O(remote*3C)); each owner divides by the slot
sizes and all-gathers the merged k and v of all K slots (O(K*C)), attends for its owned slots'
queries (attention split by slots), projects, and sends the output rows of remote slots back
(all-to-all, O(remote*C)); each rank unmerges its own tokens.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch

from ..merge.attention import SlotLayout
from ..merge.plan import MergePlan
from .comm import Comm


def shard_counts(num_frames: int, world_size: int) -> tuple[int, ...]:
    """Frames per rank: contiguous shards in rank order, the first ``S % R`` ranks one frame more."""
    if not (isinstance(num_frames, int) and isinstance(world_size, int)) or world_size < 1 or num_frames < 0:
        raise ValueError(f"need num_frames >= 0 and world_size >= 1; got {num_frames!r}, {world_size!r}")
    base, extra = divmod(num_frames, world_size)
    return tuple(base + (r < extra) for r in range(world_size))


def frame_range(num_frames: int, rank: int, world_size: int) -> tuple[int, int]:
    """(start, stop) of the frames rank ``rank`` holds among ``num_frames`` (see `shard_counts`)."""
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


def shard_layout(plan: MergePlan, shard: FrameShard, tokens_per_frame: int) -> SlotLayout:
    """Where the slots of the whole-scene ``plan`` live for this rank's tokens (no communication: every
    rank holds the same plan and derives every rank's layout alike).

    Slot ``g`` of item ``b`` is owned by the rank holding its kept token (``plan.kept_idx``; padding slots
    too). A rank's rows are its owned slots in flat-slot order, then the remote slots its tokens feed
    (primary and extra references), grouped by owner rank and sorted: the order in which the owner
    receives them, since the owner derives the same lists.

    Args:
        plan: the single-process plan of the scene.
        shard: this rank's frames.
        tokens_per_frame: P.
    """
    B, N = plan.assign.shape
    K = plan.num_slots
    P, R, me = tokens_per_frame, shard.world_size, shard.rank
    dev = plan.assign.device
    ar = torch.arange
    frame_rank = torch.repeat_interleave(ar(R, device=dev), torch.tensor(shard.counts, device=dev))  # [S]
    token_rank = frame_rank.repeat_interleave(P)  # [N]
    slot_rank = token_rank[plan.kept_idx].reshape(-1)  # [B*K] owner of every flat slot
    ref_tok, ref_slot = ar(B * N, device=dev), plan.flat_assign  # (flat token, flat slot) references
    if plan.extra_pos is not None and plan.extra_slot is not None:
        ref_tok, ref_slot = torch.cat([ref_tok, plan.extra_pos]), torch.cat([ref_slot, plan.extra_slot])
    ref_rank = token_rank[ref_tok % N]
    ref_owner = slot_rank[ref_slot]
    remote = ref_rank != ref_owner
    # every (source rank, owner rank, slot) that crosses ranks, once, sorted: source-major, owner, slot
    key = torch.unique((ref_rank[remote] * R + ref_owner[remote]) * (B * K) + ref_slot[remote])
    pair, slot = key // (B * K), key % (B * K)
    src_rank, own_rank = pair // R, pair % R
    mine = src_rank == me
    own_slots = (slot_rank == me).nonzero().squeeze(1)  # [Ko] sorted flat slots
    Ko = int(own_slots.shape[0])
    remote_slots = slot[mine]  # grouped by owner, sorted within
    row_of_slot = torch.full((B * K,), -1, dtype=torch.long, device=dev)
    row_of_slot[own_slots] = ar(Ko, device=dev)
    row_of_slot[remote_slots] = Ko + ar(remote_slots.shape[0], device=dev)
    n0, n1 = shard.start * P, shard.stop * P
    Nl = n1 - n0
    local = (ar(B, device=dev)[:, None] * N + n0 + ar(Nl, device=dev)).reshape(-1)  # [B*Nl] flat tokens held
    row_of_token = row_of_slot[plan.flat_assign[local]]
    extra_token = extra_row = None
    if plan.extra_pos is not None and plan.extra_slot is not None:
        held = token_rank[plan.extra_pos % N] == me
        pos = plan.extra_pos[held]
        extra_token = (pos // N) * Nl + (pos % N - n0)
        extra_row = row_of_slot[plan.extra_slot[held]]
    to_me = own_rank == me
    recv_rows = row_of_slot[slot[to_me]]  # source-major: the order every source sends its rows to this rank
    send_counts = tuple(int(v) for v in torch.bincount(own_rank[mine], minlength=R).tolist())
    recv_counts = tuple(int(v) for v in torch.bincount(src_rank[to_me], minlength=R).tolist())
    gather_counts = tuple(int(v) for v in torch.bincount(slot_rank, minlength=R).tolist())
    gathered_slots = torch.argsort(slot_rank, stable=True)  # [B*K] every rank's owned slots, rank order
    item = own_slots // K  # queries per item, padded to the largest count
    per_item = torch.bincount(item, minlength=B)
    Kq = max(int(per_item.max()), 1)
    first = per_item.cumsum(0) - per_item  # [B] first own row of each item
    j = ar(Kq, device=dev)
    query_valid = j[None] < per_item[:, None]  # [B, Kq]
    query_rows = torch.where(query_valid, first[:, None] + j[None], 0).clamp_max(max(Ko - 1, 0))
    return SlotLayout(
        row_of_token,
        extra_token,
        extra_row,
        own_slots,
        int(remote_slots.shape[0]),
        send_counts,
        recv_counts,
        recv_rows,
        gather_counts,
        gathered_slots,
        query_rows,
        query_valid,
    )


def gather_frames_dim(
    t: torch.Tensor, counts: Sequence[int], comm: Comm, layer: int | None, purpose: str, dim: int = 1
) -> torch.Tensor:
    """All-gather ``t`` along its frame dimension ``dim`` (counts[r] frames per rank), in rank order."""
    moved = t.movedim(dim, 0)  # [Sr, ...]
    full = comm.gather_rows(moved, counts, layer, purpose)  # [S, ...]
    return full.movedim(0, dim)

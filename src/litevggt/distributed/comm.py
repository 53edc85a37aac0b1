"""Collectives of the sequence-parallel forward, with a byte count per global layer.

Every collective here moves rows along dimension 0 of a contiguous tensor, where the row count may
differ between ranks (shards of S frames over R ranks need not be equal): blocks are padded to the
largest count, exchanged, then trimmed. The `CommLog` records, per global layer and purpose,
the payload a rank *receives* under the bandwidth-optimal algorithm of the collective (all-gather:
the other ranks' blocks, ``(R-1) * block``; all-to-all: the rows
addressed to it), which is also what it sends. That is the figure the cost model predicts
(`litevggt.costs`); NCCL and gloo ring algorithms reach it, naive ones send more.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import torch
import torch.distributed as dist
from torch import Tensor


@dataclass
class CommLog:
    """Bytes received per rank in one forward, by global layer and purpose.

    Attributes:
        layers: global layer -> {purpose: bytes}; purposes: ``"kv"`` (keys and values of all
            tokens, merging off), ``"merge_partials"`` (slot sums of sources whose slot lives on
            another rank), ``"merged_kv"`` (the K merged keys and values), ``"merged_out"`` (the
            attention output of remote slots, for unmerge); plan layers add ``"plan_metric"``
            (every token's normalised metric: each rank builds the whole plan).
        other: bytes outside the global layers (``"scores"``: the GA map, once per forward;
            ``"camera_tokens"``; ``"meta"``).
    """

    layers: dict[int, dict[str, int]] = field(default_factory=dict)
    other: dict[str, int] = field(default_factory=dict)

    def add(self, layer: int | None, purpose: str, nbytes: int) -> None:
        table = self.other if layer is None else self.layers.setdefault(layer, {})
        table[purpose] = table.get(purpose, 0) + int(nbytes)

    def layer_bytes(self, layer: int) -> int:
        return sum(self.layers.get(layer, {}).values())

    @property
    def total_bytes(self) -> int:
        return sum(sum(t.values()) for t in self.layers.values()) + sum(self.other.values())

    def to_dict(self) -> dict[str, object]:
        return {"layers": {int(k): dict(v) for k, v in sorted(self.layers.items())}, "other": dict(self.other),
                "total_bytes": self.total_bytes}


class Comm:
    """The collectives of one forward over ``group`` (None: the default group), logged in ``log``."""

    def __init__(self, group: dist.ProcessGroup | None, log: CommLog | None = None) -> None:
        self.group = group
        self.rank = dist.get_rank(group)
        self.world = dist.get_world_size(group)
        self.log = CommLog() if log is None else log

    # ------------------------------------------------------------------ all-gather of rows
    def gather_rows(self, t: Tensor, counts: Sequence[int], layer: int | None, purpose: str) -> Tensor:
        """Concatenate every rank's ``t`` [counts[r], ...] along dim 0, in rank order: [sum(counts), ...]."""
        if t.shape[0] != counts[self.rank]:
            raise RuntimeError(f"rank {self.rank}: {purpose} has {t.shape[0]} rows, expected {counts[self.rank]}")
        blocks = self.gather_padded(t, max(counts), layer, purpose)
        return torch.cat([b[:n] for b, n in zip(blocks, counts)], dim=0)

    def gather_padded(self, t: Tensor, rows: int, layer: int | None, purpose: str) -> list[Tensor]:
        """Every rank's ``t`` padded with zeros to ``rows`` rows: R tensors [rows, ...] in rank order."""
        t = t.contiguous()
        if t.shape[0] < rows:
            t = torch.cat([t, t.new_zeros(rows - t.shape[0], *t.shape[1:])], dim=0)
        blocks = [torch.empty_like(t) for _ in range(self.world)]
        dist.all_gather(blocks, t, group=self.group)
        self.log.add(layer, purpose, (self.world - 1) * t.numel() * t.element_size())
        return blocks

    # ------------------------------------------------------------------ all-to-all of rows
    def exchange_rows(self, t: Tensor, send_counts: Sequence[int], recv_counts: Sequence[int], layer: int | None,
                      purpose: str) -> Tensor:
        """Rows ``t`` [sum(send_counts), ...] grouped by destination rank -> rows from every rank, grouped by source."""
        t = t.contiguous()
        out = t.new_empty(sum(recv_counts), *t.shape[1:])
        dist.all_to_all_single(out, t, list(map(int, recv_counts)), list(map(int, send_counts)), group=self.group)
        row = math.prod(t.shape[1:]) * t.element_size()
        self.log.add(layer, purpose, (sum(recv_counts) - recv_counts[self.rank]) * row)
        return out

    # ------------------------------------------------------------------ small host-side values
    def gather_ints(self, values: Sequence[int], device: torch.device) -> list[list[int]]:
        """Every rank's list of ints (same length everywhere), in rank order."""
        t = torch.tensor(list(values), dtype=torch.long, device=device)
        blocks = self.gather_padded(t.view(1, -1), 1, None, "meta")
        return [[int(v) for v in b[0].tolist()] for b in blocks]

"""Sequence (frame) parallel inference: VGGT / LiteVGGT over the frames of a scene split across ranks.

``sp = litevggt.distributed.shard(model, group)`` wraps a model (nothing on it changes: no patch,
no new attribute); ``sp(images)`` takes this rank's contiguous shard of the frames, [B, Sr, 3, H, W]
(frame 0 on rank 0; shards of any size >= 1, from `frame_range`
or not) and returns the model's output dict for those frames; ``sp.gather(pred)`` assembles the
whole scene's predictions on one rank. Every rank must call both (they are collectives).

It is the model's own forward (the aggregator's one block loop and the heads) run with a
`litevggt.engine.Runner` handed a `ShardComm`. What runs where:

* patch embedding, frame blocks, the depth and point heads, the track head's feature maps: local,
  on the rank's frames (in chunks when the model has a low-memory setting);
* a global block without merging: q, k, v of the local tokens; the keys and values of all tokens
  are all-gathered (2*N*C elements per layer) and each rank attends for its own queries;
* a merged global block: every rank builds the single-process plan (any method, official plans
  included) from gathered GA scores and metric, and attends for the slots it owns
  (`litevggt.distributed.plan`; O(K*C) per layer);
* the camera head and the tracker (attention across frames, over camera tokens / feature maps):
  their inputs are all-gathered and every rank runs them on all frames.

Outputs equal the single-process forward's up to summation order (float32: ~1e-6 relative).
Inference only (the collectives carry no gradients): call it under ``torch.inference_mode()``.
"""

from __future__ import annotations

import time
import zlib
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.distributed as dist
from torch import Tensor, nn

from ..engine.runner import Runner
from ..merge.config import MergeConfig
from ..merge.plan import MergePlan
from ..models.aggregator import Aggregator
from .comm import Comm, CommLog
from .plan import FrameShard, gather_frames_dim

FRAME_KEYS = ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf", "images", "track", "vis", "conf")


@dataclass
class ShardStats:
    """What one sharded forward did: frames, communication, merging (``ShardedVGGT.last_stats``)."""

    shard: FrameShard | None = None
    comm: CommLog = field(default_factory=CommLog)
    tokens_per_layer: dict[int, int] = field(default_factory=dict)  # global layer -> K (merged layers)
    plan_layers: list[int] = field(default_factory=list)
    plans: dict[int, MergePlan] = field(default_factory=dict, repr=False)  # the single-process plans
    remote_rows: dict[int, int] = field(default_factory=dict)  # plan layer -> remote slot rows of this rank
    own_rows: dict[int, int] = field(default_factory=dict)  # plan layer -> slots this rank owns
    layer_time_s: dict[int, float] = field(default_factory=dict)  # host wall time of each global block
    plan_time_s: float = 0.0
    forward_s: float = 0.0

    def to_dict(self) -> dict[str, object]:
        return {"counts": list(self.shard.counts) if self.shard else None, "comm": self.comm.to_dict(),
                "tokens_per_layer": dict(self.tokens_per_layer), "plan_layers": list(self.plan_layers),
                "layer_time_s": dict(self.layer_time_s), "plan_time_s": self.plan_time_s,
                "remote_rows": dict(self.remote_rows), "forward_s": self.forward_s}


def _crc(obj: Any) -> int:
    return zlib.crc32(repr(obj).encode()) & 0x7FFFFFFF


def _weights_checksum(model: nn.Module) -> tuple[float, float]:
    s = q = 0.0
    with torch.no_grad():
        for p in model.parameters():
            d = p.detach().double()
            s += float(d.sum())
            q += float((d * d).sum())
    return s, q


class ShardedVGGT:
    """A VGGT or LiteVGGT whose forward runs over frames sharded across the ranks of ``group``.

    Building it is a collective: it checks that every rank holds the same weights and
    architecture. See the module docstring for what runs where.

    Args:
        model: a `VGGT` or `LiteVGGT` (merging is read from it at
            every call, so ``merge_config`` changes apply). Left unchanged.
        group: the process group (None: the default group, which must be initialised).
        check_weights: compare a checksum of the parameters across ranks (one all-gather).
    """

    def __init__(self, model: nn.Module, group: dist.ProcessGroup | None = None, check_weights: bool = True) -> None:
        if not (dist.is_available() and dist.is_initialized()):
            raise RuntimeError("litevggt.distributed.shard needs an initialised torch.distributed process group: "
                               "run under torchrun (then dist.init_process_group()) or call "
                               "litevggt.distributed.init_from_env(device)")
        if not isinstance(getattr(model, "aggregator", None), Aggregator) or not hasattr(model, "forward_with"):
            raise TypeError(f"shard needs a litevggt VGGT or LiteVGGT (our aggregator, whose block loop takes a "
                            f"runner); got {type(model).__name__}")
        self.model = model
        self.group = group
        self.rank = dist.get_rank(group)
        self.world_size = dist.get_world_size(group)
        self.last_stats: ShardStats | None = None
        if check_weights:
            dev = next(model.parameters()).device
            mine = torch.tensor([*_weights_checksum(model), float(_crc(model.config))], dtype=torch.float64,
                                device=dev)
            blocks = [torch.empty_like(mine) for _ in range(self.world_size)]
            dist.all_gather(blocks, mine, group=group)
            ref = blocks[0].cpu()
            for r, b in enumerate(blocks):
                b = b.cpu()
                if b[2] != ref[2] or not torch.allclose(b[:2], ref[:2], rtol=1e-9, atol=0):
                    raise ValueError(f"the model differs across ranks: rank {r}'s architecture or weights are not "
                                     "rank 0's (load the same checkpoint on every rank)")

    # ------------------------------------------------------------------ the forward
    @property
    def merge_config(self) -> MergeConfig | None:
        from ..engine.patch import _MERGE_ATTR

        cfg = getattr(self.model.aggregator, _MERGE_ATTR, None)
        return cfg if cfg is not None and cfg.enabled else None

    def __call__(self, images: Tensor, query_points: Tensor | None = None,
                 keep_all_layers: bool | None = None) -> dict[str, Any]:
        return self.forward(images, query_points, keep_all_layers)

    def forward(self, images: Tensor, query_points: Tensor | None = None,
                keep_all_layers: bool | None = None) -> dict[str, Any]:
        """Args:
            images: this rank's frames, [Sr, 3, H, W] or [B, Sr, 3, H, W] in [0, 1] (ranks in frame order).
            query_points: [N, 2] or [B, N, 2] pixel (x, y) in frame 0, the same on every rank (track head).
            keep_all_layers: as in `litevggt.VGGT.forward`.

        Returns:
            the model's output dict for this rank's frames (pose_enc [B, Sr, 9], depth [B, Sr, H, W, 1], ...).
        """
        if torch.is_grad_enabled():
            raise RuntimeError("sequence-parallel inference only: run it under torch.inference_mode() "
                               "(the collectives carry no gradients)")
        model = self.model
        merge = self.merge_config
        stats = ShardStats()
        comm = Comm(self.group, stats.comm)
        if isinstance(images, Tensor) and images.dim() == 4:
            images = images.unsqueeze(0)
        frames = self._shard_of(images, merge, keep_all_layers, comm, query_points)  # first: every rank refuses alike
        images, query_points, trunk = model.prepare_inputs(images, query_points)
        agg = model.aggregator
        H, W = images.shape[-2:]
        P = agg.patch_start_idx + (H // agg.patch_size) * (W // agg.patch_size)
        sc = ShardComm(frames, comm, P, stats.layer_time_s)
        stats.shard = frames
        self.last_stats = stats
        plans = None
        if merge is not None:
            from ..merge.methods import make_plans

            plans = make_plans(merge, trunk, agg.patch_size, agg.patch_start_idx, comm=sc)
        made: list[Runner] = []

        def runner(a: nn.Module, imgs: Tensor, kept: set[int]) -> Runner:
            made.append(Runner(a, imgs, kept, plans=plans, low_memory=model.low_memory, shard=sc,
                               attention=getattr(a, "attention", None)))  # refused by name when set
            return made[-1]

        t0 = time.perf_counter()
        out = model.forward_with(images, query_points, keep_all_layers, trunk, runner=runner, frames=sc)
        if plans is not None:
            plans.stats.num_layers = len(agg.global_blocks)
        stats.forward_s = time.perf_counter() - t0
        if plans is not None:
            st = plans.stats
            stats.plans, stats.plan_layers = dict(st.plans), list(st.plan_layers)
            stats.tokens_per_layer, stats.plan_time_s = dict(st.tokens_per_layer), st.plan_time_s
            layouts = {layer: made[0].layout(plan) for layer, plan in st.plans.items()}
            stats.remote_rows = {layer: lay.num_remote for layer, lay in layouts.items()}
            stats.own_rows = {layer: lay.num_own for layer, lay in layouts.items()}
        return out

    def _shard_of(self, images: Tensor, merge: MergeConfig | None, keep_all: bool | None, comm: Comm,
                  query_points: Tensor | None = None) -> FrameShard:
        """All-gather every rank's input description; refuse inconsistent inputs on every rank alike."""
        ok = isinstance(images, Tensor) and images.dim() == 5 and images.shape[2] == 3
        B, Sr, _, H, W = images.shape if ok else (-1, -1, 3, -1, -1)
        dev = images.device if isinstance(images, Tensor) else next(self.model.parameters()).device
        queries = -1 if query_points is None else (
            zlib.crc32(query_points.detach().float().cpu().contiguous().numpy().tobytes()) & 0x7FFFFFFF
            if isinstance(query_points, Tensor) else _crc(query_points))
        meta = [B, Sr, H, W, _crc(images.dtype) if ok else -1, _crc(merge), _crc(keep_all), queries]
        table = comm.gather_ints(meta, dev)
        R = self.world_size
        bad = [r for r, t in enumerate(table) if t[1] < 0]
        if bad:
            raise ValueError(f"images must be [S, 3, H, W] or [B, S, 3, H, W] on every rank; rank(s) {bad} passed "
                             "something else")
        S = sum(t[1] for t in table)
        empty = [r for r, t in enumerate(table) if t[1] == 0]
        if empty:
            raise ValueError(f"sequence-parallel inference needs at least one frame on every rank: rank(s) "
                             f"{empty} hold none (S={S} frames over world size {R}); use at most S processes")
        for what, i in (("[B, H, W]", (0, 2, 3)), ("dtype", (4,)), ("merge configuration", (5,)),
                        ("keep_all_layers", (6,)), ("query_points (the same points on every rank)", (7,))):
            ref = [table[0][j] for j in i]
            bad = [r for r, t in enumerate(table) if [t[j] for j in i] != ref]
            if bad:
                desc = "; ".join(f"rank {r}: B={t[0]} S={t[1]} H={t[2]} W={t[3]}" for r, t in enumerate(table))
                raise ValueError(f"inputs differ across ranks ({what} of rank(s) {bad} is not rank 0's): every rank "
                                 f"must pass frames of the same scenes, size and dtype with the same settings ({desc})")
        return FrameShard(self.rank, R, tuple(t[1] for t in table))

    # ------------------------------------------------------------------ assembling the scene
    def gather(self, pred: dict[str, Any], dst: int = 0, device: torch.device | str | None = "cpu"
               ) -> dict[str, Any] | None:
        """The whole scene's predictions on rank ``dst`` (None on the others); a collective.

        Args:
            pred: this rank's output of the last call.
            dst: the rank that receives.
            device: where the gathered tensors go (CPU by default: a scene's depth maps need not fit a GPU).
        """
        shard = self.last_stats.shard if self.last_stats is not None else None
        if shard is None:
            raise RuntimeError("gather: call the sharded model first")
        out: dict[str, Any] | None = {} if self.rank == dst else None
        for key in FRAME_KEYS:
            if key in pred:
                full = _gather_to(pred[key], shard, dst, self.group)
                if out is not None:
                    out[key] = full if device is None else full.to(device)
        if "pose_enc_list" in pred:
            lst = [_gather_to(p, shard, dst, self.group) for p in pred["pose_enc_list"]]
            if out is not None:
                out["pose_enc_list"] = lst if device is None else [p.to(device) for p in lst]
        return out


def _gather_to(t: Tensor, shard: FrameShard, dst: int, group) -> Tensor | None:
    """``t`` [B, Sr, ...] of every rank concatenated along frames on ``dst`` (padded blocks, one gather)."""
    rows = max(shard.counts)
    x = t.movedim(1, 0).contiguous()  # [Sr, B, ...]
    if x.shape[0] < rows:
        x = torch.cat([x, x.new_zeros(rows - x.shape[0], *x.shape[1:])], dim=0)
    rank = dist.get_rank(group)
    blocks = [torch.empty_like(x) for _ in range(shard.world_size)] if rank == dst else None
    dist.gather(x, blocks, dst=dist.get_global_rank(group, dst) if group is not None else dst, group=group)
    if blocks is None:
        return None
    return torch.cat([b[:n] for b, n in zip(blocks, shard.counts)], dim=0).movedim(0, 1)  # [B, S, ...]


# ---------------------------------------------------------------------------------------- what the engine is handed
class ShardComm:
    """This rank's frames and the collectives of one sharded forward: what the runner (keys and values,
    merged slots), the plans (scores and metric) and the heads (camera tokens, track features) are
    handed.

    Args:
        frames: this rank's frames in the scene.
        comm: the logged collectives.
        tokens_per_frame: P (special + patch tokens).
        layer_time_s: where the runner records the host wall time of each global block (or None).
    """

    def __init__(self, frames: FrameShard, comm: Comm, tokens_per_frame: int,
                 layer_time_s: dict[int, float] | None = None) -> None:
        self.frames, self.comm, self.P = frames, comm, tokens_per_frame
        self.layer_time_s = layer_time_s

    def gather_frames(self, t: Tensor, purpose: str, layer: int | None = None) -> Tensor:
        """[B, Sr, ...] of every rank -> [B, S, ...] (rank order)."""
        return gather_frames_dim(t.contiguous(), self.frames.counts, self.comm, layer, purpose)

    def gather_tokens(self, t: Tensor, purpose: str, layer: int | None = None) -> Tensor:
        """[B, Sr*P, ...] of every rank -> [B, S*P, ...]."""
        rows = self.comm.gather_rows(t.movedim(1, 0), [c * self.P for c in self.frames.counts], layer, purpose)
        return rows.movedim(0, 1)

    def gather_kv(self, k: Tensor, v: Tensor, layer: int) -> tuple[Tensor, Tensor]:
        """Keys and values [B, h, Nr, d] of every rank's tokens -> [B, h, N, d] each."""
        kv = torch.stack([k, v]).permute(3, 0, 1, 2, 4)  # [Nr, 2, B, h, d]
        kv = self.comm.gather_rows(kv, [c * self.P for c in self.frames.counts], layer, "kv")  # [N, 2, B, h, d]
        return kv[:, 0].permute(1, 2, 0, 3).contiguous(), kv[:, 1].permute(1, 2, 0, 3).contiguous()

    def all(self, t: Tensor, purpose: str = "head_inputs") -> Tensor:
        """A head's per-frame input of every frame (camera tokens, track feature maps)."""
        return self.gather_frames(t, purpose)

    def own(self, t: Tensor) -> Tensor:
        """This rank's frames of an output over all frames [B, S, ...]."""
        return t[:, self.frames.start:self.frames.stop]


def shard(model: nn.Module, group: dist.ProcessGroup | None = None, check_weights: bool = True) -> ShardedVGGT:
    """``model`` with its forward run over frames sharded across ``group`` (see `ShardedVGGT`)."""
    return ShardedVGGT(model, group, check_weights)

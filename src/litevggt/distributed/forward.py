"""Sequence (frame) parallel inference: VGGT / LiteVGGT over the frames of a scene split across ranks.

``sp = litevggt.distributed.shard(model, group)`` wraps a model (nothing on it changes: no patch,
no new attribute); ``sp(images)`` takes this rank's contiguous shard of the frames, [B, Sr, 3, H, W]
(frame 0 on rank 0; shards of any size >= 1, from :func:`~litevggt.distributed.plan.frame_range`
or not) and returns the model's output dict for those frames; ``sp.gather(pred)`` assembles the
whole scene's predictions on one rank. Every rank must call both (they are collectives).

What runs where (the aggregator's structure, reused block by block as :mod:`litevggt.lowmem` does):

* patch embedding, frame blocks, the depth and point heads: local, on the rank's frames;
* a global block without merging: q, k, v of the local tokens; the keys and values of all tokens
  are all-gathered (2*N*C elements per layer) and each rank attends for its own queries;
* a merged global block: see :mod:`litevggt.distributed.plan` (the plan equals the single
  process's; communication O(K*C) per layer; attention split by slots);
* the camera head (attention across frames, over camera tokens only): the last layer's camera
  tokens are all-gathered ([B, S, 2C], tiny) and every rank runs the head on all frames.

Outputs equal the single-process forward's up to summation order (float32: ~1e-6 relative).
Inference only (the collectives carry no gradients): call it under ``torch.inference_mode()``.
Not covered: the track head (``query_points``), official-compatible plans
(``MergeConfig.official()``) and the low-memory chunking (a model's low-memory setting is ignored).
"""

from __future__ import annotations

import time
import zlib
from dataclasses import dataclass, field
from typing import Any

import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import Tensor, nn

from ..merge.config import MergeConfig
from ..models.aggregator import block_schedule, kept_layers
from ..merge.ga import ga_map
from ..merge.plan import Partition, build_partition
from .comm import Comm, CommLog
from .plan import FrameShard, ShardPlan, build_shard_plan, gather_frames_dim

FRAME_KEYS = ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf", "images")


@dataclass
class ShardStats:
    """What one sharded forward did: frames, communication, merging (``ShardedVGGT.last_stats``)."""

    shard: FrameShard | None = None
    comm: CommLog = field(default_factory=CommLog)
    tokens_per_layer: dict[int, int] = field(default_factory=dict)  # global layer -> K (merged layers)
    plan_layers: list[int] = field(default_factory=list)
    plans: dict[int, ShardPlan] = field(default_factory=dict, repr=False)
    layer_time_s: dict[int, float] = field(default_factory=dict)  # host wall time of each global block
    plan_time_s: float = 0.0

    def to_dict(self) -> dict[str, object]:
        return {"counts": list(self.shard.counts) if self.shard else None, "comm": self.comm.to_dict(),
                "tokens_per_layer": dict(self.tokens_per_layer), "plan_layers": list(self.plan_layers),
                "layer_time_s": dict(self.layer_time_s), "plan_time_s": self.plan_time_s,
                "remote_rows": {k: p.num_remote for k, p in self.plans.items()}}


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
        model: a :class:`~litevggt.VGGT` or :class:`~litevggt.LiteVGGT` (merging is read from it at
            every call, so ``merge_config`` changes apply). Left unchanged.
        group: the process group (None: the default group, which must be initialised).
        check_weights: compare a checksum of the parameters across ranks (one all-gather).
    """

    def __init__(self, model: nn.Module, group: dist.ProcessGroup | None = None, check_weights: bool = True) -> None:
        if not (dist.is_available() and dist.is_initialized()):
            raise RuntimeError("litevggt.distributed.shard needs an initialised torch.distributed process group: "
                               "run under torchrun (then dist.init_process_group()) or call "
                               "litevggt.distributed.init_from_env(device)")
        agg = getattr(model, "aggregator", None)
        if agg is None or not all(hasattr(agg, n) for n in ("embed_frames", "frame_blocks", "global_blocks", "cfg")):
            raise TypeError(f"shard needs a litevggt VGGT or LiteVGGT (an aggregator with embed_frames, frame_blocks "
                            f"and global_blocks); got {type(model).__name__}")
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
        from ..merge.patch import _MERGE_ATTR

        cfg = getattr(self.model.aggregator, _MERGE_ATTR, None)
        return cfg if cfg is not None and cfg.enabled else None

    def __call__(self, images: Tensor, query_points: Tensor | None = None,
                 keep_all_layers: bool | None = None) -> dict[str, Any]:
        return self.forward(images, query_points, keep_all_layers)

    def forward(self, images: Tensor, query_points: Tensor | None = None,
                keep_all_layers: bool | None = None) -> dict[str, Any]:
        """Args:
            images: this rank's frames, [Sr, 3, H, W] or [B, Sr, 3, H, W] in [0, 1] (ranks in frame order).
            query_points: not supported (the track head), must be None.
            keep_all_layers: as in :meth:`litevggt.VGGT.forward`.

        Returns:
            the model's output dict for this rank's frames (pose_enc [B, Sr, 9], depth [B, Sr, H, W, 1], ...).
        """
        from ..validation import check_images

        if query_points is not None:
            raise ValueError("query_points: the track head is not supported in sequence-parallel inference")
        if torch.is_grad_enabled():
            raise RuntimeError("sequence-parallel inference only: run it under torch.inference_mode() "
                               "(the collectives carry no gradients)")
        model = self.model
        merge = self.merge_config
        if merge is not None and merge.spec.official_compatible:
            raise ValueError("MergeConfig.official() plans are not supported in sequence-parallel inference; "
                             "use MergeConfig() (method 'ga') or 'naive'")
        stats = ShardStats()
        comm = Comm(self.group, stats.comm)
        if isinstance(images, Tensor) and images.dim() == 4:
            images = images.unsqueeze(0)
        shard = self._shard_of(images, merge, keep_all_layers, comm)  # first: every rank refuses alike
        images = check_images(images, model.config.patch_size)
        param = next(model.parameters(), None)
        if param is not None and images.dtype != param.dtype:
            images = images.to(param.dtype)
        stats.shard = shard
        self.last_stats = stats
        tokens, psi = self._aggregate(images, shard, merge, keep_all_layers, comm, stats)
        return self._heads(tokens, psi, images, shard, comm)

    def _shard_of(self, images: Tensor, merge: MergeConfig | None, keep_all: bool | None, comm: Comm) -> FrameShard:
        """All-gather every rank's input description; refuse inconsistent inputs on every rank alike."""
        ok = isinstance(images, Tensor) and images.dim() == 5 and images.shape[2] == 3
        B, Sr, _, H, W = images.shape if ok else (-1, -1, 3, -1, -1)
        dev = images.device if isinstance(images, Tensor) else next(self.model.parameters()).device
        meta = [B, Sr, H, W, _crc(images.dtype) if ok else -1, _crc(merge), _crc(keep_all)]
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
                        ("keep_all_layers", (6,))):
            ref = [table[0][j] for j in i]
            bad = [r for r, t in enumerate(table) if [t[j] for j in i] != ref]
            if bad:
                desc = "; ".join(f"rank {r}: B={t[0]} S={t[1]} H={t[2]} W={t[3]}" for r, t in enumerate(table))
                raise ValueError(f"inputs differ across ranks ({what} of rank(s) {bad} is not rank 0's): every rank "
                                 f"must pass frames of the same scenes, size and dtype with the same settings ({desc})")
        return FrameShard(self.rank, R, tuple(t[1] for t in table))

    def _aggregate(self, images: Tensor, shard: FrameShard, merge: MergeConfig | None, keep_all_layers: bool | None,
                   comm: Comm, stats: ShardStats) -> tuple[list[Tensor | None], int]:
        """The aggregator over this rank's frames: outputs [B, Sr, P, 2C] per kept layer."""
        from ..layers import patch_positions

        agg = self.model.aggregator
        cfg = agg.cfg
        B, Sr, _, H, W = images.shape
        T = agg.patch_start_idx
        h, w = H // agg.patch_size, W // agg.patch_size
        tokens = agg.embed_frames(images, shard.start)  # [B, Sr, P, C]
        P, C = tokens.shape[2], tokens.shape[3]
        kept = kept_layers(cfg, keep_all_layers)
        pos = patch_positions(B * Sr, (h, w), T, images.device) if agg.rope is not None else None  # [B*Sr, P, 2]
        pos_global = None if pos is None else pos.reshape(B, Sr * P, 2)
        plans = _ShardPlans(merge, images, agg.patch_size, T, shard, comm, stats) if merge is not None else None
        outputs: list[Tensor | None] = [None] * cfg.depth
        halves: dict[int, list[Tensor]] = {}  # layer -> its frame and global outputs, until both exist
        x = tokens
        for kind, layer in block_schedule(cfg):
            if kind == "frame":
                x = agg.frame_blocks[layer](x.reshape(B * Sr, P, C), pos)  # [B*Sr, P, C]
            else:
                t0 = time.perf_counter()
                x = self._global_block(agg.global_blocks[layer], x.reshape(B, Sr * P, C), pos_global,
                                       layer, shard, plans, comm)  # [B, Sr*P, C]
                stats.layer_time_s[layer] = time.perf_counter() - t0
            halves.setdefault(layer, [None, None])[kind == "global"] = x
            f, g = halves[layer]
            if f is not None and g is not None:
                del halves[layer]
                if layer in kept:
                    outputs[layer] = torch.cat([f.reshape(B, Sr, P, C), g.reshape(B, Sr, P, C)], dim=-1)
        return outputs, agg.patch_start_idx

    def _global_block(self, block: nn.Module, x: Tensor, pos: Tensor | None, layer: int, shard: FrameShard,
                      plans: "_ShardPlans | None", comm: Comm) -> Tensor:
        """One global block over this rank's tokens x [B, Nr, C] -> [B, Nr, C]."""
        if plans is not None and plans.cfg.merges_at(layer):
            y = block.norm1(x)  # [B, Nr, C]
            plan = plans.plan_for(layer, y)
            x = x + block.ls1(_merged_attention(block.attn, y, pos, plan, plans.cfg, comm, layer))
        else:
            x = x + block.ls1(_sharded_attention(block.attn, block.norm1(x), pos, shard, comm, layer))
        return x + block.ls2(block.mlp(block.norm2(x)))

    def _heads(self, tokens: list[Tensor | None], psi: int, images: Tensor, shard: FrameShard,
               comm: Comm) -> dict[str, Any]:
        """Camera head over all frames' camera tokens; depth and point heads on the local frames."""
        model = self.model
        taps = [t if t is None or t.dtype == torch.float32 else t.float() for t in tokens]
        chunk = model.config.frames_chunk_size
        out: dict[str, Any] = {}
        with torch.autocast(images.device.type, enabled=False):
            if model.camera_head is not None:
                last = taps[-1]
                if last is None:
                    raise ValueError("camera head needs the last aggregator layer; it was not kept")
                cam = gather_frames_dim(last[:, :, :1].contiguous(), shard.counts, comm, None,
                                        "camera_tokens")  # [B, S, 1, 2C]
                pose_list = [p[:, shard.start:shard.stop] for p in model.camera_head([cam])]  # each [B, Sr, 9]
                out["pose_enc"] = pose_list[-1]
                out["pose_enc_list"] = pose_list
            if model.depth_head is not None:
                out["depth"], out["depth_conf"] = model.depth_head(taps, images, psi, frames_chunk_size=chunk)
            if model.point_head is not None:
                out["world_points"], out["world_points_conf"] = model.point_head(taps, images, psi,
                                                                                 frames_chunk_size=chunk)
        if not model.training:
            out["images"] = images
        return out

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


# ---------------------------------------------------------------------------------------- global attention
def _qkv_tokens(attn: nn.Module, y: Tensor, pos: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
    """q, k, v [B, L, h, d] after the q/k norms and RoPE, as :func:`litevggt.merge.merged_attention` computes them."""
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


def _sharded_attention(attn: nn.Module, y: Tensor, pos: Tensor | None, shard: FrameShard, comm: Comm,
                       layer: int) -> Tensor:
    """Global attention of this rank's queries over the keys and values of all ranks' tokens (all-gathered)."""
    from ..layers import Attention

    B, Nr, C = y.shape
    P = Nr // shard.local_frames
    q, k, v = Attention.qkv_heads(attn, y, pos)  # [B, h, Nr, d]
    kv = torch.stack([k, v]).permute(3, 0, 1, 2, 4)  # [Nr, 2, B, h, d]
    kv = comm.gather_rows(kv, [c * P for c in shard.counts], layer, "kv")  # [N, 2, B, h, d]
    k_all, v_all = (kv[:, i].permute(1, 2, 0, 3).contiguous() for i in (0, 1))  # [B, h, N, d]
    out = F.scaled_dot_product_attention(q, k_all, v_all)  # [B, h, Nr, d]
    return attn.proj(out.transpose(1, 2).reshape(B, Nr, C))


def _merged_attention(attn: nn.Module, y: Tensor, pos: Tensor | None, plan: ShardPlan, cfg: MergeConfig, comm: Comm,
                      layer: int) -> Tensor:
    """:func:`litevggt.merge.merged_attention` over a sharded plan: y [B, Nr, C] -> [B, Nr, C] (unmerged)."""
    from ..merge.attention import attend_slots
    from ..merge.plan import accumulation_dtype

    B, Nr, C = y.shape
    h = attn.num_heads
    d = C // h
    q, k, v = _qkv_tokens(attn, y, pos)  # [B, Nr, h, d]
    dtype = q.dtype
    acc = accumulation_dtype(dtype)
    K_me = plan.own_slots  # this rank's slots; K_sp = sum(plan.slot_counts) in all
    rows = torch.cat([t.reshape(B * Nr, C) for t in (q, k, v)], dim=1).to(acc)  # [B*Nr, 3C]
    buf = torch.zeros(B * K_me + plan.num_remote, 3 * C, dtype=acc, device=y.device)
    buf.index_add_(0, plan.row_of_token, rows)  # own slots, then the remote slots this rank's sources chose
    recv = comm.exchange_rows(buf[B * K_me:], plan.send_counts, plan.recv_counts, layer, "merge_partials")
    own = buf[:B * K_me].index_add_(0, plan.recv_rows, recv)  # [B*K_me, 3C] sums over all ranks
    lo = plan.slot_offset
    sizes = plan.sizes[:, lo:lo + K_me].reshape(B * K_me, 1).clamp_min(1).to(acc)
    own = (own / sizes).to(dtype).view(B, K_me, 3, h, d)  # slot means
    qm = own[:, :, 0].transpose(1, 2)  # [B, h, K_me, d]
    kv = own[:, :, 1:].permute(1, 0, 2, 3, 4)  # [K_me, B, 2, h, d]
    kv = comm.gather_rows(kv, plan.slot_counts, layer, "merged_kv")  # [K_sp, B, 2, h, d]
    km, vm = (kv[:, :, i].permute(1, 2, 0, 3).contiguous() for i in (0, 1))  # [B, h, K_sp, d]
    o = attend_slots(qm, km, vm, plan.bias, cfg.size_weighted_mode)  # [B, h, K_me, d]
    out = attn.proj(o.transpose(1, 2).reshape(B, K_me, C)).reshape(B * K_me, C)  # [B*K_me, C]
    back = comm.exchange_rows(out.index_select(0, plan.recv_rows), plan.recv_counts, plan.send_counts, layer,
                              "merged_out")  # [n_remote, C]
    table = torch.cat([out, back], dim=0)  # [B*K_me + n_remote, C]
    return table.index_select(0, plan.row_of_token).view(B, Nr, C)  # unmerge


# ---------------------------------------------------------------------------------------- the plans of a forward
class _ShardPlans:
    """:class:`litevggt.merge.plan.ForwardPlans` for a sharded forward: the same GA map, partition and
    generator stream, the matching split over ranks (:func:`~litevggt.distributed.plan.build_shard_plan`)."""

    def __init__(self, cfg: MergeConfig, images: Tensor, patch_size: int, num_special: int, shard: FrameShard,
                 comm: Comm, stats: ShardStats) -> None:
        B, Sr, _, H, W = images.shape
        self.cfg, self.images, self.patch_size, self.T = cfg, images, patch_size, num_special
        self.grid = (H // patch_size, W // patch_size)
        self.B, self.shard, self.comm, self.stats = B, shard, comm, stats
        self.generator = torch.Generator(device="cpu").manual_seed(cfg.seed) if cfg.needs_generator else None
        self.scores: Tensor | None = None
        self.partition: Partition | None = None
        self.current: ShardPlan | None = None

    def plan_for(self, layer: int, metric: Tensor) -> ShardPlan:
        cfg = self.cfg
        if self.current is None or cfg.recompute_at(layer):
            t0 = time.perf_counter()
            self.current = self._build(metric, layer)
            self.stats.plan_time_s += time.perf_counter() - t0
            self.stats.plan_layers.append(layer)
            self.stats.plans[layer] = self.current
        self.stats.tokens_per_layer[layer] = self.current.num_slots
        return self.current

    def _build(self, metric: Tensor, layer: int) -> ShardPlan:
        cfg, B, (Hp, Wp) = self.cfg, self.B, self.grid
        S = self.shard.num_frames
        C = metric.shape[-1]
        if cfg.uses_scores and self.scores is None:  # per frame, then all-gathered (once per forward)
            patch = metric.view(B, self.shard.local_frames, -1, C)[:, :, self.T:]  # [B, Sr, Hp*Wp, C]
            local = ga_map(self.images, patch, cfg, None, patch_size=self.patch_size)  # [B, Sr, Hp, Wp]
            self.scores = gather_frames_dim(local.contiguous(), self.shard.counts, self.comm, None, "scores")
        if self.partition is None or cfg.spec.redraw_partition:
            self.partition = build_partition(self.scores, self.T, cfg, self.generator, shape=(B, S, Hp, Wp),
                                             device=metric.device)
        return build_shard_plan(self.partition, metric, self.shard, cfg, self.generator, self.comm, layer)


def shard(model: nn.Module, group: dist.ProcessGroup | None = None, check_weights: bool = True) -> ShardedVGGT:
    """``model`` with its forward run over frames sharded across ``group`` (see :class:`ShardedVGGT`)."""
    return ShardedVGGT(model, group, check_weights)

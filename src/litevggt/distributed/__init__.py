"""Sequence (frame) parallel inference over several processes with torch.distributed.

Each rank holds a contiguous shard of a scene's frames (frame 0 on rank 0); the patch embedding,
frame blocks and dense heads run locally, global attention exchanges what it needs (keys and
values of all tokens without merging; O(K*C) merged sums, keys and outputs with LiteVGGT merging,
the plan equal to one process's), and the camera head sees every frame's camera token.

    import torch.distributed as dist, litevggt
    from litevggt.distributed import frame_range, shard
    dist.init_process_group("nccl")                      # torchrun --nproc-per-node 8 ...
    sp = shard(model.cuda().eval())                      # a collective: same weights on every rank
    s0, s1 = frame_range(S, dist.get_rank(), dist.get_world_size())
    with torch.inference_mode():
        pred = sp(images[s0:s1].cuda())                  # this rank's frames
        full = sp.gather(pred)                           # whole scene on rank 0 (CPU), None elsewhere

The command line does this under ``torchrun --nproc-per-node N -m litevggt reconstruct ...``.
`costs` predicts time and traffic for R ranks.
"""

from .comm import CommLog
from ..costs import ClusterSpec, predict, speedup_table
from .forward import ShardComm, ShardedVGGT, ShardStats, shard
from .launch import init_from_env, run_local
from .plan import FrameShard, frame_range, shard_counts, shard_layout

__all__ = ["ClusterSpec", "CommLog", "FrameShard", "ShardComm", "ShardStats", "ShardedVGGT", "frame_range", "shard_layout",
           "init_from_env", "predict", "run_local", "shard", "shard_counts", "speedup_table"]

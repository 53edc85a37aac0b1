"""Sequence-parallel check under torchrun on NCCL (scripts/gpu_check.sh, several GPUs).

Every rank: the tiny model's sharded forward against the single-process forward (float32, VGGT*
and LiteVGGT, 2 scenes of 7 frames, 56x70), then the VGGT-1B architecture (random weights, bf16
autocast) sharded over all GPUs at ``--frames`` frames of 392x518: time and bytes per global layer.
Rank 0 writes JSON to ``--out``.

    torchrun --standalone --nproc-per-node 8 scripts/sp_check.py --out sp.json
"""

from __future__ import annotations

import argparse
import json
import time

import torch
import torch.distributed as dist

import litevggt
from litevggt import MergeConfig, VGGTConfig
from litevggt.distributed import frame_range, init_from_env, shard
from litevggt.testing import randomize_weights


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--frames", type=int, default=200)
    args = ap.parse_args()
    device, owns = init_from_env("cuda")
    rank, world = dist.get_rank(), dist.get_world_size()
    report: dict = {"world_size": world, "device": torch.cuda.get_device_name(device), "equality": {}, "timing": {}}
    for name, merge in (("VGGT*", None), ("LiteVGGT", MergeConfig(recompute_layers=(0, 2)))):
        cfg = VGGTConfig.tiny(enable_track=False)
        model = litevggt.VGGT(cfg) if merge is None else litevggt.LiteVGGT(cfg, merge)
        model = randomize_weights(model, 0).eval().to(device)
        images = torch.rand(2, 7, 3, 56, 70, generator=torch.Generator().manual_seed(1)).to(device)
        s0, s1 = frame_range(7, rank, world) if world <= 7 else (0, 0)
        with torch.inference_mode():
            ref = model(images)
            pred = shard(model)(images[:, s0:s1])
        rel = max(float((pred[k] - ref[k][:, s0:s1]).abs().max() / ref[k].abs().max())
                  for k in ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf"))
        worst = torch.tensor([rel], device=device)
        dist.all_reduce(worst, op=dist.ReduceOp.MAX)
        report["equality"][name] = float(worst)
    cfg = VGGTConfig(enable_track=False)
    for name, merge in (("VGGT*", None), ("LiteVGGT", MergeConfig())):
        model = (litevggt.VGGT(cfg) if merge is None else litevggt.LiteVGGT(cfg, merge)).to(device, torch.bfloat16).eval()
        S = args.frames
        s0, s1 = frame_range(S, rank, world)
        images = torch.rand(1, s1 - s0, 3, 392, 518, device=device, dtype=torch.bfloat16)
        sp = shard(model, check_weights=False)  # random weights: every rank draws its own
        try:
            with torch.inference_mode():
                sp(images)  # warm-up
                torch.cuda.synchronize()
                dist.barrier()
                t0 = time.perf_counter()
                sp(images)
                torch.cuda.synchronize()
                dist.barrier()
                t = time.perf_counter() - t0
            st = sp.last_stats
            report["timing"][name] = {"frames": S, "forward_s": t, "peak_gib": torch.cuda.max_memory_allocated(device) / 2**30,
                                      "bytes_per_layer_rank0": {k: sum(v.values()) for k, v in st.comm.layers.items()},
                                      "layer_time_s": st.layer_time_s}
        except torch.cuda.OutOfMemoryError as e:
            report["timing"][name] = {"frames": S, "oom": str(e)[:200]}
        del model, sp
        torch.cuda.empty_cache()
    if rank == 0:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=1)
        print(json.dumps(report["equality"]), {k: v.get("forward_s") for k, v in report["timing"].items()})
    if owns:
        dist.destroy_process_group()


if __name__ == "__main__":
    main()

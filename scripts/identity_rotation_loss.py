#!/usr/bin/env python
"""The rotation loss an identity-pose predictor would get on a training run's own batches.

Replays a training config's batch plans (the same samples the run trains on, step by step: the data
are pure functions of the seed and position), normalises the ground truth as the trainer does and
writes ``runs/trivial_<config>.json`` with, per step, the L1 error of the ground-truth quaternions
against the identity (the per-iteration ``loss_R`` of a model that always predicts identity
rotations; the trainer's logged ``loss_R`` is that times sum(0.6^k, k<4)/4 = 0.544 for 4 camera-head
iterations that all predict the same).

    python scripts/identity_rotation_loss.py pilot-wide-geo-attn 800
"""
import json
import sys

import numpy as np
import torch

from litevggt.train.config import TrainConfig
from litevggt.train.data import BatchLoader, DynamicBatchSampler, TrainDataset, build_sources
from litevggt.train.normalization import normalize_camera_extrinsics_and_points_batch
from litevggt.utils.geometry import extri_intri_to_pose_encoding

torch.set_num_threads(1)
name, n_steps = sys.argv[1], int(sys.argv[2])
cfg = TrainConfig.from_json(f'configs/{name}.json')
src = build_sources(cfg.data, cfg.seed)
ds = TrainDataset(cfg.data, cfg.seed, 'train', 14, src)
sp = DynamicBatchSampler(cfg.data, cfg.seed)
ld = BatchLoader(ds, 0)
pos = 0
rows = []
allq = []
for step in range(n_steps):
    plan = sp.plan(step, 0, pos)
    pos = plan.end
    b = ld.load(plan)
    E, *_ = normalize_camera_extrinsics_and_points_batch(b['extrinsics'], cam_points=b['cam_points'], world_points=b['world_points'], depths=b['depths'], point_masks=b['point_masks'])
    enc = extri_intri_to_pose_encoding(E, b['intrinsics'], b['images'].shape[-2:])
    q = enc[..., 3:7]
    ident = torch.tensor([0, 0, 0, 1.0])
    rows.append({'step': step + 1, 'S': plan.num_frames, 'identity_loss_R': float((q - ident).abs().mean())})
    allq.append(q.reshape(-1, 4))
allq = torch.cat(allq)
med = allq.median(0).values
json.dump({'config': name, 'rows': rows, 'median_quat': med.tolist()}, open(f'runs/trivial_{name}.json', 'w'))
print(name, 'identity loss_R mean', np.mean([r['identity_loss_R'] for r in rows]))

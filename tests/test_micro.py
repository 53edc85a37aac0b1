"""The shipped micro checkpoints: they load offline, and the trained model has learned geometry.

Held-out synthetic scenes (seeds disjoint from training: 900000 + ...) with exact ground truth. The
margins come from the accuracy study's measured means and spreads (benchmarks/accuracy_micro.json),
not tuned to pass: see each assertion.
"""

from __future__ import annotations

import hashlib

import numpy as np
import pytest
import torch

import litevggt
from litevggt import LiteVGGT, MergeConfig, VGGT
from litevggt.data.synthetic import render_scene
from litevggt.eval import metrics as M
from litevggt.utils.geometry import pose_encoding_to_extri_intri
from litevggt.weights import SHIPPED, shipped_info, shipped_path

SEEDS = (900_001, 900_002)


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_checkpoints_load_offline_and_strictly(name):
    info = shipped_info(name)
    path = shipped_path(name)
    assert path.stat().st_size < 10.5 * 2**20
    assert hashlib.sha256(path.read_bytes()).hexdigest() == info["sha256"]
    assert info["command"].startswith("litevggt train configs/") and isinstance(info["seed"], int)
    m = VGGT.from_pretrained(name)
    assert m.config == litevggt.VGGTConfig.from_dict(info["config"]) == litevggt.VGGTConfig.micro()
    lite = LiteVGGT.from_vggt(name)
    assert isinstance(lite, LiteVGGT) and lite.merge_config == MergeConfig()
    for k, v in m.state_dict().items():
        assert v.dtype == torch.float32 and torch.isfinite(v).all(), k


def _scene(seed, S=8):
    return render_scene(num_frames=S, height=84, width=112, trajectory="orbit", seed=seed, num_points=500)


def _absrel(model, scene):
    with torch.inference_mode():
        pred = model(scene.images)
    d = pred["depth"][0, ..., 0].double().numpy()
    gt = scene.depth.double().numpy()
    errs, const = [], []
    for i in range(d.shape[0]):
        v = gt[i] > 0
        s = np.median(gt[i][v]) / np.median(d[i][v])
        errs.append(np.mean(np.abs(s * d[i][v] - gt[i][v]) / gt[i][v]))
        const.append(np.mean(np.abs(np.median(gt[i][v]) - gt[i][v]) / gt[i][v]))
    E, _ = pose_encoding_to_extri_intri(pred["pose_enc"].double(), scene.images.shape[-2:])
    r, _ = M.relative_pose_errors(E[0].numpy(), scene.extrinsics.double().numpy())
    return float(np.mean(errs)), float(np.mean(const)), float(np.mean(r))


@pytest.fixture(scope="module")
def results():
    micro = VGGT.from_pretrained("micro").eval()
    merged = LiteVGGT.from_vggt(micro, merge=MergeConfig()).eval()
    tuned = LiteVGGT.from_vggt("micro-lite", merge=MergeConfig()).eval()
    return {seed: {"micro": _absrel(micro, sc), "micro_merged": _absrel(merged, sc), "lite_tuned": _absrel(tuned, sc)}
            for seed in SEEDS for sc in [_scene(seed)]}


def test_micro_beats_the_constant_depth_baseline_by_a_wide_margin(results):
    for seed, r in results.items():
        absrel, const, rot = r["micro"]
        # measured (benchmarks/accuracy_micro.json, S=8, 3 held-out scenes): micro 0.066 +- 0.014 against a
        # constant depth 0.422 +- 0.082; half the constant's error is ~10 spreads above the model's
        assert absrel < 0.5 * const, (seed, absrel, const)


def test_finetuned_lite_with_merging_is_no_worse_than_micro_with_merging(results):
    for seed, r in results.items():
        merged, tuned = r["micro_merged"][0], r["lite_tuned"][0]
        # measured (S=8): micro merged 0.066 +- 0.014, micro-lite merged 0.070 +- 0.015 (S=16: 0.063 vs 0.059);
        # the margin (10% + 0.005, about one scene-to-scene spread) allows that noise and no more
        assert tuned <= merged * 1.10 + 0.005, (seed, merged, tuned)

"""The training loop (litevggt.train): schedule, data, freezing, gradients through merging, exact resume,
non-finite steps, configuration and checkpoint errors. CPU, the tiny model, synthetic scenes; one torch
thread (the machine is shared: the run is faster and bit-exactness only needs the same thread count)."""

from __future__ import annotations

import hashlib
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from litevggt import LiteVGGT, MergeConfig, VGGT, VGGTConfig
from litevggt.train import (DataConfig, DynamicBatchSampler, OptimConfig, ResumeError, SourceConfig, TrainConfig,
                            TrainDataset, Trainer, TrainingDiverged, WarmupCosine, load_trained)
from litevggt.train.data import SAMPLE_KEYS, color_jitter, target_hw
from litevggt.train.config import ColorJitterConfig

PAPER_FREEZE = ("aggregator.patch_embed.*", "point_head.*", "track_head.*")


pytestmark = pytest.mark.usefixtures("one_thread")


def tiny(steps=4, *, freeze=("point_head.*", "track_head.*"), lr=(1e-4, 1e-3, 1e-4), data=None, accum=1,
         **kw) -> TrainConfig:
    data = data or DataConfig(sources=(SourceConfig(num_scenes=3, cache=12),), image_size=56, frames=(2, 3),
                              images_per_batch=4, aspects=(0.5, 1.0), val_frames=2)
    kw = {"log_every": 1, "checkpoint_every": 2, **kw}
    return TrainConfig(model="tiny", steps=steps, seed=0, freeze=freeze, data=data,
                       optim=OptimConfig(lr_start=lr[0], lr_peak=lr[1], lr_end=lr[2], warmup=0.25, accum_steps=accum),
                       **kw)


def params_of(folder: Path) -> dict:
    return load_file(str(folder / "model.safetensors"))


def files_digest(root: Path) -> dict:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


# ---------------------------------------------------------------------------------------- schedule
def test_schedule_is_the_papers_warmup_then_cosine():
    s = WarmupCosine(total=20000, start=1e-6, peak=4e-5, end=7e-7, warmup=0.05)
    assert s(0) == 1e-6
    assert s(500) == pytest.approx(1e-6 + 0.5 * (4e-5 - 1e-6))  # halfway through the 5% warm-up
    assert s(1000) == pytest.approx(4e-5)  # the peak at 5%
    assert s(10500) == pytest.approx((4e-5 + 7e-7) / 2)  # the cosine's midpoint
    assert s(19999) == pytest.approx(7e-7, rel=1e-3) and s(19999) > 7e-7
    warm = [s(i) for i in range(0, 1001, 100)]
    decay = [s(i) for i in range(1000, 20000, 500)]
    assert all(a < b for a, b in zip(warm, warm[1:])) and all(a > b for a, b in zip(decay, decay[1:]))
    with pytest.raises(ValueError, match="warmup"):
        WarmupCosine(total=10, warmup=1.5)


# ---------------------------------------------------------------------------------------- data
def test_a_sample_is_a_pure_function_of_seed_and_index():
    cfg = DataConfig(sources=(SourceConfig(render_size=(56, 70)),), image_size=56, frames=(2, 3), images_per_batch=6)
    a = TrainDataset(cfg, seed=3)[(5, 3, 0.75)]
    b = TrainDataset(cfg, seed=3)[(5, 3, 0.75)]  # a fresh dataset: no hidden state
    c = TrainDataset(cfg, seed=3)[(6, 3, 0.75)]
    d = TrainDataset(cfg, seed=4)[(5, 3, 0.75)]
    assert a["images"].shape == (3, 3, 42, 56) and a["point_masks"].dtype == torch.bool
    assert all(torch.equal(a[k], b[k]) for k in SAMPLE_KEYS)
    assert not torch.equal(a["images"], c["images"]) and not torch.equal(a["images"], d["images"])
    v = TrainDataset(cfg, seed=3, split="val")[(5, 3, 0.75)]
    assert v["seq_name"] != a["seq_name"]  # validation scenes have their own seeds
    assert float(a["images"].min()) >= 0 and float(a["images"].max()) <= 1


def test_augmented_depth_and_intrinsics_match_a_direct_render():
    """Crop, resize and crop again must carry depth and intrinsics exactly: rendering the scene with the
    augmented cameras at the augmented size gives the augmented depth (up to nearest-neighbour sampling)."""
    from litevggt.data.synthetic import Scene

    cfg = DataConfig(sources=(SourceConfig(render_size=(84, 112)),), image_size=56, frames=(3, 3),
                     images_per_batch=3, scales=(0.6, 0.9), color_jitter=None)
    ds = TrainDataset(cfg, seed=0)
    s = ds[(2, 3, 0.5)]
    K = s["intrinsics"]
    assert not torch.allclose(K[0], K[1])  # each frame has its own random crop
    scene = Scene.random(ds.sources[0].scene_seed(2, "train"))
    H, W = s["depths"].shape[1:]
    _, depth = scene.render(s["extrinsics"], K, H, W)
    rel = (depth - s["depths"]).abs() / depth
    assert float(rel.median()) < 0.01 and float((rel < 0.03).float().mean()) > 0.97
    # the point maps: cam = K^-1 [u, v, 1] d, world = R^T (cam - t)
    u = torch.arange(W, dtype=torch.float32)
    x = (u - K[:, 0, 2, None, None]) * s["depths"] / K[:, 0, 0, None, None]
    torch.testing.assert_close(s["cam_points"][..., 0], x, rtol=1e-5, atol=1e-5)
    E = s["extrinsics"]
    world = torch.einsum("shwj,sjk->shwk", s["cam_points"] - E[:, None, None, :, 3], E[:, :, :3])
    torch.testing.assert_close(s["world_points"], world, rtol=1e-4, atol=1e-4)


def test_color_jitter_is_seeded_and_shared_when_asked():
    img = torch.rand(1, 3, 14, 14).expand(3, 3, 14, 14).contiguous()  # three identical frames
    shared = ColorJitterConfig(p=1.0, gray_p=0.0, shared_p=1.0)
    out = color_jitter(img, np.random.default_rng(0), shared)
    assert torch.equal(out, color_jitter(img, np.random.default_rng(0), shared))
    assert not torch.allclose(out, img) and torch.equal(out[0], out[1]) and torch.equal(out[1], out[2])
    own = color_jitter(img, np.random.default_rng(0), ColorJitterConfig(p=1.0, gray_p=0.0, shared_p=0.0))
    assert not torch.equal(own[0], own[1])
    assert float(out.min()) >= 0 and float(out.max()) <= 1


def test_batches_keep_the_image_budget_and_ranks_split_one_global_batch():
    cfg = DataConfig(image_size=56, frames=(2, 6), images_per_batch=12)
    one = DynamicBatchSampler(DataConfig(image_size=56, frames=(2, 6), images_per_batch=24), seed=1)
    r0, r1 = (DynamicBatchSampler(cfg, seed=1, world_size=2, rank=r) for r in (0, 1))
    pos = 7
    for step in range(6):
        p0, p1, p = r0.plan(step, 0, pos), r1.plan(step, 0, pos), one.plan(step, 0, pos)
        assert p0.num_frames == p1.num_frames == p.num_frames and p0.hw == p1.hw == p.hw
        assert len(p0.indices) * p0.num_frames <= 12 and len(p0.indices) == 12 // p0.num_frames
        assert set(p0.indices).isdisjoint(p1.indices) and p0.indices + p1.indices == p.indices
        assert p0.hw[0] % 14 == 0 and p0.hw[1] == 56
        pos = p.end
    assert target_hw(518, 0.33) == (168, 518)  # upstream get_target_shape


@pytest.mark.parametrize("layout", ["scannet", "7scenes"])
def test_reader_sources_give_the_layouts_ground_truth(tmp_path, layout):
    from litevggt.data.layouts import render_for_7scenes, write_7scenes, write_scannet
    from litevggt.data.synthetic import render_scene

    scene = render_for_7scenes(num_frames=5, height=42, width=56, seed=1) if layout == "7scenes" else \
        render_scene(num_frames=5, height=42, width=56, seed=1, num_points=200)
    (write_7scenes if layout == "7scenes" else write_scannet)(scene, tmp_path)
    cfg = DataConfig(sources=(SourceConfig(kind=layout, root=str(tmp_path), nearby=0.0),), image_size=56,
                     frames=(3, 3), images_per_batch=3, augment=False)
    s = TrainDataset(cfg, seed=0)[(0, 3, 0.75)]  # 42 x 56: the stored size, no resampling
    ids = s["ids"].tolist()
    assert s["images"].shape == (3, 3, 42, 56) and len(set(ids)) == 3
    torch.testing.assert_close(s["extrinsics"], scene.extrinsics[ids], rtol=0, atol=1e-5)
    torch.testing.assert_close(s["intrinsics"], scene.intrinsics[ids], rtol=0, atol=1e-4)
    torch.testing.assert_close(s["depths"], scene.depth[ids], rtol=0, atol=6e-4)  # millimetre PNGs
    assert bool(s["point_masks"].all())
    with pytest.raises(ValueError, match="val_scenes"):
        TrainDataset(DataConfig(sources=(SourceConfig(kind=layout, root=str(tmp_path), val_scenes=("nope",)),)), 0)


def test_prefetching_threads_give_the_same_batches():
    from litevggt.train.data import BatchLoader

    cfg = DataConfig(sources=(SourceConfig(num_scenes=2),), image_size=56, frames=(2, 3), images_per_batch=6)
    ds = TrainDataset(cfg, seed=0)
    sampler = DynamicBatchSampler(cfg, seed=0)
    plans = [sampler.plan(0, 0, 0)]
    plans.append(sampler.plan(1, 0, plans[0].end))
    threaded = BatchLoader(ds, workers=2)
    try:
        threaded.prefetch(plans[0])
        got = [threaded.load(plans[0])]
        threaded.prefetch(plans[1])
        got.append(threaded.load(plans[1]))
    finally:
        threaded.close()
    want = [BatchLoader(ds, workers=0).load(p) for p in plans]
    for g, w in zip(got, want):
        assert all(torch.equal(g[k], w[k]) for k in SAMPLE_KEYS)


def test_the_paper_preset_is_the_papers_recipe():
    from litevggt.train.trainer import clip_groups, select_frozen

    root = Path(__file__).resolve().parents[1] / "configs"
    cfg = TrainConfig.from_json(root / "finetune-paper.json")
    assert (cfg.model, cfg.checkpoint, cfg.steps, cfg.merge_config()) == ("vggt-1b", "facebook/VGGT-1B", 20000,
                                                                          MergeConfig.paper())
    o = cfg.optim
    assert (o.lr_start, o.lr_peak, o.lr_end, o.warmup, o.weight_decay) == (1e-6, 4e-5, 7e-7, 0.05, 0.05)
    assert cfg.data.frames == (4, 48) and cfg.data.images_per_batch == 48 and cfg.amp == "auto"
    with torch.device("meta"):
        model = VGGT(cfg.model_config())
    frozen = set(select_frozen(model, cfg.freeze))
    trainable = [n for n, _ in model.named_parameters() if n not in frozen]
    assert {n.split(".")[0] for n in trainable} == {"aggregator", "camera_head", "depth_head"}
    assert not any(n.startswith("aggregator.patch_embed.") for n in trainable)
    assert all(n in frozen for n, _ in model.named_parameters() if n.startswith(("point_head.", "track_head.")))
    assert sum(len(v) for v in clip_groups(trainable, o.clip).values()) == len(trainable)
    tiny_cfg = TrainConfig.from_json(root / "train-tiny.json")
    assert tiny_cfg.model_config() == VGGTConfig.tiny() and tiny_cfg.checkpoint is None


# ---------------------------------------------------------------------------------------- learning
def test_a_fixed_batch_is_overfitted(tmp_path):
    data = DataConfig(sources=(SourceConfig(num_scenes=1, cache=2),), image_size=56, frames=(3, 3),
                      images_per_batch=3, aspects=(1.0, 1.0), augment=False)
    rows = []
    Trainer(tiny(24, lr=(1e-3, 1e-3, 1e-3), data=data, checkpoint_every=100), tmp_path / "o", device="cpu",
            tensorboard=False, on_step=rows.append).run()
    first, last = rows[0], rows[-3:]
    mean = lambda k: sum(r[k] for r in last) / len(last)  # noqa: E731
    assert mean("objective") < 0.4 * first["objective"]
    assert mean("loss_camera") < 0.4 * first["loss_camera"]
    assert mean("loss_reg_depth") < 0.8 * first["loss_reg_depth"]


@pytest.mark.parametrize("B,aspect", [(1, 1.0), (2, 0.75)])
def test_every_trainable_parameter_gets_a_gradient_through_merged_attention(tmp_path, B, aspect):
    data = DataConfig(sources=(SourceConfig(num_scenes=2),), image_size=56, frames=(3, 3), images_per_batch=3 * B,
                      aspects=(aspect, aspect), val_frames=2)
    cfg = tiny(1, data=data, merge="paper", gradient_checkpointing=True)
    tr = Trainer(cfg, tmp_path / "o", device="cpu", tensorboard=False)
    plan = tr.sampler.plan(0, 0, 0)
    batch = tr.prepare(tr.loader.load(plan))
    assert batch["images"].shape[:2] == (B, 3) and batch["images"].shape[-2] == int(56 * aspect)
    tr.losses(batch)["objective"].backward()
    params = dict(tr.model.named_parameters())
    missing = [n for n in tr.trainable if params[n].grad is None or not bool(params[n].grad.abs().sum() > 0)]
    assert missing == []
    stats = tr.model.aggregator.last_merge_stats
    assert stats.plan_computations >= 1 and stats.kept_fraction(1) < 0.8  # tokens really were merged
    assert all(params[n].grad is None for n in tr.frozen)


# ---------------------------------------------------------------------------------------- a run, resumed
RESUME_FREEZE = PAPER_FREEZE + ("re:aggregator\\.frame_blocks\\.0\\..*",)


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
    """A 4-step run (augmentations, two micro-batches per step, varying frames and aspect ratios), with
    the parameters before training."""
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("straight") / "out"
    cfg = tiny(4, freeze=RESUME_FREEZE, accum=2)
    tr = Trainer(cfg, out, device="cpu", tensorboard=False)
    before = {n: p.detach().clone() for n, p in tr.model.named_parameters()}
    rows = []
    tr.on_step = rows.append
    result = tr.run()
    return cfg, out, before, tr, result, rows


def test_resumed_run_is_bit_identical_to_a_straight_one(tmp_path, straight):
    cfg, out, _, _, result, rows = straight
    assert result.status == "complete" and result.step == 4
    part = tmp_path / "part"
    first = Trainer(cfg, part, device="cpu", max_steps=2, tensorboard=False).run()
    assert first.status == "stopped" and first.step == 2 and (part / "checkpoints/step_0000002").is_dir()
    resumed_rows = []
    second = Trainer(cfg, part, device="cpu", resume=True, tensorboard=False, on_step=resumed_rows.append).run()
    assert second.status == "complete" and second.step == 4
    a, b = params_of(out / "checkpoints/step_0000004"), params_of(part / "checkpoints/step_0000004")
    assert a.keys() == b.keys()
    assert [k for k in a if not torch.equal(a[k], b[k])] == []
    assert [r["objective"] for r in resumed_rows] == [r["objective"] for r in rows[2:]]
    lines = (part / "metrics.csv").read_text().splitlines()
    assert [ln.split(",")[0] for ln in lines[1:]] == ["1", "2", "3", "4"]


def test_frozen_parameters_stay_bit_identical(straight):
    _, out, before, tr, _, _ = straight
    after = params_of(out / "checkpoints/step_0000004")
    frozen = set(tr.frozen)
    assert any(n.startswith("aggregator.frame_blocks.0.") for n in frozen)  # the regex pattern
    assert any(n.startswith("aggregator.patch_embed.") for n in frozen) and "aggregator.patch_embed.mask_token" in frozen
    assert [n for n in frozen if not torch.equal(after[n], before[n])] == []
    changed = [n for n in tr.trainable if not torch.equal(after[n], before[n])]
    assert len(changed) >= 0.95 * len(tr.trainable)


def test_the_saved_model_loads_strictly_and_carries_the_merge_config(straight):
    cfg, out, _, tr, _, _ = straight
    folder = out / "checkpoints/step_0000004"
    plain = VGGT.from_pretrained(str(folder / "model.safetensors"), config=VGGTConfig.tiny(), fp8="off")  # strict
    lite = load_trained(out)  # LATEST
    assert isinstance(lite, LiteVGGT) and lite.merge_config == MergeConfig.paper()
    sd = plain.state_dict()
    assert all(torch.equal(v, sd[k]) for k, v in lite.state_dict().items())
    assert all(torch.equal(p, sd[n]) for n, p in tr.model.named_parameters())
    lite.eval()
    pred = lite(torch.rand(1, 2, 3, 56, 56))
    assert bool(torch.isfinite(pred["depth"]).all()) and lite.last_merge_stats.plan_computations >= 1


def test_resume_refuses_another_config_and_a_corrupt_checkpoint(tmp_path, straight):
    from litevggt import CheckpointError

    cfg, out, *_ = straight
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    Trainer(cfg.replace(log_every=3, checkpoint_every=7), copy, device="cpu", resume=True, tensorboard=False)  # run-only keys
    digest = files_digest(copy)
    with pytest.raises(ResumeError, match=r"another configuration \(seed: 0 vs 1"):
        Trainer(cfg.replace(seed=1), copy, device="cpu", resume=True)
    state = copy / "checkpoints/step_0000004/state.pt"
    good = state.read_bytes()
    state.write_bytes(good[:200])  # truncated
    digest = files_digest(copy)
    with pytest.raises(ResumeError, match=r"cannot read the training state .*state\.pt"):
        Trainer(cfg, copy, device="cpu", resume=True)
    assert files_digest(copy) == digest  # nothing overwritten
    state.write_bytes(good)
    (copy / "checkpoints/step_0000004/model.safetensors").write_bytes(b"garbage")
    digest = files_digest(copy)
    with pytest.raises(CheckpointError, match="safetensors"):
        Trainer(cfg, copy, device="cpu", resume=True)
    assert files_digest(copy) == digest
    (tmp_path / "empty").mkdir()
    with pytest.raises(ResumeError, match="has no checkpoint"):
        Trainer(cfg, tmp_path / "empty", device="cpu", resume=True)


# ---------------------------------------------------------------------------------------- failures
def test_a_non_finite_loss_skips_the_step(tmp_path, caplog):
    tr = Trainer(tiny(3, max_consecutive_skips=2), tmp_path / "o", device="cpu", tensorboard=False)
    real = tr.loss
    calls = {"n": 0}

    def poisoned(preds, batch):
        out = dict(real(preds, batch))
        calls["n"] += 1
        if calls["n"] == 1:
            out["objective"] = out["objective"] * float("nan")
        return out

    tr.loss = poisoned
    before = {n: p.detach().clone() for n, p in tr.model.named_parameters()}
    with caplog.at_level("WARNING"):
        m1 = tr.train_step()
    assert m1["skipped"] == 1 and math.isnan(m1["objective"]) and "skipped" in caplog.text
    assert all(torch.equal(p, before[n]) for n, p in tr.model.named_parameters())
    assert tr.step == 1 and tr.position > 0  # the schedule and the data move on
    m2 = tr.train_step()
    assert m2["skipped"] == 0 and tr.counters["skipped"] == 1
    assert any(not torch.equal(p, before[n]) for n, p in tr.model.named_parameters())
    tr.loss = lambda p, b: {**real(p, b), "objective": real(p, b)["objective"] * float("inf")}
    tr.train_step()
    with pytest.raises(TrainingDiverged, match="2 optimiser steps in a row"):
        tr.train_step()


def test_configuration_errors_name_the_culprit(tmp_path):
    with pytest.raises(ValueError, match="unknown key 'modle'"):
        TrainConfig.from_dict({"modle": "tiny"})
    with pytest.raises(ValueError, match="unknown key 'data.frame'"):
        TrainConfig.from_dict({"data": {"frame": [2, 4]}})
    with pytest.raises(ValueError, match=r"unknown key 'data.sources\[0\].rooot'"):
        TrainConfig.from_dict({"data": {"sources": [{"kind": "scannet", "rooot": "x"}]}})
    with pytest.raises(ValueError, match="loss: depth config has an unknown key 'gama'"):
        TrainConfig.from_dict({"loss": {"depth": {"weight": 1.0, "gama": 1}}})
    with pytest.raises(ValueError, match="images_per_batch"):
        DataConfig(frames=(2, 8), images_per_batch=4)
    out = tmp_path / "o"
    with pytest.raises(ValueError, match="freeze pattern 'point_heads.*' matches no parameter"):
        Trainer(tiny(freeze=("point_heads.*", "track_head.*")), out, device="cpu")
    with pytest.raises(ValueError, match="track_head has .* trainable parameters but no loss term"):
        Trainer(tiny(freeze=("point_head.*",)), out, device="cpu")
    with pytest.raises(ValueError, match="no gradient-clip group.*'camera_head'"):
        Trainer(tiny().replace(optim=OptimConfig(clip={"aggregator": 1.0, "depth_head": 1.0})), out, device="cpu")
    assert not out.exists()  # refused before anything was written


def test_frame_pool_samples_are_subsets_of_one_render():
    """pool_frames: a scene's trajectory is rendered once and every sample draws its frames from it, in path
    order; the pool must hold the largest frame count."""
    from litevggt.train.data import SyntheticSource
    src_cfg = SourceConfig(num_scenes=2, cache=2, pool_frames=6, render_size=(42, 56))
    src = SyntheticSource(src_cfg, 56, seed=0)
    a = src.load(np.random.default_rng(1), 0, 3, "train")
    b = src.load(np.random.default_rng(2), 0, 4, "train")
    full = src._cached(("train", 0, 6))
    for s in (a, b):
        assert s.ids == sorted(s.ids) and len(set(s.ids)) == len(s.ids)
        np.testing.assert_array_equal(s.images, full.images[s.ids])
        np.testing.assert_array_equal(s.extrinsics, full.extrinsics[s.ids])
    assert len(src._cache) == 1  # one render for both samples
    with pytest.raises(ValueError, match="pool_frames"):
        DataConfig(sources=(SourceConfig(pool_frames=2),), image_size=56, frames=(2, 3), images_per_batch=6)
    with pytest.raises(ValueError, match="synthetic"):
        SourceConfig(kind="scannet", root="x", pool_frames=4)

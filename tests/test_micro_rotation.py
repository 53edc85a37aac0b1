"""Issue 24's pieces: the rotation targets' convention end to end, wide-baseline paths, varied rooms,
exact tracks and the pose / point summaries. Small renders only (seconds)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from litevggt.data.synthetic import Scene, load_textures, pinhole_intrinsics
from litevggt.data.wide import exact_tracks, random_varied_scene, relative_rotation_deg, wide_trajectory
from litevggt.eval import metrics as M
from litevggt.train.config import DataConfig, SourceConfig
from litevggt.train.data import TrainDataset
from litevggt.train.normalization import normalize_camera_extrinsics_and_points_batch
from litevggt.utils.geometry import extri_intri_to_pose_encoding, pose_encoding_to_extri_intri


def _rot_y(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def test_rotation_targets_round_trip_through_normalisation_and_the_pose_encoding():
    """GT cameras -> the trainer's normalisation -> the loss's pose encoding -> the decoder the evaluation
    uses: the rotation of every frame relative to frame 0 comes back, angle and axis, for rotations up
    to 170 degrees (a sign or transpose slip anywhere would flip the axis or change the angle)."""
    rng = np.random.default_rng(0)
    S = 6
    angles = [0, 10, 45, 90, 135, 170]
    R0 = M._project_so3(rng.normal(size=(3, 3)))
    E = np.zeros((S, 3, 4))
    for i, a in enumerate(angles):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        th = math.radians(a)
        Rrel = np.eye(3) + math.sin(th) * K + (1 - math.cos(th)) * K @ K
        E[i, :, :3] = Rrel @ R0
        E[i, :, 3] = rng.normal(size=3)
    H = W = 28
    Kmat = torch.tensor([[30.0, 0, W / 2], [0, 30.0, H / 2], [0, 0, 1]]).expand(1, S, 3, 3)
    Et = torch.from_numpy(E).float()[None]
    world = torch.from_numpy(rng.normal(size=(1, S, 4, 4, 3)) + np.array([0, 0, 5.0])).float()
    En, *_ = normalize_camera_extrinsics_and_points_batch(Et, world_points=world, point_masks=torch.ones(1, S, 4, 4, dtype=torch.bool))
    enc = extri_intri_to_pose_encoding(En, Kmat, (H, W))
    dec, _ = pose_encoding_to_extri_intri(enc.double(), (H, W))
    got = relative_rotation_deg(dec[0].numpy())
    np.testing.assert_allclose(got, angles, atol=0.05)
    # and the decoded relative rotations equal the GT's (axis and sign included)
    for i in range(S):
        want = E[i, :, :3] @ E[0, :, :3].T
        np.testing.assert_allclose(dec[0, i, :, :3].numpy(), want, atol=2e-3)


def test_wide_paths_spread_rotations_and_stay_in_free_space():
    scene = random_varied_scene(5)
    E = wide_trajectory(scene, 24, seed=5, dtype=torch.float64)
    R = E[:, :, :3]
    torch.testing.assert_close(R @ R.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(24, 3, 3), atol=1e-9, rtol=0)
    centres = -(R.transpose(1, 2) @ E[:, :, 3:])[..., 0]
    assert all(scene.camera_is_free(c.tolist(), margin=0.29) for c in centres)
    spans = [relative_rotation_deg(wide_trajectory(random_varied_scene(s), 24, seed=s)).max() for s in range(12)]
    assert max(spans) > 120 and min(spans) < 90  # wide, and spread over scenes (not one fixed magnitude)
    ang = relative_rotation_deg(E)
    assert np.all(np.diff(ang[: len(ang) // 2]) > -30)  # the heading sweeps; pitch and roll add jitter
    assert not torch.equal(E, wide_trajectory(scene, 24, seed=6, dtype=torch.float64))
    assert torch.equal(E, wide_trajectory(scene, 24, seed=5, dtype=torch.float64))


def test_varied_rooms_differ_and_render():
    a, b = random_varied_scene(1), random_varied_scene(2)
    assert a == random_varied_scene(1) and a != b
    sizes = {tuple(round(v, 2) for v in random_varied_scene(s).room_hi) for s in range(8)}
    walls = {random_varied_scene(s).walls.texture for s in range(30)}
    assert len(sizes) == 8 and len(walls) >= 3
    E = wide_trajectory(a, 3, seed=1)
    img, depth = a.render(E, pinhole_intrinsics(3, 28, 42, 65.0), 28, 42)
    assert torch.isfinite(depth).all() and (depth > 0.25).all() and (img.std(dim=(1, 2, 3)) > 0.01).all()


def test_exact_tracks_match_the_rendered_geometry():
    """A tracked point's depth in frame j equals the projected depth (visible) and its colour matches the
    query's; points leaving the image or hidden are invisible."""
    scene = Scene.random(3)
    from litevggt.data.synthetic import camera_trajectory

    E = camera_trajectory(scene, "orbit", 3, seed=3)
    K = pinhole_intrinsics(3, 42, 56, 65.0)
    img, depth = scene.render(E, K, 42, 56, textures=load_textures())
    q = torch.stack(torch.meshgrid(torch.arange(0, 56, 4.0), torch.arange(0, 42, 4.0), indexing="xy"), -1).reshape(-1, 2)
    tracks, vis = exact_tracks(depth, E, K, q)
    assert torch.equal(tracks[0], q) and vis[0].all()
    assert 0.3 < vis[2].float().mean() < 1.0  # the orbit turns: some points leave the view
    u, v = tracks[2][vis[2]].round().long().unbind(-1)
    src = img[0][:, q[vis[2], 1].long(), q[vis[2], 0].long()]
    dst = img[2][:, v, u]
    assert (src - dst).abs().mean() < 0.06  # the same surface point (Lambert shading, nearest pixel)
    wrong = img[2][:, v.flip(0), u.flip(0)]
    assert (src - wrong).abs().mean() > 2 * (src - dst).abs().mean()


def test_pose_accuracy_and_aligned_chamfer():
    rng = np.random.default_rng(1)
    S = 5
    E = np.zeros((S, 3, 4))
    for i in range(S):
        E[i, :, :3] = _rot_y(20 * i)
        E[i, :, 3] = rng.normal(size=3)
    perfect = M.pose_accuracy(E, E)
    assert perfect["rra@5"] == perfect["rta@5"] == perfect["auc@30"] == 100.0 and perfect["rot_err_first"] < 1e-6
    ident = np.tile(np.eye(4)[:3], (S, 1, 1))
    r = M.pose_accuracy(ident, E)
    np.testing.assert_allclose(r["rot_err_first"], np.mean([20, 40, 60, 80]), atol=1e-6)  # identity: the true angles
    assert r["auc@30"] == 0.0 and r["rta@30"] == 0.0
    pts = rng.normal(size=(2, 8, 8, 3))
    moved = 2.0 * pts @ _rot_y(30).T + 1.0
    c = M.aligned_chamfer(moved, pts)
    assert c["chamfer"] < 1e-9 and c["pixel_err"] < 1e-9
    noisy = M.aligned_chamfer(moved + rng.normal(scale=0.1, size=moved.shape), pts)
    assert noisy["chamfer"] > 0.01


def test_training_source_with_varied_rooms_and_wide_paths():
    src = SourceConfig(num_scenes=2, cache=2, pool_frames=6, render_size=(28, 28), rooms="varied", trajectories=("wide",))
    cfg = DataConfig(sources=(src,), image_size=28, frames=(2, 4), images_per_batch=4, aspects=(0.5, 1.0),
                     color_jitter=None, val_frames=4)
    ds = TrainDataset(cfg, seed=1)
    s = ds[(0, 4, 1.0)]
    assert s["images"].shape == (4, 3, 28, 28) and "varied" in s["seq_name"] and "wide" in s["seq_name"]
    assert s["point_masks"].float().mean() > 0.99
    with pytest.raises(ValueError, match="rooms"):
        SourceConfig(rooms="castle")
    with pytest.raises(ValueError, match="trajectories"):
        SourceConfig(trajectories=("spiral",))


def test_patch_correspondences_agree_with_exact_tracks():
    """The attention-correspondence targets (patch level, from the normalised batch) are the exact
    tracks of the patch centres into frame 0."""
    from litevggt.data.synthetic import camera_trajectory
    from litevggt.train.aux import patch_correspondences
    from litevggt.train.data import depth_to_points

    scene = Scene.random(4)
    E = camera_trajectory(scene, "handheld", 3, seed=4)
    K = pinhole_intrinsics(3, 42, 56, 65.0)
    _, depth = scene.render(E, K, 42, 56, textures=load_textures())
    cam, world, valid = depth_to_points(depth.numpy(), E.double().numpy(), K.double().numpy())
    w = torch.from_numpy(world).float()[None]
    En, _, wn, dn = normalize_camera_extrinsics_and_points_batch(
        E[None], cam_points=torch.from_numpy(cam).float()[None], world_points=w, depths=depth[None],
        point_masks=torch.from_numpy(valid)[None])
    target, vis = patch_correspondences(wn, torch.from_numpy(valid)[None], dn, K[None], patch=14)
    assert torch.equal(target[0, 0], torch.arange(12)) and vis[0, 0].all()  # frame 0 maps onto itself
    cy, cx = torch.meshgrid(torch.arange(3) * 14 + 7, torch.arange(4) * 14 + 7, indexing="ij")
    q = torch.stack([cx.reshape(-1), cy.reshape(-1)], -1).float()
    for j in (1, 2):
        tr, tv = exact_tracks(depth, E, K, q, frame=j, rel_tol=0.03)
        want = (tr[0, :, 1].round().long() // 14).clamp(max=2) * 4 + (tr[0, :, 0].round().long() // 14).clamp(max=3)
        assert torch.equal(vis[0, j], tv[0])
        assert torch.equal(target[0, j][tv[0]], want[tv[0]])
        assert tv[0].any()


def test_aux_config_is_checked_and_old_runs_keep_their_resolved_config():
    from litevggt.train.config import TrainConfig

    base = dict(model="tiny", merge="none", data=DataConfig(image_size=28, frames=(2, 2), images_per_batch=2,
                                                            aspects=(1.0, 1.0)))
    plain = TrainConfig(**base)
    d = plain.to_dict()
    assert "aux" not in d and "rooms" not in d["data"]["sources"][0]  # what runs before issue 24 recorded
    assert TrainConfig.from_dict(d) == plain
    ok = TrainConfig(**base, aux={"attention_correspondence": {"weight": 0.5, "layer": 0, "heads": [1]}})
    assert TrainConfig.from_dict(ok.to_dict()) == ok
    with pytest.raises(ValueError, match="unknown aux"):
        TrainConfig(**base, aux={"flow": {}})
    with pytest.raises(ValueError, match="weight"):
        TrainConfig(**base, aux={"attention_correspondence": {"weight": -1}})
    with pytest.raises(ValueError, match="merge"):
        TrainConfig(**dict(base, merge="paper"), aux={"attention_correspondence": {}})

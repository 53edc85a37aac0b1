"""Known-answer tests of litevggt.eval.metrics (and cross-checks against open3d / evo when installed)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from litevggt.eval import metrics as M
from conftest import optional_import


def _rot(axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    a = math.radians(deg)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K


def _random_rotation(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _grid(n=6, spacing=1.0):
    g = np.arange(n) * spacing
    return np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)


def _trajectory(S=8, seed=0):
    """Camera-from-world extrinsics [S, 3, 4] on a noisy arc, looking around."""
    rng = np.random.default_rng(seed)
    E = []
    for i in range(S):
        R = _rot([0, 1, 0], 12 * i) @ _rot(rng.normal(size=3), 3)
        c = np.array([2 * math.cos(0.3 * i), 0.2 * math.sin(i), 2 * math.sin(0.3 * i)]) + rng.normal(0, 0.05, 3)
        E.append(np.concatenate([R, (-R @ c)[:, None]], 1))
    return np.stack(E)


# ------------------------------------------------------------------------------------------------ clouds
@pytest.mark.usefixtures("needs_scipy")
def test_identical_clouds_give_zero():
    p = np.random.default_rng(0).uniform(-1, 1, (500, 3))
    assert M.accuracy(p, p) == 0.0
    assert M.completeness(p, p) == 0.0
    assert M.chamfer_distance(p, p) == 0.0
    assert M.overall(0.0, 0.0) == 0.0
    assert M.normal_consistency(p, p) == pytest.approx(1.0)
    assert M.precision_recall_f1(p, p, 1e-6) == (100.0, 100.0, 100.0)
    assert M.scannet_chamfer(p, p) == 0.0


@pytest.mark.usefixtures("needs_scipy")
def test_known_offset_gives_the_offset():
    p = _grid(6, 1.0)
    q = p + np.array([0.0, 0.0, 0.1])  # every point's nearest neighbour is its own shifted copy
    assert M.accuracy(q, p) == pytest.approx(0.1)
    assert M.completeness(q, p) == pytest.approx(0.1)
    assert M.accuracy(q, p, median=True) == pytest.approx(0.1)
    assert M.chamfer_distance(q, p, max_dist=None) == pytest.approx(0.2)  # the sum of the two means
    assert M.chamfer_distance(q, p, max_dist=0.05) == pytest.approx(0.1)  # each clipped at 0.05
    assert M.precision_recall_f1(q, p, 0.11) == pytest.approx((100.0, 100.0, 100.0))
    assert M.precision_recall_f1(q, p, 0.09) == (0.0, 0.0, 0.0)
    f = M.scaled_f1(q, p, 0.015)  # x5 = 0.075 < 0.1 < x10 = 0.15
    assert f == {"f1_x5": 0.0, "f1_x10": pytest.approx(100.0)}


@pytest.mark.usefixtures("needs_scipy")
def test_partial_overlap_precision_recall():
    p = _grid(4, 1.0)  # 64 points
    extra = p[:16] + np.array([10.0, 0, 0])  # 16 far outliers in the prediction
    pred = np.concatenate([p, extra])
    prec, rec, f1 = M.precision_recall_f1(pred, p, 0.5)
    assert prec == pytest.approx(100 * 64 / 80) and rec == pytest.approx(100.0)
    assert f1 == pytest.approx(2 * prec * rec / (prec + rec))


@pytest.mark.usefixtures("needs_scipy")
def test_normals_and_normal_consistency_of_tilted_planes():
    rng = np.random.default_rng(1)
    xy = rng.uniform(-1, 1, (2000, 2))
    plane = np.c_[xy, np.zeros(len(xy))]
    n = M.estimate_normals(plane, k=20)
    assert np.allclose(np.abs(n[:, 2]), 1.0, atol=1e-9)
    tilted = plane @ _rot([1, 0, 0], 30).T
    assert M.normal_consistency(tilted, plane, k=20) == pytest.approx(math.cos(math.radians(30)), abs=1e-6)


def test_voxel_downsample_matches_brute_force():
    rng = np.random.default_rng(2)
    p = rng.uniform(0, 1, (3000, 3))
    v = 0.13
    out = M.voxel_downsample(p, v)
    origin = p.min(0) - v / 2
    buckets = {}
    for x in p:
        buckets.setdefault(tuple(np.floor((x - origin) / v).astype(int)), []).append(x)
    ref = np.array([np.mean(buckets[k], 0) for k in sorted(buckets)])
    assert out.shape == ref.shape
    assert np.allclose(out, ref)
    pts, cols = M.voxel_downsample(p, v, colors=p[:, :1])
    assert np.allclose(cols[:, 0], pts[:, 0])


def test_random_subsample_is_the_seeded_legacy_choice():
    p = np.arange(1000 * 3).reshape(1000, 3)
    a = M.random_subsample(p, 100, seed=33)
    assert np.array_equal(a, p[np.random.RandomState(33).choice(1000, 100, replace=False)])
    assert np.array_equal(a, M.random_subsample(p, 100, seed=33))
    assert M.random_subsample(p, 5000, seed=33) is p


def test_bad_inputs_are_clear():
    with pytest.raises(ValueError, match=r"\[N, 3\]"):
        M.accuracy(np.zeros((3, 2)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="NaN"):
        M.accuracy(np.full((3, 3), np.nan), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="empty"):
        M.completeness(np.zeros((0, 3)), np.zeros((3, 3)))


# ------------------------------------------------------------------------------------------------ alignment
@pytest.mark.parametrize("with_scale", [True, False])
def test_umeyama_recovers_a_known_transform(with_scale):
    rng = np.random.default_rng(3)
    src = rng.normal(size=(200, 3))
    R, s, t = _random_rotation(rng), (2.5 if with_scale else 1.0), rng.normal(size=3)
    dst = s * src @ R.T + t
    sim = M.umeyama(src, dst, with_scale=with_scale)
    assert sim.scale == pytest.approx(s, rel=1e-10)
    assert np.allclose(sim.rotation, R, atol=1e-10) and np.allclose(sim.translation, t, atol=1e-10)
    assert np.allclose(sim.apply(src), dst, atol=1e-9)
    assert np.allclose(sim.inverse().apply(dst), src, atol=1e-9)
    assert np.allclose(sim.compose(sim.inverse()).matrix(), np.eye(4), atol=1e-9)


def test_umeyama_returns_a_proper_rotation_for_a_mirror():
    rng = np.random.default_rng(4)
    src = rng.normal(size=(100, 3))
    sim = M.umeyama(src, src * np.array([1, 1, -1]))
    assert np.linalg.det(sim.rotation) == pytest.approx(1.0)


@pytest.mark.usefixtures("needs_scipy")
def test_icp_recovers_a_small_rigid_motion():
    rng = np.random.default_rng(5)
    # three orthogonal textured planes: a well-constrained cloud
    a = rng.uniform(0, 1, (1500, 2))
    cloud = np.concatenate([np.c_[a, np.zeros(1500)], np.c_[a[:, :1], np.zeros(1500), a[:, 1:]],
                            np.c_[np.zeros(1500), a]]) + 0.05 * np.sin(7 * a.sum(1)).repeat(3)[:, None]
    R, t = _rot([1, 2, 3], 2.0), np.array([0.02, -0.01, 0.015])
    moved = cloud @ R.T + t
    T, info = M.icp(moved, cloud, max_correspondence_distance=0.1, max_iterations=60)
    assert np.allclose(T.apply(moved), cloud, atol=1e-5)
    assert info["fitness"] == pytest.approx(1.0) and info["inlier_rmse"] < 1e-5


# ------------------------------------------------------------------------------------------------ cameras
def test_camera_metrics_are_zero_for_a_similar_trajectory():
    rng = np.random.default_rng(6)
    gt = _trajectory(10)
    sim = M.Similarity(0.37, _random_rotation(rng), rng.normal(size=3))
    pred = sim.inverse().transform_extrinsics(gt)  # the same cameras in another similarity frame
    assert np.allclose(M.camera_centers(pred), sim.inverse().apply(M.camera_centers(gt)))
    assert M.ate(pred, gt) == pytest.approx(0.0, abs=1e-9)
    assert M.are(pred, gt) == pytest.approx(0.0, abs=1e-5)
    rt, rr = M.rpe(pred, gt)
    assert rt == pytest.approx(0.0, abs=1e-9) and rr == pytest.approx(0.0, abs=1e-5)
    r, t = M.relative_pose_errors(pred, gt)  # gauge invariant: no alignment needed
    assert r.shape == (45,) and np.all(r < 1e-5) and np.all(t < 1e-5)
    assert M.pose_auc(r, t) == {"auc@3": 100.0, "auc@5": 100.0, "auc@15": 100.0, "auc@20": 100.0, "auc@30": 100.0}


def test_ate_of_a_known_offset():
    gt = _trajectory(6)
    pred = gt.copy()
    # move every centre by +d along its own camera x axis: no similarity undoes alternating offsets
    d = 0.1 * np.array([1, -1, 1, -1, 1, -1])
    pred[:, 0, 3] -= d  # t_new = t - d e_x  => centre moves by +d R^T e_x
    assert M.ate(pred, gt, align=False) == pytest.approx(0.1)
    assert M.ate(pred, gt) <= 0.1 + 1e-12  # alignment can only reduce it


def test_relative_pose_errors_take_rotation_and_translation_direction():
    E0 = np.concatenate([np.eye(3), np.zeros((3, 1))], 1)
    E1 = np.concatenate([np.eye(3), np.array([[0.0], [0.0], [1.0]])], 1)
    gt = np.stack([E0, E1])
    roll = np.stack([E0, np.concatenate([_rot([0, 0, 1], 10), E1[:, 3:]], 1)])  # 10 deg about the baseline
    r, t = M.relative_pose_errors(roll, gt)
    assert r[0] == pytest.approx(10.0) and t[0] == pytest.approx(0.0, abs=1e-6)
    turned = np.stack([E0, np.concatenate([np.eye(3), _rot([0, 1, 0], 20) @ E1[:, 3:]], 1)])
    r, t = M.relative_pose_errors(turned, gt)
    assert r[0] == pytest.approx(0.0, abs=1e-6) and t[0] == pytest.approx(20.0)
    flipped = np.stack([E0, np.concatenate([np.eye(3), -E1[:, 3:]], 1)])
    assert M.relative_pose_errors(flipped, gt)[1][0] == pytest.approx(0.0, abs=1e-6)  # sign ambiguity
    assert M.relative_pose_errors(flipped, gt, ambiguity=False)[1][0] == pytest.approx(180.0)
    # AUC takes the max of the two: 20 deg fails AUC@15 bins 1..15 entirely
    assert M.pose_auc([0.0], [20.0], (15, 30))["auc@15"] == 0.0


def test_auc_of_known_error_distributions():
    # uniform errors on [0, 60): frac(err < k) = k / 60 exactly (N = 6000), so AUC@T = 100 (T + 1) / 120
    N = 6000
    e = 60.0 * (np.arange(N) + 0.5) / N
    auc = M.pose_auc(e, np.zeros(N), (5, 15, 30))
    for T in (5, 15, 30):
        assert auc[f"auc@{T}"] == pytest.approx(100.0 * (T + 1) / 120.0)
    # a constant error c (not an integer): AUC@T = 100 (T - floor(c)) / T
    for c in (0.4, 2.5, 12.7):
        auc = M.pose_auc(np.full(10, c), np.zeros(10), (3, 5, 15, 30))
        for T in (3, 5, 15, 30):
            assert auc[f"auc@{T}"] == pytest.approx(100.0 * max(T - math.floor(c), 0) / T)
    # histograms pool exactly: two halves give the AUC of the whole
    h1, h2 = M.auc_histogram(e[:N // 2], np.zeros(N // 2)), M.auc_histogram(e[N // 2:], np.zeros(N // 2))
    assert M.auc_from_histogram(h1 + h2, N, 30) == pytest.approx(M.pose_auc(e, np.zeros(N), (30,))["auc@30"])


def test_align_cameras_on_a_straight_path_uses_orientations():
    rng = np.random.default_rng(7)
    gt = []
    for i in range(5):
        R = _rot(rng.normal(size=3), 20)
        c = np.array([0.5 * i, 0.0, 0.0])  # collinear centres
        gt.append(np.concatenate([R, (-R @ c)[:, None]], 1))
    gt = np.stack(gt)
    sim = M.Similarity(1.7, _random_rotation(rng), rng.normal(size=3))
    pred = sim.inverse().transform_extrinsics(gt)
    est = M.align_cameras(pred, gt)
    assert est.scale == pytest.approx(1.7) and np.allclose(est.rotation, sim.rotation, atol=1e-9)
    assert M.ate(pred, gt) == pytest.approx(0.0, abs=1e-9)
    assert M.are(pred, gt) == pytest.approx(0.0, abs=1e-5)


# ------------------------------------------------------------------------------------------------ references
def test_cross_check_against_open3d():
    o3d = optional_import("open3d", "the Chamfer / voxel cross-check needs it")
    optional_import("scipy.spatial", "litevggt.eval's Chamfer distance uses scipy's cKDTree")
    rng = np.random.default_rng(8)
    a, b = rng.uniform(0, 1, (2000, 3)), rng.uniform(0, 1, (1500, 3)) + 0.02
    pa, pb = o3d.geometry.PointCloud(), o3d.geometry.PointCloud()
    pa.points, pb.points = o3d.utility.Vector3dVector(a), o3d.utility.Vector3dVector(b)
    d1 = np.asarray(pa.compute_point_cloud_distance(pb))
    d2 = np.asarray(pb.compute_point_cloud_distance(pa))
    assert M.chamfer_distance(a, b, max_dist=None) == pytest.approx(d1.mean() + d2.mean())
    down = np.asarray(pa.voxel_down_sample(0.1).points)
    ours = M.voxel_downsample(a, 0.1)
    assert len(down) == len(ours)
    assert np.allclose(np.sort(down, axis=0), np.sort(ours, axis=0), atol=1e-9)


def test_cross_check_against_evo():
    evo_metrics = optional_import("evo.core.metrics", "the ATE / RPE cross-check needs evo")
    optional_import("evo.core.sync", "the ATE / RPE cross-check needs evo")
    PoseTrajectory3D = optional_import("evo.core.trajectory", "the ATE / RPE cross-check needs evo").PoseTrajectory3D

    gt = _trajectory(12, seed=1)
    noisy = gt.copy()
    noisy[:, :, 3] += np.random.default_rng(9).normal(0, 0.05, (12, 3))
    P_gt = np.linalg.inv(M.to_4x4(gt))
    P_est = np.linalg.inv(M.to_4x4(noisy))
    ts = np.arange(12, dtype=float)
    ref, est = PoseTrajectory3D(poses_se3=list(P_gt), timestamps=ts), PoseTrajectory3D(poses_se3=list(P_est), timestamps=ts)
    est.align(ref, correct_scale=True)
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    assert M.ate(noisy, gt) == pytest.approx(ape.get_statistic(evo_metrics.StatisticsType.rmse), rel=1e-6)

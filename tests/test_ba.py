"""Bundle adjustment (``litevggt.ba``, ``reconstruct --ba``) against rendered scenes with exact ground truth."""

import json
import sys

import cv2
import numpy as np
import pytest
import torch

from conftest import optional_import, run_cli as run
from litevggt.ba import (BAOptions, HeadTracker, Tracks, detect_keypoints, patch_ncc, query_frames, refine_cameras,
                         reprojection_errors, track_opencv, triangulate)
from litevggt.data.synthetic import render_scene, write_image_folder
from litevggt.eval import metrics as M
from litevggt.io import read_cameras_json

pycolmap = optional_import("pycolmap", "bundle adjustment needs pycolmap: pip install 'litevggt[ba]'; "
                                        "the test extra installs it")


def _cam_errors(E, gt):
    r, t = M.relative_pose_errors(E, gt)
    return float(r.mean()), float(t.mean())


@pytest.fixture(scope="module")
def orbit():
    return render_scene(num_frames=8, height=210, width=280, trajectory="orbit", seed=3)


def _perturbed(scene, seed=0, rot=0.02, trans=0.03):
    E = scene.extrinsics.double().numpy().copy()
    rng = np.random.default_rng(seed)
    for s in range(1, E.shape[0]):  # frame 0 stays (the gauge)
        R, _ = cv2.Rodrigues(rng.normal(0, rot, 3))
        E[s, :, :3] = R @ E[s, :, :3]
        E[s, :, 3] += rng.normal(0, trans, 3)
    return E


def test_triangulate_exact_and_errors():
    rng = np.random.default_rng(0)
    scene = render_scene(num_frames=4, height=42, width=56, seed=1)
    E, K = scene.extrinsics.double().numpy(), scene.intrinsics.double().numpy()
    X = scene.points.double().numpy()[:50]
    cam = np.einsum("sij,tj->tsi", E[:, :, :3], X) + E[None, :, :, 3]
    xy = np.einsum("sij,tsj->tsi", K[:, :2, :2], cam[..., :2] / cam[..., 2:]) + K[None, :, :2, 2]
    mask = rng.random(xy.shape[:2]) < 0.8
    mask[:, :2] = True
    X2 = triangulate(xy, mask, E, K)
    in_front = (cam[..., 2] > 0).all(1)
    np.testing.assert_allclose(X2[in_front], X[in_front], atol=1e-6)
    err = reprojection_errors(X2, xy, E, K)
    assert np.nanmax(err[in_front]) < 1e-4
    xy_bad = xy.copy()
    xy_bad[:, 1, 1] += 3.0  # 3 px in y in frame 1
    assert np.isclose(np.median(reprojection_errors(X, xy_bad, E, K)[in_front, 1]), 3.0)
    one = mask.copy()
    one[0] = False
    one[0, 0] = True
    assert np.isnan(triangulate(xy, one, E, K)[0]).all()  # one observation: no point


def test_query_frames_and_keypoints(orbit):
    assert query_frames(8, 4) == [0, 2, 5, 7] and query_frames(3, 10) == [0, 1, 2] and query_frames(5, 1) == [0]
    img = (orbit.images[0].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
    for det in ("gftt", "sift", "orb"):
        kp = detect_keypoints(img, 100, det)
        assert 10 <= len(kp) <= 100, det
        assert (kp >= 0).all() and (kp[:, 0] <= 279).all() and (kp[:, 1] <= 209).all()
    flat = np.full((50, 60, 3), 128, np.uint8)
    assert len(detect_keypoints(flat, 100, "gftt")) == 0


def test_opencv_tracks_follow_the_ground_truth(orbit):
    """LK tracks land where the exact depth and cameras project the query pixel (corners often sit on depth
    edges, where the rounded pixel's depth is off: median within 1.5 px, a quarter within 0.5 px)."""
    img = orbit.images.permute(0, 2, 3, 1).numpy()
    q = 2
    kp = detect_keypoints(img[q], 200, "gftt")
    tr = track_opencv(img, q, kp)
    E, K, D = orbit.extrinsics.double().numpy(), orbit.intrinsics.double().numpy(), orbit.depth.double().numpy()
    z = D[q][np.round(kp[:, 1]).astype(int), np.round(kp[:, 0]).astype(int)]
    cam = np.concatenate([(kp - K[q, :2, 2]) / np.diag(K[q])[:2], np.ones((len(kp), 1))], 1) * z[:, None]
    X = (cam - E[q, :, 3]) @ E[q, :, :3]  # world = R^T (cam - t)
    err = reprojection_errors(X, tr.xy, E, K)
    ok = tr.vis > 0
    assert ok[:, q].all() and ok.mean() > 0.5
    assert np.median(err[ok]) < 1.5 and np.percentile(err[ok], 25) < 0.5
    ncc = patch_ncc((img * 255).round().astype(np.uint8), tr)
    assert np.median(ncc[ok]) > 0.75
    xy = tr.xy.copy()
    xy[:, q + 2] = tr.xy[::-1, q + 2]  # another track's point in frame q + 2: patches disagree
    shuffled = Tracks(xy, tr.vis, tr.conf, tr.query_frame)
    assert np.median(patch_ncc((img * 255).round().astype(np.uint8), shuffled)[:, q + 2]) < 0.3


def test_ba_refines_perturbed_ground_truth_cameras(orbit):
    img = orbit.images.permute(0, 2, 3, 1).numpy()
    gt = orbit.extrinsics.double().numpy()
    E0 = _perturbed(orbit)
    res = refine_cameras(img, E0, orbit.intrinsics.double().numpy(), BAOptions(shared_camera=True))
    st = res.stats
    assert res.applied, res.reason
    assert st["tracks_used"] >= 100 and st["observations"] >= 3 * st["tracks_used"]
    assert st["reproj_error_after_px"]["mean"] < 0.5 * st["reproj_error_before_px"]["mean"]
    r0, t0 = _cam_errors(E0, gt)
    r1, t1 = _cam_errors(res.extrinsics, gt)
    assert r1 < 0.5 * r0 and t1 < 0.5 * t0, (r0, t0, r1, t1)
    assert r1 < 0.5 and t1 < 3.0
    np.testing.assert_allclose(res.extrinsics[0], E0[0], atol=1e-9)  # the gauge: the first camera stays
    assert res.points.shape == (st["tracks_used"], 3) and res.colors.dtype == np.uint8
    assert len(res.point_index) == st["observations"] and res.errors.max() <= 8.0


def test_ba_does_not_worsen_the_micro_models_cameras():
    """The shipped micro model's predictions on held-out rendered scenes, refined: the rotation error
    against the exact ground truth goes down on average, the reprojection error everywhere."""
    import litevggt
    from litevggt.utils.geometry import pose_encoding_to_extri_intri

    model = litevggt.LiteVGGT.from_vggt("micro").eval()
    before, after = [], []
    for seed, traj in [(7, "orbit"), (13, "walk"), (19, "handheld")]:
        sc = render_scene(num_frames=8, height=84, width=112, seed=seed, trajectory=traj)
        with torch.inference_mode():
            pred = model(sc.images)
        E, K = pose_encoding_to_extri_intri(pred["pose_enc"].double(), (84, 112))
        res = refine_cameras(sc.images.permute(0, 2, 3, 1).numpy(), E[0].numpy(), K[0].numpy(),
                             BAOptions(shared_camera=True))
        gt = sc.extrinsics.double().numpy()
        before.append(_cam_errors(E[0].numpy(), gt))
        after.append(_cam_errors(res.extrinsics, gt))
        assert res.stats["reproj_error_after_px"]["mean"] <= res.stats["reproj_error_before_px"]["mean"]
    b, a = np.mean(before, 0), np.mean(after, 0)
    assert a[0] < b[0] and a[1] <= b[1] * 1.05, (before, after)


def test_head_tracker_puts_the_query_frame_first(orbit):
    """Tracks from a query frame q != 0 start at the query points in frame q (the permutation is undone)."""
    import litevggt
    from litevggt.ba import load_track_head

    cfg = litevggt.VGGTConfig.tiny()
    model = litevggt.VGGT(cfg).eval()
    head, trained = load_track_head(cfg, None, "cpu", (112, 140))
    assert trained is False
    model.track_head = head
    sc = render_scene(num_frames=3, height=112, width=140, seed=2)
    kp0 = np.array([[30.0, 40.0], [70.0, 50.0]])
    ht = HeadTracker(model, kp0)
    with torch.inference_mode(), ht:
        pred = model(sc.images, query_points=ht.query_points)
    assert ht.fmaps is not None and ht.fmaps.shape[1] == 3
    pts = np.array([[10.0, 20.0], [100.0, 80.0], [60.0, 60.0]])
    tr = ht(2, pts)
    np.testing.assert_allclose(tr.xy[:, 2], pts, atol=1e-4)
    assert tr.xy.shape == (3, 3, 2) and (tr.query_frame == 2).all()
    t0 = ht(0, kp0, pred)
    np.testing.assert_allclose(t0.xy[:, 0], kp0, atol=1e-4)
    np.testing.assert_allclose(t0.xy, ht(0, kp0).xy, atol=1e-4)  # the forward's tracks = the tracker's own


# ---------------------------------------------------------------------------------------------- command line
@pytest.fixture(scope="module")
def walk_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("walk")
    sc = render_scene(num_frames=8, height=84, width=112, seed=19, trajectory="handheld")
    write_image_folder(sc, d)
    return d, sc


def _reconstruct(walk_dir, out, capsys, *extra):
    d, sc = walk_dir
    code, outp, err = run(["reconstruct", str(d / "frame_*.png"), "--out", str(out), *extra], capsys)
    assert code == 0, err
    return json.loads((out / "summary.json").read_text()), outp


@pytest.mark.parametrize("merge", ["ga", "none"])
def test_cli_ba_writes_a_refined_colmap_model(walk_dir, tmp_path, capsys, merge):
    d, sc = walk_dir
    gt = sc.extrinsics.double().numpy()
    plain, _ = _reconstruct(walk_dir, tmp_path / "plain", capsys, "--merge", merge)
    s, printed = _reconstruct(walk_dir, tmp_path / "ba", capsys, "--merge", merge, "--ba")
    b = s["ba"]
    assert b["applied"], b["reason"]
    assert b["tracker"] == "opencv" and b["track_head_trained"] is False  # micro: no trained track head
    assert b["tracks_used"] >= 50 and b["reproj_error_after_px"]["mean"] < b["reproj_error_before_px"]["mean"]
    assert b["time_s"] > 0 and "ba_s" in s["timing_s"] and "bundle adjustment (opencv)" in printed
    rec = pycolmap.Reconstruction(str(tmp_path / "ba" / "sparse" / "0"))
    assert rec.num_reg_images() == 8 and rec.num_cameras() == 1  # one input size: one shared camera
    assert rec.num_points3D() == b["points"] == s["points"]["sparse"]
    assert rec.compute_num_observations() == b["observations"]
    assert rec.compute_mean_reprojection_error() < 1.0  # in the original photos' pixels (here the same size)
    E_ba = read_cameras_json(tmp_path / "ba" / "cameras.json")["camera_from_world"][:, :3]
    E_plain = read_cameras_json(tmp_path / "plain" / "cameras.json")["camera_from_world"][:, :3]
    for i in range(8):  # pycolmap's view of the written cameras = cameras.json
        np.testing.assert_allclose(rec.image(i + 1).cam_from_world().matrix(), E_ba[i], atol=1e-6)
    rb, tb = _cam_errors(E_ba, gt)
    rp, tp = _cam_errors(E_plain, gt)
    assert rb < rp and tb < tp, (rp, tp, rb, tb)


def test_cli_ba_text_format_and_original_cameras(scene_dir, tmp_path, capsys):
    """Text model; photos of 112x140 fed at 84 px wide: observations are written in the photos' pixels."""
    out = tmp_path / "txt"
    code, _, err = run(["reconstruct", str(scene_dir / "frame_*.png"), "--out", str(out), "--ba", "--colmap-format",
                        "txt", "--resolution", "84", "--ba-query-frames", "4"], capsys)
    assert code == 0, err
    assert (out / "sparse/0/points3D.txt").is_file() and not (out / "sparse/0/points3D.bin").exists()
    b = json.loads((out / "summary.json").read_text())["ba"]
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert rec.num_points3D() == b["points"]
    cam = rec.camera(1)
    assert (cam.width, cam.height) == (140, 112)
    if b["points"]:  # the reprojection in the photos is the model-resolution one scaled by 140/84
        assert rec.compute_mean_reprojection_error() < 140 / 84 * 8.0


def test_cli_ba_untrained_head_runs_and_does_no_harm(walk_dir, tmp_path, capsys):
    d, sc = walk_dir
    gt = sc.extrinsics.double().numpy()
    plain, _ = _reconstruct(walk_dir, tmp_path / "plain", capsys)
    s, _ = _reconstruct(walk_dir, tmp_path / "head", capsys, "--ba", "--ba-tracker", "head")
    b = s["ba"]
    assert b["tracker"] == "head" and b["track_head_trained"] is False and b["tracks"] > 0
    E_h = read_cameras_json(tmp_path / "head" / "cameras.json")["camera_from_world"][:, :3]
    E_p = read_cameras_json(tmp_path / "plain" / "cameras.json")["camera_from_world"][:, :3]
    rh, th = _cam_errors(E_h, gt)
    rp, tp = _cam_errors(E_p, gt)
    assert rh <= rp + 0.5 and th <= tp + 1.0, (rp, tp, rh, th)
    assert b["reproj_error_after_px"]["mean"] <= b["reproj_error_before_px"]["mean"] or not b["applied"]


def test_cli_ba_without_pycolmap_says_what_to_install(scene_dir, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "pycolmap", None)  # import pycolmap -> ImportError
    code, _, err = run(["reconstruct", str(scene_dir), "--out", str(tmp_path / "x"), "--ba"], capsys)
    assert code == 2
    assert "pip install 'litevggt[ba]'" in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "x").exists()


def test_ba_options_are_checked():
    with pytest.raises(ValueError, match="detector"):
        BAOptions(detector="akaze")
    with pytest.raises(ValueError, match="min_track_length"):
        BAOptions(min_track_length=1)
    with pytest.raises(ValueError, match="max_reproj_error"):
        BAOptions(max_reproj_error=0)

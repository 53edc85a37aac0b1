"""The GLB scene (``litevggt.io.glb``, ``reconstruct --glb``), read back with trimesh."""

import json
import sys

import numpy as np
import pytest

from conftest import optional_import, run_cli as run
from litevggt.io.glb import OPENCV_TO_GLTF, write_glb

trimesh = optional_import("trimesh", "the GLB export needs trimesh: pip install 'litevggt[glb]'; "
                                      "the test extra installs it")


def _cams(S=3):
    E = np.zeros((S, 3, 4))
    for i in range(S):
        E[i, :, :3] = np.eye(3)
        E[i, :, 3] = [-0.5 * i, 0.0, 0.0]  # camera i at x = 0.5 i
    K = np.tile(np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]]), (S, 1, 1))
    return E, K


def _split(scene):
    clouds = [g for g in scene.geometry.values() if isinstance(g, trimesh.PointCloud)]
    cams = {n: g for n, g in scene.geometry.items() if n.startswith("camera_")}
    return clouds, cams


def test_glb_roundtrip_counts_orientation_and_bound(tmp_path):
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(5000, 3)) + [0, 0, 4]  # in front of camera 0 (OpenCV: +z forward)
    pts[0] = [0.0, -1.0, 4.0]  # above the optical axis (OpenCV: y down)
    cols = rng.integers(0, 256, (5000, 3)).astype(np.uint8)
    E, K = _cams()
    info = write_glb(tmp_path / "s.glb", pts, cols, E, K, (48, 64), max_points=1000)
    assert info == {"points": 1000, "cameras": 3, "bytes": (tmp_path / "s.glb").stat().st_size}
    scene = trimesh.load(str(tmp_path / "s.glb"))
    clouds, cams = _split(scene)
    assert len(clouds) == 1 and len(clouds[0].vertices) == 1000
    assert sorted(cams) == ["camera_000", "camera_001", "camera_002"]
    v = np.asarray(clouds[0].vertices)
    # glTF: y up, the first camera looks along -z
    assert np.median(v[:, 2]) < -3 and abs(np.median(v[:, 1])) < 0.5
    full = write_glb(tmp_path / "all.glb", pts, cols, E, K, (48, 64), max_points=10_000)
    assert full["points"] == 5000
    clouds, cams = _split(trimesh.load(str(tmp_path / "all.glb")))
    allv = np.asarray(clouds[0].vertices)
    np.testing.assert_allclose(allv[0], pts[0] @ OPENCV_TO_GLTF.T, atol=1e-5)  # above the axis: y > 0
    assert allv[0, 1] > 0
    # camera 1's frustum apex sits at its centre, x = 0.5; its base lies ahead of it (-z)
    cam1 = np.asarray(cams["camera_001"].vertices)
    np.testing.assert_allclose(cam1[0], [0.5, 0, 0], atol=1e-5)
    assert (cam1[1:, 2] < 0).all()


def test_glb_checks_arguments(tmp_path):
    E, K = _cams(2)
    with pytest.raises(ValueError, match="colors"):
        write_glb(tmp_path / "x.glb", np.zeros((4, 3)), np.zeros((3, 3), np.uint8), E, K, (48, 64))
    with pytest.raises(ValueError, match="max_points"):
        write_glb(tmp_path / "x.glb", np.zeros((4, 3)), np.zeros((4, 3), np.uint8), E, K, (48, 64), max_points=0)
    assert not (tmp_path / "x.glb").exists()


def test_cli_glb(scene_dir, tmp_path, capsys):
    out = tmp_path / "rec"
    code, printed, err = run(["reconstruct", str(scene_dir / "frame_*.png"), "--out", str(out), "--glb",
                              "--glb-max-points", "3000"], capsys)
    assert code == 0, err
    s = json.loads((out / "summary.json").read_text())
    assert s["glb"]["points"] == min(3000, s["points"]["dense"]) and s["glb"]["cameras"] == 4
    assert "scene.glb" in s["files"] and "scene.glb (3000 points, 4 cameras)" in printed
    clouds, cams = _split(trimesh.load(str(out / "scene.glb")))
    assert len(clouds[0].vertices) == 3000 and len(cams) == 4
    colors = np.asarray(clouds[0].colors)[:, :3]
    assert colors.std() > 5  # coloured from the images, not one flat colour


def test_cli_glb_without_trimesh(scene_dir, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "trimesh", None)
    code, _, err = run(["reconstruct", str(scene_dir), "--out", str(tmp_path / "x"), "--glb"], capsys)
    assert code == 2 and "pip install 'litevggt[glb]'" in err and len(err.strip().splitlines()) == 1, err

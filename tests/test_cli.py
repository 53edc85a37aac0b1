"""The command line end to end on a generated scene, and its handling of bad inputs."""

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest
import torch


from colmap_reader import read_colmap_model
from conftest import optional_import, run_cli as run
from litevggt.io import read_cameras_json, read_ply

RES = 140  # small width (multiple of 14) so the tiny model runs in a second




def test_reconstruct_writes_all_outputs(scene_dir, tmp_path, capsys):
    out = tmp_path / "rec"
    code, _, err = run(["--quiet", "reconstruct", str(scene_dir), "--out", str(out), "--config", "tiny",
                        "--resolution", str(RES), "--conf-threshold", "20"], capsys)
    assert code == 0, err
    for rel in ("points.ply", "sparse/0/cameras.bin", "sparse/0/images.bin", "sparse/0/points3D.bin",
                "cameras.json", "summary.json"):
        assert (out / rel).is_file(), rel
    names = sorted(p.name for p in scene_dir.iterdir() if p.suffix in (".png", ".jpg"))
    assert sorted((out / "depth").glob("*.npy")) and len(list((out / "depth").glob("*.npy"))) == len(names)
    png = cv2.imread(str(next((out / "depth").glob("*.png"))), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint16
    pts, cols = read_ply(out / "points.ply")
    assert pts.shape[1] == 3 and cols.shape == pts.shape and len(pts) > 0
    trimesh = optional_import("trimesh", "trimesh (MIT) cross-checks the PLY writer")
    np.testing.assert_array_equal(np.asarray(trimesh.load(out / "points.ply").vertices, dtype=np.float32), pts)
    cams = read_cameras_json(out / "cameras.json")
    model = read_colmap_model(out / "sparse" / "0")
    np.testing.assert_allclose(model.extrinsics, cams["camera_from_world"][:, :3], atol=1e-9)
    np.testing.assert_allclose(model.intrinsics, cams["intrinsics"], atol=1e-9)
    np.testing.assert_allclose(cams["world_from_camera"] @ cams["camera_from_world"], np.broadcast_to(np.eye(4), (4, 4, 4)), atol=1e-9)
    assert cams["names"] == model.names == names
    # the COLMAP model holds a per-frame budget of the dense cloud's points (2000 per frame by default)
    assert 0 < len(model.points) <= 2000 * len(names) and len(model.points) < len(pts)
    dense = {tuple(p) for p in pts.astype(np.float64)}
    assert all(tuple(p) in dense for p in model.points)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["input"]["frames"] == len(names)
    assert summary["model"]["random_weights"] is True
    assert summary["merge"]["method"] == "ga"
    assert summary["tokens"]["plan_computations"] >= 1
    assert {"load_s", "inference_s", "export_s"} <= set(summary["timing_s"])


def test_the_attention_choices_are_the_method_table():
    from litevggt.cli import ATTENTION_CHOICES
    from litevggt.merge.methods import ATTENTION_METHODS

    assert ATTENTION_CHOICES == ("dense", *ATTENTION_METHODS)


def test_reconstruct_with_a_peers_attention_method(scene_dir, tmp_path, capsys):
    """--attention avggt (with --merge none) runs and is recorded; with GA merging it is refused in one line
    before any image is read, and nothing is written."""
    out = tmp_path / "avggt"
    base = ["--quiet", "reconstruct", str(scene_dir), "--config", "tiny", "--resolution", str(RES)]
    code, _, err = run([*base, "--out", str(out), "--attention", "avggt", "--merge", "none"], capsys)
    assert code == 0, err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["attention"]["method"] == "avggt" and summary["attention"]["config"]["early_layers"] == 2
    assert summary["merge"]["method"] == "none"
    code, _, err = run([*base, "--out", str(tmp_path / "refused"), "--attention", "avggt"], capsys)
    assert code != 0 and "--attention avggt: AVGGT with token merging ('ga') is not supported" in err
    assert "--merge none" in err
    assert len(err.strip().splitlines()) == 1 and not (tmp_path / "refused").exists()


def test_existing_output_not_overwritten(scene_dir, tmp_path, capsys):
    out = tmp_path / "taken"
    out.mkdir()
    (out / "mine.txt").write_text("keep me")
    code, _, err = run(["reconstruct", str(scene_dir), "--out", str(out), "--config", "tiny", "--resolution", str(RES)], capsys)
    assert code == 2 and "--overwrite" in err and len(err.strip().splitlines()) == 1
    assert sorted(p.name for p in out.iterdir()) == ["mine.txt"]
    assert (out / "mine.txt").read_text() == "keep me"


def _bad_case(kind, tmp_path, scene_dir):
    d = tmp_path / kind
    d.mkdir()
    if kind == "empty":
        return d, []
    if kind == "corrupt":
        for p in sorted(scene_dir.glob("*.png"))[:2]:
            (d / p.name).write_bytes(p.read_bytes())
        (d / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"garbage" * 10)
        return d, []
    if kind == "text":
        f = d / "notes.txt"
        f.write_text("this is not an image\n")
        return f, []
    if kind == "mixed":
        cv2.imwrite(str(d / "a.png"), np.full((100, 200, 3), 128, np.uint8))
        cv2.imwrite(str(d / "b.png"), np.full((200, 100, 3), 64, np.uint8))
        return d, []
    if kind == "missing_ckpt":
        return scene_dir, ["--ckpt", str(tmp_path / "nope.pt")]
    if kind == "wrong_ckpt":
        ck = tmp_path / "wrong.pt"
        torch.save({"encoder.weight": torch.zeros(3, 3)}, ck)
        return scene_dir, ["--ckpt", str(ck)]
    raise AssertionError(kind)


@pytest.mark.parametrize("kind", ["empty", "corrupt", "text", "mixed", "missing_ckpt", "wrong_ckpt"])
def test_bad_inputs_one_line_exit_2_nothing_written(kind, scene_dir, tmp_path, capsys):
    src, extra = _bad_case(kind, tmp_path, scene_dir)
    out = tmp_path / f"out_{kind}"
    code, _, err = run(["reconstruct", str(src), "--out", str(out), "--config", "tiny", "--resolution", str(RES),
                        *extra], capsys)
    lines = [l for l in err.strip().splitlines() if l.startswith("litevggt:")]
    assert code == 2, err
    assert len(lines) == 1 and "Traceback" not in err, err
    assert not out.exists()


def test_module_entry_point_exit_codes(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    r = subprocess.run([sys.executable, "-m", "litevggt", "reconstruct", str(empty), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.strip().startswith("litevggt: error:"), r.stderr
    r = subprocess.run([sys.executable, "-m", "litevggt", "frobnicate"], capture_output=True, text=True)
    assert r.returncode == 2


def test_info_describes_checkpoint(tmp_path, tiny_state_dict, capsys):
    from litevggt.checkpoint import save_checkpoint
    path = save_checkpoint(tiny_state_dict, tmp_path / "tiny.safetensors")
    code, out, _ = run(["info", str(path)], capsys)
    assert code == 0
    info = json.loads(out)
    assert info["architecture"] == "tiny" and info["missing_keys"] == [] and info["unexpected_keys"] == []
    assert info["parameters"] == 1_299_708 and info["layout"] == "upstream"


def test_demo_runs_on_bundled_scene_with_the_micro_model(tmp_path, capsys, caplog):
    out = tmp_path / "demo"
    code, _, err = run(["demo", "--out", str(out), "--frames", "3"], capsys)
    assert code == 0, err
    assert "shipped micro model" in caplog.text and "facebook/VGGT-1B" in caplog.text
    summary = json.loads((out / "summary.json").read_text())
    assert summary["input"]["frames"] == 3 and summary["model"]["random_weights"] is False
    assert summary["model"]["checkpoint"] == "micro" and summary["input"]["image_hw"][1] == 112
    pts, _ = read_ply(out / "points.ply")
    assert len(pts) == summary["points"]["dense"] > 0 and np.isfinite(pts).all()
    cams = read_cameras_json(out / "cameras.json")
    assert np.isfinite(cams["intrinsics"]).all() and len(cams["names"]) == 3
    assert "demo accuracy against the exact ground truth" in caplog.text


def test_random_weights_only_on_request(scene_dir, tmp_path, capsys, caplog):
    out = tmp_path / "rand"
    code, _, err = run(["reconstruct", str(scene_dir), "--out", str(out), "--config", "tiny", "--resolution", str(RES)],
                       capsys)
    assert code == 0, err
    assert "RANDOM weights" in caplog.text
    assert json.loads((out / "summary.json").read_text())["model"]["random_weights"] is True


def test_memory_estimate_refuses_runs_that_cannot_fit(scene_dir, tmp_path, capsys, monkeypatch):
    import litevggt.cli as cli
    monkeypatch.setattr(cli, "available_memory", lambda device: 1 << 20)  # pretend 1 MiB is free
    out = tmp_path / "o"
    code, _, err = run(["reconstruct", str(scene_dir), "--out", str(out), "--config", "tiny", "--resolution", str(RES)], capsys)
    assert code == 2 and "exceeds" in err and "--max-frames" in err
    assert not out.exists()


def test_video_input_frames_sampled_in_order(tmp_path, capsys, caplog):
    import logging
    caplog.set_level(logging.INFO, logger="litevggt")
    from litevggt.data.synthetic import render_scene
    scene = render_scene(num_frames=6, height=112, width=140, seed=2)
    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 5, (140, 112))
    if not writer.isOpened():
        pytest.skip(reason="this OpenCV build cannot write MJPG video (needed to make the test clip)")
    for img in (scene.images.permute(0, 2, 3, 1).numpy() * 255).astype(np.uint8):
        writer.write(cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    writer.release()
    out = tmp_path / "rec"
    code, _, err = run(["reconstruct", str(video), "--out", str(out), "--config", "tiny", "--resolution", str(RES),
                        "--stride", "2"], capsys)
    assert code == 0, err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["input"]["names"] == ["frame_000000.png", "frame_000002.png", "frame_000004.png"]
    assert "sampled 3 frames" in caplog.text


def test_max_frames_says_what_it_skips(scene_dir, tmp_path, capsys, caplog):
    out = tmp_path / "o"
    code, _, err = run(["reconstruct", str(scene_dir), "--out", str(out), "--config", "tiny", "--resolution", str(RES),
                        "--max-frames", "2"], capsys)
    assert code == 0, err
    assert json.loads((out / "summary.json").read_text())["input"]["frames"] == 2
    assert "skipping the last 2 frames" in caplog.text


def test_reconstruct_on_the_device(scene_dir, tmp_path, capsys, device):
    """``reconstruct --device <device>`` end to end: the files, the summary's device, finite depth; against a
    CPU run of the same (seeded random) weights. On the CPU both runs are float32 and write the same depth
    and cameras. On CUDA the command runs bf16 autocast (the heads stay float32); measured with CPU bf16
    autocast on this scene: depth moves by 3.5e-6 relative L2, camera_from_world by 0.014 at most (entries
    of magnitude <= 1.2), intrinsics not at all (the random-weights run fixes the field of view). Bounds:
    depth 1e-3 relative L2, camera_from_world 0.1 absolute, intrinsics 1e-5 relative; MPS runs float32,
    under the same bounds."""
    runs = {}
    for name, dev in (("cpu", "cpu"), ("dev", device.type)):
        out = tmp_path / name
        code, _, err = run(["--quiet", "reconstruct", str(scene_dir), "--out", str(out), "--config", "tiny",
                            "--resolution", str(RES), "--device", dev], capsys)
        assert code == 0, err
        runs[name] = out
    ref, out = runs["cpu"], runs["dev"]
    summary = json.loads((out / "summary.json").read_text())
    assert torch.device(summary["model"]["device"]).type == device.type
    assert sorted(p.name for p in (out / "depth").glob("*.npy")) == sorted(p.name for p in (ref / "depth").glob("*.npy"))
    a, b = read_cameras_json(ref / "cameras.json"), read_cameras_json(out / "cameras.json")
    for f in sorted((ref / "depth").glob("*.npy")):
        x, y = np.load(f), np.load(out / "depth" / f.name)
        assert np.isfinite(y).all() and y.shape == x.shape, f.name
        if device.type == "cpu":
            np.testing.assert_array_equal(y, x)
        else:
            assert np.linalg.norm(y - x) / np.linalg.norm(x) <= 1e-3, f.name
    if device.type == "cpu":
        np.testing.assert_array_equal(b["camera_from_world"], a["camera_from_world"])
    else:
        np.testing.assert_allclose(b["camera_from_world"], a["camera_from_world"], rtol=0, atol=0.1)
    np.testing.assert_allclose(b["intrinsics"], a["intrinsics"], rtol=1e-5)

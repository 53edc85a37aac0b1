"""The command line as users meet it: checks before inference, cameras for the original photos,
whole-set overwrite, interruption by signals, finite demo cameras, and flag validation."""

from __future__ import annotations

import errno
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import cv2
import numpy as np
import pytest

import litevggt.cli as cli

from colmap_reader import read_colmap_model
from conftest import optional_import, run_cli as run
from litevggt.io import read_cameras_json

RES = 140
TINY = ["--config", "tiny", "--resolution", str(RES)]




@pytest.fixture
def no_inference(monkeypatch):
    """Fail the test if the model is built: a check that must come first did not."""
    def boom(*a, **k):
        raise AssertionError("the model was built although a check should have refused the run first")
    monkeypatch.setattr(cli, "build_model", boom)


def _leftovers(parent: Path) -> list[str]:
    return sorted(p.name for p in parent.iterdir() if ".litevggt-" in p.name or ".tmp-" in p.name)


# ---------------------------------------------------------------------------------------- before inference
@pytest.mark.parametrize("flags,what", [
    (["--conf-threshold", "100"], "--conf-threshold"), (["--conf-threshold", "-1"], "--conf-threshold"),
    (["--stride", "0"], "--stride"), (["--stride", "-1"], "--stride"),
    (["--max-frames", "0"], "--max-frames"), (["--max-frames", "-2"], "--max-frames"),
    (["--resolution", "150"], "--resolution"), (["--sparse-points-per-frame", "0"], "--sparse-points-per-frame"),
])
def test_bad_flags_refused_by_name(flags, what, scene_dir, tmp_path, capsys, no_inference):
    out = tmp_path / "o"
    code, _, err = run(["reconstruct", str(scene_dir), "--out", str(out), "--config", "tiny", *flags], capsys)
    assert code == 2 and what in err and "Traceback" not in err, err
    assert not out.exists()


def test_stride_zero_on_a_video_is_a_usage_error(tmp_path, capsys, no_inference):
    video = tmp_path / "clip.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 5, (140, 112))
    if not w.isOpened():
        pytest.skip(reason="this OpenCV build cannot write MJPG video (needed to make the test clip)")
    for i in range(3):
        w.write(np.full((112, 140, 3), 40 * i, np.uint8))
    w.release()
    code, _, err = run(["reconstruct", str(video), "--out", str(tmp_path / "o"), "--stride", "0"], capsys)
    assert code == 2 and "--stride" in err


def test_debug_and_quiet_accepted_after_the_subcommand(scene_dir, tmp_path, capsys):
    code, out, err = run(["reconstruct", str(scene_dir), "--out", str(tmp_path / "o"), *TINY, "--quiet"], capsys)
    assert code == 0, err
    assert out == ""
    # --debug after the subcommand shows the traceback, and a usage error still exits 2 (it exited 1)
    code, _, err = run(["reconstruct", str(tmp_path / "missing"), "--out", str(tmp_path / "p"), "--debug"], capsys)
    assert code == 2 and "Traceback" in err and err.strip().splitlines()[-1].startswith("litevggt: error:"), err


def test_non_json_config_is_named(scene_dir, tmp_path, capsys, no_inference):
    cfg = tmp_path / "my.yaml"
    cfg.write_text("embed_dim: 64\n")
    code, _, err = run(["reconstruct", str(scene_dir), "--out", str(tmp_path / "o"), "--config", str(cfg)], capsys)
    assert code == 2 and "my.yaml" in err and "JSON" in err, err


@pytest.mark.parametrize("where", ["under_a_file", "proc"])
def test_unwritable_output_refused_before_inference(where, scene_dir, tmp_path, capsys, no_inference):
    if where == "under_a_file":
        (tmp_path / "file.txt").write_text("x")
        out = tmp_path / "file.txt" / "rec"
    else:
        if not Path("/proc/self").exists():
            pytest.skip(reason="needs /proc (Linux) for a folder nobody can write into")
        out = Path("/proc/litevggt-test-out")
    code, _, err = run(["reconstruct", str(scene_dir), "--out", str(out), *TINY], capsys)
    assert code == 2 and "cannot write the results" in err and str(out) in err, err
    if where == "under_a_file":
        assert (tmp_path / "file.txt").read_text() == "x" and _leftovers(tmp_path) == []


def test_too_little_disk_refused_up_front(scene_dir, tmp_path, capsys, monkeypatch, no_inference):
    import collections
    usage = collections.namedtuple("usage", "total used free")
    monkeypatch.setattr(cli.shutil, "disk_usage", lambda p: usage(1 << 30, 1 << 30, 1000))
    out = tmp_path / "o"
    code, _, err = run(["reconstruct", str(scene_dir), "--out", str(out), *TINY], capsys)
    assert code == 2 and "MiB are free" in err, err
    assert not out.exists() and _leftovers(tmp_path) == []


def test_full_disk_mid_write_names_the_path_and_keeps_previous_results(scene_dir, tmp_path, capsys, monkeypatch):
    import litevggt.io as io_mod
    out = tmp_path / "rec"
    assert run(["--quiet", "reconstruct", str(scene_dir), "--out", str(out), *TINY], capsys)[0] == 0
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    real = io_mod.write_depth

    def full(folder, names, *a, **k):
        path = Path(folder) / "depth" / "x.npy"
        raise OSError(errno.ENOSPC, "No space left on device", str(path))
    monkeypatch.setattr(io_mod, "write_depth", full)
    code, _, err = run(["reconstruct", str(scene_dir), "--out", str(out), *TINY, "--overwrite"], capsys)
    assert code == 2 and "No space left" in err and "x.npy" in err, err
    after = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert after == before and _leftovers(tmp_path) == []
    monkeypatch.setattr(io_mod, "write_depth", real)


def test_memory_check_runs_before_images_are_loaded(scene_dir, tmp_path, capsys, monkeypatch):
    import litevggt.utils.images as images_mod
    monkeypatch.setattr(cli, "available_memory", lambda device: 1 << 20)

    def no_images(*a, **k):
        raise AssertionError("all images were loaded before the memory check")
    monkeypatch.setattr(images_mod, "load_and_preprocess_images", no_images)
    code, _, err = run(["reconstruct", str(scene_dir), "--out", str(tmp_path / "o"), *TINY], capsys)
    assert code == 2 and "exceeds" in err, err


# ---------------------------------------------------------------------------------------- names
def test_names_with_spaces_newlines_and_duplicates(tmp_path, capsys):
    from litevggt.data.synthetic import render_scene
    scene = render_scene(num_frames=4, height=112, width=140, seed=1)
    imgs = (scene.images.permute(0, 2, 3, 1).numpy() * 255).astype(np.uint8)
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    files = [tmp_path / "a" / "holiday photo 1.png", tmp_path / "a" / "line\nbreak.png",
             tmp_path / "a" / "IMG_1.png", tmp_path / "b" / "IMG_1.png"]
    for f, im in zip(files, imgs):
        cv2.imwrite(str(f), cv2.cvtColor(im, cv2.COLOR_RGB2BGR))
    lst = tmp_path / "list.txt"
    lst.write_text("a/holiday photo 1.png\nb/IMG_1.png\na/IMG_1.png\n")
    out = tmp_path / "rec"
    code, _, err = run(["--quiet", "reconstruct", str(lst), "--out", str(out), *TINY], capsys)
    assert code == 0, err
    model = read_colmap_model(out / "sparse" / "0")
    assert len(set(model.names)) == 3 and all(not any(c.isspace() for c in n) for n in model.names)
    cams = read_cameras_json(out / "cameras.json")
    assert cams["names"] == ["holiday photo 1.png", "IMG_1.png", "IMG_1.png"]
    assert [f["colmap_name"] for f in cams["frames_extra"]] == model.names
    # a newline in a file name: listed from its folder
    out2 = tmp_path / "rec2"
    code, _, err = run(["--quiet", "reconstruct", str(tmp_path / "a"), "--out", str(out2), *TINY], capsys)
    assert code == 0, err
    names = read_colmap_model(out2 / "sparse" / "0").names
    assert "line_break.png" in names and "holiday_photo_1.png" in names


def test_symlink_loop_is_named(scene_dir, tmp_path, capsys, caplog):
    d = tmp_path / "imgs"
    d.mkdir()
    for p in sorted(scene_dir.glob("*.png"))[:2]:
        (d / p.name).write_bytes(p.read_bytes())
    os.symlink(d / "loop.png", d / "loop.png")
    code, _, err = run(["--quiet", "reconstruct", str(d), "--out", str(tmp_path / "o"), *TINY], capsys)
    assert code == 0, err
    assert "loop.png" in caplog.text and "symlink loop" in caplog.text


# ---------------------------------------------------------------------------------------- cameras
def _photos(tmp_path: Path, hw: tuple[int, int], n: int = 3) -> Path:
    from litevggt.data.synthetic import render_scene
    scene = render_scene(num_frames=n, height=hw[0], width=hw[1], seed=3)
    d = tmp_path / f"photos_{hw[0]}x{hw[1]}"
    d.mkdir()
    for i, im in enumerate((scene.images.permute(0, 2, 3, 1).numpy() * 255).astype(np.uint8)):
        cv2.imwrite(str(d / f"p{i}.png"), cv2.cvtColor(im, cv2.COLOR_RGB2BGR))
    return d


@pytest.mark.parametrize("hw", [(150, 200), (200, 150)])  # landscape (resized), portrait (centre-cropped)
@pytest.mark.parametrize("fmt", ["bin", "txt"])
def test_cameras_are_for_the_original_photos(hw, fmt, tmp_path, capsys):
    """A 3D point projected with the written camera lands on the photo pixel the model saw it at."""
    from litevggt.utils.images import list_images, load_and_preprocess_images
    d = _photos(tmp_path, hw)
    out = tmp_path / "rec"
    code, _, err = run(["--quiet", "reconstruct", str(d), "--out", str(out), *TINY, "--colmap-format", fmt], capsys)
    assert code == 0, err
    cams = read_cameras_json(out / "cameras.json")
    model = read_colmap_model(out / "sparse" / "0")
    _, infos = load_and_preprocess_images(list_images(d), target_size=RES, return_info=True)
    assert (model.image_size_hw == np.array(hw)).all() and (cams["image_size_hw"] == np.array(hw)).all()
    np.testing.assert_allclose(model.intrinsics, cams["intrinsics"], atol=1e-9)
    rng = np.random.default_rng(0)
    for i, (info, extra) in enumerate(zip(infos, cams["frames_extra"])):
        depth = np.load(out / "depth" / f"p{i}.npy")  # model resolution
        Km = np.array(extra["model_intrinsics"])
        assert depth.shape == tuple(extra["model_hw"])
        v, u = rng.integers(0, depth.shape[0], 20), rng.integers(0, depth.shape[1], 20)
        z = depth[v, u]
        cam_pts = np.stack([(u - Km[0, 2]) * z / Km[0, 0], (v - Km[1, 2]) * z / Km[1, 1], z], 1)  # [20, 3]
        E = model.extrinsics[i]
        world = (cam_pts - E[:, 3]) @ E[:, :3]  # R^T (X - t)
        proj = (world @ E[:, :3].T + E[:, 3]) @ model.intrinsics[i].T
        xy = proj[:, :2] / proj[:, 2:]
        expect = info.processed_to_original(np.stack([u, v], 1).astype(np.float64))
        np.testing.assert_allclose(xy, expect, atol=1e-6)
        x0, y0, x1, y1 = extra["model_region"]
        if hw[0] > hw[1]:  # portrait: the model saw a centre crop
            assert y0 > 0 and y1 < hw[0] and x0 == 0 and x1 == pytest.approx(hw[1])
        else:
            assert (x0, y0) == (0, 0) and (x1, y1) == pytest.approx((hw[1], hw[0]))


def test_model_resolution_cameras_on_request(tmp_path, capsys):
    d = _photos(tmp_path, (150, 200))
    out = tmp_path / "rec"
    assert run(["--quiet", "reconstruct", str(d), "--out", str(out), *TINY, "--cameras", "model"], capsys)[0] == 0
    model = read_colmap_model(out / "sparse" / "0")
    depth = np.load(out / "depth" / "p0.npy")
    assert (model.image_size_hw == np.array(depth.shape)).all()


def test_portraits_that_crop_to_one_size_are_accepted(tmp_path, capsys):
    d = tmp_path / "portraits"
    d.mkdir()
    rng = np.random.default_rng(0)
    cv2.imwrite(str(d / "a.png"), rng.integers(0, 255, (300, 150, 3), dtype=np.uint8))
    cv2.imwrite(str(d / "b.png"), rng.integers(0, 255, (400, 150, 3), dtype=np.uint8))
    code, _, err = run(["--quiet", "reconstruct", str(d), "--out", str(tmp_path / "o"), *TINY], capsys)
    assert code == 0, err


@pytest.mark.parametrize("kind", ["rgba", "one_pixel", "pad_mixed"])
def test_demo_model_cameras_are_finite(kind, tmp_path, capsys):
    d = tmp_path / kind
    d.mkdir()
    rng = np.random.default_rng(1)
    extra = []
    if kind == "rgba":
        for i in range(2):
            cv2.imwrite(str(d / f"{i}.png"), rng.integers(0, 255, (112, 140, 4), dtype=np.uint8))
    elif kind == "one_pixel":
        for i in range(2):
            cv2.imwrite(str(d / f"{i}.png"), rng.integers(0, 255, (1, 1, 3), dtype=np.uint8))
    else:
        cv2.imwrite(str(d / "a.png"), rng.integers(0, 255, (100, 200, 3), dtype=np.uint8))
        cv2.imwrite(str(d / "b.png"), rng.integers(0, 255, (200, 100, 3), dtype=np.uint8))
        extra = ["--pad-mixed"]
    out = tmp_path / "o"
    code, _, err = run(["--quiet", "reconstruct", str(d), "--out", str(out), *TINY, *extra], capsys)
    assert code == 0, err
    cams = read_cameras_json(out / "cameras.json")
    assert np.isfinite(cams["intrinsics"]).all() and (cams["intrinsics"][:, 0, 0] > 0).all()


def test_zero_field_of_view_names_the_frame_and_cause(scene_dir, tmp_path, capsys, monkeypatch):
    import litevggt.testing as testing

    def zero_fov(model, fov_rad=1.0):
        head = model.camera_head
        head.pose_branch.fc2.weight.data[7:9] = 0
        head.pose_branch.fc2.bias.data[7:9] = -1.0  # ReLU -> exactly 0
        return model
    monkeypatch.setattr(testing, "set_constant_fov", zero_fov)
    out = tmp_path / "o"
    code, _, err = run(["reconstruct", str(scene_dir), "--out", str(out), *TINY], capsys)
    assert code == 2 and "field of view" in err and "frame_" in err and "infinite" in err, err
    assert not out.exists() and _leftovers(tmp_path) == []


# ---------------------------------------------------------------------------------------- overwrite
def test_overwrite_replaces_the_whole_result_set(scene_dir, tmp_path, capsys):
    out = tmp_path / "rec"
    assert run(["--quiet", "reconstruct", str(scene_dir), "--out", str(out), *TINY], capsys)[0] == 0
    assert len(list((out / "depth").glob("*.npy"))) == 4
    (out / "points.ply.tmp-123-abcdef12").write_bytes(b"0" * 1000)  # an interrupted run's temp file
    assert run(["--quiet", "reconstruct", str(scene_dir), "--out", str(out), *TINY, "--max-frames", "2",
                "--overwrite"], capsys)[0] == 0
    assert len(list((out / "depth").glob("*.npy"))) == 2 and len(list((out / "conf").glob("*.npy"))) == 2
    assert not list(out.glob("*.tmp-*")) and _leftovers(tmp_path) == []
    summary = json.loads((out / "summary.json").read_text())
    listed = set(summary["files"])
    assert listed == {str(p.relative_to(out)) for p in out.rglob("*") if p.is_file()}


def test_overwrite_never_replaces_a_folder_that_is_not_a_result(scene_dir, tmp_path, capsys, no_inference):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "thesis.tex").write_text("keep")
    code, _, err = run(["reconstruct", str(scene_dir), "--out", str(out), *TINY, "--overwrite"], capsys)
    assert code == 2 and "not a litevggt result" in err
    assert (out / "thesis.tex").read_text() == "keep"


def test_output_inside_the_inputs_refused(tmp_path, capsys, scene_dir, no_inference):
    d = tmp_path / "photos"
    d.mkdir()
    for p in sorted(scene_dir.glob("*.png"))[:2]:
        (d / p.name).write_bytes(p.read_bytes())
    code, _, err = run(["reconstruct", str(d / "*.png"), "--out", str(d), *TINY, "--overwrite"], capsys)
    assert code == 2 and "input" in err
    assert len(list(d.glob("*.png"))) == 2


# ---------------------------------------------------------------------------------------- signals
_INTERRUPT = textwrap.dedent("""
    import os, signal, sys
    import litevggt.io as io
    real = io.write_depth
    def interrupted(*a, **k):
        real(*a, **k)
        os.kill(os.getpid(), signal.{sig})   # mid-export: depth written, summary not yet
    io.write_depth = interrupted
    from litevggt.cli import main
    sys.exit(main(sys.argv[1:]))
""")


@pytest.mark.parametrize("sig,code", [("SIGINT", 130), ("SIGTERM", 143)])
def test_signal_mid_export_keeps_the_previous_state(sig, code, scene_dir, tmp_path, capsys):
    out = tmp_path / "rec"
    assert run(["--quiet", "reconstruct", str(scene_dir), "--out", str(out), *TINY, "--max-frames", "3"], capsys)[0] == 0
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    script = tmp_path / "run.py"
    script.write_text(_INTERRUPT.format(sig=sig))
    env = dict(os.environ, TMPDIR=str(tmp_path / "tmp"))
    (tmp_path / "tmp").mkdir()
    r = subprocess.run([sys.executable, str(script), "--quiet", "reconstruct", str(scene_dir), "--out", str(out),
                        *TINY, "--overwrite"], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == code, r.stderr
    assert f"interrupted by {sig}" in r.stderr and "previous results, unchanged" in r.stderr, r.stderr
    after = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert after == before and _leftovers(tmp_path) == []
    assert list((tmp_path / "tmp").iterdir()) == []
    # the demo: its rendered scene in the temp folder is removed too, and a fresh --out stays absent
    r = subprocess.run([sys.executable, str(script), "--quiet", "demo", "--out", str(tmp_path / "demo"),
                        "--frames", "2", "--resolution", str(RES)], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == code and "nothing was written" in r.stderr, r.stderr
    assert not (tmp_path / "demo").exists() and list((tmp_path / "tmp").iterdir()) == []


def test_pycolmap_reads_the_cli_model_with_the_photos_cameras(tmp_path, capsys):
    pycolmap = optional_import("pycolmap", "pycolmap (in the test extra) reads the COLMAP output back")
    d = _photos(tmp_path, (200, 150))
    out = tmp_path / "rec"
    assert run(["--quiet", "reconstruct", str(d), "--out", str(out), *TINY], capsys)[0] == 0
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    cams = read_cameras_json(out / "cameras.json")
    assert rec.num_images() == 3 and rec.num_points3D() == json.loads((out / "summary.json").read_text())["points"]["sparse"]
    for img in rec.images.values():
        cam = rec.cameras[img.camera_id]
        i = cams["names"].index(img.name)
        assert (cam.width, cam.height) == (150, 200)
        K = cams["intrinsics"][i]
        np.testing.assert_allclose(cam.params, [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5], atol=1e-9)


def test_mixed_sizes_are_refused_without_a_padding_warning(tmp_path, capsys, caplog):
    """Without --pad-mixed, crop mode refuses images of different sizes by name, and does not first log that it
    pads them (it does not)."""
    from PIL import Image

    d = tmp_path / "mixed"
    d.mkdir()
    Image.fromarray(np.zeros((100, 140, 3), np.uint8)).save(d / "a.png")
    Image.fromarray(np.zeros((140, 100, 3), np.uint8)).save(d / "b.png")
    Image.fromarray(np.zeros((100, 140, 3), np.uint8)).save(d / "c.png")
    code, _, err = run(["reconstruct", str(d), "--out", str(tmp_path / "o"), *TINY], capsys)
    assert code == 2 and "3 images have 2 different sizes" in err and "2 of 98x140" in err and "--pad-mixed" in err, err
    assert "padding each with white" not in caplog.text + err
    code, _, err = run(["--quiet", "reconstruct", str(d), "--out", str(tmp_path / "o"), *TINY, "--pad-mixed"], capsys)
    assert code == 0, err


def test_newcomers_api_mistakes_are_named(tmp_path, capsys):
    import litevggt

    model = litevggt.LiteVGGT(litevggt.VGGTConfig.tiny())
    with pytest.raises(TypeError, match="merge must be a litevggt.MergeConfig.*str 'ga'"):
        litevggt.set_merge_config(model, "ga")
    with pytest.raises(TypeError, match="strict must be True or False; got str 'no'"):
        litevggt.load(None, config=litevggt.VGGTConfig.tiny(), strict="no")


def test_upper_case_safetensors_suffix_is_read_as_safetensors(tmp_path, capsys):
    from litevggt.checkpoint import read_checkpoint

    p = tmp_path / "M.SAFETENSORS"
    p.write_bytes((Path(__file__).parent / "data" / "tiny_state_dict.safetensors").read_bytes())
    assert len(read_checkpoint(p)) > 100  # torch.load would fail on a safetensors file


def test_view_names_a_corrupt_cameras_json(tmp_path, capsys, scene_dir):
    from litevggt.viewer import NotAResult, load_result

    out = tmp_path / "rec"
    assert run(["--quiet", "reconstruct", str(scene_dir), "--out", str(out), *TINY, "--max-frames", "1"], capsys)[0] == 0
    (out / "cameras.json").write_text('{"frames": [')
    with pytest.raises(NotAResult, match=r"cameras\.json is not valid JSON"):
        load_result(out)


def test_a_truncated_video_says_how_many_frames_it_lost(tmp_path, capsys, caplog):
    video = tmp_path / "cut.avi"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 5, (140, 112))
    if not w.isOpened():
        pytest.skip(reason="this OpenCV build cannot write MJPG video (needed to make the test clip)")
    rng = np.random.default_rng(0)
    for _ in range(20):
        w.write(rng.integers(0, 255, (112, 140, 3), dtype=np.uint8))
    w.release()
    data = video.read_bytes()
    video.write_bytes(data[: int(len(data) * 0.6)])  # the header still says 20 frames
    cap = cv2.VideoCapture(str(video))
    declared = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    cap.release()
    if declared != 20:
        pytest.skip(reason=f"this OpenCV build reports {declared} frames for the cut clip (the check needs the header's 20)")
    code, _, err = run(["reconstruct", str(video), "--out", str(tmp_path / "o"), *TINY], capsys)
    assert code == 0, err
    assert "of its 20 frames could be read" in caplog.text + err


def test_a_cpu_run_says_how_long_it_will_take(scene_dir, tmp_path, capsys, caplog):
    import logging

    from litevggt import MergeConfig, VGGTConfig
    from litevggt.cli import _log_cpu_time

    with caplog.at_level(logging.INFO, logger="litevggt"):
        code, _, err = run(["reconstruct", str(scene_dir), "--out", str(tmp_path / "o"), *TINY, "--device", "cpu"], capsys)
    assert code == 0, err
    assert "estimated inference time on this CPU: about" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="litevggt"):  # 300 frames of VGGT-1B: minutes, a warning
        seconds = _log_cpu_time(VGGTConfig(), MergeConfig(), None, 300, 294, 518)
    assert seconds > 600 and "min for 300 frames" in caplog.text


def test_a_long_inference_shows_it_is_still_running(caplog):
    import logging
    import time

    from litevggt.cli import _still_running

    with caplog.at_level(logging.WARNING, logger="litevggt"):
        with _still_running(10.0, every_s=0.05):
            time.sleep(0.3)
    beats = [r for r in caplog.records if "still computing" in r.getMessage()]
    assert 2 <= len(beats) <= 8 and "of about 10 s estimated" in beats[0].getMessage()
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="litevggt"):
        with _still_running(float("nan"), every_s=0.05):  # no estimate: silent
            time.sleep(0.15)
    assert not caplog.records

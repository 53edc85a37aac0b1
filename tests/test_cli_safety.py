"""Issue 21: nothing the user gave is lost, nothing hangs, every mistake is one line.

Each test here failed before its fix (run against the previous commit): an input inside --out deleted
by --overwrite, a symlinked --out leaving a hidden folder, the result folder narrowed to 0700, `view`
hanging on a bad port or host, a Ctrl-C traceback while torch is imported, argparse's whole usage
block, --debug changing a usage error's exit code, a bad --ckpt read only after VGGT-1B is built,
``--out .`` refused as "Device or resource busy", and `info` exiting 0 for a refused checkpoint.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import signal
import stat
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

import litevggt.cli as cli

from conftest import DATA, optional_import, run_cli as run

RES = 140
TINY = ["--config", "tiny", "--resolution", str(RES)]
SRC = str(Path(__file__).resolve().parents[1] / "src")


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _leftovers(*parents: Path) -> list[str]:
    return sorted(p.name for parent in parents for p in parent.iterdir() if ".litevggt-" in p.name)


@pytest.fixture
def no_inference(monkeypatch):
    """Fail the test if the model is built: a check that must come first did not."""
    def boom(*a, **k):
        raise AssertionError("the model was built although a check should have refused the run first")
    monkeypatch.setattr(cli, "build_model", boom)


@pytest.fixture(scope="module")
def earlier_result(tmp_path_factory, scene_dir):
    """A finished tiny-model result folder (copied by each test that changes it)."""
    out = tmp_path_factory.mktemp("earlier") / "rec"
    assert cli.main(["reconstruct", str(scene_dir), "--out", str(out), *TINY, "--quiet"]) == 0
    return out


def _copy_result(src: Path, dst: Path) -> Path:
    import shutil
    shutil.copytree(src, dst)
    return dst


def _write_video(path: Path) -> None:
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 5, (RES, 112))
    if not w.isOpened():
        pytest.skip(reason="this OpenCV build cannot write MJPG video (needed to make the test clip)")
    for i in range(3):
        w.write(np.full((112, RES, 3), 40 * i + 20, np.uint8))
    w.release()


# ---------------------------------------------------------------------------------------- 1. inputs inside --out
def test_a_video_inside_out_survives_overwrite(earlier_result, tmp_path, capsys, no_inference):
    rec = _copy_result(earlier_result, tmp_path / "recA")
    video = rec / "walk.avi"
    _write_video(video)
    before = _digest(video)
    code, _, err = run(["reconstruct", str(video), "--out", str(rec), *TINY, "--overwrite"], capsys)
    # refused by name: a file the result did not write (the manifest check), or an input inside --out
    assert code == 2 and "walk.avi" in err and len(err.strip().splitlines()) == 1, err
    assert video.exists() and _digest(video) == before
    assert not _leftovers(tmp_path)


def test_a_list_file_inside_out_survives_overwrite(earlier_result, scene_dir, tmp_path, capsys, no_inference):
    rec = _copy_result(earlier_result, tmp_path / "recA")
    listing = rec / "list.txt"
    listing.write_text("".join(f"{p}\n" for p in sorted(scene_dir.glob("*.png"))))
    before = _digest(listing)
    code, _, err = run(["reconstruct", str(listing), "--out", str(rec), *TINY, "--overwrite"], capsys)
    assert code == 2 and "list.txt" in err, err
    assert _digest(listing) == before


def test_a_link_into_out_is_caught(earlier_result, scene_dir, tmp_path, capsys, no_inference):
    """The input named through a symbolic link that points into --out (the result's own images/) is still an input
    inside --out."""
    rec = _copy_result(earlier_result, tmp_path / "recA")
    link = tmp_path / "images-link"
    link.symlink_to(rec / "images")
    code, _, err = run(["reconstruct", str(link), "--out", str(rec), *TINY, "--overwrite"], capsys)
    assert code == 2 and "images-link" in err, err
    assert any((rec / "images").iterdir())


@pytest.mark.parametrize("flag", ["--ckpt", "--config"])
def test_ckpt_and_config_inside_out_survive_overwrite(flag, earlier_result, scene_dir, tmp_path, capsys,
                                                      no_inference):
    rec = _copy_result(earlier_result, tmp_path / "recA")
    config = DATA / "tiny_config.json"
    if flag == "--config":
        named = rec / "arch.json"
        named.write_bytes(config.read_bytes())
        argv = ["--config", str(named), "--resolution", str(RES)]
    else:
        named = rec / "weights.safetensors"
        named.write_bytes((DATA / "tiny_state_dict.safetensors").read_bytes())
        argv = ["--ckpt", str(named), "--config", str(config), "--resolution", str(RES)]
    before = _digest(named)
    code, _, err = run(["reconstruct", str(scene_dir), "--out", str(rec), *argv, "--overwrite"], capsys)
    assert code == 2 and named.name in err, err
    assert _digest(named) == before


def test_an_input_that_is_part_of_the_result_survives_overwrite(earlier_result, tmp_path, capsys, no_inference):
    """The result's own images/ (in its manifest) as INPUT: the inputs check names it before anything is replaced."""
    rec = _copy_result(earlier_result, tmp_path / "recA")
    before = {p.name: _digest(p) for p in (rec / "images").iterdir()}
    code, _, err = run(["reconstruct", str(rec / "images"), "--out", str(rec), *TINY, "--overwrite"], capsys)
    assert code == 2 and "INPUT" in err and "images" in err and len(err.strip().splitlines()) == 1, err
    assert {p.name: _digest(p) for p in (rec / "images").iterdir()} == before


# ---------------------------------------------------------------------------------------- 2. a symlinked --out
def test_symlinked_out_replaces_the_targets_content_without_leftovers(earlier_result, scene_dir, tmp_path, capsys):
    real = _copy_result(earlier_result, tmp_path / "realres")
    stale = sorted((real / "depth").glob("*.npy"))[-1]  # a frame the new run (--max-frames 2) does not write
    links = tmp_path / "links"
    links.mkdir()
    link = links / "linkres"
    link.symlink_to(real)
    code, _, err = run(["reconstruct", str(scene_dir), "--out", str(link), *TINY, "--overwrite", "--quiet",
                        "--max-frames", "2"], capsys)
    assert code == 0, err
    assert link.is_symlink() and link.resolve() == real.resolve()  # the link is left as it was
    assert (real / "summary.json").exists() and not stale.exists()  # the target was replaced as a whole
    assert not _leftovers(tmp_path, links)


def test_dangling_symlink_out_is_refused(scene_dir, tmp_path, capsys, no_inference):
    link = tmp_path / "gone"
    link.symlink_to(tmp_path / "nowhere")
    code, _, err = run(["reconstruct", str(scene_dir), "--out", str(link), *TINY], capsys)
    assert code == 2 and "symbolic link" in err and "does not exist" in err, err
    assert link.is_symlink() and not (tmp_path / "nowhere").exists()


def test_a_leftover_that_cannot_be_removed_is_reported(earlier_result, scene_dir, tmp_path, capsys, monkeypatch,
                                                       caplog):
    """No silent ``ignore_errors``: a previous result that cannot be removed is named in a warning."""
    rec = _copy_result(earlier_result, tmp_path / "rec")

    rmtree = cli.shutil.rmtree

    def refuse(path, *a, **k):  # only the swapped-out previous result cannot be removed
        if "litevggt-old-" not in str(path):
            return rmtree(path, *a, **k)
        raise PermissionError(errno.EACCES, "Permission denied", str(path))
    monkeypatch.setattr(cli.shutil, "rmtree", refuse)
    code, _, err = run(["reconstruct", str(scene_dir), "--out", str(rec), *TINY, "--overwrite", "--quiet"], capsys)
    assert code == 0, err
    assert any("could not remove the previous results" in r.getMessage() and "litevggt-old-" in r.getMessage()
               for r in caplog.records), caplog.text


# ---------------------------------------------------------------------------------------- 3. permissions
def test_overwrite_keeps_the_folder_mode(earlier_result, scene_dir, tmp_path, capsys):
    rec = _copy_result(earlier_result, tmp_path / "rec")
    os.chmod(rec, 0o751)
    code, _, err = run(["reconstruct", str(scene_dir), "--out", str(rec), *TINY, "--overwrite", "--quiet"], capsys)
    assert code == 0, err
    assert stat.S_IMODE(rec.stat().st_mode) == 0o751


def test_a_read_only_result_folder_is_replaced_and_stays_read_only(earlier_result, scene_dir, tmp_path, capsys):
    rec = _copy_result(earlier_result, tmp_path / "rec")
    os.chmod(rec, 0o555)
    try:
        code, _, err = run(["reconstruct", str(scene_dir), "--out", str(rec), *TINY, "--overwrite", "--quiet"],
                           capsys)
        assert code == 0, err
        assert stat.S_IMODE(rec.stat().st_mode) == 0o555 and (rec / "summary.json").exists()
    finally:
        os.chmod(rec, 0o755)


def test_a_new_result_folder_gets_the_umask_default(scene_dir, tmp_path, capsys):
    old = os.umask(0o022)
    try:
        code, _, err = run(["reconstruct", str(scene_dir), "--out", str(tmp_path / "new"), *TINY, "--quiet"], capsys)
    finally:
        os.umask(old)
    assert code == 0, err
    assert stat.S_IMODE((tmp_path / "new").stat().st_mode) == 0o755


# ---------------------------------------------------------------------------------------- 4. view: bad port or host
@pytest.mark.parametrize("flags,what", [(["--port", "99999"], "--port"), (["--port", "-1"], "--port"),
                                        (["--host", "999.1.1.1"], "--host"), (["--host", "10.255.255.1"], "--host")])
def test_view_with_a_bad_port_or_host_exits_within_seconds(flags, what, earlier_result):
    optional_import("viser", "litevggt view needs viser: pip install 'litevggt[viewer]'")
    t0 = time.monotonic()
    p = subprocess.run([sys.executable, "-m", "litevggt", "view", str(earlier_result), *flags],
                       capture_output=True, text=True, timeout=60, env={**os.environ, "PYTHONPATH": SRC})
    took = time.monotonic() - t0
    err = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(err) == 1 and what in err[0], p.stderr
    assert took < 10, f"took {took:.1f} s"


def test_a_server_that_never_listens_ends_with_an_error():
    """viser's constructor waits without a timeout for its server thread: bounded here."""
    from litevggt.viewer import ServeError, _start_server

    class Stuck:
        def ViserServer(self, **kw):  # noqa: N802 - mimics viser's class
            time.sleep(30)

    t0 = time.monotonic()
    with pytest.raises(ServeError, match="did not start listening"):
        _start_server(Stuck(), "127.0.0.1", 8080, timeout_s=0.5)
    assert time.monotonic() - t0 < 5


def test_check_address_accepts_loopback_and_names_the_problem():
    from litevggt.viewer import ServeError, check_address

    check_address("127.0.0.1", 0)
    check_address("localhost", 65535)
    for host, port, what in [("127.0.0.1", 70000, "--port"), ("127.0.0.1", True, "--port"),
                             ("999.1.1.1", 80, "not a valid host"), ("10.255.255.1", 80, "not an address of this")]:
        with pytest.raises(ServeError, match=what):
            check_address(host, port)


# ---------------------------------------------------------------------------------------- 5. Ctrl-C during the import
def test_importing_the_command_line_does_not_import_torch():
    """The console script runs ``from litevggt.cli import main`` before main() can catch anything."""
    code = "import sys, litevggt.cli, litevggt; print('torch' in sys.modules)"
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                       env={**os.environ, "PYTHONPATH": SRC})
    assert p.returncode == 0 and p.stdout.strip() == "False", p.stdout + p.stderr


def test_ctrl_c_while_torch_is_imported_is_one_line():
    """A KeyboardInterrupt raised inside ``import torch`` (where Ctrl-C lands in the first seconds)."""
    code = textwrap.dedent("""
        import sys
        class Interrupt:
            def find_spec(self, name, path=None, target=None):
                if name == "torch":
                    raise KeyboardInterrupt
        sys.meta_path.insert(0, Interrupt())
        from litevggt.cli import main
        sys.exit(main(["reconstruct", "x", "--out", "y", "--config", "tiny"]))
    """)
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                       env={**os.environ, "PYTHONPATH": SRC})
    assert p.returncode == 130 and p.stderr.strip().splitlines() == ["litevggt: interrupted by SIGINT; nothing was "
                                                                     "written to 'y'"], p.stderr


def _mapped(pid: int, needle: str) -> bool:
    try:
        return needle in Path(f"/proc/{pid}/maps").read_text()
    except OSError:
        return False


@pytest.mark.skipif(not Path("/proc/self/maps").exists(), reason="needs /proc to see when torch starts loading")
def test_sigint_while_torch_loads_is_one_line(scene_dir, tmp_path):
    """A real SIGINT as soon as the command starts loading torch's libraries (seen in /proc/PID/maps), so
    the signal lands during ``import torch`` or just after, never in the interpreter's own start-up,
    which no program can handle (a fixed delay did, on a loaded machine)."""
    p = subprocess.Popen([sys.executable, "-m", "litevggt", "reconstruct", str(scene_dir), "--out",
                          str(tmp_path / "o"), *TINY], stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                         env={**os.environ, "PYTHONPATH": SRC})
    deadline = time.monotonic() + 60
    while not _mapped(p.pid, "libtorch") and p.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)
    assert p.poll() is None, "the command ended before torch was loaded"
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130, err
    assert len(err.strip().splitlines()) == 1 and "interrupted by SIGINT" in err and "Traceback" not in err, err
    assert not (tmp_path / "o").exists()


# ---------------------------------------------------------------------------------------- 6. usage errors
@pytest.mark.parametrize("argv,prog", [
    (["reconstruct"], "litevggt reconstruct"), (["reconstruct", "x", "--out", "y", "--merge", "bogus"],
                                                "litevggt reconstruct"),
    (["nosuch"], "litevggt"), (["view", "d", "--port", "x"], "litevggt view"),
    (["train"], "litevggt train"), (["eval"], "litevggt eval"), (["bench", "--preset", "nope"], "litevggt bench"),
])
def test_usage_errors_are_one_line_with_a_help_hint(argv, prog, capsys):
    try:
        code = cli.main(argv)
    except SystemExit as e:  # bench lets argparse exit
        code = e.code
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1, err
    assert err[0].startswith(f"{prog}: error:") and f"'{prog} --help'" in err[0], err


def test_debug_keeps_the_exit_code_of_a_usage_error(scene_dir, tmp_path, capsys, no_inference):
    code, _, err = run(["--debug", "reconstruct", str(scene_dir), "--out", str(tmp_path / "o"),
                        "--conf-threshold", "5", "--config", str(tmp_path / "none.json")], capsys)
    assert code == 2 and "Traceback" in err and err.strip().splitlines()[-1].startswith("litevggt: error:"), err


# ---------------------------------------------------------------------------------------- 7. a bad --ckpt, read first
def test_a_text_file_as_ckpt_is_refused_before_any_model_is_built(scene_dir, tmp_path, capsys, monkeypatch):
    """No --config: VGGT-1B would be built (15-31 s, 5.6 GB) before the file was read."""
    import torch

    from litevggt.models.vggt import VGGTModel as VGGT  # every model class builds through its __init__

    built = []
    init = VGGT.__init__

    def record(self, *a, **k):
        built.append(torch.empty(0).device.type)  # the default device: "meta" inside the check
        init(self, *a, **k)
    monkeypatch.setattr(VGGT, "__init__", record)
    bad = tmp_path / "model.pt"
    bad.write_text("not a checkpoint\n")
    t0 = time.monotonic()
    code, _, err = run(["reconstruct", str(scene_dir), "--out", str(tmp_path / "o"), "--ckpt", str(bad)], capsys)
    assert code == 2 and "model.pt" in err and "cannot read checkpoint" in err, err
    # meta-device models (the memory planner's, the key check's) cost nothing; no real one was built
    assert set(built) <= {"meta"}, f"models built before the checkpoint was read: {built}"
    assert time.monotonic() - t0 < 10


def test_a_mismatched_checkpoint_is_checked_on_the_meta_device(tiny_state_dict, tiny_config, monkeypatch):
    """The Python API too: keys are compared with a meta-device model before the real one is built."""
    import torch

    import litevggt
    from litevggt.models.vggt import VGGTModel as VGGT  # every model class builds through its __init__

    built = []
    init = VGGT.__init__

    def record(self, *a, **k):
        built.append(torch.empty(0).device.type)
        init(self, *a, **k)
    monkeypatch.setattr(VGGT, "__init__", record)
    sd = dict(tiny_state_dict)
    sd.pop("aggregator.camera_token")
    with pytest.raises(litevggt.CheckpointError, match="camera_token"):
        litevggt.load(sd, config=tiny_config)
    assert built == ["meta"]


# ---------------------------------------------------------------------------------------- 8. --out . / mount; info
def test_out_dot_is_refused_in_words(earlier_result, scene_dir, tmp_path, capsys, monkeypatch, no_inference):
    rec = _copy_result(earlier_result, tmp_path / "rec")
    monkeypatch.chdir(rec)
    before = sorted(p.name for p in rec.iterdir())
    for out in (".", str(rec), ".."):
        code, _, err = run(["reconstruct", str(scene_dir), "--out", out, *TINY, "--overwrite"], capsys)
        assert code == 2 and "current folder" in err and "busy" not in err, err
    assert sorted(p.name for p in rec.iterdir()) == before


def test_a_mount_point_is_refused_in_words(earlier_result, scene_dir, tmp_path, capsys, monkeypatch, no_inference):
    rec = _copy_result(earlier_result, tmp_path / "rec")
    real = os.path.ismount
    monkeypatch.setattr(cli.os.path, "ismount", lambda p: Path(p) == rec.resolve() or real(p))
    code, _, err = run(["reconstruct", str(scene_dir), "--out", str(rec), *TINY, "--overwrite"], capsys)
    assert code == 2 and "mount point" in err, err


def test_a_busy_folder_is_explained(earlier_result, scene_dir, tmp_path, capsys, monkeypatch, no_inference):
    rec = _copy_result(earlier_result, tmp_path / "rec")
    rename = os.rename

    def busy(a, b):
        if Path(a) == rec.resolve():
            raise OSError(errno.EBUSY, os.strerror(errno.EBUSY), str(a))
        rename(a, b)
    monkeypatch.setattr(cli.os, "rename", busy)
    code, _, err = run(["reconstruct", str(scene_dir), "--out", str(rec), *TINY, "--overwrite"], capsys)
    assert code == 2 and "in use" in err and "Device or resource busy" not in err, err
    assert not _leftovers(tmp_path)


def test_info_exit_code_is_the_verdict(tiny_state_dict, tmp_path, capsys):
    from safetensors.torch import save_file

    good, bad = tmp_path / "good.safetensors", tmp_path / "bad.safetensors"
    save_file(tiny_state_dict, str(good))
    sd = dict(tiny_state_dict)
    sd.pop("aggregator.camera_token")
    save_file(sd, str(bad))
    code, out, err = run(["info", str(good), "--config", "tiny"], capsys)
    assert code == 0 and json.loads(out)["reconstruct"]["accepted"] is True, err
    code, out, err = run(["info", str(bad), "--config", "tiny"], capsys)
    assert code == 1 and json.loads(out)["reconstruct"]["accepted"] is False
    assert "reconstruct would refuse" in err and len(err.strip().splitlines()) == 1, err

"""Nothing the user made is removed, and no inference is lost, when other processes touch ``--out`` during a run.

The races run in real processes: each run is a ``litevggt reconstruct`` in its own Python process, held just
before its commit (its ``write_outputs`` is wrapped by the launcher script below, in the test, not in the library)
until the test lets it go, so that a folder can appear, or another run can finish, in between.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path


import pytest

from conftest import run_cli as run

TINY = ["--config", "tiny", "--resolution", "140", "--quiet"]
SRC = str(Path(__file__).resolve().parents[1] / "src")

# A reconstruct run that stops after writing its results into its staging folder, says so (the "ready" file) and
# waits for the "go" file before committing.
LAUNCH = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    import litevggt.cli as cli
    ready, go = Path(sys.argv[1]), Path(sys.argv[2])
    write = cli.write_outputs
    def held(*a, **k):
        out = write(*a, **k)
        ready.write_text("ready")
        while not go.exists():
            time.sleep(0.05)
        return out
    cli.write_outputs = held
    sys.exit(cli.main(sys.argv[3:]))
""")


class HeldRun:
    def __init__(self, tmp: Path, name: str, argv: list[str]):
        self.ready, self.go = tmp / f"{name}.ready", tmp / f"{name}.go"
        env = dict(os.environ, PYTHONPATH=SRC + os.pathsep + os.environ.get("PYTHONPATH", ""))
        self.proc = subprocess.Popen([sys.executable, "-c", LAUNCH, str(self.ready), str(self.go), *argv], env=env,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def wait_ready(self, timeout: float = 240) -> None:
        t0 = time.time()
        while not self.ready.exists():
            if self.proc.poll() is not None:
                raise AssertionError(f"the run ended early: {self.proc.communicate()[1]}")
            if time.time() - t0 > timeout:
                self.proc.kill()
                raise AssertionError("the run never reached its commit")
            time.sleep(0.1)

    def release(self, timeout: float = 120) -> tuple[int, str]:
        self.go.write_text("go")
        _, err = self.proc.communicate(timeout=timeout)
        return self.proc.returncode, err


def _one_error(err: str) -> bool:
    """The refusal is one line (the log's warnings are other lines)."""
    return sum(ln.startswith("litevggt: error") for ln in err.splitlines()) == 1 and "Traceback" not in err


def _unclaimed(parent: Path, name: str) -> list[Path]:
    return sorted(parent.glob(f"{name}.unclaimed-*"))


def _hidden(parent: Path) -> list[str]:
    return sorted(p.name for p in parent.iterdir() if ".litevggt-" in p.name)


def test_a_folder_created_at_out_during_the_run_is_kept(scene_dir, tmp_path):
    out = tmp_path / "rec"
    held = HeldRun(tmp_path, "a", ["reconstruct", str(scene_dir), "--out", str(out), *TINY])
    held.wait_ready()
    out.mkdir()
    (out / "mine.txt").write_text("the user's")
    code, err = held.release()
    assert code == 2 and _one_error(err), err
    assert "created by another process" in err and "nothing was replaced" in err
    assert (out / "mine.txt").read_text() == "the user's" and sorted(p.name for p in out.iterdir()) == ["mine.txt"]
    kept = _unclaimed(tmp_path, "rec")
    assert len(kept) == 1 and str(kept[0]) in err and (kept[0] / "summary.json").exists()
    assert _hidden(tmp_path) == []


def test_two_runs_into_one_new_out(scene_dir, tmp_path):
    out = tmp_path / "rec"
    a = HeldRun(tmp_path, "a", ["reconstruct", str(scene_dir), "--out", str(out), *TINY, "--max-frames", "2"])
    b = HeldRun(tmp_path, "b", ["reconstruct", str(scene_dir), "--out", str(out), *TINY, "--max-frames", "3"])
    a.wait_ready()
    b.wait_ready()
    code_a, err_a = a.release()
    assert code_a == 0, err_a
    code_b, err_b = b.release()
    assert code_b == 2 and _one_error(err_b) and "nothing was replaced" in err_b, err_b
    assert json.loads((out / "summary.json").read_text())["input"]["frames"] == 2  # the winner's, intact
    kept = _unclaimed(tmp_path, "rec")
    assert len(kept) == 1 and json.loads((kept[0] / "summary.json").read_text())["input"]["frames"] == 3
    assert _hidden(tmp_path) == []


def test_two_overwrites_of_one_result(scene_dir, tmp_path, capsys):
    out = tmp_path / "rec"
    assert run(["reconstruct", str(scene_dir), "--out", str(out), *TINY, "--max-frames", "1"], capsys)[0] == 0
    a = HeldRun(tmp_path, "a", ["reconstruct", str(scene_dir), "--out", str(out), *TINY, "--max-frames", "2",
                                "--overwrite"])
    b = HeldRun(tmp_path, "b", ["reconstruct", str(scene_dir), "--out", str(out), *TINY, "--max-frames", "3",
                                "--overwrite"])
    a.wait_ready()
    b.wait_ready()
    assert a.release()[0] == 0
    code_b, err_b = b.release()
    assert code_b == 2 and "replaced or removed by another process" in err_b, err_b
    assert json.loads((out / "summary.json").read_text())["input"]["frames"] == 2
    assert len(_unclaimed(tmp_path, "rec")) == 1 and _hidden(tmp_path) == []


def test_a_file_saved_into_the_result_during_an_overwrite_is_kept(scene_dir, tmp_path, capsys):
    out = tmp_path / "rec"
    assert run(["reconstruct", str(scene_dir), "--out", str(out), *TINY, "--max-frames", "1"], capsys)[0] == 0
    held = HeldRun(tmp_path, "a", ["reconstruct", str(scene_dir), "--out", str(out), *TINY, "--overwrite"])
    held.wait_ready()
    (out / "notes.txt").write_text("mine")
    code, err = held.release()
    assert code == 2 and "files were added" in err, err
    assert (out / "notes.txt").read_text() == "mine"
    assert json.loads((out / "summary.json").read_text())["input"]["frames"] == 1  # the earlier result, unchanged
    assert len(_unclaimed(tmp_path, "rec")) == 1 and _hidden(tmp_path) == []


def test_overwrite_refuses_a_result_holding_the_users_files(scene_dir, tmp_path, capsys):
    out = tmp_path / "rec"
    assert run(["reconstruct", str(scene_dir), "--out", str(out), *TINY, "--max-frames", "1"], capsys)[0] == 0
    (out / "notes.txt").write_text("mine")
    (out / "depth" / "extra").mkdir()
    code, _, err = run(["reconstruct", str(scene_dir), "--out", str(out), *TINY, "--overwrite"], capsys)
    assert code == 2 and "notes.txt" in err and "depth/extra/" in err and _one_error(err), err
    assert (out / "notes.txt").read_text() == "mine" and (out / "depth" / "extra").is_dir()


def test_a_summary_json_alone_does_not_make_a_result(scene_dir, tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "summary.json").write_text(json.dumps({"litevggt_version": "0.1.0"}))
    (out / "thesis.tex").write_text("keep")
    code, _, err = run(["reconstruct", str(scene_dir), "--out", str(out), *TINY, "--overwrite"], capsys)
    assert code == 2 and "not a litevggt result" in err, err
    assert (out / "thesis.tex").read_text() == "keep"


def test_a_refused_run_leaves_no_parent_folders(tmp_path, capsys):
    import numpy as np
    from PIL import Image

    photos = tmp_path / "photos"
    photos.mkdir()
    Image.fromarray(np.zeros((100, 140, 3), np.uint8)).save(photos / "a.png")
    Image.fromarray(np.zeros((140, 100, 3), np.uint8)).save(photos / "b.png")  # refused later: mixed sizes
    out = tmp_path / "x" / "y" / "z" / "out"
    code, _, err = run(["reconstruct", str(photos), "--out", str(out), *TINY], capsys)
    assert code == 2 and "different sizes" in err, err
    assert not (tmp_path / "x").exists()


def test_a_killed_runs_staging_folder_is_removed_by_the_next_run(scene_dir, tmp_path, capsys, caplog):
    out = tmp_path / "rec"
    held = HeldRun(tmp_path, "a", ["reconstruct", str(scene_dir), "--out", str(out), *TINY])
    held.wait_ready()
    os.kill(held.proc.pid, signal.SIGKILL)  # as the OOM killer does
    held.proc.communicate()
    left = _hidden(tmp_path)
    assert len(left) == 1 and any((tmp_path / left[0]).iterdir())
    code, _, err = run(["reconstruct", str(scene_dir), "--out", str(tmp_path / "other"), *TINY], capsys)
    assert code == 0, err
    assert _hidden(tmp_path) == [] and left[0] in caplog.text and "killed" in caplog.text


def test_a_live_runs_staging_folder_is_left_alone(scene_dir, tmp_path, capsys):
    held = HeldRun(tmp_path, "a", ["reconstruct", str(scene_dir), "--out", str(tmp_path / "rec"), *TINY])
    held.wait_ready()
    try:
        left = _hidden(tmp_path)
        assert run(["reconstruct", str(scene_dir), "--out", str(tmp_path / "other"), *TINY], capsys)[0] == 0
        assert _hidden(tmp_path) == left
    finally:
        code, err = held.release()
    assert code == 0, err


def test_a_long_legal_out_name_works(scene_dir, tmp_path, capsys):
    limit = os.pathconf(tmp_path, "PC_NAME_MAX")
    out = tmp_path / ("r" * min(250, limit))
    code, _, err = run(["reconstruct", str(scene_dir), "--out", str(out), *TINY, "--max-frames", "1"], capsys)
    assert code == 0, err
    assert (out / "summary.json").exists() and _hidden(tmp_path) == []


# ---------------------------------------------------------------------------------------- two trainings
TRAIN_TINY = str(Path(__file__).resolve().parents[1] / "configs" / "train-tiny.json")
HOLD_TRAIN = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    import litevggt.train.trainer as trainer
    import litevggt.cli as cli
    ready, go, where = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3]
    original = getattr(trainer.Trainer, where)
    def held(self, *a, **k):
        ready.write_text("ready")
        while not go.exists():
            time.sleep(0.05)
        return original(self, *a, **k)
    setattr(trainer.Trainer, where, held)
    sys.exit(cli.main(sys.argv[4:]))
""")
RUN_CLI = "import sys; from litevggt.cli import main; sys.exit(main(sys.argv[1:]))"


@pytest.mark.parametrize("held_at, second, refused", [
    ("_start_logs", [], "first"),  # both checked an empty --out; the second to lock it must re-check and refuse
    ("run", ["--overwrite"], "second"),  # the first holds the lock: an --overwrite must not delete its files
    ("run", ["--resume"], "second"),
])
def test_two_trainings_into_one_out(held_at, second, refused, tmp_path):
    out = tmp_path / "run"
    env = dict(os.environ, PYTHONPATH=SRC + os.pathsep + os.environ.get("PYTHONPATH", ""), OMP_NUM_THREADS="1")
    ready, go = tmp_path / "a.ready", tmp_path / "a.go"
    argv = ["train", TRAIN_TINY, "--out", str(out), "--quiet", "--device", "cpu"]
    a = subprocess.Popen([sys.executable, "-c", HOLD_TRAIN, str(ready), str(go), held_at, *argv], env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t0 = time.time()
    while not ready.exists():
        assert a.poll() is None, a.communicate()[1]
        assert time.time() - t0 < 240, "the first training never reached the hold"
        time.sleep(0.1)
    b = subprocess.run([sys.executable, "-c", RUN_CLI, *argv, *second], env=env, capture_output=True, text=True,
                       timeout=600)
    go.write_text("go")
    _, err_a = a.communicate(timeout=600)
    loser, err, winner = (a.returncode, err_a, b.returncode) if refused == "first" else (b.returncode, b.stderr, a.returncode)
    assert winner == 0, (err_a, b.stderr)
    assert loser != 0 and _one_error(err), err
    lines = (out / "metrics.csv").read_text().splitlines()
    assert len(lines) == 7 and [ln.split(",")[0] for ln in lines[1:]] == [str(i) for i in range(1, 7)]  # one run's rows

"""``litevggt train`` on a full disk (a small tmpfs mounted for the test): one line naming the disk and what was
needed, no partial files, LATEST always a complete checkpoint, and ``--resume`` working once there is space."""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
from pathlib import Path

import pytest

from litevggt.cli import main as litevggt_main

TRAIN_TINY = str(Path(__file__).resolve().parents[1] / "configs" / "train-tiny.json")


def _can_mount() -> bool:
    if os.name != "posix" or os.geteuid() != 0:
        return False
    probe = Path("/tmp") / f"litevggt-mount-probe-{os.getpid()}"
    probe.mkdir(exist_ok=True)
    try:
        ok = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(probe)], capture_output=True).returncode == 0
        if ok:
            subprocess.run(["umount", str(probe)], check=True)
        return ok
    except (OSError, subprocess.CalledProcessError):
        return False
    finally:
        probe.rmdir()


pytestmark = [pytest.mark.usefixtures("one_thread"),
              pytest.mark.skipif(not _can_mount(), reason="mounting a small tmpfs needs root and mount permission "
                                 "(a container without CAP_SYS_ADMIN cannot)")]


@contextlib.contextmanager
def tmpfs(path: Path, size: int):
    path.mkdir(parents=True)
    subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], check=True)
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def train(out: Path, capsys, *flags) -> tuple[int, str]:
    code = litevggt_main(["train", TRAIN_TINY, "--out", str(out), "--quiet", "--device", "cpu", *flags])
    return code, capsys.readouterr().err


def _checkpoint_bytes(tmp_path: Path, capsys) -> tuple[int, int]:
    """(one checkpoint folder, everything else a finished run writes) on an ordinary disk."""
    out = tmp_path / "reference"
    assert train(out, capsys)[0] == 0
    one = sum(f.stat().st_size for f in (out / "checkpoints" / "step_0000003").rglob("*") if f.is_file())
    rest = sum(f.stat().st_size for f in out.rglob("*") if f.is_file() and "checkpoints" not in f.parts)
    return one, rest


def _no_partial(out: Path) -> None:
    root = out / "checkpoints"
    if root.exists():
        assert not [p.name for p in root.iterdir() if p.name.startswith(".")], "partial checkpoint folders left"
        latest = root / "LATEST"
        if latest.exists():
            folder = root / latest.read_text().strip()
            assert {p.name for p in folder.iterdir()} >= {"model.safetensors", "state.pt", "train_config.json"}


def test_the_first_checkpoint_on_a_full_disk(tmp_path, capsys):
    one, rest = _checkpoint_bytes(tmp_path, capsys)
    with tmpfs(tmp_path / "small", rest + one // 2) as disk:
        out = disk / "run"
        code, err = train(out, capsys)
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert code == 2 and len(lines) == 1 and "Traceback" not in err, err
        assert "no space for checkpoint step_0000003" in err and str(disk) in err and "MiB" in err, err
        assert "no checkpoint was written" in err
        _no_partial(out)


def test_a_later_checkpoint_on_a_full_disk_then_resume(tmp_path, capsys):
    one, rest = _checkpoint_bytes(tmp_path, capsys)
    with tmpfs(tmp_path / "small", rest + one + one // 2) as disk:
        out = disk / "run"
        code, err = train(out, capsys)
        assert code == 2 and "no space for checkpoint step_0000006" in err and "LATEST still names step_0000003" in err, err
        assert (out / "checkpoints" / "LATEST").read_text().strip() == "step_0000003"
        _no_partial(out)
        code, err = train(out, capsys, "--resume")  # still full: the same one line, nothing lost
        assert code == 2 and "no space for checkpoint step_0000006" in err and "Traceback" not in err, err
        assert "enforce fail" not in err and (out / "checkpoints" / "LATEST").read_text().strip() == "step_0000003"
        _no_partial(out)
        subprocess.run(["mount", "-o", f"remount,size={rest + 4 * one}", str(disk)], check=True)  # space again
        code, err = train(out, capsys, "--resume")
        assert code == 0, err
        assert (out / "checkpoints" / "LATEST").read_text().strip() == "step_0000006"
        _no_partial(out)
        rows = (out / "metrics.csv").read_text().splitlines()[1:]
        assert [r.split(",")[0] for r in rows] == [str(i) for i in range(1, 7)]
        assert json.loads((out / "checkpoints" / "step_0000006" / "train_config.json").read_text())

"""``litevggt train`` end to end with configs/train-tiny.json: outputs, exit codes, one-line errors,
--max-steps then --resume (bit-identical to a straight run), --overwrite, and SIGINT (finish the step,
checkpoint, exit 130)."""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from litevggt import LiteVGGT, MergeConfig, VGGT, VGGTConfig
from litevggt.cli import main as litevggt_main
from litevggt.train import load_trained

ROOT = Path(__file__).resolve().parents[1]
TINY = str(ROOT / "configs" / "train-tiny.json")


pytestmark = pytest.mark.usefixtures("one_thread")


def run(*args) -> int:
    return litevggt_main(["train", *map(str, args)])


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("cli") / "run"
    assert run(TINY, "--out", out, "--quiet", "--device", "cpu") == 0
    return out


def test_the_tiny_preset_trains_end_to_end(tiny_run):
    out = tiny_run
    assert (out / "checkpoints/LATEST").read_text().strip() == "step_0000006"
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == ["LATEST", "step_0000003", "step_0000006"]
    lines = (out / "metrics.csv").read_text().splitlines()
    assert lines[0].startswith("step,lr,objective,loss_camera") and len(lines) == 7
    assert len((out / "val.csv").read_text().splitlines()) == 3  # validations at steps 3 and 6
    saved = json.loads((out / "train_config.json").read_text())
    assert saved["model"]["embed_dim"] == 64 and saved["merge"]["method"] == "ga"
    folder = out / "checkpoints/step_0000006"
    model = VGGT.from_pretrained(str(folder / "model.safetensors"), config=VGGTConfig.tiny(), fp8="off")  # strict
    assert sum(p.numel() for p in model.parameters()) > 1e6
    assert MergeConfig(**{k: tuple(v) if isinstance(v, list) else v
                          for k, v in json.loads((folder / "merge.json").read_text()).items()}) == MergeConfig.paper()
    lite = load_trained(folder)
    assert isinstance(lite, LiteVGGT) and lite.merge_config == MergeConfig.paper()
    state = torch.load(str(folder / "state.pt"), weights_only=True)
    assert state["step"] == 6 and set(state["rng"]) >= {"torch", "numpy", "python"} and state["position"] > 0


def test_a_used_folder_is_refused_without_resume_or_overwrite(tiny_run, capsys):
    before = (tiny_run / "metrics.csv").read_bytes()
    assert run(TINY, "--out", tiny_run, "--quiet") == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "not empty" in err and "--resume" in err and "--overwrite" in err
    assert (tiny_run / "metrics.csv").read_bytes() == before
    assert run(TINY, "--out", tiny_run, "--quiet", "--resume") == 0  # complete: nothing left to train
    assert (tiny_run / "checkpoints/LATEST").read_text().strip() == "step_0000006"
    assert run(TINY, "--out", tiny_run, "--resume", "--overwrite") == 2


def test_max_steps_then_resume_equals_the_straight_run(tiny_run, tmp_path, capsys):
    out = tmp_path / "split"
    assert run(TINY, "--out", out, "--max-steps", "4", "--device", "cpu") == 0
    assert "stopped at step 4 of 6" in capsys.readouterr().out
    assert (out / "checkpoints/LATEST").read_text().strip() == "step_0000004"
    assert run(TINY, "--out", out, "--resume", "--quiet") == 0
    a = load_file(str(out / "checkpoints/step_0000006/model.safetensors"))
    b = load_file(str(tiny_run / "checkpoints/step_0000006/model.safetensors"))
    assert [k for k in a if not torch.equal(a[k], b[k])] == []
    assert (out / "metrics.csv").read_text() .count("\n") == 7


def test_overwrite_replaces_only_a_training_run(tmp_path, capsys):
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    assert run(TINY, "--out", foreign, "--overwrite", "--quiet") == 2
    assert "not a litevggt training output" in capsys.readouterr().err
    assert (foreign / "notes.txt").read_text() == "mine"


def test_bad_configs_and_checkpoints_are_one_line_errors(tmp_path, tiny_run, capsys):
    bad = tmp_path / "bad.json"
    cfg = json.loads(Path(TINY).read_text())
    bad.write_text(json.dumps({**cfg, "data": {**cfg["data"], "frame": [2, 3]}}))
    assert run(bad, "--out", tmp_path / "x") == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "unknown key 'data.frame'" in err
    other = tmp_path / "other.json"
    other.write_text(json.dumps({**cfg, "seed": 5}))
    assert run(other, "--out", tiny_run, "--resume") == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "another configuration (seed: 0 vs 5)" in err
    assert run(tmp_path / "missing.json", "--out", tmp_path / "y") == 2
    assert "cannot read the training config" in capsys.readouterr().err
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()
    assert run(TINY, "--out", tmp_path / "z", "--max-steps", "0") == 2


def test_sigint_finishes_the_step_writes_a_checkpoint_and_exits_130(tmp_path, monkeypatch, capsys):
    from litevggt.train.trainer import Trainer

    real = Trainer.train_step

    def step_then_signal(self):
        m = real(self)
        if self.step == 2:
            os.kill(os.getpid(), signal.SIGINT)  # delivered to the CLI's handler, in this thread
        return m

    monkeypatch.setattr(Trainer, "train_step", step_then_signal)
    out = tmp_path / "sig"
    assert run(TINY, "--out", out, "--quiet") == 130
    err = capsys.readouterr().err
    assert "SIGINT" in err and "step 2 of 6" in err and "--resume" in err
    assert (out / "checkpoints/LATEST").read_text().strip() == "step_0000002"
    monkeypatch.setattr(Trainer, "train_step", real)
    assert run(TINY, "--out", out, "--resume", "--quiet") == 0

"""`reconstruct` / `info` with real (complete) checkpoints in every layout users have, end to end.

A complete checkpoint holds every head (facebook/VGGT-1B has 394 track_head keys); the command line
builds its model without the track head and must load such a file strictly: the disabled head's keys
are checked against the full architecture, then dropped and named in the log and the summary.
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from litevggt.checkpoint import save_checkpoint

from conftest import run_cli as run

from test_te_checkpoint import to_te_layout

RES = 140


@pytest.fixture(scope="module")
def full_sd(tiny_state_dict):
    """The tiny upstream checkpoint (every head, random weights) with a fixed positive field of view:
    with its random camera head some frames get a field of view of exactly 0 (an infinite focal),
    which the command line refuses (tested in test_cli_robust)."""
    sd = {k: v.clone() for k, v in tiny_state_dict.items()}
    sd["camera_head.pose_branch.fc2.weight"][7:9] = 0
    sd["camera_head.pose_branch.fc2.bias"][7:9] = 0.25
    return sd




def _write(kind: str, sd: dict, tmp_path: Path) -> Path:
    """The tiny upstream state dict (all heads) saved the way users' checkpoints come."""
    if kind == "safetensors":
        return save_checkpoint(sd, tmp_path / "model.safetensors")
    if kind == "pt":
        return save_checkpoint(sd, tmp_path / "model.pt")
    if kind == "wrapped":
        torch.save({"model": sd, "epoch": 3}, tmp_path / "ckpt.pth")
        return tmp_path / "ckpt.pth"
    if kind == "ddp":
        torch.save({"state_dict": {f"module.{k}": v for k, v in sd.items()}}, tmp_path / "ddp.pt")
        return tmp_path / "ddp.pt"
    if kind == "te":
        te, _ = to_te_layout(sd)
        torch.save(te, tmp_path / "te_dict.pt")
        return tmp_path / "te_dict.pt"
    if kind == "hub_folder":
        folder = tmp_path / "snapshot"
        folder.mkdir()
        save_checkpoint(sd, folder / "model.safetensors")
        (folder / "config.json").write_text("{}")
        return folder
    raise AssertionError(kind)


@pytest.mark.parametrize("kind", ["safetensors", "pt", "wrapped", "ddp", "te", "hub_folder"])
def test_full_checkpoint_loads_from_the_command_line(kind, scene_dir, tmp_path, full_sd, capsys, caplog):
    import logging
    caplog.set_level(logging.INFO, logger="litevggt")
    assert sum(k.startswith("track_head.") for k in full_sd) > 0  # a complete checkpoint
    ck = _write(kind, full_sd, tmp_path)
    out = tmp_path / "rec"
    code, _, err = run(["--quiet", "reconstruct", str(scene_dir), "--out", str(out), "--ckpt", str(ck),
                        "--config", "tiny", "--resolution", str(RES)], capsys)
    assert code == 0, err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["model"]["random_weights"] is False
    n_track = sum(k.startswith("track_head.") for k in full_sd)
    assert any(f"dropped the {n_track} keys of the track_head" in n for n in summary["model"]["checkpoint_notes"])
    assert "track_head" in caplog.text and "dropped" in caplog.text
    # info agrees with what reconstruct accepted
    code, text, err = run(["info", str(ck)], capsys)
    assert code == 0, err
    res = json.loads(text)
    assert res["architecture"] == "tiny" and res["reconstruct"]["accepted"] is True
    assert res["reconstruct"]["dropped_heads"] == {"track_head": n_track}


def test_cli_outputs_are_the_checkpoints_predictions(scene_dir, tmp_path, full_sd, capsys):
    """The weights really are used: depth written by the CLI equals the Python API's on the same images."""
    from litevggt import LiteVGGT, VGGTConfig
    from litevggt.utils.images import list_images, load_and_preprocess_images
    ck = _write("safetensors", full_sd, tmp_path)
    out = tmp_path / "rec"
    code, _, err = run(["--quiet", "reconstruct", str(scene_dir), "--out", str(out), "--ckpt", str(ck),
                        "--config", "tiny", "--resolution", str(RES), "--no-points-head"], capsys)
    assert code == 0, err
    model = LiteVGGT.from_vggt(full_sd, config=VGGTConfig.tiny(enable_track=False, enable_point=False)).eval()
    paths = list_images(scene_dir)
    with torch.inference_mode():
        pred = model(load_and_preprocess_images(paths, target_size=RES))
    for i, p in enumerate(paths):
        np.testing.assert_allclose(np.load(out / "depth" / f"{p.stem}.npy"), pred["depth"][0, i, ..., 0].numpy(),
                                   rtol=1e-5, atol=1e-6)


def test_disabled_heads_keys_are_still_checked(tmp_path, full_sd, scene_dir, capsys):
    bad = dict(full_sd)
    k = next(k for k in bad if k.startswith("track_head.") and bad[k].dim() >= 2)
    bad[k] = torch.zeros(*bad[k].shape[:-1], bad[k].shape[-1] + 1)
    ck = save_checkpoint(bad, tmp_path / "bad.safetensors")
    out = tmp_path / "o"
    code, _, err = run(["reconstruct", str(scene_dir), "--out", str(out), "--ckpt", str(ck), "--config", "tiny",
                        "--resolution", str(RES)], capsys)
    assert code == 2 and "track_head" in err and k in err, err
    assert not out.exists()


def test_checkpoint_without_point_head_needs_the_flag(tmp_path, full_sd, scene_dir, capsys):
    sd = {k: v for k, v in full_sd.items() if not k.startswith("point_head.")}
    ck = save_checkpoint(sd, tmp_path / "nopoint.safetensors")
    code, _, err = run(["reconstruct", str(scene_dir), "--out", str(tmp_path / "a"), "--ckpt", str(ck),
                        "--config", "tiny", "--resolution", str(RES)], capsys)
    assert code == 2 and "--no-points-head" in err, err
    code, _, err = run(["--quiet", "reconstruct", str(scene_dir), "--out", str(tmp_path / "b"), "--ckpt", str(ck),
                        "--config", "tiny", "--resolution", str(RES), "--no-points-head"], capsys)
    assert code == 0, err
    res = json.loads(run(["info", str(ck)], capsys)[1])
    assert res["heads"] == ["camera_head", "depth_head", "track_head"]
    assert res["reconstruct"]["accepted"] is False and "--no-points-head" in res["reconstruct"]["reason"]
    res = json.loads(run(["info", str(ck), "--no-points-head"], capsys)[1])
    assert res["reconstruct"]["accepted"] is True


def test_non_finite_weights_rejected_at_load_naming_the_key(tmp_path, full_sd, scene_dir, capsys, monkeypatch):
    import litevggt.utils.images as images_mod
    sd = dict(full_sd)
    keys = [k for k in sd if k.startswith("aggregator.global_blocks.1.")]
    sd[keys[0]] = sd[keys[0]].clone()
    sd[keys[0]].view(-1)[0] = float("nan")
    sd[keys[1]] = sd[keys[1]].clone()
    sd[keys[1]].view(-1)[0] = float("inf")
    ck = save_checkpoint(sd, tmp_path / "nan.safetensors")

    def no_images(*a, **k):
        raise AssertionError("images were loaded although the checkpoint is unusable")
    monkeypatch.setattr(images_mod, "load_and_preprocess_images", no_images)
    code, _, err = run(["reconstruct", str(scene_dir), "--out", str(tmp_path / "o"), "--ckpt", str(ck),
                        "--config", "tiny", "--resolution", str(RES)], capsys)
    assert code == 2 and keys[0] in err and "non-finite" in err and keys[1] not in err, err
    res = json.loads(run(["info", str(ck)], capsys)[1])
    assert [b["key"] for b in res["non_finite"]] == keys[:2]
    assert res["reconstruct"]["accepted"] is False and keys[0] in res["reconstruct"]["reason"]
    assert set(res["dtypes"]) == {"float32"}


def test_typo_in_a_relative_path_is_not_a_hub_id(tmp_path, scene_dir, capsys, monkeypatch):
    import litevggt.checkpoint as ckmod
    monkeypatch.chdir(tmp_path)
    (tmp_path / "models").mkdir()

    def no_hub(repo_id):
        raise AssertionError(f"{repo_id!r} was sent to the hub")
    monkeypatch.setattr(ckmod, "download_from_hub", no_hub)
    for typo in ("models/modl.pt", "weights/model.safetensors"):
        code, _, err = run(["reconstruct", str(scene_dir), "--out", "o", "--ckpt", typo, "--config", "tiny",
                            "--resolution", str(RES)], capsys)
        assert code == 2 and "not found" in err and typo in err, err
    assert not (tmp_path / "o").exists()


def test_malicious_pickle_names_the_global_and_never_suggests_unsafe_loading(tmp_path, capsys):
    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))
    path = tmp_path / "evil.pt"
    torch.save({"w": torch.zeros(2), "hook": Evil()}, path)  # torch's zip format, a code reference inside
    with open(tmp_path / "raw.pkl", "wb") as f:
        pickle.dump({"w": Evil()}, f)
    (tmp_path / "random.pt").write_bytes(np.random.default_rng(0).bytes(4096))
    for p in (path, tmp_path / "raw.pkl", tmp_path / "random.pt"):
        code, out, err = run(["info", str(p)], capsys)
        assert code == 2 and len(err.strip().splitlines()) == 1, err
        assert "weights_only=False" not in err and "pwned" not in out
    code, _, err = run(["info", str(path)], capsys)
    assert "print" in err and ("GLOBAL" in err or "global" in err), err


def test_preset_names_accepted_by_the_python_api():
    from litevggt import VGGT
    assert VGGT("tiny").config.embed_dim == 64
    with pytest.raises(ValueError, match="vggt-1b"):
        VGGT("small")


def test_float64_and_requires_grad_images(tiny_model):
    import warnings
    x = torch.rand(2, 3, 28, 28, dtype=torch.float64)
    out64 = tiny_model(x)
    out32 = tiny_model(x.float())
    torch.testing.assert_close(out64["depth"], out32["depth"])
    g = torch.rand(2, 3, 28, 28, requires_grad=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        tiny_model(g)


@pytest.mark.usefixtures("needs_scipy")
def test_eval_loads_a_full_checkpoint(tmp_path, full_sd):
    from litevggt.data.layouts import write_scannet
    from litevggt.data.synthetic import render_scene
    from litevggt.eval.runner import main as eval_main
    write_scannet(render_scene(4, 56, 70, "orbit", 0, num_points=5000), tmp_path / "scannet", name="scene0000_00")
    ck = _write("pt", full_sd, tmp_path)
    out = tmp_path / "eval"
    assert eval_main(["--dataset", "scannet", "--root", str(tmp_path / "scannet"), "--out", str(out), "--resolution",
                      "70", "--no-progress", "--quiet", "--ckpt", str(ck), "--config", "tiny", "--method", "lite",
                      "--frames", "4"]) == 0
    assert json.loads((out / "results.json").read_text())["methods"]["lite"]["scenes"] == 1

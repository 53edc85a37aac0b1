"""``--ckpt facebook/VGGT-1B`` from the core install: the hub's code path against a local stand-in of the hub.

The stand-in is a Hugging Face cache (``HF_HOME``) holding the repo's snapshot, read in offline mode
(``HF_HUB_OFFLINE=1``): ``huggingface_hub.hf_hub_download`` resolves the repo id and file name as it does against
the hub, without the network. The weights are the shipped micro model's (``--config micro``: trained, so its cameras are finite).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

DATA = Path(__file__).parent / "data"
SRC = str(Path(__file__).resolve().parents[1] / "src")
MICRO = Path(SRC) / "litevggt" / "weights" / "micro.safetensors"


def _cache_with(repo: str, files: dict[str, bytes], home: Path) -> None:
    """The layout huggingface_hub writes: hub/models--ORG--NAME/{refs/main, snapshots/REV/FILE}."""
    root = home / "hub" / f"models--{repo.replace('/', '--')}"
    rev = "0" * 40
    (root / "refs").mkdir(parents=True)
    (root / "refs" / "main").write_text(rev)
    snap = root / "snapshots" / rev
    snap.mkdir(parents=True)
    for name, data in files.items():
        (snap / name).write_bytes(data)


def test_a_repo_id_loads_through_huggingface_hub(tmp_path, scene_dir):
    import huggingface_hub  # a core dependency: importable in every install

    assert huggingface_hub.__version__
    home = tmp_path / "hf"
    _cache_with("facebook/VGGT-1B", {"model.safetensors": MICRO.read_bytes()}, home)
    env = dict(os.environ, HF_HOME=str(home), HF_HUB_OFFLINE="1", PYTHONPATH=SRC + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.pop("HF_HUB_CACHE", None)
    out = tmp_path / "rec"
    cmd = [sys.executable, "-c", "import sys; from litevggt.cli import main; sys.exit(main(sys.argv[1:]))",
           "reconstruct", str(scene_dir), "--out", str(out), "--ckpt", "facebook/VGGT-1B", "--config",
           "micro", "--resolution", "112", "--quiet", "--max-frames", "2"]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert (out / "summary.json").exists() and "RANDOM weights" not in r.stderr
    # and a repo the cache does not hold: one line that names the repo and the way out
    other = [*cmd[:3], "reconstruct", str(scene_dir), "--out", str(tmp_path / "rec2"), "--ckpt", "someone/not-cached",
             "--config", "micro", "--resolution", "112"]
    r = subprocess.run(other, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode != 0 and "someone/not-cached" in r.stderr and "Traceback" not in r.stderr, r.stderr


# ---------------------------------------------------------------------------------------- hub conventions
def test_save_pretrained_round_trip_without_config(tmp_path):
    """A non-1B model saved as a hub folder loads back without ``config=`` (its config.json says what it is)."""
    import json

    import torch

    import litevggt
    from litevggt.testing import randomize_weights

    cfg = litevggt.VGGTConfig.tiny(enable_track=False)
    model = randomize_weights(litevggt.VGGT(cfg), 3).eval()
    folder = model.save_pretrained(tmp_path / "hubdir")
    assert sorted(p.name for p in folder.iterdir()) == ["config.json", "model.safetensors"]
    doc = json.loads((folder / "config.json").read_text())
    assert doc["img_size"] == cfg.img_size and doc["embed_dim"] == cfg.embed_dim and doc["enable_track"] is False
    for source in (folder, folder / "model.safetensors"):
        back = litevggt.load(source)
        assert back.config == cfg
        x = torch.rand(2, 3, 28, 42)
        with torch.no_grad():
            assert torch.equal(back(x)["depth"], model(x)["depth"])


def test_a_shipped_weight_file_loads_by_its_path():
    """weights/micro.safetensors with micro.json beside it: no 'keys missing ... another VGGTConfig?'."""
    import litevggt

    model = litevggt.load(MICRO)
    assert model.config == litevggt.load("micro").config


def test_upstreams_config_json_is_read_and_foreign_ones_ignored(tmp_path):
    import json

    from litevggt.checkpoint import CheckpointError, config_from_json

    p = tmp_path / "config.json"
    p.write_text(json.dumps({"img_size": 518, "patch_size": 14, "embed_dim": 1024, "enable_track": False}))
    cfg = config_from_json(p)
    assert cfg.img_size == 518 and cfg.enable_track is False and cfg.depth == 24
    p.write_text(json.dumps({"architectures": ["SomethingElse"]}))
    assert config_from_json(p) is None
    p.write_text(json.dumps({"img_size": 518, "embed_dim": 768}))
    with pytest.raises(CheckpointError, match="embed_dim 768"):
        config_from_json(p)


def test_push_to_hub_uploads_the_saved_folder(tmp_path, monkeypatch):
    """Against a stand-in of huggingface_hub.HfApi (the code path, not the network)."""
    import huggingface_hub

    import litevggt

    calls = {}

    class StandIn:
        def __init__(self, token=None):
            calls["token"] = token

        def create_repo(self, repo_id, private=None, exist_ok=False):
            calls["create"] = (repo_id, private, exist_ok)

        def upload_folder(self, repo_id, folder_path, commit_message):
            calls["files"] = sorted(p.name for p in Path(folder_path).iterdir())
            return type("Info", (), {"commit_url": f"https://hub.example/{repo_id}/commit/1"})()

    monkeypatch.setattr(huggingface_hub, "HfApi", StandIn)
    model = litevggt.VGGT(litevggt.VGGTConfig.tiny())
    url = model.push_to_hub("me/tiny-vggt", private=True)
    assert url == "https://hub.example/me/tiny-vggt/commit/1"
    assert calls["create"] == ("me/tiny-vggt", True, True) and calls["files"] == ["config.json", "model.safetensors"]
    with pytest.raises(ValueError, match="owner/name"):
        model.push_to_hub("no-owner")


def test_reconstruct_takes_the_architecture_from_a_saved_folder(tmp_path, scene_dir, capsys):
    """`--ckpt FOLDER` of a save_pretrained micro model, without --config."""
    import litevggt
    from conftest import run_cli

    folder = litevggt.load("micro").save_pretrained(tmp_path / "micro-hub")
    code, _, err = run_cli(["--quiet", "reconstruct", str(scene_dir), "--out", str(tmp_path / "rec"), "--ckpt",
                            str(folder), "--max-frames", "2", "--resolution", "112"], capsys)
    assert code == 0, err

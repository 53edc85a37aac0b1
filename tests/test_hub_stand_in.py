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

"""Training checkpoints: the folder layout, atomic writes, exact-resume state and its checks.

A training output folder ``OUT`` holds::

    OUT/train_config.json                 the run's configuration, resolved (a valid TrainConfig JSON)
    OUT/metrics.csv, OUT/val.csv          one row per logged step / validation
    OUT/tensorboard/                      when tensorboard is importable
    OUT/checkpoints/LATEST                the name of the newest complete checkpoint
    OUT/checkpoints/step_0001000/
        model.safetensors                 the weights: VGGT.from_pretrained(path, config=...) loads it strictly
        model_config.json                 VGGTConfig.to_dict()
        merge.json                        the MergeConfig active during training
        train_config.json                 as OUT/train_config.json
        state.pt                          torch.load(weights_only=True): optimiser, schedule, step, data
                                          position, counters and every RNG state

Each checkpoint folder is written under a hidden temporary name and renamed into place; ``LATEST`` is
replaced atomically afterwards, so an interrupted save leaves the previous checkpoint in charge.
`load_trained` rebuilds the trained model (merging included) from a checkpoint folder.
"""

from __future__ import annotations

import json
import errno
import os
import random
import shutil
import uuid
import warnings
from pathlib import Path
from typing import Any, Dict, Mapping, Optional

import numpy as np
import torch
from torch import nn

__all__ = ["ResumeError", "CHECKPOINTS", "LATEST", "CONFIG_FILE", "STATE_FORMAT", "save_training_checkpoint",
           "latest_checkpoint", "read_training_state", "load_trained", "capture_rng", "restore_rng",
           "write_json"]

CHECKPOINTS = "checkpoints"
LATEST = "LATEST"
CONFIG_FILE = "train_config.json"
MODEL_FILE = "model.safetensors"
STATE_FILE = "state.pt"
STATE_FORMAT = "litevggt-train-state"
STATE_VERSION = 1
MARKER_KEY = "_litevggt_train"


class ResumeError(ValueError):
    """A checkpoint that cannot be resumed (missing, corrupt, or of another configuration)."""


def write_json(path: Path, obj: Any) -> None:
    from ..io import atomic_write

    with atomic_write(path, "w") as f:
        f.write(json.dumps(obj, indent=1) + "\n")


def step_name(step: int) -> str:
    return f"step_{step:07d}"


# ---------------------------------------------------------------------------------------- RNG states
def capture_rng() -> Dict[str, Any]:
    """torch (CPU and every CUDA device), numpy's and Python's global generators, in weights-only types."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    version, state, gauss = random.getstate()
    out: Dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "numpy": {"kind": str(kind), "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
        "python": {"version": int(version), "state": torch.tensor(state, dtype=torch.int64), "gauss": gauss},
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        out["cuda"] = torch.cuda.get_rng_state_all()
    return out


def restore_rng(state: Mapping[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state((n["kind"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))
    p = state["python"]
    random.setstate((p["version"], tuple(int(x) for x in p["state"].tolist()), p["gauss"]))
    if "cuda" in state and torch.cuda.is_available() and len(state["cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(state["cuda"])


# ---------------------------------------------------------------------------------------- saving
def save_training_checkpoint(out: Path, step: int, model: nn.Module, state: Mapping[str, Any],
                             config: Mapping[str, Any], model_config: Mapping[str, Any],
                             merge: Mapping[str, Any], keep: int) -> Path:
    """Write ``OUT/checkpoints/step_<step>/`` atomically, point ``LATEST`` at it, keep the newest ``keep``.

    Args:
        model: the (unwrapped) model; its state dict is written as safetensors.
        state: the training state (``state.pt``).
        config, model_config, merge: resolved configurations (JSON-ready).
    """
    from ..checkpoint import save_checkpoint
    from ..io import atomic_write

    root = Path(out) / CHECKPOINTS
    final = root / step_name(step)
    need = _tensor_bytes(model.state_dict()) + _tensor_bytes(state) + (1 << 20)  # + JSON files and slack
    previous = _latest_name(root)
    try:
        root.mkdir(parents=True, exist_ok=True)
        free = shutil.disk_usage(root).free
    except OSError as e:
        raise _disk_error(root, final.name, need, previous, e) from None
    if need > free:  # refused before a byte is written: nothing partial, LATEST unchanged
        raise _disk_error(root, final.name, need, previous, None)
    tmp = root / f".{final.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:6]}"
    try:
        tmp.mkdir()
        save_checkpoint(model, tmp / MODEL_FILE)
        torch.save(dict(state), tmp / STATE_FILE)
        write_json(tmp / "model_config.json", model_config)
        write_json(tmp / "merge.json", merge)
        write_json(tmp / CONFIG_FILE, {MARKER_KEY: STATE_VERSION, **config})
        if final.exists():  # the same step saved again (a resumed run that stopped at once)
            old = root / f".{final.name}.old-{uuid.uuid4().hex[:6]}"
            os.rename(final, old)
            shutil.rmtree(old, ignore_errors=True)
        os.rename(tmp, final)
    except BaseException as e:
        shutil.rmtree(tmp, ignore_errors=True)
        if _out_of_space(e):  # safetensors' and torch.save's own errors for a full disk, as one clear line
            raise _disk_error(root, final.name, need, previous, e) from None
        raise
    try:
        with atomic_write(root / LATEST, "w") as f:
            f.write(final.name + "\n")
    except OSError as e:
        shutil.rmtree(final, ignore_errors=True)  # LATEST still names the previous checkpoint: keep them in step
        raise _disk_error(root, final.name, need, previous, e) from None
    steps = sorted(p for p in root.iterdir() if p.is_dir() and p.name.startswith("step_"))
    for p in steps[:-keep] if keep > 0 else []:
        if p != final:
            shutil.rmtree(p, ignore_errors=True)
    return final


class DiskFull(OSError):
    """A checkpoint did not fit on its disk (nothing partial was left; ``LATEST`` names the previous one)."""

    def __str__(self) -> str:
        return str(self.strerror)


def _tensor_bytes(obj: Any) -> int:
    if isinstance(obj, torch.Tensor):
        return obj.numel() * obj.element_size()
    if isinstance(obj, Mapping):
        return sum(_tensor_bytes(v) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return sum(_tensor_bytes(v) for v in obj)
    return 0


def _latest_name(root: Path) -> Optional[str]:
    try:
        return (root / LATEST).read_text(encoding="utf-8").strip() or None
    except OSError:
        return None


def _mount_point(path: Path) -> Path:
    p = path.resolve()
    while not os.path.ismount(p) and p != p.parent:
        p = p.parent
    return p


def _out_of_space(e: BaseException) -> bool:
    if isinstance(e, OSError) and e.errno in (errno.ENOSPC, errno.EDQUOT):
        return True
    text = str(e)
    return any(s in text for s in ("No space left", "Disk quota exceeded", "unexpected pos", "failed writing file"))


def _disk_error(root: Path, name: str, need: int, previous: Optional[str], cause: Optional[BaseException]) -> DiskFull:
    try:
        free = f"{shutil.disk_usage(root if root.exists() else root.parent).free / 2**20:.0f} MiB free"
    except OSError:
        free = "free space unknown"
    kept = f"{CHECKPOINTS}/{LATEST} still names {previous}" if previous else "no checkpoint was written"
    why = f" ({' '.join(str(cause).split())[:120]})" if cause is not None else ""
    return DiskFull(errno.ENOSPC, f"no space for checkpoint {name} on the disk of {str(root)!r} (mounted at "
                    f"{str(_mount_point(root if root.exists() else root.parent))!r}): it needs about {need / 2**20:.0f} MiB, "
                    f"{free}{why}; {kept}, complete; free some space and continue with --resume")


def clean_stale(out: Path) -> None:
    """Remove temporary folders of interrupted saves."""
    root = Path(out) / CHECKPOINTS
    if root.is_dir():
        for p in root.iterdir():
            if p.name.startswith(".step_") and (".tmp-" in p.name or ".old-" in p.name):
                shutil.rmtree(p, ignore_errors=True)


# ---------------------------------------------------------------------------------------- reading
def latest_checkpoint(out: str | os.PathLike) -> Optional[Path]:
    """The checkpoint folder ``OUT/checkpoints/LATEST`` names, or None when there is none."""
    root = Path(out) / CHECKPOINTS
    try:
        name = (root / LATEST).read_text(encoding="utf-8").strip()
    except (OSError, UnicodeDecodeError):
        return None
    if not name.startswith("step_") or "/" in name or not (root / name).is_dir():
        raise ResumeError(f"{str(root / LATEST)!r} names {name!r}, which is not a checkpoint folder in {str(root)!r}")
    return root / name


def read_json(path: Path, what: str) -> Dict[str, Any]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ResumeError(f"{what} {str(path)!r} is missing") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ResumeError(f"{what} {str(path)!r} cannot be read ({type(e).__name__}: {e}); is it corrupt?") from None
    if not isinstance(data, dict):
        raise ResumeError(f"{what} {str(path)!r} does not hold a JSON object")
    return data


def read_training_state(folder: Path) -> Dict[str, Any]:
    """``state.pt`` of a checkpoint folder, read with ``weights_only=True`` and checked."""
    path = Path(folder) / STATE_FILE
    if not path.is_file():
        raise ResumeError(f"training state {str(path)!r} is missing")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            state = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as e:  # a truncated zip, garbage, a pickle that references code
        msg = str(e).strip().splitlines()[0][:200] if str(e).strip() else type(e).__name__
        raise ResumeError(f"cannot read the training state {str(path)!r} with torch.load(weights_only=True): "
                          f"{type(e).__name__}: {msg} (corrupt or truncated?)") from None
    if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
        raise ResumeError(f"{str(path)!r} is not a litevggt training state (no format {STATE_FORMAT!r})")
    if state.get("version") != STATE_VERSION:
        raise ResumeError(f"{str(path)!r} has training-state version {state.get('version')!r}; this litevggt "
                          f"reads version {STATE_VERSION}")
    for key, kind in (("step", int), ("position", int), ("optimizer", dict), ("rng", dict), ("counters", dict)):
        if not isinstance(state.get(key), kind):
            raise ResumeError(f"{str(path)!r}: entry {key!r} is missing or not a {kind.__name__}")
    return state


def load_trained(folder: str | os.PathLike, device: str | torch.device | None = None, fp8: str | None = "off"):
    """The model of a training checkpoint folder (or of ``OUT``: its ``LATEST``), with its merge config.

    Returns a `LiteVGGT` when the run merged tokens, else a `VGGT`,
    loaded strictly with the run's architecture.
    """
    from ..config import VGGTConfig
    from ..lite import LiteVGGT
    from ..merge import MergeConfig
    from ..lite import VGGT

    folder = Path(folder)
    if not (folder / MODEL_FILE).is_file():
        latest = latest_checkpoint(folder)
        if latest is None:
            raise ResumeError(f"{str(folder)!r} is neither a training checkpoint folder ({MODEL_FILE}) nor a "
                              f"training output with {CHECKPOINTS}/{LATEST}")
        folder = latest
    cfg = VGGTConfig.from_dict(read_json(folder / "model_config.json", "model config"))
    merge = MergeConfig(**{k: tuple(v) if isinstance(v, list) else v
                           for k, v in read_json(folder / "merge.json", "merge config").items()})
    path = folder / MODEL_FILE
    if merge.enabled:
        return LiteVGGT.from_vggt(path, merge=merge, config=cfg, device=device, fp8=fp8)
    return VGGT.from_pretrained(path, config=cfg, device=device, fp8=fp8)

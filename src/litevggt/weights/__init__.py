"""Checkpoints shipped inside the package (small models trained on the synthetic generator's scenes).

- ``"micro"``: a ~4M-parameter VGGT (112 px) trained from scratch with ``litevggt train
  configs/train-micro.json`` (merging off);
- ``"micro-lite"``: ``micro`` fine-tuned with the paper's GA merging active
  (``configs/finetune-micro-lite.json``), for the "+ fine-tuning" rows of the accuracy study.

- ``come-micro.safetensors``: Co-Me's confidence predictor distilled from ``micro``
  (``scripts/distill_come.py``; ``litevggt.merge.come.CoMe.load("micro")``; float32, 22k parameters; its
  ``come-micro.json`` holds the command, the loss curve and the held-out ranking agreement).

Each model's ``NAME.safetensors`` (float16 weights, loaded into float32 models) has a ``NAME.json`` beside it
with its ``VGGTConfig``, the merge configuration it was trained with, the command and seed that
trained it and its held-out accuracy. They load offline:
``litevggt.VGGT.from_pretrained("micro")``, ``litevggt.LiteVGGT.from_vggt("micro")``,
``litevggt.load("micro-lite", merge=litevggt.MergeConfig())``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

SHIPPED = ("micro", "micro-lite")
_DIR = Path(__file__).parent


def is_shipped(name: object) -> bool:
    """Whether `name` names a shipped checkpoint (and is not an existing path)."""
    return isinstance(name, str) and name in SHIPPED and not Path(name).exists()


def shipped_path(name: str) -> Path:
    """The ``.safetensors`` file of a shipped checkpoint; ValueError naming what is missing."""
    if name not in SHIPPED:
        raise ValueError(f"unknown shipped checkpoint {name!r}; expected one of {SHIPPED}")
    path = _DIR / f"{name}.safetensors"
    if not path.is_file():
        raise ValueError(
            f"the shipped checkpoint {name!r} is missing from this installation ({path}); "
            "reinstall litevggt, or train it: see litevggt/weights/__init__.py"
        )
    return path


def shipped_info(name: str) -> dict[str, Any]:
    """The metadata of a shipped checkpoint (its ``NAME.json``)."""
    shipped_path(name)
    return json.loads((_DIR / f"{name}.json").read_text(encoding="utf-8"))


def shipped_config(name: str):
    """The `VGGTConfig` of a shipped checkpoint."""
    from ..config import VGGTConfig

    return VGGTConfig.from_dict(shipped_info(name)["config"])

"""Training in several gloo processes on one machine (CPU): `run_local_group`.

Kept apart from `litevggt.train.distributed` (the process-group helpers the trainer uses), since
it starts trainers: the trainer imports the helpers, this module imports the trainer.
"""

from __future__ import annotations

import os
from typing import Any, Mapping

from ..distributed.launch import run_local
from .config import TrainConfig
from .trainer import Trainer

__all__ = ["run_local_group"]


def _train_rank(rank: int, world_size: int, config: Mapping[str, Any], out: str, kwargs: Mapping[str, Any]) -> None:
    Trainer(TrainConfig.from_dict(config), out, device="cpu", **dict(kwargs)).run()


def run_local_group(config, out: str | os.PathLike, world_size: int = 2, threads_per_process: int = 1,
                    **trainer_kwargs: Any) -> None:
    """Train ``config`` in ``world_size`` gloo processes on this machine (CPU), writing to ``out``
    (the one launcher: `litevggt.distributed.run_local`).

    Args:
        config: a `TrainConfig` (or its ``to_dict()``).
        out: the output folder (written by rank 0).
        threads_per_process: torch threads of each process.
        trainer_kwargs: passed to `Trainer` (``max_steps``, ``resume``, ...).

    Raises:
        the first worker's exception (as ``torch.multiprocessing.ProcessRaisedException``).
    """
    cfg = config.to_dict() if hasattr(config, "to_dict") else dict(config)
    run_local(_train_rank, world_size, cfg, str(out), dict(trainer_kwargs), threads_per_process=threads_per_process)

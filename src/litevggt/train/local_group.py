"""Training in several gloo processes on one machine (CPU): :func:`run_local_group`.

Kept apart from :mod:`litevggt.train.distributed` (the process-group helpers the trainer uses), since
it starts trainers: the trainer imports the helpers, this module imports the trainer.
"""

from __future__ import annotations

import os
import tempfile
from datetime import timedelta
from pathlib import Path
from typing import Any, Mapping

import torch
import torch.distributed as dist

from .config import TrainConfig
from .trainer import Trainer

__all__ = ["run_local_group"]


def _local_worker(rank: int, world_size: int, init_file: str, config: Mapping[str, Any], out: str,
                  kwargs: Mapping[str, Any], threads: int) -> None:
    torch.set_num_threads(threads)
    os.environ["LOCAL_RANK"] = str(rank)
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world_size,
                            timeout=timedelta(minutes=10))
    try:
        Trainer(TrainConfig.from_dict(config), out, device="cpu", **dict(kwargs)).run()
    finally:
        dist.destroy_process_group()


def run_local_group(config, out: str | os.PathLike, world_size: int = 2, threads_per_process: int = 1,
                    **trainer_kwargs: Any) -> None:
    """Train ``config`` in ``world_size`` gloo processes on this machine (CPU), writing to ``out``.

    Args:
        config: a :class:`~litevggt.train.TrainConfig` (or its ``to_dict()``).
        out: the output folder (written by rank 0).
        threads_per_process: torch threads of each process.
        trainer_kwargs: passed to :class:`~litevggt.train.Trainer` (``max_steps``, ``resume``, ...).

    Raises:
        the first worker's exception (as ``torch.multiprocessing.ProcessRaisedException``).
    """
    import torch.multiprocessing as mp

    cfg = config.to_dict() if hasattr(config, "to_dict") else dict(config)
    with tempfile.TemporaryDirectory(prefix="litevggt-dist-") as tmp:
        init_file = str(Path(tmp) / "init")
        mp.spawn(_local_worker, args=(world_size, init_file, cfg, str(out), dict(trainer_kwargs),
                                      threads_per_process), nprocs=world_size, join=True)

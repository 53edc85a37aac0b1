"""Process groups for data-parallel training: torchrun's environment, or local gloo processes.

``torchrun --nproc-per-node N -m litevggt train CONFIG --out DIR`` sets ``WORLD_SIZE``, ``RANK`` and
``LOCAL_RANK``; :func:`init_from_env` then joins the group (NCCL on CUDA, gloo on CPU).
:func:`run_local_group` starts ``N`` gloo processes on this machine without torchrun (a shared init
file), each running a :class:`~litevggt.train.Trainer`: the tests use it, and it is a quick way to try a
multi-process run on a CPU.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path
from typing import Any, Mapping

import torch
import torch.distributed as dist

__all__ = ["DistContext", "current", "init_from_env", "run_local_group"]


@dataclass(frozen=True)
class DistContext:
    """Where this process stands: ``rank`` of ``world_size``, ``local_rank`` on its machine."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def current() -> DistContext:
    """The context of an initialised default process group (a single process otherwise)."""
    if dist.is_available() and dist.is_initialized():
        return DistContext(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", dist.get_rank())))
    return DistContext()


def init_from_env(device_type: str, timeout_minutes: int = 30) -> tuple[DistContext, bool]:
    """Join the process group torchrun describes (``WORLD_SIZE > 1``), if not joined yet.

    Returns:
        (the context, whether this call created the group and must destroy it).
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1 or (dist.is_available() and dist.is_initialized()):
        return current(), False
    if not dist.is_available():
        raise RuntimeError("WORLD_SIZE > 1 but this torch build has no torch.distributed")
    backend = "nccl" if device_type == "cuda" else "gloo"
    if device_type == "cuda":
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
    dist.init_process_group(backend=backend, timeout=timedelta(minutes=timeout_minutes))
    return current(), True


def _local_worker(rank: int, world_size: int, init_file: str, config: Mapping[str, Any], out: str,
                  kwargs: Mapping[str, Any], threads: int) -> None:
    from .config import TrainConfig
    from .trainer import Trainer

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

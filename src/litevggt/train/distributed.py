"""Process groups for data-parallel training: torchrun's environment, or local gloo processes.

``torchrun --nproc-per-node N -m litevggt train CONFIG --out DIR`` sets ``WORLD_SIZE``, ``RANK`` and
``LOCAL_RANK``; :func:`init_from_env` then joins the group (NCCL on CUDA, gloo on CPU).
:func:`run_local_group` starts ``N`` gloo processes on this machine without torchrun (a shared init
file), each running a :class:`~litevggt.train.Trainer`: the tests use it, and it is a quick way to try a
multi-process run on a CPU.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from datetime import timedelta

import torch
import torch.distributed as dist

__all__ = ["DistContext", "current", "init_from_env"]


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

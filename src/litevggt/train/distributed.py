"""Process groups for data-parallel training: torchrun's environment, or local gloo processes.

``torchrun --nproc-per-node N -m litevggt train CONFIG --out DIR`` sets ``WORLD_SIZE``, ``RANK`` and
``LOCAL_RANK``; `init_from_env` then joins the group through the one launcher,
`litevggt.distributed.launch` (NCCL on CUDA, gloo on CPU), whose ``run_local`` also starts the
local gloo processes of `litevggt.train.run_local_group`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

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
    """Join the process group torchrun describes (``WORLD_SIZE > 1``), if not joined yet, with the one
    launcher (`litevggt.distributed.init_from_env`: NCCL on CUDA, gloo on the CPU).

    Returns:
        (the context, whether this call created the group and must destroy it).
    """
    from ..distributed.launch import init_from_env as join, world_size_from_env

    if world_size_from_env() <= 1 or (dist.is_available() and dist.is_initialized()):
        return current(), False
    _, created = join(device_type, timeout_minutes)
    return current(), created

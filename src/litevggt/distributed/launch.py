"""Process groups for sequence-parallel inference: torchrun's environment, or local gloo processes.

`init_from_env` joins the group torchrun describes (NCCL for CUDA devices, gloo otherwise) and
pins CUDA to ``LOCAL_RANK``; `run_local` starts ``N`` gloo processes on this machine without
torchrun (tests, the benchmark). The command line's rank handling is `ParallelRun`.
"""

from __future__ import annotations

import contextlib
import io
import logging
import os
import tempfile
import sys
import traceback
import threading
from datetime import timedelta
from pathlib import Path
from typing import Any, Callable

import torch
import torch.distributed as dist

__all__ = ["NoResults", "ParallelRun", "PeerFailed", "init_from_env", "parallel_from_env", "run_local",
           "world_size_from_env"]


def world_size_from_env() -> int:
    """``WORLD_SIZE`` as torchrun sets it (1 when unset)."""
    try:
        return int(os.environ.get("WORLD_SIZE", "1"))
    except ValueError:
        raise ValueError(f"WORLD_SIZE must be an integer; got {os.environ.get('WORLD_SIZE')!r}") from None


def init_from_env(device: torch.device | str, timeout_minutes: float = 30) -> tuple[torch.device, bool]:
    """Join torchrun's process group if needed: gloo for the CPU, NCCL for CUDA (device = cuda:LOCAL_RANK).

    Returns:
        (the device this rank computes on, whether this call created the group and must destroy it).
    """
    device = torch.device(device)
    if device.type == "cuda":
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        torch.cuda.set_device(device)
    if dist.is_initialized():
        return device, False
    if not dist.is_available():
        raise RuntimeError("WORLD_SIZE > 1 but this torch build has no torch.distributed")
    for var in ("RANK", "MASTER_ADDR", "MASTER_PORT"):
        if var not in os.environ:
            raise ValueError(f"WORLD_SIZE={os.environ.get('WORLD_SIZE')} but {var} is not set: start the "
                             "processes with torchrun (torchrun --nproc-per-node N -m litevggt ...)")
    dist.init_process_group("nccl" if device.type == "cuda" else "gloo", timeout=timedelta(minutes=timeout_minutes))
    return device, True


def _local_worker(rank: int, world_size: int, init_file: str, fn: Callable[..., Any], args: tuple, threads: int,
                  out_dir: str) -> None:
    import pickle

    torch.set_num_threads(threads)
    os.environ["LOCAL_RANK"] = str(rank)
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world_size,
                            timeout=timedelta(minutes=10))
    try:
        result = fn(rank, world_size, *args)
    finally:
        dist.destroy_process_group()
    with open(Path(out_dir) / f"rank{rank}.pkl", "wb") as f:
        pickle.dump(result, f)


def run_local(fn: Callable[..., Any], world_size: int = 2, *args: Any, threads_per_process: int = 1) -> list[Any]:
    """Run ``fn(rank, world_size, *args)`` in ``world_size`` gloo processes on this machine (CPU).

    ``fn`` must be importable (a module-level function); each process joins a fresh default group
    first. Returns the ranks' return values (picklable), in rank order.

    Raises:
        the first failing process's exception (``torch.multiprocessing.ProcessRaisedException``).
    """
    import pickle

    import torch.multiprocessing as mp

    with tempfile.TemporaryDirectory(prefix="litevggt-sp-") as tmp:
        mp.spawn(_local_worker, args=(world_size, str(Path(tmp) / "init"), fn, args, threads_per_process, tmp),
                 nprocs=world_size, join=True)
        out = []
        for r in range(world_size):
            with open(Path(tmp) / f"rank{r}.pkl", "rb") as f:
                out.append(pickle.load(f))
        return out


# ---------------------------------------------------------------------------------------- the command line
class PeerFailed(Exception):
    """Another rank failed; it reports the error (this rank exits with its code, quietly)."""

    def __init__(self, rank: int, code: int, message: str) -> None:
        super().__init__(f"rank {rank} failed: {message}")
        self.rank, self.code = rank, code


class ParallelRun:
    """One rank of ``litevggt reconstruct`` under torchrun.

    Ranks meet at checkpoints (an all-gather of a status on a gloo group of their own, whatever the
    data backend): a rank that fails reports its error at the checkpoint its peers wait at, and they
    all stop there. Rank 0 alone writes; it reports the commit at a last checkpoint, so a failed
    write ends every rank too. A rank that fails inside a collective of the forward (its peers
    wait elsewhere) reports with a short timeout and exits; torchrun then ends the others.

    Args:
        device: the device asked for (``cuda`` becomes ``cuda:LOCAL_RANK``).
    """

    def __init__(self, device: torch.device | str, timeout_minutes: float = 30) -> None:
        from ..runtime import pick_device

        if isinstance(device, str):
            device = pick_device(device)
        self.device, self._owns = init_from_env(device, timeout_minutes)
        self.rank = dist.get_rank()
        self.world_size = dist.get_world_size()
        self.control = dist.new_group(backend="gloo", timeout=timedelta(minutes=timeout_minutes))
        self.reported = False
        if self.rank != 0:  # the command line's notes and warnings once, from rank 0
            logging.getLogger("litevggt").setLevel(logging.ERROR)

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def prog(self) -> str:
        return f"litevggt (rank {self.rank}/{self.world_size})"

    def frames(self, num_frames: int) -> slice:
        """This rank's frames among ``num_frames``; refuses a world larger than the scene."""
        from ..runtime import UsageError
        from .plan import frame_range

        if num_frames < self.world_size:
            raise UsageError(f"{self.world_size} processes but only {num_frames} frames: sequence-parallel "
                             f"reconstruction needs at least one frame per process (use --nproc-per-node <= "
                             f"{num_frames})")
        return slice(*frame_range(num_frames, self.rank, self.world_size))

    def share(self, num_frames: int) -> int:
        """How many of ``num_frames`` this rank holds."""
        f = self.frames(num_frames)
        return f.stop - f.start

    def results(self, make: Callable[[], Any]) -> Any:
        """The output folder: ``make()`` on rank 0, a folder that writes nothing on the others."""
        return make() if self.is_main else NoResults(self.rank)

    def predict(self, model: torch.nn.Module, images: torch.Tensor, query_points: Any = None) -> dict | None:
        """The sharded forward of this rank's frames [S_r, 3, H, W]; the whole scene's predictions
        (images included, on the CPU) on rank 0, None on the others."""
        from ..runtime import UsageError
        from .forward import shard

        if query_points is not None:
            raise UsageError("--ba is not supported with several processes yet (the sharded model tracks, but the "
                             "command line's bundle adjustment is not wired to it); run it in one process")
        sp = shard(model)
        pred = sp(images)
        self.stats = sp.last_stats
        return sp.gather(pred)

    def finish(self) -> dict:
        """A rank other than 0, done: wait for rank 0's commit (its failure ends this rank too)."""
        self.checkpoint()
        return {"rank": self.rank, "frames": self.stats.shard.local_frames if self.stats else 0}

    def fail(self, exc: BaseException, **exit_kw: Any) -> int:
        """The command line's error handler under torchrun: one line for the whole job, every rank's exit code."""
        if isinstance(exc, PeerFailed):
            return exc.code
        if isinstance(exc, KeyboardInterrupt) and not self.is_main:  # torchrun ends the ranks: rank 0 says so
            return self.exit_code(exc, **{**exit_kw, "debug": False})[0]
        code, line = self.exit_code(exc, **{**exit_kw, "debug": False})
        if self.report(exc, code, line):
            print(line, file=sys.stderr)
        if exit_kw.get("debug") and not isinstance(exc, KeyboardInterrupt):  # the traceback; the same exit code
            traceback.print_exception(type(exc), exc, exc.__traceback__, file=sys.stderr)
        return code

    def checkpoint(self, payload: Any = None) -> list[Any]:
        """Meet every rank; returns their payloads (rank order), or raises PeerFailed if one failed."""
        got: list[Any] = [None] * self.world_size
        dist.all_gather_object(got, ("ok", payload), group=self.control)
        for r, (status, value) in enumerate(got):
            if status == "failed":
                self.reported = True
                raise PeerFailed(r, *value)
        return [value for _, value in got]

    def report(self, exc: BaseException, code: int, message: str, wait_s: float = 20.0) -> bool:
        """After a failure on this rank: tell the peers at their checkpoint. True if this rank should print.

        The lowest failing rank prints (errors that every rank hit alike are printed once); a rank that
        failed because a peer did (`PeerFailed`) stays quiet.
        """
        if isinstance(exc, PeerFailed) or self.reported:
            return False
        self.reported = True
        got: list[Any] = [None] * self.world_size
        done = threading.Event()

        def meet() -> None:
            try:
                dist.all_gather_object(got, ("failed", (code, message)), group=self.control)
                done.set()
            except Exception:  # the peers are gone or stuck elsewhere
                pass

        threading.Thread(target=meet, daemon=True).start()
        if not done.wait(wait_s):
            return True
        first = min(r for r, g in enumerate(got) if g is not None and g[0] == "failed")
        return first == self.rank

    def exit_code(self, exc: BaseException, **kwargs: Any) -> tuple[int, str]:
        """(code, the one line) of `litevggt.runtime.exit_code`, without printing."""
        from ..runtime import exit_code

        buf = io.StringIO()
        with contextlib.redirect_stderr(buf):
            code = exit_code(exc, self.prog, **kwargs)
        return code, buf.getvalue().strip()

    stats: Any = None  # the last sharded forward's ShardStats

    def close(self) -> None:
        if self._owns and dist.is_initialized():
            dist.destroy_process_group()
            self._owns = False


class NoResults:
    """The output folder of a rank other than 0: it writes nothing (rank 0 writes the results)."""

    staging = staging_name = None
    committed = had_previous = False

    def __init__(self, rank: int) -> None:
        self.rank = rank

    def check_inputs(self, paths: Any, what: str = "the input") -> None:
        pass

    def prepare(self, need_bytes: int) -> None:
        pass

    def commit(self) -> None:
        pass

    def abort(self) -> None:
        pass

    def state(self) -> str:
        return f"rank {self.rank} writes nothing"


def parallel_from_env(device: str) -> ParallelRun | None:
    """A `ParallelRun` under torchrun (``WORLD_SIZE > 1``), None in one process."""
    return ParallelRun(device) if world_size_from_env() > 1 else None

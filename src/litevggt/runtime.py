"""What the command lines share: the model configuration, the device, free memory, exit codes.

Used by ``litevggt`` (`litevggt.cli`) and ``litevggt eval`` (`litevggt.eval.runner`), so that
``--config`` and ``--device`` mean the same in both and an error ends both the same way. torch and the
model code are imported inside the functions: importing this module is cheap.

Exit codes (`exit_code`): 0 success, 2 a mistake in the command line or its inputs (one line, no
traceback), 1 any other failure, 130 interrupted by Ctrl-C (SIGINT), 143 terminated by SIGTERM (raised as
`Interrupted` by the command line's signal handler).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import traceback
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Optional, Tuple, Type

if TYPE_CHECKING:  # pragma: no cover
    import torch

    from .config import VGGTConfig

__all__ = [
    "UsageError",
    "USAGE_ERRORS",
    "SIGNAL_EXIT_CODES",
    "Interrupted",
    "CONFIG_PRESETS",
    "OneLineParser",
    "load_config",
    "pick_device",
    "available_memory",
    "exit_code",
]

CONFIG_PRESETS = ("vggt-1b", "tiny", "micro")


class UsageError(ValueError):
    """A mistake in the command line or its inputs: reported in one line with exit code 2."""


#: Exit codes of the signals the command line turns into `Interrupted`.
SIGNAL_EXIT_CODES = {signal.SIGINT: 130, signal.SIGTERM: 143}


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM arrived; raised from a command line's signal handler so that every ``finally`` runs."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


#: Exceptions that mean "the command line or its inputs are wrong": exit code 2, one line.
USAGE_ERRORS: Tuple[Type[BaseException], ...] = (ValueError, TypeError, FileNotFoundError, ImportError, OSError)


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line on stderr with a hint to ``--help``, exit code 2.

    argparse's default prints the whole usage block (two dozen lines for ``reconstruct``) before the
    message. Subparsers made with ``add_subparsers`` are of the same class.
    """

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


def load_config(spec: Optional[str], have_ckpt: bool) -> "VGGTConfig":
    """The architecture named by ``--config``.

    Args:
        spec: None (``vggt-1b`` with a checkpoint, else ``tiny``), a preset name (`CONFIG_PRESETS`),
            a `VGGTConfig` JSON file, or an upstream ``tiny_config.json`` (one with
            a ``modules`` section).
        have_ckpt: whether a checkpoint will be loaded (picks the default).

    Raises:
        UsageError: naming the flag and the value: neither a preset nor a file, not JSON, not a JSON
            object, or not a valid configuration.
    """
    from .config import VGGTConfig

    if spec is None:
        return VGGTConfig() if have_ckpt else VGGTConfig.tiny()
    if spec in CONFIG_PRESETS:
        return VGGTConfig.preset(spec)
    p = Path(spec)
    if not p.is_file():
        raise UsageError(f"--config {spec!r} is neither a preset ({', '.join(CONFIG_PRESETS)}) nor a JSON file")
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise UsageError(f"--config {spec!r} is not a JSON file ({e})") from e
    if not isinstance(data, dict):
        raise UsageError(f"--config {spec!r} must hold a JSON object; got {type(data).__name__}")
    try:
        return VGGTConfig.from_upstream(data) if "modules" in data else VGGTConfig.from_dict(data)
    except (TypeError, ValueError) as e:
        raise UsageError(f"--config {spec!r} is not a valid VGGTConfig: {e}") from e


def _mps_available() -> bool:
    import torch

    return getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available()


def pick_device(name: str) -> "torch.device":
    """``--device``: ``auto`` is CUDA, else MPS, else the CPU; ``cuda`` / ``mps`` must be available.

    Raises:
        UsageError: the named accelerator is not available.
    """
    import torch

    if name == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda")
        return torch.device("mps") if _mps_available() else torch.device("cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise UsageError("--device cuda asked for, but torch sees no CUDA device")
    if name == "mps" and not _mps_available():
        raise UsageError("--device mps asked for, but MPS is not available")
    return torch.device(name)


def available_memory(device: "torch.device") -> Optional[int]:
    """Bytes free on ``device``: CUDA's free memory, else ``MemAvailable`` of ``/proc/meminfo``; None when
    unknown (MPS, or no ``/proc``)."""
    import torch

    if device.type == "cuda":
        return int(torch.cuda.mem_get_info(device)[0])
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def exit_code(
    exc: BaseException,
    prog: str,
    *,
    debug: bool = False,
    usage: Tuple[Type[BaseException], ...] = (),
    interrupted: str = "",
    explain: Optional[Callable[[BaseException, str], str]] = None,
) -> int:
    """Report the exception that ended a command on stderr, in one line, and return its exit code.

    Call it from the command's ``except (KeyboardInterrupt, Exception) as e:`` clause:

    - ``KeyboardInterrupt`` (Ctrl-C): 130; `Interrupted` carries the signal that
      raised it: 130 for SIGINT, 143 for SIGTERM. ``"<prog>: interrupted by SIGINT; <interrupted>"``.
    - `USAGE_ERRORS` and ``usage``: 2, ``"<prog>: error: <message>"`` (an ``OSError``'s file name
      is appended when the message lacks it).
    - anything else: 1, ``"<prog>: unexpected failure: <type>: <message> (rerun with --debug for the
      traceback)"``.

    Args:
        exc: the exception.
        prog: the command's name, which starts the line.
        debug: print the error's traceback (not an interruption's) before the line; the exit code is the same.
        usage: more exception types that mean a usage error (e.g. the command's own).
        interrupted: what an interruption leaves behind (e.g. which results are complete).
        explain: ``(exc, message) -> message`` for a usage error, to add what only the command knows.
    """
    if isinstance(exc, KeyboardInterrupt):
        signum = exc.signum if isinstance(exc, Interrupted) else signal.SIGINT
        note = f"; {interrupted}" if interrupted else ""
        print(f"{prog}: interrupted by {signal.Signals(signum).name}{note}", file=sys.stderr)
        return SIGNAL_EXIT_CODES.get(signal.Signals(signum), 130)
    if debug:  # the traceback first; the one line and the exit code stay what they are without --debug
        traceback.print_exception(type(exc), exc, exc.__traceback__, file=sys.stderr)
    if isinstance(exc, USAGE_ERRORS + tuple(usage)):
        msg = str(exc)
        if isinstance(exc, OSError) and exc.filename and str(exc.filename) not in msg:
            msg += f" ({exc.filename})"
        if explain is not None:
            msg = explain(exc, msg)
        print(f"{prog}: error: {msg}", file=sys.stderr)
        return 2
    print(f"{prog}: unexpected failure: {type(exc).__name__}: {exc} (rerun with --debug for the traceback)", file=sys.stderr)
    return 1

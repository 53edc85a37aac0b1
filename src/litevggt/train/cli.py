"""``litevggt train CONFIG --out DIR``: fine-tune or train with merging active.

Exit codes as the other commands: 0 done (or stopped at ``--max-steps``), 2 bad usage, configuration,
data or checkpoint (one line; ``--debug`` shows the traceback), 1 any other failure (a diverged run
included), 130 / 143 interrupted by SIGINT / SIGTERM. The first signal lets the current step finish and
writes a checkpoint (continue with ``--resume``); a second one stops at once, leaving the newest
complete checkpoint in charge.

Under ``torchrun --nproc-per-node N -m litevggt train ...`` every process trains on its own samples (DDP,
NCCL on CUDA, gloo on CPU); only rank 0 logs, shows progress and writes to ``DIR``.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import signal
import sys
import threading
from pathlib import Path
from typing import Any, Optional, Sequence

from ..runtime import SIGNAL_EXIT_CODES as EXIT_SIGNAL
from ..runtime import Interrupted, OneLineParser

__all__ = ["main", "build_parser"]

logger = logging.getLogger("litevggt")


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1; got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1; got {v}")
    return v


def build_parser() -> argparse.ArgumentParser:
    ap = OneLineParser(
        prog="litevggt train",
        description="Fine-tune (or train) VGGT with LiteVGGT token merging active. Presets: configs/finetune-paper.json "
                    "(the paper's recipe), configs/train-tiny.json (a tiny model on synthetic scenes, seconds on a CPU).")
    ap.add_argument("config", help="training configuration JSON (a TrainConfig)")
    ap.add_argument("--out", required=True, help="output folder: checkpoints, metrics.csv, val.csv, train_config.json")
    ap.add_argument("--resume", action="store_true", help="continue the newest checkpoint in --out (same configuration)")
    ap.add_argument("--overwrite", action="store_true", help="replace an earlier training run in --out")
    ap.add_argument("--max-steps", type=_positive_int, help="stop after this global step (a checkpoint is written)")
    ap.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    ap.add_argument("--quiet", action="store_true", help="no progress bar, warnings only")
    ap.add_argument("--debug", action="store_true", help="show tracebacks")
    ap.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return ap


class _Signals:
    """First SIGINT/SIGTERM: finish the step and checkpoint; second: stop now (Interrupted)."""

    def __init__(self) -> None:
        self.trainer = None
        self.received: Optional[int] = None

    def handler(self, signum: int, frame: Any) -> None:
        if self.trainer is None or self.received is not None:
            raise Interrupted(signum)
        self.received = signum
        self.trainer.request_stop(signum)
        if self.trainer.dist.is_main:
            print(f"litevggt: {signal.Signals(signum).name} received: stopping after this step and writing a checkpoint "
                  "(again to stop at once)", file=sys.stderr)

    @contextlib.contextmanager
    def installed(self):
        if threading.current_thread() is not threading.main_thread():
            yield self
            return
        old = {s: signal.signal(s, self.handler) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield self
        finally:
            for s, h in old.items():
                signal.signal(s, h)


def _progress(trainer, quiet: bool):
    """A tqdm bar on rank 0 (step, loss, LR, images/s, ETA); None with --quiet or no terminal."""
    if quiet or not trainer.dist.is_main or not sys.stderr.isatty():
        return None
    from tqdm import tqdm

    return tqdm(total=trainer.end_step, initial=trainer.step, desc="train", unit="step", dynamic_ncols=True)


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = build_parser()
    try:
        args = ap.parse_args(argv)
    except SystemExit as e:
        return int(e.code or 0) if e.code in (0, None) else 2
    if args.debug and args.quiet:
        args.quiet = False

    import torch

    from ..checkpoint import CheckpointError
    from . import distributed
    from .config import TrainConfig
    from .trainer import Trainer, TrainingDiverged

    dev_type = "cuda" if args.device == "cuda" or (args.device == "auto" and torch.cuda.is_available()) else "cpu"
    ctx, created = distributed.init_from_env(dev_type)
    level = logging.DEBUG if args.verbose else (logging.WARNING if args.quiet or not ctx.is_main else logging.INFO)
    logging.basicConfig(level=level, format="%(levelname)s: %(message)s" if args.verbose else "%(message)s")
    prefix = f"[rank {ctx.rank}] " if ctx.enabled else ""
    signals = _Signals()
    trainer = None
    bar = None
    try:
        with signals.installed():
            config = TrainConfig.from_json(args.config)
            trainer = Trainer(config, args.out, device=args.device, resume=args.resume, overwrite=args.overwrite,
                              max_steps=args.max_steps)
            signals.trainer = trainer
            bar = _progress(trainer, args.quiet)
            if bar is not None:
                def on_step(m: dict) -> None:
                    bar.update(1)
                    bar.set_postfix(loss=f"{m['objective']:.4g}", lr=f"{m['lr']:.3g}",
                                    img_s=f"{m['images_per_s']:.1f}", refresh=False)
                trainer.on_step = on_step
            result = trainer.run()
        if bar is not None:
            bar.close()
        where = f"{result.checkpoint}" if result.checkpoint is not None else str(args.out)
        if result.status == "interrupted":
            name = signal.Signals(result.signum or signal.SIGINT).name
            if ctx.is_main:
                print(f"litevggt: interrupted by {name} at step {result.step} of {result.steps}; checkpoint {where} "
                      "is complete; continue with --resume", file=sys.stderr)
            return EXIT_SIGNAL.get(result.signum or signal.SIGINT, 130)
        if ctx.is_main and not args.quiet:
            loss = result.last.get("objective")
            loss_text = f", last loss {loss:.4g}" if isinstance(loss, float) else ""
            skipped = f", {result.skipped} steps skipped (non-finite)" if result.skipped else ""
            if result.status == "stopped":
                print(f"stopped at step {result.step} of {result.steps} (--max-steps){loss_text}; checkpoint {where}; "
                      "continue with --resume")
            else:
                print(f"trained {result.steps} steps{loss_text}{skipped}; model {where}/model.safetensors "
                      f"(metrics in {Path(args.out) / 'metrics.csv'})")
        return 0
    except KeyboardInterrupt as e:
        if bar is not None:
            bar.close()
        signum = getattr(e, "signum", signal.SIGINT)
        if trainer is None:
            state = "nothing was trained"
        elif trainer.checkpoint_path is not None:
            state = f"the newest complete checkpoint is {trainer.checkpoint_path}; continue with --resume"
        else:
            state = "no checkpoint was written"
        print(f"{prefix}litevggt: interrupted by {signal.Signals(signum).name}; {state}", file=sys.stderr)
        return EXIT_SIGNAL.get(signum, 130)
    except (ValueError, TypeError, FileNotFoundError, ImportError, OSError, CheckpointError) as e:
        if bar is not None:
            bar.close()
        if args.debug:
            raise
        msg = " ".join(str(e).split()) or type(e).__name__
        if isinstance(e, OSError) and e.filename and str(e.filename) not in msg:
            msg += f" ({e.filename})"
        print(f"{prefix}litevggt: error: {msg}", file=sys.stderr)
        return 2
    except TrainingDiverged as e:
        if bar is not None:
            bar.close()
        if args.debug:
            raise
        print(f"{prefix}litevggt: training diverged: {e}", file=sys.stderr)
        return 1
    except Exception as e:  # noqa: BLE001
        if bar is not None:
            bar.close()
        if args.debug:
            raise
        print(f"{prefix}litevggt: unexpected failure: {type(e).__name__}: {e} (rerun with --debug for the traceback)",
              file=sys.stderr)
        return 1
    finally:
        if created:
            import torch.distributed as dist
            dist.destroy_process_group()

"""The training loop: one plain PyTorch loop, upstream VGGT's recipe, merging active, exact resume.

What one optimiser step does (upstream ``training/trainer.py``, with the differences noted):

1. The learning rate of `WarmupCosine` at this step is set on the optimiser.
2. ``accum_steps`` micro-batches, each a full batch of the `DynamicBatchSampler`:
   the ground truth is normalised into the first camera's frame
   (`normalize_camera_extrinsics_and_points_batch`, on the CPU in float32, as
   upstream's ``_process_batch``), the model runs under bf16 autocast on CUDA (float32 on the CPU; its
   heads stay float32), the loss (`MultitaskLoss`) is computed in float32 outside
   autocast, and ``objective / accum_steps`` is back-propagated (DDP synchronises on the last one only).
   Upstream splits one batch into chunks instead; here every micro-batch keeps the image budget.
3. Per clip group (aggregator, camera head, depth head by default) the gradient norm is taken and
   clipped on its own (upstream's ``GradientClipper``).
4. A non-finite objective on any process, or a non-finite gradient norm, skips the optimiser step:
   gradients are dropped, a warning is logged and the step is counted as skipped (upstream logs and
   skips the backward, which with several processes would leave the others waiting). The schedule
   and the data move on. ``max_consecutive_skips`` skipped steps in a row stop the run
   (`TrainingDiverged`).
5. AdamW steps (decoupled weight decay on every trainable parameter, as upstream).

Frozen parameters (``freeze`` patterns, DINO's ``mask_token``, which VGGT never uses) have
``requires_grad=False`` and are not given to the optimiser, so they stay bit-identical. A head that no
loss term reads must be frozen (it would receive no gradient, and DDP would wait for one); a frozen head
no loss term reads is not run at all during training (its attribute is set to None for the forward and
restored right after; its weights stay in every checkpoint).

Merging is applied with `litevggt.patch` before training (``merge`` in the config; ``"none"`` trains
vanilla VGGT); gradients flow through merge and unmerge, and activation checkpointing recomputes
merged blocks with their forward's plan.

Determinism: the model's initialisation uses ``torch.manual_seed(seed)``; the data are pure functions of
the seed and the sample position; merging uses its own seeded generator. A run stopped at step ``k``
(``max_steps``, a signal) and resumed to ``n`` therefore ends with bit-identical parameters to a run of
``n`` steps on the same machine and thread count.
"""

from __future__ import annotations

import contextlib
import csv
import fnmatch
import logging
import math
import os
import re
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import torch
import torch.distributed as dist
from torch import nn

from . import distributed
from .config import TrainConfig, config_differences
from .data import BatchLoader, BatchPlan, DynamicBatchSampler, TrainDataset, build_sources, collate
from .normalization import normalize_camera_extrinsics_and_points_batch
from .schedule import WarmupCosine
from .state import (CHECKPOINTS, CONFIG_FILE, MARKER_KEY, MODEL_FILE, STATE_FORMAT, STATE_VERSION, ResumeError,
                    capture_rng, clean_stale, latest_checkpoint, read_json, read_training_state, restore_rng,
                    save_training_checkpoint, write_json)

logger = logging.getLogger(__name__)

__all__ = ["Trainer", "TrainingDiverged", "OutputExists", "select_frozen", "clip_groups", "loss_keys",
           "ALWAYS_FROZEN", "HEAD_TERMS"]

#: Parameters VGGT's forward never uses (DINOv2's mask token serves masked-image modelling only).
ALWAYS_FROZEN = ("aggregator.patch_embed.mask_token",)
#: The loss term that reads each head's output (the track head has none in training).
HEAD_TERMS = {"camera_head": "camera", "depth_head": "depth", "point_head": "point", "track_head": None}
_TERM_KEYS = {"camera": ("loss_camera", "loss_T", "loss_R", "loss_FL"),
              "depth": ("loss_conf_depth", "loss_reg_depth", "loss_grad_depth"),
              "point": ("loss_conf_point", "loss_reg_point", "loss_grad_point")}


class TrainingDiverged(RuntimeError):
    """Too many consecutive steps had a non-finite loss or gradient."""


class OutputExists(ValueError):
    """The output folder holds files and neither resume nor overwrite was asked for."""


# ---------------------------------------------------------------------------------------- parameters
def _pattern_matches(pattern: str, names: Sequence[str]) -> List[str]:
    if pattern.startswith("re:"):
        try:
            rx = re.compile(pattern[3:])
        except re.error as e:
            raise ValueError(f"freeze pattern {pattern!r} is not a valid regular expression: {e}") from None
        return [n for n in names if rx.fullmatch(n)]
    return [n for n in names if fnmatch.fnmatchcase(n, pattern)]


def select_frozen(model: nn.Module, patterns: Sequence[str]) -> List[str]:
    """Names of the parameters matched by ``patterns`` (fnmatch, or a full-match regex after ``re:``),
    plus `ALWAYS_FROZEN`, in model order.

    Raises:
        ValueError: naming a pattern that matches no parameter (with the model's top-level modules).
    """
    names = [n for n, _ in model.named_parameters()]
    frozen = set(n for n in ALWAYS_FROZEN if n in names)
    for pat in patterns:
        hit = _pattern_matches(pat, names)
        if not hit:
            tops = sorted({n.split(".")[0] for n in names})
            raise ValueError(f"freeze pattern {pat!r} matches no parameter of the model (top-level modules: "
                             f"{', '.join(tops)}; e.g. 'point_head.*', 'aggregator.patch_embed.*', "
                             "or 're:<regex>')")
        frozen.update(hit)
    return [n for n in names if n in frozen]


def clip_groups(trainable: Sequence[str], clip: Sequence[Tuple[str, Optional[float]]]) -> Dict[str, List[str]]:
    """Assign every trainable parameter to the first clip group whose module name prefixes it.

    Raises:
        ValueError: naming trainable parameters that fall in no group.
    """
    groups: Dict[str, List[str]] = {name: [] for name, _ in clip}
    loose = []
    for n in trainable:
        for g, _ in clip:
            if n == g or n.startswith(g + "."):
                groups[g].append(n)
                break
        else:
            loose.append(n)
    if loose:
        mods = sorted({n.split(".")[0] for n in loose})
        raise ValueError(f"{len(loose)} trainable parameters are in no gradient-clip group (e.g. "
                         f"{', '.join(loose[:3])}); add {', '.join(repr(m) for m in mods)} to optim.clip or freeze them")
    return groups


def loss_keys(loss_cfg: Mapping[str, Any]) -> List[str]:
    """The scalar keys `MultitaskLoss` returns for this configuration, ``objective`` first."""
    keys = ["objective"]
    for term in ("camera", "depth", "point"):
        if loss_cfg.get(term) is not None:
            keys += _TERM_KEYS[term]
    return keys


# ---------------------------------------------------------------------------------------- logs
class CsvLog:
    """Rows of fixed columns; on resume the rows after the checkpoint's step are dropped."""

    def __init__(self, path: Path, columns: Sequence[str]) -> None:
        self.path, self.columns = path, list(columns)

    def start(self, keep_until: Optional[int]) -> None:
        rows: List[List[str]] = []
        if keep_until is not None and self.path.is_file():
            with open(self.path, newline="") as f:
                reader = csv.reader(f)
                header = next(reader, None)
                if header == self.columns:
                    rows = [r for r in reader if r and r[0].isdigit() and int(r[0]) <= keep_until]
        from ..io import atomic_write

        with atomic_write(self.path, "w") as f:
            w = csv.writer(f)
            w.writerow(self.columns)
            w.writerows(rows)

    def append(self, row: Mapping[str, Any]) -> None:
        with open(self.path, "a", newline="") as f:
            csv.writer(f).writerow([_fmt(row.get(c, "")) for c in self.columns])


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else str(v)
    return str(v)


def _tensorboard(path: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except Exception:  # tensorboard not installed
        logger.info("tensorboard is not installed: metrics go to metrics.csv only (pip install tensorboard)")
        return None
    return SummaryWriter(str(path))


# ---------------------------------------------------------------------------------------- the trainer
@dataclass
class TrainResult:
    """What `Trainer.run` did."""

    status: str  # "complete" (config.steps reached), "stopped" (max_steps), "interrupted" (a signal)
    step: int
    steps: int
    checkpoint: Optional[Path]
    skipped: int = 0
    last: Dict[str, Any] = field(default_factory=dict)
    val: Optional[Dict[str, float]] = None
    signum: Optional[int] = None


class Trainer:
    """Fine-tune or train a VGGT with merging active (module docstring).

    Args:
        config: the run.
        out: output folder (see `litevggt.train.state` for its layout); written by rank 0 only.
        device: ``"auto"`` (CUDA when available), ``"cpu"``, ``"cuda"`` or a torch device. Under DDP with
            CUDA each process uses ``cuda:LOCAL_RANK``.
        resume: continue the newest checkpoint in ``out`` (its configuration must equal ``config`` but for
            the log, validation and checkpoint intervals).
        overwrite: replace an earlier training output in ``out`` (never another kind of folder).
        max_steps: stop after this global step (a checkpoint is written), for a run split over invocations.
        on_step: ``on_step(metrics)`` after every step (rank 0), for progress bars.
        on_val: ``on_val(metrics)`` after every validation (rank 0).
        tensorboard: also log to ``out/tensorboard`` when tensorboard is importable.

    Raises (before anything is written):
        OutputExists, ResumeError, ValueError (configuration, freeze patterns, clip groups, data), and
        `CheckpointError` for weights that do not load.
    """

    def __init__(self, config: TrainConfig, out: str | Path, *, device: str | torch.device = "auto",
                 resume: bool = False, overwrite: bool = False, max_steps: Optional[int] = None,
                 on_step: Optional[Callable[[Dict[str, Any]], None]] = None,
                 on_val: Optional[Callable[[Dict[str, Any]], None]] = None, tensorboard: bool = True) -> None:
        if not isinstance(config, TrainConfig):
            raise TypeError(f"config must be a TrainConfig; got {type(config).__name__}")
        if resume and overwrite:
            raise ValueError("resume and overwrite exclude each other: resume continues the run in the folder, "
                             "overwrite replaces it")
        if max_steps is not None and not (isinstance(max_steps, int) and max_steps >= 1):
            raise ValueError(f"max_steps must be an int >= 1; got {max_steps!r}")
        self.config = config
        self.out = Path(out)
        self.dist = distributed.current()
        self.device = _pick_device(device, self.dist)
        self.on_step, self.on_val = on_step, on_val
        self.resolved = config.resolved()
        self.model_cfg = config.model_config()
        self.merge = config.merge_config()
        self.end_step = min(config.steps, max_steps) if max_steps is not None else config.steps
        self._stop_signal: Optional[int] = None
        self._autocast_dtype = _amp_dtype(config.amp, self.device)
        self._tb_wanted = tensorboard
        self._overwrite = overwrite
        self._lock: Optional[int] = None

        # 1. the output folder and, for a resume, everything the checkpoint holds: read and checked first
        resume_from, state = None, None
        if resume:
            resume_from, state = self._check_resume()
        else:
            self._check_fresh(overwrite)

        # 2. data (before the model: a missing dataset is reported before a checkpoint download)
        patch = self.model_cfg.patch_size
        sources = build_sources(config.data, config.seed)
        self.train_data = TrainDataset(config.data, config.seed, "train", patch, sources)
        if not self.train_data.available:
            raise ValueError("no data source has training scenes")
        self.val_data = TrainDataset(config.data, config.seed, "val", patch, sources)
        if config.val_every and not self.val_data.available:
            logger.warning("val_every is set but no source has held-out scenes (set val_scenes on a reader "
                           "source, or add a synthetic source): no validation")
        self.sampler = DynamicBatchSampler(config.data, config.seed, self.dist.world_size, self.dist.rank, patch)
        self.loader = BatchLoader(self.train_data, config.data.workers)

        # 3. the model, frozen parameters, clip groups, loss, optimiser
        weights = resume_from / MODEL_FILE if resume_from is not None else config.checkpoint
        self.model = self._build_model(weights)
        self.loss = config.build_loss()
        from .aux import build_aux

        self.aux = build_aux(config.aux, self.model)
        self.loss_keys = loss_keys(config.loss) + list(self.aux)
        names = [n for n, _ in self.model.named_parameters()]
        frozen = set(select_frozen(self.model, config.freeze))
        params = dict(self.model.named_parameters())
        for n, p in params.items():
            p.requires_grad_(n not in frozen)
        self.trainable = [n for n in names if n not in frozen]
        self.frozen = [n for n in names if n in frozen]
        if not self.trainable:
            raise ValueError("every parameter is frozen: nothing to train (check freeze)")
        self.idle_heads = self._check_heads(set(self.trainable))
        groups = clip_groups(self.trainable, config.optim.clip)
        norms = dict(config.optim.clip)
        self.clip = [(g, [params[n] for n in ns], norms[g]) for g, ns in groups.items() if ns]
        self.schedule = WarmupCosine.from_optim(config.optim, config.steps)
        o = config.optim
        self.optimizer = torch.optim.AdamW([params[n] for n in self.trainable], lr=self.schedule(0),
                                           betas=o.betas, eps=o.eps, weight_decay=o.weight_decay)
        self.step, self.position = 0, 0
        self.counters = {"skipped": 0, "consecutive_skips": 0, "images": 0, "elapsed_s": 0.0}
        if state is not None:
            self._load_state(state, resume_from)

        # 4. DDP
        self.ddp: Optional[nn.parallel.DistributedDataParallel] = None
        if self.dist.enabled:
            self.ddp = nn.parallel.DistributedDataParallel(
                self.model, device_ids=[self.device.index] if self.device.type == "cuda" else None,
                find_unused_parameters=False, gradient_as_bucket_view=True)

        # 5. logs (rank 0)
        self.last_saved: Optional[int] = self.step if resume_from is not None else None
        self.checkpoint_path: Optional[Path] = resume_from
        self.metrics_log = self.val_log = self.tb = None
        if self.dist.is_main:
            self._start_logs(resumed=resume_from is not None)
        n_train = sum(params[n].numel() for n in self.trainable)
        logger.info("training %d of %d parameters (%d tensors frozen); merge %s; device %s%s; steps %d..%d of %d",
                    n_train, sum(p.numel() for p in params.values()), len(self.frozen), self.merge.method,
                    self.device, f" x{self.dist.world_size}" if self.dist.enabled else "", self.step,
                    self.end_step, config.steps)

    # ------------------------------------------------------------------ setup pieces
    def _check_fresh(self, overwrite: bool) -> None:
        out = self.out
        if out.exists() and not out.is_dir():
            raise OutputExists(f"--out {str(out)!r} exists and is not a folder")
        if out.is_dir() and any(p.name != LOCK_FILE for p in out.iterdir()):
            if not overwrite:
                raise OutputExists(f"output folder {str(out)!r} is not empty; pass --resume to continue its training "
                                   "or --overwrite to replace it")
            if not _is_training_output(out):
                raise OutputExists(f"output folder {str(out)!r} holds files that are not a litevggt training output "
                                   f"(no {CONFIG_FILE} written by litevggt train); --overwrite replaces only "
                                   "earlier training runs: pick another --out")

    def _check_resume(self) -> Tuple[Path, Dict[str, Any]]:
        if not self.out.is_dir():
            raise ResumeError(f"--resume: {str(self.out)!r} does not exist; start the run without --resume")
        latest = latest_checkpoint(self.out)
        if latest is None:
            raise ResumeError(f"--resume: {str(self.out)!r} has no checkpoint ({CHECKPOINTS}/LATEST); start the run "
                              "without --resume (or --overwrite to replace it)")
        saved = read_json(latest / CONFIG_FILE, "checkpoint config")
        saved.pop(MARKER_KEY, None)
        diffs = config_differences(saved, self.resolved)
        if diffs:
            raise ResumeError(f"checkpoint {str(latest)!r} was written by another configuration "
                              f"({'; '.join(diffs[:4])}{' ...' if len(diffs) > 4 else ''}); resume with the same "
                              "config, or start a new --out")
        state = read_training_state(latest)
        if state["step"] > self.config.steps:
            raise ResumeError(f"checkpoint {str(latest)!r} is at step {state['step']}, beyond steps = {self.config.steps}")
        if not (latest / MODEL_FILE).is_file():
            raise ResumeError(f"checkpoint {str(latest)!r} has no {MODEL_FILE}")
        return latest, state

    def _build_model(self, weights) -> nn.Module:
        from .. import patch
        from ..lite import VGGT

        torch.manual_seed(self.config.seed)
        if weights is None:
            model = VGGT(self.model_cfg)
        else:
            model = VGGT.from_pretrained(str(weights), config=self.model_cfg, fp8="off")
        if self.merge.enabled:
            patch(model, self.merge)
        model.aggregator.gradient_checkpointing = self.config.gradient_checkpointing
        return model.to(self.device).train()

    def _check_heads(self, trainable: set) -> List[str]:
        """Heads no loss term reads must be frozen; returns those (present) to skip in the forward."""
        idle = []
        for head, term in HEAD_TERMS.items():
            if getattr(self.model, head, None) is None:
                continue
            used = term is not None and self.config.loss.get(term) is not None
            if used:
                continue
            live = [n for n in trainable if n.startswith(head + ".")]
            if live:
                hint = f"or configure loss.{term}" if term else "(training has no track loss)"
                raise ValueError(f"{head} has {len(live)} trainable parameters but no loss term reads it, so it would "
                                 f"get no gradient: freeze it (\"{head}.*\") {hint}")
            idle.append(head)
        for term in ("camera", "depth", "point"):
            head = next(h for h, t in HEAD_TERMS.items() if t == term)
            if self.config.loss.get(term) is not None and getattr(self.model, head, None) is None:
                raise ValueError(f"loss.{term} is configured but the model has no {head} (enable_{term} is false)")
        return idle

    def _load_state(self, state: Mapping[str, Any], folder: Path) -> None:
        try:
            self.optimizer.load_state_dict(state["optimizer"])
        except (ValueError, KeyError, TypeError, RuntimeError) as e:
            raise ResumeError(f"checkpoint {str(folder)!r}: the optimiser state does not fit the trainable "
                              f"parameters ({e})") from None
        self.step, self.position = int(state["step"]), int(state["position"])
        self.counters.update({k: state["counters"][k] for k in self.counters if k in state["counters"]})
        try:
            restore_rng(state["rng"])
        except (KeyError, TypeError, ValueError, RuntimeError) as e:
            raise ResumeError(f"checkpoint {str(folder)!r}: RNG states cannot be restored ({e})") from None
        ws = state.get("world_size", 1)
        if ws != self.dist.world_size:
            logger.warning("checkpoint was written by %d processes, resuming with %d: the batches per step change "
                           "(the run is no longer the one the checkpoint started)", ws, self.dist.world_size)
        logger.info("resuming %s at step %d (sample position %d)", folder, self.step, self.position)

    def _start_logs(self, resumed: bool) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        self._lock = lock_output(self.out)  # before anything in OUT is removed or written
        try:  # again under the lock: another run may have written OUT since the checks at the start
            if not resumed:
                self._check_fresh(self._overwrite)
            elif latest_checkpoint(self.out) != self.checkpoint_path:
                raise OutputExists(f"--out {str(self.out)!r} got a newer checkpoint from another run while this one "
                                   "was starting; resume again to continue from it")
        except (OutputExists, ResumeError):
            if self._lock is not None:
                os.close(self._lock)
                self._lock = None
            raise
        if not resumed:
            for p in list(self.out.iterdir()):  # --overwrite of an earlier training output (checked above)
                if p.name != LOCK_FILE:
                    shutil.rmtree(p) if p.is_dir() else p.unlink()
        clean_stale(self.out)
        write_json(self.out / CONFIG_FILE, {MARKER_KEY: STATE_VERSION, **self.resolved})
        cols = ["step", "lr", *self.loss_keys, *[f"grad_norm/{g}" for g, _, _ in self.clip], "images",
                "images_per_s", "step_time_s", "skipped"]
        self.metrics_log = CsvLog(self.out / "metrics.csv", cols)
        self.metrics_log.start(self.step if resumed else None)
        self.val_log = CsvLog(self.out / "val.csv", ["step", *self.loss_keys])
        self.val_log.start(self.step if resumed else None)
        self.tb = _tensorboard(self.out / "tensorboard") if self._tb_wanted else None

    # ------------------------------------------------------------------ the step
    def request_stop(self, signum: int) -> None:
        """Finish the current step, write a checkpoint and return (call from a signal handler)."""
        self._stop_signal = signum

    @contextlib.contextmanager
    def _idle_heads_off(self):
        saved = {h: getattr(self.model, h) for h in self.idle_heads}
        try:
            for h in saved:
                setattr(self.model, h, None)
            yield
        finally:
            for h, m in saved.items():
                setattr(self.model, h, m)

    def _autocast(self):
        if self._autocast_dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(self.device.type, dtype=self._autocast_dtype)

    def prepare(self, batch: Dict[str, Any]) -> Dict[str, Any]:
        """Normalise the ground truth (CPU, float32, as upstream) and move the batch to the device."""
        with torch.autocast("cpu", enabled=False):
            E, cam, world, depths = normalize_camera_extrinsics_and_points_batch(
                batch["extrinsics"], cam_points=batch["cam_points"], world_points=batch["world_points"],
                depths=batch["depths"], point_masks=batch["point_masks"])
        batch = dict(batch, extrinsics=E, cam_points=cam, world_points=world, depths=depths)
        nb = self.device.type == "cuda"
        return {k: v.to(self.device, non_blocking=nb) if torch.is_tensor(v) else v for k, v in batch.items()}

    def losses(self, batch: Mapping[str, Any], model: Optional[nn.Module] = None) -> Dict[str, torch.Tensor]:
        """Forward the (prepared) batch and compute the loss terms."""
        model = model if model is not None else (self.ddp or self.model)
        with contextlib.ExitStack() as stack:
            for fn, _ in self.aux.values():
                stack.enter_context(fn.capturing())
            with self._autocast(), self._idle_heads_off():
                preds = model(batch["images"])
            with torch.autocast(self.device.type, enabled=False):
                out = self.loss(preds, batch)
                for key, (fn, weight) in self.aux.items():
                    out[key] = fn(batch, self.model.aggregator.patch_start_idx)
                    out["objective"] = out["objective"] + weight * out[key]
        return out

    def _next_plan(self, plan: BatchPlan) -> Optional[BatchPlan]:
        if plan.micro + 1 < self.config.optim.accum_steps:
            return self.sampler.plan(plan.step, plan.micro + 1, plan.end)
        if plan.step + 1 < self.end_step:
            return self.sampler.plan(plan.step + 1, 0, plan.end)
        return None

    def train_step(self) -> Dict[str, Any]:
        """One optimiser step (module docstring); advances ``step`` and the data position."""
        t0 = time.perf_counter()
        step, accum = self.step, self.config.optim.accum_steps
        lr = self.schedule(step)
        for g in self.optimizer.param_groups:
            g["lr"] = lr
        self.optimizer.zero_grad(set_to_none=True)
        sums = torch.zeros(len(self.loss_keys) + 3, dtype=torch.float64)
        for micro in range(accum):
            plan = self.sampler.plan(step, micro, self.position)
            batch = self.prepare(self.loader.load(plan))
            nxt = self._next_plan(plan)
            if nxt is not None:
                self.loader.prefetch(nxt)
            sync = self.ddp.no_sync() if self.ddp is not None and micro < accum - 1 else contextlib.nullcontext()
            with sync:
                out = self.losses(batch)
                objective = out["objective"]
                (objective / accum).backward()
            vals = torch.stack([out[k].detach().double().cpu() for k in self.loss_keys])
            sums[: len(self.loss_keys)] += torch.nan_to_num(vals, nan=0.0, posinf=0.0, neginf=0.0)
            if not bool(torch.isfinite(objective.detach())):
                sums[-2] += 1
            sums[-3] += plan.num_frames * len(plan.indices)
            self.position = plan.end
        sums[-1] = 1.0 if self._stop_signal is not None else 0.0
        if self.ddp is not None:
            dist.all_reduce(sums, op=dist.ReduceOp.SUM)
        norms = {}
        for g, ps, max_norm in self.clip:
            norms[g] = float(torch.nn.utils.clip_grad_norm_(ps, max_norm if max_norm is not None else math.inf))
        bad = sums[-2].item() > 0 or not all(math.isfinite(v) for v in norms.values())
        if bad:
            self.optimizer.zero_grad(set_to_none=True)
            self.counters["skipped"] += 1
            self.counters["consecutive_skips"] += 1
            what = "objective" if sums[-2].item() > 0 else "gradient norm (" + ", ".join(
                f"{g} {v}" for g, v in norms.items() if not math.isfinite(v)) + ")"
            logger.warning("step %d: non-finite %s; the optimiser step is skipped (%d skipped so far)", step + 1,
                           what, self.counters["skipped"])
        else:
            self.optimizer.step()
            self.counters["consecutive_skips"] = 0
        self.step += 1
        if self._stop_signal is None and sums[-1].item() > 0:
            self._stop_signal = 2  # another process was signalled
        n_runs = accum * self.dist.world_size
        dt = time.perf_counter() - t0
        images = int(sums[-3].item())
        self.counters["images"] += images
        self.counters["elapsed_s"] += dt
        metrics: Dict[str, Any] = {"step": self.step, "lr": lr}
        metrics.update({k: float(sums[i].item()) / n_runs if not bad or k != "objective" else float("nan")
                        for i, k in enumerate(self.loss_keys)})
        metrics.update({f"grad_norm/{g}": v for g, v in norms.items()})
        metrics.update(images=images, images_per_s=images / dt if dt > 0 else 0.0, step_time_s=dt, skipped=int(bad))
        if self.device.type == "cuda":
            metrics["max_memory_gib"] = torch.cuda.max_memory_allocated(self.device) / 2 ** 30
        if self.counters["consecutive_skips"] >= self.config.max_consecutive_skips:
            raise TrainingDiverged(f"{self.counters['consecutive_skips']} optimiser steps in a row had a non-finite "
                                   f"loss or gradient (up to step {self.step}); the last good state is the newest "
                                   "checkpoint; lower the learning rate or check the data")
        return metrics

    # ------------------------------------------------------------------ validation
    @torch.no_grad()
    def validate(self) -> Optional[Dict[str, float]]:
        """Mean loss terms over ``val_samples`` held-out samples (``val_frames`` frames, aspect 1, not
        augmented), the model in eval mode; rank 0 only. None without held-out data."""
        if not self.val_data.available:
            return None
        self.model.eval()
        try:
            sums = torch.zeros(len(self.loss_keys), dtype=torch.float64)
            for j in range(self.config.val_samples):
                batch = self.prepare(collate([self.val_data[(j, self.config.data.val_frames, 1.0)]]))
                out = self.losses(batch, model=self.model)
                sums += torch.stack([out[k].double().cpu() for k in self.loss_keys])
        finally:
            self.model.train()
        return {k: float(sums[i]) / self.config.val_samples for i, k in enumerate(self.loss_keys)}

    # ------------------------------------------------------------------ checkpoints
    def save(self) -> Optional[Path]:
        """Write a checkpoint of the current step (rank 0; the others wait)."""
        path = None
        if self.dist.is_main:
            state = {"format": STATE_FORMAT, "version": STATE_VERSION, "step": self.step, "position": self.position,
                     "optimizer": self.optimizer.state_dict(), "schedule": self.schedule.state_dict(),
                     "rng": capture_rng(), "counters": dict(self.counters), "world_size": self.dist.world_size}
            path = save_training_checkpoint(self.out, self.step, self.model, state, self.resolved,
                                            self.resolved["model"], self.resolved["merge"],
                                            self.config.keep_checkpoints)
            self.checkpoint_path = path
            logger.info("checkpoint %s", path)
        if self.dist.enabled:
            dist.barrier()
        self.last_saved = self.step
        return path

    # ------------------------------------------------------------------ the loop
    def run(self) -> TrainResult:
        """Train from the current step to ``max_steps`` (or ``steps``); checkpoint at the end."""
        cfg = self.config
        last: Dict[str, Any] = {}
        val = None
        try:
            while self.step < self.end_step:
                last = self.train_step()
                s = self.step
                if self.dist.is_main:
                    if s % cfg.log_every == 0 or s == self.end_step:
                        self._log(last)
                    if self.on_step is not None:
                        self.on_step(last)
                stopping = self._stop_signal is not None
                if cfg.val_every and (s % cfg.val_every == 0 or s == cfg.steps) and self.dist.is_main:
                    val = self.validate()
                    if val is not None:
                        self._log_val(s, val)
                if s % cfg.checkpoint_every == 0 or s == self.end_step or stopping:
                    self.save()
                if stopping:
                    break
            if self.last_saved != self.step:
                self.save()
        finally:
            self.loader.close()
            if self.tb is not None:
                self.tb.close()
            if getattr(self, "_lock", None) is not None:
                os.close(self._lock)  # releases the lock (the process's end would too, even on SIGKILL)
                self._lock = None
        status = "complete" if self.step >= cfg.steps else ("interrupted" if self._stop_signal else "stopped")
        return TrainResult(status=status, step=self.step, steps=cfg.steps, checkpoint=self.checkpoint_path,
                           skipped=self.counters["skipped"], last=last, val=val, signum=self._stop_signal)

    def _log(self, metrics: Mapping[str, Any]) -> None:
        if self.metrics_log is not None:
            self.metrics_log.append(metrics)
        if self.tb is not None:
            for k, v in metrics.items():
                if k != "step" and isinstance(v, (int, float)):
                    self.tb.add_scalar(f"train/{k}", v, metrics["step"])

    def _log_val(self, step: int, val: Mapping[str, float]) -> None:
        if self.val_log is not None:
            self.val_log.append({"step": step, **val})
        if self.tb is not None:
            for k, v in val.items():
                self.tb.add_scalar(f"val/{k}", v, step)
        if self.on_val is not None:
            self.on_val({"step": step, **val})
        logger.info("validation at step %d: %s", step, ", ".join(f"{k} {v:.4g}" for k, v in val.items()))


#: The lock a running ``litevggt train`` holds in its output folder (``flock``; released when the process ends).
LOCK_FILE = ".litevggt-train.lock"


def lock_output(out: Path) -> Optional[int]:
    """An exclusive lock on ``out`` for this run: the open descriptor of ``out/LOCK_FILE`` under ``flock``, which
    the kernel releases when the process ends, however it ends. None where ``fcntl`` is missing (Windows).

    Raises:
        OutputExists: another process holds it (another ``litevggt train`` writing into ``out``).
    """
    try:
        import fcntl
    except ImportError:
        logger.debug("no fcntl on this platform: two runs into one --out are not detected")
        return None
    fd = os.open(out / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.read(fd, 64).decode(errors="replace").strip() or "unknown"
        os.close(fd)
        raise OutputExists(f"another litevggt train (process {holder}) is writing into --out {str(out)!r}; wait for it "
                           "to end or choose another --out") from None
    os.ftruncate(fd, 0)
    os.write(fd, f"{os.getpid()}\n".encode())
    return fd


def _is_training_output(out: Path) -> bool:
    try:
        return MARKER_KEY in __import__("json").loads((out / CONFIG_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError, TypeError):
        return False


def _pick_device(device, ctx: "distributed.DistContext") -> torch.device:
    if isinstance(device, torch.device):
        dev = device
    elif device == "auto":
        dev = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    elif device in ("cpu", "cuda"):
        if device == "cuda" and not torch.cuda.is_available():
            raise ValueError("device cuda asked for, but torch sees no CUDA device")
        dev = torch.device(device)
    else:
        raise ValueError(f"device must be 'auto', 'cpu', 'cuda' or a torch.device; got {device!r}")
    if dev.type == "cuda" and dev.index is None:
        dev = torch.device("cuda", ctx.local_rank if ctx.enabled else torch.cuda.current_device())
    return dev


def _amp_dtype(amp: str, device: torch.device) -> Optional[torch.dtype]:
    if amp == "off":
        return None
    if amp == "bf16":
        return torch.bfloat16
    if device.type == "cuda" and torch.cuda.is_bf16_supported():
        return torch.bfloat16
    return None

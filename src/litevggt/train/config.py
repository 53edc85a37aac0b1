"""Training configuration: frozen dataclasses loaded from JSON, unknown keys refused by name.

`TrainConfig` holds everything that decides a training run: the model (a preset, a
``VGGTConfig`` JSON or an inline dict), the checkpoint to start from (optional: from scratch is
allowed), the merge configuration active during training, the freeze patterns, the optimiser and
its schedule (`OptimConfig`), the data (`DataConfig` with one or more
`SourceConfig`), the loss (the dicts `litevggt.train.MultitaskLoss` takes), seeds and
the log / validation / checkpoint intervals. ``TrainConfig.from_json(path)`` reads one;
``to_dict()`` writes it back (the form stored with every checkpoint).

The presets are ``configs/finetune-paper.json`` (the paper's recipe) and ``configs/train-tiny.json``
(the tiny model on synthetic scenes, seconds on a CPU).
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Mapping

from ..validation import is_finite_real, is_plain_int

__all__ = ["TrainConfig", "OptimConfig", "DataConfig", "SourceConfig", "ColorJitterConfig", "SOURCE_KINDS",
           "AMP_MODES", "RUN_ONLY_KEYS"]

SOURCE_KINDS = ("synthetic", "scannet", "7scenes")
AMP_MODES = ("auto", "bf16", "off")
#: Keys that do not change the trajectory of a run (what is computed, in which order): a resumed run may
#: change them; every other key must equal the checkpoint's.
RUN_ONLY_KEYS = ("log_every", "val_every", "val_samples", "checkpoint_every", "keep_checkpoints", "data.workers")


def _fail(msg: str) -> None:
    raise ValueError(msg)


def _int(owner: str, name: str, v: Any, low: int) -> None:
    if not (is_plain_int(v) and v >= low):
        _fail(f"{owner}.{name} must be an int >= {low}; got {v!r}")


def _real(owner: str, name: str, v: Any, low: float | None = None, high: float | None = None,
          open_low: bool = False) -> None:
    ok = is_finite_real(v) and (low is None or (v > low if open_low else v >= low)) and (high is None or v <= high)
    if not ok:
        lo = "" if low is None else (f" > {low}" if open_low else f" >= {low}")
        hi = "" if high is None else f" <= {high}"
        _fail(f"{owner}.{name} must be a finite number{lo}{hi}; got {v!r}")


def _pair(owner: str, name: str, v: Any, kind: str) -> tuple:
    check = is_plain_int if kind == "int" else is_finite_real
    if not (isinstance(v, (list, tuple)) and len(v) == 2 and all(check(x) for x in v) and v[0] <= v[1]):
        _fail(f"{owner}.{name} must be [min, max] ({kind}s, min <= max); got {v!r}")
    return tuple(v)


def _from_mapping(cls: type, d: Any, where: str) -> dict[str, Any]:
    """The keyword arguments of ``cls`` from mapping ``d``; an unknown key raises naming it."""
    if not isinstance(d, Mapping):
        raise ValueError(f"{where} must be a JSON object; got {type(d).__name__}")
    known = [f.name for f in fields(cls)]
    unknown = [k for k in d if k not in known]
    if unknown:
        names = ", ".join(repr(f"{where}.{k}" if where else k) for k in unknown)
        raise ValueError(f"unknown key{'s' if len(unknown) > 1 else ''} {names}; accepted: {', '.join(known)}")
    return dict(d)


# ---------------------------------------------------------------------------------------- data
@dataclass(frozen=True)
class ColorJitterConfig:
    """Upstream's colour augmentation (torchvision ``ColorJitter`` in ``RandomApply(p)`` + ``RandomGrayscale``).

    Args:
        brightness, contrast, saturation: factors drawn uniformly from ``[max(0, 1 - x), 1 + x]``.
        hue: shift drawn from ``[-hue, hue]`` (fraction of a turn, <= 0.5).
        p: probability that the jitter is applied (the four in a random order).
        gray_p: probability of converting to grayscale afterwards.
        shared_p: probability that all frames of a sample share one draw (upstream ``cojitter`` with
            ``cojitter_ratio`` 0.3: shared when ``random() > 0.3``); otherwise each frame draws its own.
    """

    brightness: float = 0.5
    contrast: float = 0.5
    saturation: float = 0.5
    hue: float = 0.1
    p: float = 0.9
    gray_p: float = 0.05
    shared_p: float = 0.7

    def __post_init__(self) -> None:
        for n in ("brightness", "contrast", "saturation"):
            _real("ColorJitterConfig", n, getattr(self, n), 0.0)
        _real("ColorJitterConfig", "hue", self.hue, 0.0, 0.5)
        for n in ("p", "gray_p", "shared_p"):
            _real("ColorJitterConfig", n, getattr(self, n), 0.0, 1.0)


@dataclass(frozen=True)
class SourceConfig:
    """One data source.

    Args:
        kind: ``"synthetic"`` (scenes of `litevggt.data.synthetic` rendered on the fly), ``"scannet"``
            or ``"7scenes"`` (the layouts read by `litevggt.eval.datasets`; see ``litevggt.train.data``).
        root: dataset folder (readers only).
        weight: relative probability of drawing a sample from this source.
        scenes: readers: the training scenes (default: all but ``val_scenes``); synthetic: ignored.
        val_scenes: readers: scenes held out for validation (default: none; 7-Scenes: its test split).
        num_scenes: synthetic: a finite pool of scenes (sample ``i`` shows scene ``i % num_scenes``); None:
            a new scene for every sample.
        render_size: synthetic: ``[H, W]`` the scenes are rendered at before cropping (None: square, the
            training width).
        trajectories: synthetic: the camera paths drawn from.
        fov_x: synthetic: ``[min, max]`` horizontal field of view in degrees.
        nearby: readers: frames are drawn within ``nearby * frames`` of a random start frame (upstream's
            ``get_nearby`` expand ratio 2); 0: anywhere in the sequence.
        cache: raw samples kept in memory (useful with a small ``num_scenes``); 0: none.
        pool_frames: synthetic: render ``pool_frames`` frames of each scene's trajectory once (cached
            with ``cache``) and draw every sample's frames from them (a random subset in path order:
            varied baselines, and rendering no longer dominates a CPU step); null: render exactly the
            sample's frames. Must be at least ``data.frames[1]``.
        rooms: synthetic: ``"default"`` (``Scene.random``: one room structure, varied details) or
            ``"varied"`` (`litevggt.data.wide.random_varied_scene`: size, materials, posters,
            objects and lights all drawn per scene). ``trajectories`` may then also name ``"wide"``
            (`litevggt.data.wide.wide_trajectory`: relative rotations up to 180 deg, parallax).
    """

    kind: str = "synthetic"
    root: str | None = None
    weight: float = 1.0
    scenes: tuple[str, ...] | None = None
    val_scenes: tuple[str, ...] | None = None
    num_scenes: int | None = None
    render_size: tuple[int, int] | None = None
    trajectories: tuple[str, ...] = ("orbit", "walk", "handheld")
    fov_x: tuple[float, float] = (55.0, 75.0)
    nearby: float = 2.0
    cache: int = 0
    pool_frames: int | None = None
    rooms: str = "default"

    def __post_init__(self) -> None:
        o = "SourceConfig"
        if self.kind not in SOURCE_KINDS:
            _fail(f"{o}.kind must be one of {SOURCE_KINDS}; got {self.kind!r}")
        if self.kind == "synthetic":
            if self.root is not None:
                _fail(f"{o}.root is for the dataset readers; a synthetic source has none (got {self.root!r})")
        elif not isinstance(self.root, str) or not self.root:
            _fail(f"{o}.root must name the {self.kind} folder; got {self.root!r}")
        _real(o, "weight", self.weight, 0.0, open_low=True)
        for n in ("scenes", "val_scenes"):
            v = getattr(self, n)
            if v is not None:
                if not (isinstance(v, (list, tuple)) and all(isinstance(s, str) for s in v)):
                    _fail(f"{o}.{n} must be a list of scene names or null; got {v!r}")
                object.__setattr__(self, n, tuple(v))
        if self.num_scenes is not None:
            _int(o, "num_scenes", self.num_scenes, 1)
        if self.render_size is not None:
            rs = self.render_size
            if not (isinstance(rs, (list, tuple)) and len(rs) == 2 and all(is_plain_int(x) and x >= 14 for x in rs)):
                _fail(f"{o}.render_size must be [H, W] (ints >= 14) or null; got {rs!r}")
            object.__setattr__(self, "render_size", tuple(rs))
        from ..data.synthetic import TRAJECTORIES
        from ..data.wide import ROOM_KINDS, WIDE_TRAJECTORIES

        kinds = TRAJECTORIES + WIDE_TRAJECTORIES
        t = self.trajectories
        if not (isinstance(t, (list, tuple)) and t and all(x in kinds for x in t)):
            _fail(f"{o}.trajectories must be a non-empty list of {kinds}; got {t!r}")
        if self.rooms not in ROOM_KINDS:
            _fail(f"{o}.rooms must be one of {ROOM_KINDS}; got {self.rooms!r}")
        if self.rooms != "default" and self.kind != "synthetic":
            _fail(f"{o}.rooms is for synthetic sources only; got kind {self.kind!r}")
        object.__setattr__(self, "trajectories", tuple(t))
        fov = _pair(o, "fov_x", self.fov_x, "float")
        if not 1.0 <= fov[0] <= fov[1] < 170.0:
            _fail(f"{o}.fov_x must lie in [1, 170) degrees; got {list(fov)}")
        object.__setattr__(self, "fov_x", fov)
        _real(o, "nearby", self.nearby, 0.0)
        _int(o, "cache", self.cache, 0)
        if self.pool_frames is not None:
            if self.kind != "synthetic":
                _fail(f"{o}.pool_frames is for synthetic sources only; got kind {self.kind!r}")
            _int(o, "pool_frames", self.pool_frames, 1)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str = "data.sources[]") -> "SourceConfig":
        return cls(**_from_mapping(cls, d, where))


@dataclass(frozen=True)
class DataConfig:
    """What one batch holds (upstream's dynamic batching) and how samples are augmented.

    Every micro-batch draws a frame count ``S`` from ``frames`` and an aspect ratio ``H/W`` from
    ``aspects`` (shared by the batch); the batch holds ``images_per_batch // S`` samples per process, so
    the images per process stay within the budget (upstream ``max_img_per_gpu``).

    Args:
        sources: the data sources (mixed by their weights).
        image_size: image width W (upstream ``img_size``); heights are ``int(W * aspect)`` floored to the
            patch size.
        frames: ``[min, max]`` frames per sample.
        images_per_batch: image budget of one micro-batch on one process; at least ``frames[1]``.
        aspects: ``[min, max]`` of ``H / W`` (upstream ``augs.aspects`` [0.33, 1.0]).
        scales: ``[min, max]`` of the random crop before resizing, per frame and axis, capped at 1
            (upstream ``augs.scales``); null: no crop.
        color_jitter: the colour augmentation, or null.
        augment: apply ``scales`` and ``color_jitter`` to training samples (validation never augments).
        val_frames: frames per validation sample (aspect 1, no augmentation, one sample per batch).
        workers: threads loading the next batch while the current one trains (0: in the loop).
    """

    sources: tuple[SourceConfig, ...] = (SourceConfig(),)
    image_size: int = 518
    frames: tuple[int, int] = (4, 48)
    images_per_batch: int = 48
    aspects: tuple[float, float] = (0.33, 1.0)
    scales: tuple[float, float] | None = (0.8, 1.2)
    color_jitter: ColorJitterConfig | None = ColorJitterConfig()
    augment: bool = True
    val_frames: int = 8
    workers: int = 0

    def __post_init__(self) -> None:
        o = "DataConfig"
        if not (isinstance(self.sources, (list, tuple)) and self.sources
                and all(isinstance(s, SourceConfig) for s in self.sources)):
            _fail(f"{o}.sources must be a non-empty list of sources; got {self.sources!r}")
        object.__setattr__(self, "sources", tuple(self.sources))
        _int(o, "image_size", self.image_size, 14)
        if self.image_size % 14:
            _fail(f"{o}.image_size must be a multiple of the patch size 14; got {self.image_size}")
        fr = _pair(o, "frames", self.frames, "int")
        if fr[0] < 1:
            _fail(f"{o}.frames must be >= 1; got {list(fr)}")
        object.__setattr__(self, "frames", fr)
        _int(o, "images_per_batch", self.images_per_batch, 1)
        if self.images_per_batch < fr[1]:
            _fail(f"{o}.images_per_batch ({self.images_per_batch}) must be at least the largest frame count "
                  f"frames[1] ({fr[1]}): one sample must fit the budget")
        asp = _pair(o, "aspects", self.aspects, "float")
        if not (0 < asp[0] and asp[1] <= 1.0):
            _fail(f"{o}.aspects must lie in (0, 1] (H / W, landscape or square); got {list(asp)}")
        if int(self.image_size * round(asp[0], 2)) < 14:
            _fail(f"{o}.aspects[0] = {asp[0]} gives images less than one patch (14 px) high at width "
                  f"{self.image_size}")
        object.__setattr__(self, "aspects", asp)
        if self.scales is not None:
            sc = _pair(o, "scales", self.scales, "float")
            if sc[0] <= 0:
                _fail(f"{o}.scales must be > 0; got {list(sc)}")
            object.__setattr__(self, "scales", sc)
        if self.color_jitter is not None and not isinstance(self.color_jitter, ColorJitterConfig):
            _fail(f"{o}.color_jitter must be a ColorJitterConfig or null; got {self.color_jitter!r}")
        if not isinstance(self.augment, bool):
            _fail(f"{o}.augment must be a bool; got {self.augment!r}")
        _int(o, "val_frames", self.val_frames, 1)
        _int(o, "workers", self.workers, 0)
        for i, src in enumerate(self.sources):
            need = max(int(self.frames[1]), int(self.val_frames))
            if src.pool_frames is not None and src.pool_frames < need:
                _fail(f"data.sources[{i}].pool_frames must be >= the largest frame count ({need}); "
                      f"got {src.pool_frames}")

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "DataConfig":
        kw = _from_mapping(cls, d, "data")
        if "sources" in kw:
            src = kw["sources"]
            if not isinstance(src, (list, tuple)):
                raise ValueError(f"data.sources must be a list of sources; got {type(src).__name__}")
            kw["sources"] = tuple(SourceConfig.from_dict(s, f"data.sources[{i}]") for i, s in enumerate(src))
        if kw.get("color_jitter") is not None:
            kw["color_jitter"] = ColorJitterConfig(**_from_mapping(ColorJitterConfig, kw["color_jitter"],
                                                                   "data.color_jitter"))
        return cls(**kw)


# ---------------------------------------------------------------------------------------- optimiser
@dataclass(frozen=True)
class OptimConfig:
    """AdamW with linear warm-up and cosine decay, and per-group gradient clipping.

    Args:
        lr_start, lr_peak, lr_end: the schedule (see `litevggt.train.WarmupCosine`); the paper:
            1e-6 -> 4e-5 -> 7e-7.
        warmup: fraction of the steps spent in the linear warm-up (the paper: 0.05).
        weight_decay: AdamW's decoupled weight decay, on every trainable parameter (upstream: 0.05).
        betas, eps: AdamW's.
        accum_steps: micro-batches per optimiser step (their gradients are summed, each loss divided by
            ``accum_steps``); each is a full batch of the sampler.
        clip: ``{module name: max norm or null}``: each trainable parameter belongs to the first module
            whose name is a prefix of its own; the gradient norm of each group is clipped on its own
            (upstream: aggregator, depth head, camera head at 1.0). A trainable parameter in no group is an
            error. null: the group's norm is logged, not clipped.
    """

    lr_start: float = 1e-6
    lr_peak: float = 4e-5
    lr_end: float = 7e-7
    warmup: float = 0.05
    weight_decay: float = 0.05
    betas: tuple[float, float] = (0.9, 0.999)
    eps: float = 1e-8
    accum_steps: int = 1
    clip: tuple[tuple[str, float | None], ...] = (("aggregator", 1.0), ("camera_head", 1.0), ("depth_head", 1.0))

    def __post_init__(self) -> None:
        o = "OptimConfig"
        for n in ("lr_start", "lr_peak", "lr_end"):
            _real(o, n, getattr(self, n), 0.0)
        _real(o, "warmup", self.warmup, 0.0, 1.0)
        _real(o, "weight_decay", self.weight_decay, 0.0)
        b = self.betas
        if not (isinstance(b, (list, tuple)) and len(b) == 2 and all(is_finite_real(x) and 0 <= x < 1 for x in b)):
            _fail(f"{o}.betas must be two numbers in [0, 1); got {b!r}")
        object.__setattr__(self, "betas", tuple(float(x) for x in b))
        _real(o, "eps", self.eps, 0.0, open_low=True)
        _int(o, "accum_steps", self.accum_steps, 1)
        clip = self.clip
        if isinstance(clip, Mapping):
            clip = tuple(clip.items())
        if not (isinstance(clip, (list, tuple)) and clip):
            _fail(f"{o}.clip must be a non-empty {{module name: max norm}} object; got {self.clip!r}")
        out = []
        for item in clip:
            if not (isinstance(item, (list, tuple)) and len(item) == 2 and isinstance(item[0], str) and item[0]):
                _fail(f"{o}.clip entries must be module name -> max norm; got {item!r}")
            name, norm = item
            if norm is not None and not (is_finite_real(norm) and norm > 0):
                _fail(f"{o}.clip[{name!r}] must be a number > 0 or null; got {norm!r}")
            out.append((name, None if norm is None else float(norm)))
        names = [n for n, _ in out]
        if len(set(names)) != len(names):
            _fail(f"{o}.clip names a module twice: {names}")
        object.__setattr__(self, "clip", tuple(out))

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "OptimConfig":
        kw = _from_mapping(cls, d, "optim")
        if "clip" in kw and not isinstance(kw["clip"], Mapping):
            raise ValueError(f"optim.clip must be an object {{module name: max norm}}; got {kw['clip']!r}")
        return cls(**kw)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["betas"] = list(self.betas)
        d["clip"] = {n: v for n, v in self.clip}
        return d


# ---------------------------------------------------------------------------------------- the run
@dataclass(frozen=True)
class TrainConfig:
    """One training run.

    Args:
        model: a ``VGGTConfig`` preset (``"vggt-1b"``, ``"tiny"``), a path to a ``VGGTConfig`` JSON, or an
            inline object of ``VGGTConfig`` fields.
        checkpoint: weights to start from (a file, a hub-style folder or a Hugging Face repo id, loaded
            strictly); null: from scratch (the model's own initialisation under ``seed``).
        merge: the merge configuration active during training: a ``MergeConfig`` preset name (``"paper"``,
            ``"official"``, ``"none"``, ...) or an object of ``MergeConfig`` fields. Saved with every
            checkpoint.
        freeze: parameter-name patterns kept fixed: fnmatch style (``"point_head.*"``; ``*`` crosses dots)
            or a regular expression after ``re:`` (full match). A pattern matching no parameter is an error.
        steps: optimiser steps of the whole run (the schedule's length).
        seed: seeds the initialisation, the data and the augmentations.
        amp: ``"auto"`` (bf16 autocast on CUDA with bf16 support, float32 elsewhere), ``"bf16"`` or ``"off"``.
        gradient_checkpointing: recompute each aggregator block in backward (less activation memory).
        optim, data: see `OptimConfig`, `DataConfig`.
        loss: ``{"camera": ..., "depth": ..., "point": ...}``, the arguments of ``MultitaskLoss``.
        log_every: steps between metric rows (CSV, TensorBoard).
        val_every: steps between validations on held-out samples (0: never; also at the end when > 0).
        val_samples: held-out samples per validation.
        checkpoint_every: steps between checkpoints (and one at the end of every invocation).
        keep_checkpoints: the newest checkpoints kept (older ones are deleted after a new one is complete).
        max_consecutive_skips: a run stops with an error after this many optimiser steps in a row were
            skipped for a non-finite loss or gradient.
        aux: auxiliary losses that are not upstream's, or null: ``{"attention_correspondence": {"weight",
            "layer", "heads", "depth_tol"}}`` (`litevggt.train.aux`; merging "none" and no activation
            checkpointing).
    """

    model: str | Mapping[str, Any] = "vggt-1b"
    checkpoint: str | None = None
    merge: str | Mapping[str, Any] = "paper"
    freeze: tuple[str, ...] = ()
    steps: int = 1000
    seed: int = 0
    amp: str = "auto"
    gradient_checkpointing: bool = False
    optim: OptimConfig = OptimConfig()
    data: DataConfig = DataConfig()
    loss: Mapping[str, Any] = field(default_factory=lambda: {
        "camera": {"weight": 5.0, "loss_type": "l1"},
        "depth": {"weight": 1.0, "gradient_loss_fn": "grad", "valid_range": 0.98},
        "point": None})
    log_every: int = 10
    val_every: int = 0
    val_samples: int = 4
    checkpoint_every: int = 1000
    keep_checkpoints: int = 2
    max_consecutive_skips: int = 100
    aux: Mapping[str, Any] | None = None

    def __post_init__(self) -> None:
        o = "TrainConfig"
        if not (isinstance(self.model, str) and self.model) and not isinstance(self.model, Mapping):
            _fail(f"{o}.model must be a preset name, a VGGTConfig JSON path or an object; got {self.model!r}")
        if self.checkpoint is not None and not (isinstance(self.checkpoint, str) and self.checkpoint):
            _fail(f"{o}.checkpoint must be a path, a Hugging Face repo id or null; got {self.checkpoint!r}")
        if not (isinstance(self.merge, str) or isinstance(self.merge, Mapping)):
            _fail(f"{o}.merge must be a MergeConfig preset name or an object; got {self.merge!r}")
        if not (isinstance(self.freeze, (list, tuple)) and all(isinstance(p, str) and p for p in self.freeze)):
            _fail(f"{o}.freeze must be a list of parameter-name patterns; got {self.freeze!r}")
        object.__setattr__(self, "freeze", tuple(self.freeze))
        _int(o, "steps", self.steps, 1)
        _int(o, "seed", self.seed, 0)
        if self.amp not in AMP_MODES:
            _fail(f"{o}.amp must be one of {AMP_MODES}; got {self.amp!r}")
        if not isinstance(self.gradient_checkpointing, bool):
            _fail(f"{o}.gradient_checkpointing must be a bool; got {self.gradient_checkpointing!r}")
        if not isinstance(self.optim, OptimConfig) or not isinstance(self.data, DataConfig):
            _fail(f"{o}.optim / data must be an OptimConfig / DataConfig")
        if not isinstance(self.loss, Mapping):
            _fail(f"{o}.loss must be an object {{camera, depth, point}}; got {self.loss!r}")
        unknown = [k for k in self.loss if k not in ("camera", "depth", "point")]
        if unknown:
            _fail(f"unknown key {'loss.' + unknown[0]!r}; accepted: camera, depth, point")
        for n in ("log_every", "checkpoint_every", "keep_checkpoints", "val_samples", "max_consecutive_skips"):
            _int(o, n, getattr(self, n), 1)
        _int(o, "val_every", self.val_every, 0)
        self.build_loss()  # the loss's own checks, with its messages
        self.merge_config()
        self.model_config()
        if self.aux is not None:
            from .aux import AUX_KINDS, AttentionCorrespondenceConfig

            if not isinstance(self.aux, Mapping):
                _fail(f"{o}.aux must be an object {{kind: options}} or null; got {self.aux!r}")
            for kind, opts in self.aux.items():
                if kind not in AUX_KINDS:
                    _fail(f"unknown aux loss {'aux.' + str(kind)!r}; accepted: {', '.join(AUX_KINDS)}")
                try:
                    AttentionCorrespondenceConfig(**_from_mapping(AttentionCorrespondenceConfig, opts or {}, f"aux.{kind}"))
                except TypeError as e:
                    _fail(f"aux.{kind}: {e}")
            if self.aux and self.merge_config().enabled:
                _fail(f"{o}.aux (attention correspondence) needs merge 'none': it reads the plain global attention")
            if self.aux and self.gradient_checkpointing:
                _fail(f"{o}.aux (attention correspondence) cannot be combined with gradient_checkpointing")

    # -- resolved parts ----------------------------------------------------------------------------
    def model_config(self):
        """The `VGGTConfig` of ``model``."""
        from ..config import VGGTConfig

        spec = self.model
        try:
            if isinstance(spec, Mapping):
                return VGGTConfig.from_dict(spec)
            if spec in ("vggt-1b", "tiny"):
                return VGGTConfig.preset(spec)
            p = Path(spec)
            if not p.is_file():
                raise ValueError("is neither a preset (vggt-1b, tiny) nor a JSON file")
            data = json.loads(p.read_text(encoding="utf-8"))
            return VGGTConfig.from_upstream(data) if isinstance(data, Mapping) and "modules" in data \
                else VGGTConfig.from_dict(data)
        except (TypeError, ValueError, OSError) as e:
            raise ValueError(f"TrainConfig.model {spec if isinstance(spec, str) else 'object'!r}: {e}") from None

    def merge_config(self):
        """The `MergeConfig` of ``merge``."""
        from ..merge import MergeConfig

        try:
            if isinstance(self.merge, str):
                return MergeConfig.preset(self.merge)
            return MergeConfig(**_from_mapping(MergeConfig, self.merge, "merge"))
        except TypeError as e:
            raise ValueError(f"TrainConfig.merge: {e}") from None

    def build_loss(self):
        """A fresh `litevggt.train.MultitaskLoss` with ``loss``."""
        from .loss import MultitaskLoss

        try:
            return MultitaskLoss(**{k: self.loss.get(k) for k in ("camera", "depth", "point")})
        except (TypeError, ValueError) as e:
            raise ValueError(f"TrainConfig.loss: {e}") from None

    # -- io ----------------------------------------------------------------------------------------
    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "TrainConfig":
        kw = _from_mapping(cls, d, "")
        if "optim" in kw:
            kw["optim"] = OptimConfig.from_dict(kw["optim"])
        if "data" in kw:
            kw["data"] = DataConfig.from_dict(kw["data"])
        if isinstance(kw.get("loss"), Mapping):
            kw["loss"] = {k: (dict(v) if isinstance(v, Mapping) else v) for k, v in kw["loss"].items()}
        return cls(**kw)

    @classmethod
    def from_json(cls, path: str | os.PathLike) -> "TrainConfig":
        p = Path(path)
        try:
            data = json.loads(p.read_text(encoding="utf-8"))
        except OSError as e:
            raise ValueError(f"cannot read the training config {str(p)!r}: {e.strerror or e}") from None
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ValueError(f"training config {str(p)!r} is not valid JSON ({e})") from None
        if not isinstance(data, Mapping):
            raise ValueError(f"training config {str(p)!r} must hold a JSON object; got {type(data).__name__}")
        data = {k: v for k, v in data.items() if not k.startswith("_")}  # "_comment" keys
        return cls.from_dict(data)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready; ``TrainConfig.from_dict(c.to_dict()) == c``."""
        out: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "optim":
                v = v.to_dict()
            elif f.name == "data":
                v = _jsonable(asdict(v))
            elif isinstance(v, (tuple, Mapping)):
                v = _jsonable(v)
            out[f.name] = v
        # keys added later are written only when set, so that runs written before them still resume
        if out.get("aux") is None:
            out.pop("aux", None)
        for src in out["data"]["sources"]:
            if src.get("rooms") == "default":
                src.pop("rooms")
        return out

    def resolved(self) -> dict[str, Any]:
        """``to_dict()`` with ``model`` and ``merge`` replaced by the configurations they name: what a
        checkpoint records, and what a resumed run is compared against."""
        d = self.to_dict()
        d["model"] = _jsonable(self.model_config().to_dict())
        d["merge"] = _jsonable(asdict(self.merge_config()))
        return d

    def replace(self, **changes: Any) -> "TrainConfig":
        return replace(self, **changes)


def _jsonable(v: Any) -> Any:
    if isinstance(v, Mapping):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    return v


def config_differences(a: Mapping[str, Any], b: Mapping[str, Any], prefix: str = "") -> list[str]:
    """Dotted keys whose values differ between two resolved configurations (``RUN_ONLY_KEYS`` excluded)."""
    out = []
    for k in sorted(set(a) | set(b)):
        key = f"{prefix}{k}"
        if key in RUN_ONLY_KEYS:
            continue
        va, vb = a.get(k, "<missing>"), b.get(k, "<missing>")
        if isinstance(va, Mapping) and isinstance(vb, Mapping):
            out += config_differences(va, vb, key + ".")
        elif va != vb:
            out.append(f"{key}: {json.dumps(va)} vs {json.dumps(vb)}")
    return out

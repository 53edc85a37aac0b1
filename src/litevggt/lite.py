"""The public models and the one way to build them: `VGGT`, `LiteVGGT` and `load`.

- `VGGT` is the network (`litevggt.models.vggt.VGGTModel`) with loading
  (``from_pretrained``) and low-memory inference (``enable_low_memory``), which wrap the model from
  outside: the network itself imports nothing above it.
- `LiteVGGT` is VGGT whose aggregator's global attention runs over merged tokens (the method:
  `litevggt.merge`; wired in by the adapter `litevggt.engine.patch`).
- `load`: weights, then merging, then FP8, then the device (timm's ``create_model`` idea).
  ``VGGT.from_pretrained`` and ``LiteVGGT.from_vggt`` are thin calls into it. FP8 is never switched on
  implicitly: ``fp8="off"`` is the default everywhere.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any, Mapping

import torch
from torch import Tensor, nn

from .config import VGGTConfig
from .validation import available_device
from .engine.patch import (
    _LAYER_ATTR,
    _MERGE_ATTR,
    _SUBCLASSES,
    MergingAggregatorMixin,
    MergingBlockMixin,
    _find_aggregators,
    _merging_class,
    patch,
    set_merge_config,
)
from .engine.runner import runner_factory
from .merge.come import CoMe
from .lowmem import LowMemoryConfig
from .merge import MergeConfig
from .merge.plan import ForwardStats
from .models.aggregator import Aggregator
from .models.vggt import VGGTModel

logger = logging.getLogger(__name__)


class VGGT(VGGTModel):
    """Visual Geometry Grounded Transformer (checkpoint-compatible with facebook/VGGT-1B).

    Args:
        config: the architecture (defaults to VGGT-1B). Disabled heads are None and have no keys.

    forward(images, query_points=None) returns the upstream output dict:
    pose_enc [B,S,9], pose_enc_list (4 x [B,S,9]), depth [B,S,H,W,1], depth_conf [B,S,H,W],
    world_points [B,S,H,W,3], world_points_conf [B,S,H,W], images [B,S,3,H,W] (eval mode only) and,
    with query_points [B,N,2] (pixel x, y), track [B,S,N,2], vis [B,S,N], conf [B,S,N].
    """

    # ------------------------------------------------------------------ low-memory inference
    def enable_low_memory(self, config: LowMemoryConfig | None = None, **kwargs: Any) -> "VGGT":
        """Run inference in frame and token chunks with compact (optionally offloaded) taps.

        Off by default. Inference only (the forward refuses with autograd enabled). In float32 the
        outputs equal the normal forward's within 1e-5 (relative). See `litevggt.lowmem`;
        `litevggt.costs.plan_low_memory` picks settings that fit a memory budget.

        Args:
            config: a `LowMemoryConfig`, or None to build one from ``kwargs``
                (``frame_chunk``, ``token_chunk``, ``query_chunk``, ``head_chunk``, ``tap_dtype``,
                ``taps="device"|"cpu"``, ``offload_outputs``, ``pin_memory``).

        Returns:
            the model (for chaining).
        """
        if config is None:
            config = LowMemoryConfig(**kwargs)
        elif kwargs:
            raise TypeError("give either a LowMemoryConfig or keyword arguments, not both")
        if not isinstance(config, LowMemoryConfig):
            raise TypeError(f"config must be a LowMemoryConfig; got {type(config).__name__}")
        if not isinstance(self.aggregator, Aggregator):
            raise TypeError(f"low-memory mode needs litevggt's aggregator; this model has {type(self.aggregator).__name__}")
        method = getattr(self.aggregator, "attention", None)
        if isinstance(method, CoMe):
            raise ValueError(
                f"low-memory mode does not run {method.name} (yet): call litevggt.engine.set_global_attention(model, None) first"
            )
        self.aggregator.low_memory = config
        self.aggregator.runner = runner_factory(config, method)
        return self

    def disable_low_memory(self) -> "VGGT":
        """Back to the normal forward (a training-free method set by ``set_global_attention`` stays)."""
        self.aggregator.low_memory = None
        self.aggregator.runner = runner_factory(None, getattr(self.aggregator, "attention", None))
        return self

    # ------------------------------------------------------------------ hub-style folders
    def save_pretrained(self, folder: str | os.PathLike) -> Path:
        """Write ``folder/model.safetensors`` and ``folder/config.json`` (upstream's ``PyTorchModelHubMixin``
        layout: upstream's constructor arguments, plus ``litevggt_config``, the whole architecture), each file
        atomically. ``load(folder)`` / ``from_pretrained(folder)`` read the architecture back from it, so a
        non-1B model loads without ``config=``. Returns the folder.
        """
        from .checkpoint import CONFIG_JSON, UPSTREAM_ARGS, save_checkpoint
        from .io import atomic_write_json
        from . import __version__

        folder = Path(folder)
        if folder.exists() and not folder.is_dir():
            raise ValueError(f"folder {str(folder)!r} exists and is not a folder")
        folder.mkdir(parents=True, exist_ok=True)
        cfg = self.config
        save_checkpoint(self, folder / "model.safetensors")
        doc: dict[str, Any] = {k: getattr(cfg, k) for k in UPSTREAM_ARGS}
        doc.update(litevggt_config=cfg.to_dict(), litevggt_version=__version__)
        atomic_write_json(folder / CONFIG_JSON, doc)
        return folder

    def push_to_hub(
        self, repo_id: str, *, private: bool | None = None, commit_message: str = "litevggt model", token: str | None = None
    ) -> str:
        """``save_pretrained`` into a temporary folder and upload it to the Hugging Face repo ``repo_id`` (created
        when missing). Returns the commit's URL."""
        import tempfile

        from huggingface_hub import HfApi

        if not isinstance(repo_id, str) or repo_id.count("/") != 1:
            raise ValueError(f"repo_id must be 'owner/name'; got {repo_id!r}")
        api = HfApi(token=token)
        api.create_repo(repo_id, private=private, exist_ok=True)
        with tempfile.TemporaryDirectory(prefix="litevggt-push-") as tmp:
            self.save_pretrained(tmp)
            info = api.upload_folder(repo_id=repo_id, folder_path=tmp, commit_message=commit_message)
        return str(getattr(info, "commit_url", info))

    # ------------------------------------------------------------------ loading
    @classmethod
    def from_pretrained(
        cls,
        source: str | os.PathLike | Mapping[str, Tensor],
        config: VGGTConfig | str | None = None,
        strict: bool = True,
        map_location: str | torch.device = "cpu",
        device: str | torch.device | None = None,
        fp8: str | None = "off",
    ) -> "VGGT":
        """Build a model and load weights strictly (a thin call into `load`).

        Args:
            source: a ``.pt``/``.pth`` file (loaded with ``weights_only=True``), a ``.safetensors`` file,
                a hub-style folder, a state dict, or a Hugging Face repo id such as ``facebook/VGGT-1B``
                (needs network access, or a populated Hugging Face cache).
            config: architecture (a VGGTConfig or a preset name); by default the ``config.json`` of a
                hub-style folder or repo (or ``NAME.json`` beside ``NAME.safetensors``), else VGGT-1B.
            strict: refuse missing or unexpected keys (the default). With ``strict=False`` the
                incompatible keys are logged by name, never ignored silently.
            device: move the model there after loading.
            fp8: ``"off"`` (default) or an FP8 backend (see `litevggt.quant`); never on implicitly.
        """
        model = load(source, merge=None, config=config, strict=strict, map_location=map_location, device=device, fp8=fp8)
        assert isinstance(model, VGGT)  # load builds the class its merge argument selects
        return model


# ---------------------------------------------------------------------------------------- our classes
class LiteAggregator(MergingAggregatorMixin, Aggregator):
    """Drop-in replacement of `Aggregator` (same inputs, outputs and state-dict keys) whose
    global blocks attend over merged tokens.

    Args:
        cfg: the VGGT architecture.
        merge: the merge configuration (the paper's method by default).
    """

    _litevggt_parent = Aggregator

    def __init__(self, cfg: VGGTConfig, merge: MergeConfig | None = None) -> None:
        super().__init__(cfg)
        setattr(self, _MERGE_ATTR, MergeConfig() if merge is None else merge)
        for i, blk in enumerate(self.global_blocks):
            blk.__class__ = _merging_class(MergingBlockMixin, type(blk))
            setattr(blk, _LAYER_ATTR, i)

    @property
    def merge_config(self) -> MergeConfig | None:
        return getattr(self, _MERGE_ATTR)


_SUBCLASSES[(MergingAggregatorMixin, Aggregator)] = LiteAggregator


class LiteVGGT(VGGT):
    """VGGT with geometry-aware cached token merging in the aggregator's global attention.

    Same state dict as `VGGT` (it loads the official checkpoint strictly).

    Args:
        config: the architecture (VGGT-1B by default).
        merge: the merge configuration (the paper's method by default).
    """

    def __init__(self, config: VGGTConfig | None = None, merge: MergeConfig | None = None) -> None:
        super().__init__(config)
        patch(self, MergeConfig() if merge is None else merge)

    @property
    def merge_config(self) -> MergeConfig:
        return getattr(self.aggregator, _MERGE_ATTR)

    @merge_config.setter
    def merge_config(self, merge: MergeConfig) -> None:
        set_merge_config(self, merge)

    @property
    def last_merge_stats(self) -> ForwardStats | None:
        return getattr(self.aggregator, "last_merge_stats", None)

    @classmethod
    def from_vggt(
        cls,
        source: "VGGT | torch.nn.Module | str | os.PathLike | Mapping[str, Tensor]",
        merge: MergeConfig | None = None,
        config: VGGTConfig | str | None = None,
        strict: bool = True,
        device: str | torch.device | None = None,
        fp8: str | None = "off",
    ) -> "LiteVGGT":
        """Build a LiteVGGT (a thin call into `litevggt.load`).

        Args:
            source: a `VGGT` or any VGGT-structured module, upstream's included (its tensors
                are shared, not copied; the source is left unpatched), a checkpoint path / folder /
                Hugging Face repo id, or a state dict.
            merge: the merge configuration (the paper's method by default).
            config: the architecture for a checkpoint of a non-default model (or a foreign module
                that matches no preset).
            device: move the model there.
            fp8: ``"off"`` (default) or an FP8 backend (``"auto" | "te" | "torch" | "emulate"``);
                only the aggregator is quantized. Never on implicitly.
        """
        model = load(
            source, merge=MergeConfig() if merge is None else merge, config=config, strict=strict, device=device, fp8=fp8
        )
        assert isinstance(model, LiteVGGT)  # load builds the class its merge argument selects
        return model


Source = "VGGT | nn.Module | str | os.PathLike | Mapping[str, Tensor]"


def load(
    source: Any,
    *,
    merge: MergeConfig | None = None,
    config: VGGTConfig | str | None = None,
    fp8: str | None = "off",
    device: str | torch.device | None = None,
    strict: bool = True,
    map_location: str | torch.device = "cpu",
    seed: int | None = None,
) -> nn.Module:
    """Build a VGGT (``merge=None``) or a LiteVGGT (a `MergeConfig`) from `source`: the one builder
    behind ``VGGT.from_pretrained``, ``LiteVGGT.from_vggt``, the command line, ``eval`` and ``bench``.

    Args:
        source: a checkpoint (``.pt``/``.pth``/``.bin`` read with ``weights_only=True``,
            ``.safetensors``, a hub-style folder, a Hugging Face repo id, a state dict, or the name of a
            checkpoint shipped with the package: ``"micro"``, ``"micro-lite"``), or a model:
            our `VGGT` or any VGGT-structured module (upstream's classes included), whose
            tensors are shared, not copied (the source module itself is left unpatched).
        merge: None for vanilla VGGT; a MergeConfig for LiteVGGT (``MergeConfig()`` is the paper's).
        config: the architecture (a VGGTConfig or a preset name); default VGGT-1B for checkpoints,
            the source's own for our VGGT, the matching preset for a foreign module.
            With ``source=None`` (random weights, for tests and benchmarks) it is required.
        fp8: ``"off"`` (default) | ``"auto"`` | ``"te"`` | ``"torch"`` | ``"emulate"``: quantise the
            aggregator's linear layers (`litevggt.quant.apply_fp8`). None means "off".
        device: move the model there (after loading, before FP8).
        strict: refuse missing or unexpected checkpoint keys (default).
        map_location: where checkpoint tensors are read to.
        seed: with ``source=None``, the seed of the random initialisation (default 0; the caller's RNG
            state is left as it was).
    """

    if merge is not None and not isinstance(merge, MergeConfig):
        raise TypeError(f"merge must be a MergeConfig or None; got {type(merge).__name__}")
    if not isinstance(strict, bool):  # "no" is truthy: not taken for True
        raise TypeError(f"strict must be True or False; got {type(strict).__name__} {strict!r}")
    from .weights import is_shipped, shipped_config

    arch: VGGTConfig | None = VGGTConfig.preset(config) if isinstance(config, str) else config
    if arch is None and is_shipped(source):  # "micro", "micro-lite": their own architecture
        arch = shipped_config(source)
    if arch is None and source is not None and not isinstance(source, (nn.Module, Mapping)):
        from .checkpoint import config_beside, config_from_json

        beside = config_beside(source)  # a hub-style config.json, or NAME.json beside NAME.safetensors
        arch = config_from_json(beside) if beside is not None else None
        if arch is not None:
            logger.info("architecture from %s", beside)
    cls = VGGT if merge is None else LiteVGGT
    kwargs = {} if merge is None else {"merge": merge}
    if seed is not None and source is not None:
        raise ValueError("seed applies to random weights only (source=None); a checkpoint or model has its own")
    model: nn.Module
    if source is None:
        if not isinstance(arch, VGGTConfig):
            raise ValueError("source=None builds random weights and needs config= (a VGGTConfig or preset name)")
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(0 if seed is None else seed)
            model = cls(arch, **kwargs)
    elif isinstance(source, nn.Module):
        model = _from_module(cls, source, arch, kwargs)
    else:
        from .checkpoint import check_checkpoint, load_into, read_checkpoint

        # read and check first (keys, shapes, finiteness, against the architecture on the meta device): a
        # missing, unreadable or mismatched checkpoint is reported before a (possibly 1B) model is built
        raw = read_checkpoint(source, map_location=map_location)
        with torch.device("meta"):
            check_checkpoint(cls(arch, **kwargs), raw, strict=strict)
        model = cls(arch, **kwargs)
        load_into(model, raw, strict=strict, map_location=map_location)
    return _finish(model, device, fp8)


def _from_module(cls: type, source: nn.Module, config: VGGTConfig | None, kwargs: dict) -> nn.Module:
    from .checkpoint import check_compatible

    if isinstance(source, VGGTModel):
        if config is not None and config != source.config:
            raise ValueError("config differs from the given model's config; omit it when passing a VGGT")
        config = source.config
    else:
        _find_aggregators(source)  # a clear error for a module without a VGGT aggregator
        config = config or _matching_preset(source)
    with torch.device("meta"):
        model = cls(config, **kwargs)
    check_compatible(model, source.state_dict(), strict=True)
    _share_tensors(model, source)
    model.train(source.training)
    return model


def _matching_preset(source: nn.Module) -> VGGTConfig:
    """The preset whose keys and shapes equal the foreign module's state dict (heads as present)."""
    from .checkpoint import HEAD_FLAGS

    sd = source.state_dict()
    heads = {k.split(".")[0] for k in sd}
    for name in ("vggt-1b", "tiny"):
        cfg = VGGTConfig.preset(name).replace(**{flag: h in heads for h, flag in HEAD_FLAGS.items()})
        with torch.device("meta"):
            own = VGGTModel(cfg).state_dict()
        if own.keys() == sd.keys() and all(own[k].shape == sd[k].shape for k in own):
            return cfg
    raise ValueError(
        f"{type(source).__name__} has a VGGT structure but matches neither the vggt-1b nor the tiny "
        "preset; pass config=VGGTConfig.from_upstream(its constructor arguments)"
    )


def _share_tensors(dst: nn.Module, src: nn.Module) -> None:
    """Point every parameter and buffer of `dst` at the tensor of `src` with the same state-dict key."""
    src_sd = src.state_dict(keep_vars=True)
    src_buffers = dict(src.named_buffers())  # non-persistent ones too (image normalisation constants)
    for prefix, mod in dst.named_modules():
        base = f"{prefix}." if prefix else ""
        for key in list(mod._parameters):
            if mod._parameters[key] is not None:
                mod._parameters[key] = src_sd[base + key]
        for key in list(mod._buffers):
            if mod._buffers[key] is None:
                continue
            if base + key in src_sd:
                mod._buffers[key] = src_sd[base + key]
            elif base + key in src_buffers:
                mod._buffers[key] = src_buffers[base + key]
            elif mod._buffers[key].device.type == "meta":
                raise ValueError(f"the source model has no buffer {base + key!r}; cannot share its tensors")


def _finish(model: nn.Module, device: str | torch.device | None, fp8: str | None) -> nn.Module:
    """Move to `device`, then FP8 when asked for explicitly."""
    if device is not None:
        model = model.to(available_device(device))
    fp8 = "off" if fp8 is None else fp8
    if fp8 != "off":
        from .quant import apply_fp8

        apply_fp8(model, fp8)
    return model

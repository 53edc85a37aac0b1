"""One way to get a model: weights, then merging, then FP8, then the device (timm's create_model idea).

The model classes know nothing of quantisation or devices; :func:`load` composes them.
``VGGT.from_pretrained`` and ``LiteVGGT.from_vggt`` are thin calls into it. FP8 is never switched
on implicitly: ``fp8="off"`` is the default everywhere.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from .config import VGGTConfig
from .merge import MergeConfig

Source = "VGGT | nn.Module | str | os.PathLike | Mapping[str, Tensor]"


def load(source: Any, *, merge: MergeConfig | None = None, config: VGGTConfig | str | None = None,
         fp8: str | None = "off", device: str | torch.device | None = None, strict: bool = True,
         map_location: str | torch.device = "cpu") -> nn.Module:
    """Build a VGGT (``merge=None``) or a LiteVGGT (a :class:`MergeConfig`) from `source`.

    Args:
        source: a checkpoint (``.pt``/``.pth``/``.bin`` read with ``weights_only=True``,
            ``.safetensors``, a hub-style folder, a Hugging Face repo id, a state dict, or the name of a
            checkpoint shipped with the package: ``"micro"``, ``"micro-lite"``), or a model:
            our :class:`VGGT` or any VGGT-structured module (upstream's classes included), whose
            tensors are shared, not copied (the source module itself is left unpatched).
        merge: None for vanilla VGGT; a MergeConfig for LiteVGGT (``MergeConfig()`` is the paper's).
        config: the architecture (a VGGTConfig or a preset name); default VGGT-1B for checkpoints,
            the source's own for our VGGT, the matching preset for a foreign module.
        fp8: ``"off"`` (default) | ``"auto"`` | ``"te"`` | ``"torch"`` | ``"emulate"``: quantise the
            aggregator's linear layers (:func:`litevggt.quant.apply_fp8`). None means "off".
        device: move the model there (after loading, before FP8).
        strict: refuse missing or unexpected checkpoint keys (default).
        map_location: where checkpoint tensors are read to.
    """
    from .lite import LiteVGGT
    from .models.vggt import VGGT

    if merge is not None and not isinstance(merge, MergeConfig):
        raise TypeError(f"merge must be a MergeConfig or None; got {type(merge).__name__}")
    from .weights import is_shipped, shipped_config

    arch: VGGTConfig | None = VGGTConfig.preset(config) if isinstance(config, str) else config
    if arch is None and is_shipped(source):  # "micro", "micro-lite": their own architecture
        arch = shipped_config(source)
    cls = VGGT if merge is None else LiteVGGT
    kwargs = {} if merge is None else {"merge": merge}
    if isinstance(source, nn.Module):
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
    from .merge.patch import _find_aggregators
    from .models.vggt import VGGT

    if isinstance(source, VGGT):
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
    from .models.vggt import VGGT

    sd = source.state_dict()
    heads = {k.split(".")[0] for k in sd}
    for name in ("vggt-1b", "tiny"):
        cfg = VGGTConfig.preset(name).replace(**{flag: h in heads for h, flag in HEAD_FLAGS.items()})
        with torch.device("meta"):
            own = VGGT(cfg).state_dict()
        if own.keys() == sd.keys() and all(own[k].shape == sd[k].shape for k in own):
            return cfg
    raise ValueError(f"{type(source).__name__} has a VGGT structure but matches neither the vggt-1b nor the tiny "
                     "preset; pass config=VGGTConfig.from_upstream(its constructor arguments)")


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
        model = model.to(device)
    fp8 = "off" if fp8 is None else fp8
    if fp8 != "off":
        from .quant import apply_fp8

        apply_fp8(model, fp8)
    return model

"""FP8 inference for the aggregator, behind one switch: ``fp8 = "auto" | "te" | "torch" | "emulate" | "off"``.

Scope (as in the paper): only the aggregator, DINOv2 encoder included. Every ``nn.Linear`` of the
blocks' attention (``attn.qkv``, ``attn.proj``) and MLP (``mlp.fc1``, ``mlp.fc2``) in
``aggregator.patch_embed.blocks``, ``aggregator.frame_blocks`` and ``aggregator.global_blocks``
is replaced; the heads (camera trunk included), norms, patch embedding and tokens are untouched.

Backends (one recipe for all, `FP8Recipe`; by default E4M3 with per-tensor *current* scaling):

* ``"te"``: Transformer Engine ``te.Linear`` (optionally ``te.LayerNormMLP``) under ``fp8_autocast``
  (CUDA, compute capability >= 8.9, ``pip install 'litevggt[fp8]'``); see `.te`.
* ``"torch"``: ``torch._scaled_mm`` FP8 GEMMs (CUDA, compute capability >= 8.9); see `.torch_fp8`.
* ``"emulate"``: E4M3 rounding of inputs and weights, matmul in the original precision; any device.
* ``"off"``: nothing (removes an earlier FP8 patch).
* ``"auto"``: te, else torch, else off on CUDA; off on any other device (logged).

Scaling. By default every backend uses current scaling (TE's ``Float8CurrentScaling``): each
tensor's scale is ``448 / amax`` of that tensor, computed on every call, so inference is
deterministic: the same images give the same outputs bit for bit whatever ran before, and the
emulate backend casts to the same FP8 operands as the torch and te backends (same amax, same
float32 scale, same round-to-nearest-even cast); only their GEMMs' accumulation differs. Delayed
scaling (TE's ``DelayedScaling``: an amax history of 80 forwards, "max", as in the paper) stays
available for training: ``apply_fp8(model, backend, FP8Recipe(scaling="delayed"))``; its outputs
then depend on the calls before (the history), and TE's first call quantizes with scale 1.

The emulate and torch backends keep the state-dict keys (the new modules own the original
``weight``/``bias`` Parameters; delayed scaling's amax histories are non-persistent buffers), so
checkpoints load strictly before and after. The TE backend adds TE's ``_extra_state`` entries
(and renames the MLP keys when fusing). Apply FP8 after loading the weights.

`apply_fp8` is idempotent (it first removes an earlier patch) and `remove_fp8` restores the
original modules, holding the same Parameters (emulate, torch) or the TE values copied back (te).
"""

from __future__ import annotations

import logging
from typing import Iterable, Iterator

import torch
from torch import nn

from . import te as te_backend
from . import torch_fp8
from .base import ORIGINAL_ATTR, FP8LinearBase
from .emulate import EmulatedFP8Linear
from .recipe import CurrentScaling, FP8Recipe, ScalingState, amax_of, cast_to_fp8, current_scale, fake_quantize
from .torch_fp8 import ScaledMMFP8Linear

logger = logging.getLogger(__name__)

BACKENDS = ("te", "torch", "emulate", "off")
FP8_CHOICES = ("auto",) + BACKENDS
DEFAULT_LAYERS = ("attn.qkv", "attn.proj", "mlp.fc1", "mlp.fc2")
BLOCK_GROUPS = ("patch_embed.blocks", "frame_blocks", "global_blocks")
_STATE = "_litevggt_fp8"
_HOOKS = "_litevggt_fp8_hooks"

__all__ = [
    "FP8Recipe", "CurrentScaling", "ScalingState", "EmulatedFP8Linear", "ScaledMMFP8Linear", "FP8LinearBase",
    "apply_fp8", "remove_fp8", "fp8_backend", "available_backends", "resolve_backend", "target_layers",
    "find_aggregator", "amax_of", "cast_to_fp8", "current_scale", "fake_quantize", "BACKENDS", "FP8_CHOICES",
    "DEFAULT_LAYERS",
]


# ----------------------------------------------------------------------------------- backends
def available_backends(device: torch.device | str) -> dict[str, str | None]:
    """For each backend: None if it can run on `device`, else the reason it cannot."""
    device = torch.device(device)
    return {"te": te_backend.unavailable_reason(device), "torch": torch_fp8.unavailable_reason(device),
            "emulate": None, "off": None}


def resolve_backend(fp8: str, device: torch.device | str) -> str:
    """The backend `fp8` means on `device`; raises if an explicitly requested backend cannot run.

    Raises:
        ValueError: `fp8` is not a known choice, or ``"torch"`` / ``"te"`` on a device without FP8
            support (no CUDA, or compute capability < 8.9).
        ImportError: ``"te"`` without Transformer Engine (``pip install 'litevggt[fp8]'``).
    """
    if not isinstance(fp8, str) or fp8 not in FP8_CHOICES:
        raise ValueError(f"fp8 must be one of {', '.join(repr(c) for c in FP8_CHOICES)}; got {fp8!r}")
    device = torch.device(device)
    if fp8 in ("emulate", "off"):
        return fp8
    if fp8 == "auto":
        if device.type != "cuda":
            logger.info("fp8='auto' on %s: FP8 needs a CUDA GPU with compute capability >= 8.9, so FP8 is off "
                        "(fp8='emulate' simulates its rounding on any device)", device.type)
            return "off"
        reasons = available_backends(device)
        for b in ("te", "torch"):
            if reasons[b] is None:
                return b
        logger.info("fp8='auto': no FP8 backend on %s (te: %s; torch: %s), so FP8 is off",
                    device, reasons["te"], reasons["torch"])
        return "off"
    if fp8 == "torch":
        reason = torch_fp8.unavailable_reason(device)
        if reason is not None:
            raise ValueError(f"fp8='torch' cannot run on {device}: {reason}. Use fp8='emulate' to simulate FP8 "
                             "rounding, or fp8='off'")
        return "torch"
    # "te"
    if not te_backend.is_installed():
        raise ImportError(f"fp8='te' needs NVIDIA Transformer Engine, which is not installed: "
                          f"{te_backend.INSTALL_HINT} (on a machine with CUDA); or use fp8='torch' / 'emulate'")
    reason = te_backend.device_reason(device)
    if reason is not None:
        raise ValueError(f"fp8='te' cannot run on {device}: {reason}. Use fp8='emulate' or fp8='off'")
    te, _ = te_backend.import_te()  # ImportError with the hint if TE is broken
    reason = te_backend.support_reason(te)
    if reason is not None:
        raise ValueError(f"fp8='te' cannot run on {device}: {reason}")
    return "te"


# ----------------------------------------------------------------------------------- scope
def find_aggregator(model: nn.Module) -> nn.Module:
    """``model.aggregator`` (a VGGT / LiteVGGT) or `model` itself (an aggregator), found by structure."""
    for cand in (getattr(model, "aggregator", None), model):
        if isinstance(cand, nn.Module) and isinstance(getattr(cand, "frame_blocks", None), nn.ModuleList) \
                and isinstance(getattr(cand, "global_blocks", None), nn.ModuleList):
            return cand
    raise ValueError(f"{type(model).__name__} has no VGGT aggregator (a module with frame_blocks and "
                     "global_blocks, at .aggregator or the model itself)")


def _blocks(agg: nn.Module) -> Iterator[tuple[str, nn.Module]]:
    """(name relative to the aggregator, block) for every block in scope."""
    for group in BLOCK_GROUPS:
        try:
            blocks = agg.get_submodule(group)
        except AttributeError:
            continue
        for i, blk in enumerate(blocks):
            yield f"{group}.{i}", blk


def _check_layers(layers: Iterable[str]) -> tuple[str, ...]:
    layers = tuple(layers) if not isinstance(layers, str) else (layers,)
    bad = [p for p in layers if p not in DEFAULT_LAYERS]
    if bad or not layers:
        raise ValueError(f"layers must be a non-empty subset of {DEFAULT_LAYERS}; got {layers!r}")
    return layers


def target_layers(model: nn.Module, layers: Iterable[str] = DEFAULT_LAYERS) -> list[str]:
    """Full names (from `model`) of the nn.Linear modules FP8 would replace."""
    layers = _check_layers(layers)
    agg = find_aggregator(model)
    prefix = "" if agg is model else next(n for n, m in model.named_modules() if m is agg) + "."
    out = []
    for bname, blk in _blocks(agg):
        for path in layers:
            try:
                m = blk.get_submodule(path)
            except AttributeError:
                continue
            if isinstance(m, nn.Linear):
                out.append(f"{prefix}{bname}.{path}")
    return out


def _device(agg: nn.Module) -> torch.device:
    p = next(agg.parameters(), None)
    return p.device if p is not None else torch.device("cpu")


# ----------------------------------------------------------------------------------- apply / remove
def apply_fp8(model: nn.Module, fp8: str = "auto", recipe: FP8Recipe | None = None, *,
              layers: Iterable[str] = DEFAULT_LAYERS, fuse_layernorm_mlp: bool = False) -> str:
    """Quantize the aggregator's Linear layers in place; returns the backend used ("off" for none).

    Args:
        model: a VGGT / LiteVGGT (or an aggregator), with its weights already loaded.
        fp8: "auto" | "te" | "torch" | "emulate" | "off" (see `resolve_backend`).
        recipe: the FP8 recipe, the same for every backend. ``FP8Recipe()`` (the default): E4M3 with
            current scaling, deterministic. ``FP8Recipe(scaling="delayed")``: TE's delayed scaling
            (amax history 80, "max"), for training; outputs then depend on earlier calls.
        layers: which Linear layers of each block (all four by default; the official LiteVGGT fork
            keeps ``attn.proj`` in high precision, ``layers=("attn.qkv", "mlp.fc1", "mlp.fc2")``).
        fuse_layernorm_mlp: te only: norm2 + MLP as one te.LayerNormMLP where the GELU is tanh.
    """
    recipe = FP8Recipe() if recipe is None else recipe
    if not isinstance(recipe, FP8Recipe):
        raise TypeError(f"recipe must be an FP8Recipe; got {type(recipe).__name__}")
    layers = _check_layers(layers)
    agg = find_aggregator(model)
    backend = resolve_backend(fp8, _device(agg))
    te_recipe = te_backend.to_te_recipe(recipe) if backend == "te" else None  # may raise: model untouched
    remove_fp8(model)
    if backend == "off":
        logger.info("FP8: off (fp8=%r); the aggregator runs in its original precision", fp8)
        return "off"
    done, skipped, fused, warned = 0, [], 0, False
    for bname, blk in _blocks(agg):
        todo = list(layers)
        if backend == "te" and fuse_layernorm_mlp and {"mlp.fc1", "mlp.fc2"} <= set(todo):
            why = te_backend.fusable(getattr(blk, "norm2", None), getattr(blk, "mlp", None))
            if why is None:
                blk.mlp = te_backend.make_layernorm_mlp(blk.norm2, blk.mlp, "norm2")
                blk.norm2 = nn.Identity()
                todo = [p for p in todo if not p.startswith("mlp.")]
                fused += 1
            elif not warned:
                logger.warning("FP8 te: %s.norm2 + mlp (and maybe others) not fused into te.LayerNormMLP: %s",
                               bname, why)
                warned = True
        for path in todo:
            parent_path, attr = path.rsplit(".", 1)
            try:
                parent = blk.get_submodule(parent_path)
            except AttributeError:
                continue
            m = getattr(parent, attr, None)
            if not isinstance(m, nn.Linear):
                continue
            why = torch_fp8.layer_unsupported(m) if backend in ("te", "torch") else None
            if why is not None:
                skipped.append(f"{bname}.{path} ({why})")
                continue
            if backend == "emulate":
                new: nn.Module = EmulatedFP8Linear(m, recipe)
            elif backend == "torch":
                new = ScaledMMFP8Linear(m, recipe)
            else:
                new = te_backend.make_linear(m)
            setattr(parent, attr, new)
            done += 1
    if backend == "te":
        agg.__dict__[_HOOKS] = te_backend.add_autocast(agg, te_recipe)
    agg.__dict__[_STATE] = backend
    logger.info("FP8 backend %r: %d Linear layers%s of the aggregator quantized (%s); heads untouched",
                backend, done, f" and {fused} LayerNormMLP" if fused else "", recipe.describe())
    if skipped:
        logger.warning("FP8 %s: %d layers kept in high precision: %s", backend, len(skipped),
                       ", ".join(skipped[:6]) + (" ..." if len(skipped) > 6 else ""))
    return backend


def remove_fp8(model: nn.Module) -> nn.Module:
    """Undo `apply_fp8` in place (no-op if FP8 was never applied)."""
    agg = find_aggregator(model)
    for h in agg.__dict__.pop(_HOOKS, []):
        h.remove()
    replaced = [(n, m) for n, m in agg.named_modules()
                if ORIGINAL_ATTR in m.__dict__ and callable(getattr(m, "restore_into", None))]
    for name, m in replaced:
        parent_name, _, attr = name.rpartition(".")
        m.restore_into(agg.get_submodule(parent_name) if parent_name else agg, attr)
    agg.__dict__.pop(_STATE, None)
    agg.__dict__.pop(te_backend.CTX_ATTR, None)
    return model


def fp8_backend(model: nn.Module) -> str:
    """The FP8 backend applied to `model` ("off" if none)."""
    return find_aggregator(model).__dict__.get(_STATE, "off")

"""``fp8="te"``: NVIDIA Transformer Engine modules under ``fp8_autocast``, as the paper runs LiteVGGT.

Transformer Engine is imported lazily, only inside these functions. What `apply` changes:

* every targeted ``nn.Linear`` becomes a ``te.Linear`` with the same weight and bias (copied in,
  same names ``weight`` / ``bias``; TE adds an ``_extra_state`` entry per module);
* with ``fuse_layernorm_mlp=True``, ``norm2`` + ``mlp`` of a block become one ``te.LayerNormMLP``
  at ``mlp`` (``norm2`` turns into an Identity), as the paper describes, but only where the MLP's
  GELU is the tanh approximation (TE's "gelu" is tanh; with an exact-erf GELU the block keeps
  ``te.Linear`` layers so that FP8 is the only numerical change);
* the aggregator runs under TE's ``fp8_autocast`` with the recipe's TE counterpart (`to_te_recipe`):
  ``Float8CurrentScaling(fp8_format=E4M3)`` by default (per-tensor scales from the tensor being cast,
  so the outputs depend on the inputs alone), or with ``FP8Recipe(scaling="delayed")``
  ``DelayedScaling(E4M3, amax history 80, "max")`` (TE's own first-call behaviour: scale 1 until an
  amax has been recorded). The autocast is entered by a forward pre-hook and left by an always-called
  forward hook, so it composes with token merging (which swaps the aggregator's class) and adds no state.

TE's FP8 GEMM needs a row count divisible by 8 (``B*S*P`` rarely is: P = 1 + 4 + h*w). The TE
modules here pad the flattened rows to a multiple of 16 by repeating the last row, which leaves
every amax unchanged (padding with zeros would not, after a LayerNorm), and drop the padding after.

The original modules are kept on the meta device (no memory) and rebuilt by `restore`.
"""

from __future__ import annotations

import functools
import importlib.metadata
import importlib.util
import logging
from typing import Any

import torch
from torch import Tensor, nn

from .base import ORIGINAL_ATTR, cuda_fp8_reason
from .recipe import FP8Recipe

logger = logging.getLogger(__name__)

INSTALL_HINT = "pip install 'litevggt[fp8]'"
CTX_ATTR = "_litevggt_fp8_te_ctx"
_NORM_ATTR = "_litevggt_fp8_norm_attr"


def import_te() -> tuple[Any, Any]:
    """(transformer_engine.pytorch, transformer_engine.common.recipe), or an ImportError with the hint."""
    try:
        import transformer_engine.pytorch as te
        from transformer_engine.common import recipe as te_recipe
    except Exception as e:  # ImportError, or OSError / RuntimeError from a broken CUDA install
        raise ImportError(f"fp8='te' needs NVIDIA Transformer Engine, which could not be imported "
                          f"({type(e).__name__}: {e}): {INSTALL_HINT} (on a machine with CUDA), "
                          "or use fp8='torch' / 'emulate'") from e
    return te, te_recipe


def is_installed() -> bool:
    return importlib.util.find_spec("transformer_engine") is not None


def device_reason(device: torch.device | str) -> str | None:
    """Why `device` cannot run TE FP8 (not a CUDA device, no CUDA, compute capability < 8.9), or None."""
    return cuda_fp8_reason(device, "Transformer Engine FP8 GEMMs")


def support_reason(te: Any) -> str | None:
    """TE's own verdict on FP8 support, where this TE version can tell."""
    check = _fp8_support_check(te)
    if check is not None and not check[0]:
        return f"Transformer Engine reports no FP8 support: {check[1]}"
    return None


def unavailable_reason(device: torch.device | str) -> str | None:
    """None when ``fp8="te"`` can run on `device`, else why not (imports TE only if it is installed)."""
    if not is_installed():
        return f"transformer_engine is not installed: {INSTALL_HINT}"
    reason = device_reason(device)
    if reason is not None:
        return reason
    try:
        te, _ = import_te()
    except ImportError as e:
        return str(e)
    return support_reason(te)


def _fp8_support_check(te: Any) -> tuple[bool, str] | None:
    """TE's own FP8 check where this TE version has one (its location moved between versions)."""
    fn = getattr(te, "is_fp8_available", None)
    if callable(fn):
        try:
            out = fn(return_reason=True)
            return (bool(out[0]), str(out[1])) if isinstance(out, tuple) else (bool(out), "")
        except TypeError:
            return bool(fn()), ""
    try:
        from transformer_engine.pytorch.fp8 import check_fp8_support
        ok, reason = check_fp8_support()
        return bool(ok), str(reason)
    except Exception:
        return None


def to_te_recipe(recipe: FP8Recipe) -> Any:
    """`FP8Recipe` -> TE's recipe: ``Float8CurrentScaling(fp8_format=Format.E4M3)`` (current scaling), or
    ``DelayedScaling(fp8_format=Format.E4M3, amax_history_len=80, amax_compute_algo="max", margin=0)``.

    TE's current scaling follows ``NVTE_FP8_CURRENT_SCALING_POWER_2_SCALES``: leave it unset (or 0), or
    TE rounds its scales down to powers of two and no longer matches the emulate and torch backends.

    Raises:
        ImportError: current scaling with a Transformer Engine that has no ``Float8CurrentScaling``
            (it came with the 2.x series; older ones have delayed scaling only).
    """
    _, te_recipe = import_te()
    fmt = getattr(te_recipe.Format, recipe.format)
    if recipe.scaling == "delayed":
        return te_recipe.DelayedScaling(margin=recipe.margin, fp8_format=fmt, amax_history_len=recipe.amax_history_len,
                                        amax_compute_algo=recipe.amax_compute_algo)
    current = getattr(te_recipe, "Float8CurrentScaling", None)
    if current is None:
        raise ImportError(f"FP8Recipe(scaling='current') with fp8='te' needs Transformer Engine's Float8CurrentScaling "
                          f"recipe (TE 2.x); transformer_engine {_te_version()} has only delayed scaling: "
                          f"pip install -U 'litevggt[fp8]', or pass recipe=FP8Recipe(scaling='delayed') (outputs then "
                          "depend on earlier calls), or use fp8='torch'")
    return current(fp8_format=fmt)


def _te_version() -> str:
    try:
        return importlib.metadata.version("transformer_engine")
    except Exception:  # not installed as a distribution (a source tree on the path, a stub)
        return "(version unknown)"


def fp8_autocast(te: Any, te_recipe: Any) -> Any:
    """``te.fp8_autocast(enabled=True, fp8_recipe=...)``; ``te.autocast(recipe=...)`` where only that exists."""
    if hasattr(te, "fp8_autocast"):
        return te.fp8_autocast(enabled=True, fp8_recipe=te_recipe)
    return te.autocast(enabled=True, recipe=te_recipe)


# ------------------------------------------------------------------------------- TE module classes
def _pad_rows(x: Tensor, multiple: int = 16) -> tuple[Tensor, int]:
    """x [..., K] -> ([M + pad, K], M): rows padded with copies of the last row."""
    x2 = x.reshape(-1, x.shape[-1])  # [M, K]
    M = x2.shape[0]
    pad = (-M) % multiple
    if pad and M:
        x2 = torch.cat([x2, x2[-1:].expand(pad, -1)], dim=0)  # [M + pad, K]
    return x2, M


@functools.lru_cache(maxsize=None)
def _classes() -> tuple[type, type]:
    te, _ = import_te()

    class TELinear(te.Linear):  # type: ignore[misc, valid-type]
        """te.Linear taking [..., K] inputs with any row count (rows padded for the FP8 GEMM)."""

        def forward(self, x: Tensor, *args: Any, **kwargs: Any) -> Tensor:
            x2, M = _pad_rows(x)
            y = super().forward(x2, *args, **kwargs)  # [M + pad, N]
            return y[:M].reshape(*x.shape[:-1], y.shape[-1])

        def restore_into(self, parent: nn.Module, attr: str) -> None:
            setattr(parent, attr, _restore(self, {"weight": self.weight, "bias": _te_bias(self)}))

    class TELayerNormMLP(te.LayerNormMLP):  # type: ignore[misc, valid-type]
        """te.LayerNormMLP (LayerNorm + fc1 + tanh-GELU + fc2) with the same row padding."""

        def forward(self, x: Tensor, *args: Any, **kwargs: Any) -> Tensor:
            x2, M = _pad_rows(x)
            y = super().forward(x2, *args, **kwargs)
            return y[:M].reshape(*x.shape[:-1], y.shape[-1])

        def restore_into(self, parent: nn.Module, attr: str) -> None:
            norm, mlp = restore_layernorm_mlp(self)
            setattr(parent, attr, mlp)
            setattr(parent, self.__dict__[_NORM_ATTR], norm)

    return TELinear, TELayerNormMLP


def _te_bias(m: nn.Module) -> Tensor | None:
    b = getattr(m, "bias", None)
    return b if isinstance(b, Tensor) and b.numel() else None


def _restore(te_mod: nn.Module, values: dict[str, Tensor | None]) -> nn.Module:
    """Materialise the original (meta) module again and copy `values` (name in the original -> tensor) in."""
    orig: nn.Module = te_mod.__dict__[ORIGINAL_ATTR]
    ref = next(v for v in values.values() if v is not None)
    orig.to_empty(device=ref.device)
    with torch.no_grad():
        for name, v in values.items():
            if v is not None:
                orig.get_parameter(name).copy_(v.detach())
    return orig


def _to_meta(m: nn.Module) -> nn.Module:
    """Keep the structure of a replaced module without its memory.

    Its Parameters are replaced by new meta Parameters (never changed in place: they may be shared,
    e.g. by ``LiteVGGT.from_vggt``), so the old values are freed once nothing else holds them.
    """
    for mod in m.modules():
        for name, p in list(mod.named_parameters(recurse=False)):
            setattr(mod, name, nn.Parameter(torch.empty_like(p, device="meta"), requires_grad=p.requires_grad))
    return m


def make_linear(linear: nn.Linear) -> nn.Module:
    """A TE Linear with `linear`'s weight and bias (copied); `linear` is moved to meta and kept for restore."""
    TELinear, _ = _classes()
    w = linear.weight
    has_bias = linear.bias is not None
    m = TELinear(linear.in_features, linear.out_features, bias=has_bias, params_dtype=w.dtype, device=w.device)
    with torch.no_grad():
        m.weight.copy_(w)
        if has_bias:
            m.bias.copy_(linear.bias)
    m.weight.requires_grad_(w.requires_grad)
    m.__dict__[ORIGINAL_ATTR] = _to_meta(linear)
    return m


def fusable(norm: nn.Module, mlp: nn.Module) -> str | None:
    """None if ``norm2`` + ``mlp`` map onto te.LayerNormMLP without changing the math, else why not."""
    if not isinstance(norm, nn.LayerNorm) or not norm.elementwise_affine or norm.bias is None:
        return "norm2 is not an affine nn.LayerNorm"
    fc1, act, fc2 = (getattr(mlp, n, None) for n in ("fc1", "act", "fc2"))
    if not (isinstance(fc1, nn.Linear) and isinstance(fc2, nn.Linear)):
        return "mlp.fc1 / mlp.fc2 are not nn.Linear"
    if not isinstance(act, nn.GELU) or act.approximate != "tanh":
        return "the MLP uses the exact (erf) GELU; TE's LayerNormMLP 'gelu' is the tanh approximation"
    return None


def make_layernorm_mlp(norm: nn.LayerNorm, mlp: nn.Module, norm_attr: str = "norm2") -> nn.Module:
    """One TE LayerNormMLP holding ``norm2``'s and ``mlp.fc1/fc2``'s values (copied); the block's
    `norm_attr` must then become an Identity (done by the caller), and `restore_into` puts it back."""
    _, TELayerNormMLP = _classes()
    fc1, fc2 = mlp.fc1, mlp.fc2
    w = fc1.weight
    m = TELayerNormMLP(fc1.in_features, fc1.out_features, eps=norm.eps, bias=True, activation="gelu",
                       params_dtype=w.dtype, device=w.device)
    pairs = {"layer_norm_weight": norm.weight, "layer_norm_bias": norm.bias, "fc1_weight": fc1.weight,
             "fc1_bias": fc1.bias, "fc2_weight": fc2.weight, "fc2_bias": fc2.bias}
    with torch.no_grad():
        for name, v in pairs.items():
            getattr(m, name).copy_(v)
    m.__dict__[ORIGINAL_ATTR] = (_to_meta(norm), _to_meta(mlp))
    m.__dict__[_NORM_ATTR] = norm_attr
    return m


def restore_layernorm_mlp(m: nn.Module) -> tuple[nn.Module, nn.Module]:
    """(norm2, mlp) rebuilt from a fused module made by `make_layernorm_mlp`."""
    norm, mlp = m.__dict__[ORIGINAL_ATTR]
    dev = m.fc1_weight.device
    norm.to_empty(device=dev)
    mlp.to_empty(device=dev)
    with torch.no_grad():
        norm.weight.copy_(m.layer_norm_weight)
        norm.bias.copy_(m.layer_norm_bias)
        mlp.fc1.weight.copy_(m.fc1_weight)
        mlp.fc1.bias.copy_(m.fc1_bias)
        mlp.fc2.weight.copy_(m.fc2_weight)
        mlp.fc2.bias.copy_(m.fc2_bias)
    return norm, mlp


# ------------------------------------------------------------------------------- autocast hooks
def _enter(te_recipe: Any, module: nn.Module, args: Any) -> None:
    te, _ = import_te()
    ctx = fp8_autocast(te, te_recipe)
    ctx.__enter__()
    module.__dict__.setdefault(CTX_ATTR, []).append(ctx)


def _exit(module: nn.Module, args: Any, output: Any) -> None:
    stack = module.__dict__.get(CTX_ATTR)
    if stack:
        stack.pop().__exit__(None, None, None)


def add_autocast(agg: nn.Module, te_recipe: Any) -> list[Any]:
    """Run `agg`'s forward under TE fp8_autocast with `te_recipe` (from `to_te_recipe`); returns the hook handles."""
    pre = agg.register_forward_pre_hook(functools.partial(_enter, te_recipe))
    post = agg.register_forward_hook(_exit, always_call=True)
    return [pre, post]

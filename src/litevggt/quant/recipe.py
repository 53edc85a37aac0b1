"""The FP8 recipe shared by every backend, per-tensor current and delayed scaling, and the E4M3 cast.

`FP8Recipe` picks one of Transformer Engine's two per-tensor recipes; the TE backend converts it
(`litevggt.quant.te.to_te_recipe`), the emulate and torch backends keep one scaling object per
quantized tensor (the input activation and the weight of each Linear), made by `make_scaling`.

Cast, per tensor (all backends):

    q = cast_e4m3(clamp(x * scale, -fp8_max, fp8_max)),   x ~ q * (1 / scale)

**Current scaling** (``scaling="current"``, the default; TE's ``Float8CurrentScaling``): the scale
comes from the tensor being cast, on every call,

    scale = fp8_max / amax(x)       (float32; 1 if amax is 0, inf or NaN; float32 max if it overflows)

so the output depends on the input alone: the same images give the same result bit for bit,
whatever ran before. `CurrentScaling` holds no state. These are TE's rules for current scaling.

**Delayed scaling** (``scaling="delayed"``; TE's ``DelayedScaling``, meant for training): the scale
comes from an amax history of the last ``amax_history_len`` forwards, newest first,

    scale_t = fp8_max / amax_t / 2**margin,   amax_t = max(history)  ("max")  or  history[0]  ("most_recent")

so an output depends on what the module saw before. What `ScalingState` does at the edges (TE's
rules where TE has one):

* **first step**: TE starts from scale 1 and an all-zero history, so its first forward quantizes
  with scale 1 and only the *next* forward uses the measured amax. With scale 1, activations below
  2**-9 flush to zero and values above 448 saturate. `ScalingState` therefore records the first
  amax *before* quantizing the first tensor (one step of current scaling), and uses delayed scaling
  from the second call on (the TE backend keeps TE's own behaviour). See `ScalingState.scale_for`.
* **zero amax** (an all-zero tensor, or an all-zero history): the scale is kept (1 initially);
  the zero is recorded and cannot affect a "max" over the history.
* **inf / NaN amax**: ignored: the history is not rolled and the scale is kept, so one
  overflowing batch cannot poison the next 80 forwards (TE would record it and produce a zero or
  NaN scale). The tensor itself is still cast: NaN stays NaN, +-inf saturates to +-fp8_max.
* a scale that would overflow float32 (amax tiny but non-zero) is ignored as in TE.

Everything stays on the device as tensors (no host synchronisation per forward).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

# forward-pass format -> (torch dtype name, largest finite value). "HYBRID" is TE's E4M3-forward /
# E5M2-backward format; at inference it is E4M3.
_FORMATS = {"E4M3": ("float8_e4m3fn", 448.0), "HYBRID": ("float8_e4m3fn", 448.0)}
_ALGOS = ("max", "most_recent")
SCALINGS = ("current", "delayed")


@dataclass(frozen=True)
class FP8Recipe:
    """Per-tensor FP8 recipe (defaults: E4M3 with current scaling, as deterministic inference needs).

    Args:
        format: "E4M3" (the paper) or "HYBRID" (TE's E4M3 forward / E5M2 backward; E4M3 at inference).
        scaling: "current" (the scale from the tensor being cast, every call: outputs depend on the
            input alone) or "delayed" (the scale from an amax history of earlier calls: TE's training
            recipe, and what the paper ran; outputs then depend on what ran before).
        margin: delayed scaling only: the scale is divided by ``2**margin`` (headroom against growth
            between updates); must be 0 with current scaling, which has no such growth (and TE's
            ``Float8CurrentScaling`` no margin).
        amax_history_len: delayed scaling only: forwards remembered per tensor (80 in the paper).
        amax_compute_algo: delayed scaling only: "max" (over the history) or "most_recent".
    """

    format: str = "E4M3"
    scaling: str = "current"
    margin: int = 0
    amax_history_len: int = 80
    amax_compute_algo: str = "max"

    def __post_init__(self) -> None:
        if self.format not in _FORMATS:
            raise ValueError(f"FP8Recipe.format must be one of {sorted(_FORMATS)}; got {self.format!r}")
        if self.scaling not in SCALINGS:
            raise ValueError(f"FP8Recipe.scaling must be one of {SCALINGS}; got {self.scaling!r}")
        if not isinstance(self.margin, int) or isinstance(self.margin, bool) or self.margin < 0:
            raise ValueError(f"FP8Recipe.margin must be an int >= 0; got {self.margin!r}")
        if self.margin and self.scaling == "current":
            raise ValueError(f"FP8Recipe.margin applies to delayed scaling only (current scaling takes the scale "
                             f"from the tensor being cast); got margin={self.margin} with scaling='current'")
        if not isinstance(self.amax_history_len, int) or isinstance(self.amax_history_len, bool) \
                or self.amax_history_len < 1:
            raise ValueError(f"FP8Recipe.amax_history_len must be a positive int; got {self.amax_history_len!r}")
        if self.amax_compute_algo not in _ALGOS:
            raise ValueError(f"FP8Recipe.amax_compute_algo must be one of {_ALGOS}; got {self.amax_compute_algo!r}")

    @property
    def dtype(self) -> torch.dtype:
        """The torch dtype of the forward-pass FP8 tensors (float8_e4m3fn)."""
        return getattr(torch, _FORMATS[self.format][0])

    @property
    def fp8_max(self) -> float:
        """Largest finite value of the format (448 for E4M3)."""
        return _FORMATS[self.format][1]

    @property
    def unit_roundoff(self) -> float:
        """Relative rounding error bound of one cast in the normal range: 2**-(mantissa bits + 1) = 2**-4."""
        return torch.finfo(self.dtype).eps / 2

    def describe(self) -> str:
        """One line for logs: ``"E4M3, current scaling"`` or ``"E4M3, delayed scaling (amax history 80, max)"``."""
        if self.scaling == "current":
            return f"{self.format}, current scaling"
        margin = f", margin {self.margin}" if self.margin else ""
        history = f"amax history {self.amax_history_len}, {self.amax_compute_algo}{margin}"
        return f"{self.format}, delayed scaling ({history})"


def _fp8_max_over(amax: Tensor, recipe: FP8Recipe) -> Tensor:
    """fp8_max / amax as one correctly rounded float32 division, as TE computes it (``448 / t`` in torch
    is ``t.reciprocal() * 448``, two roundings, which differs in the last bit for about a quarter of amaxes)."""
    return torch.full_like(amax, recipe.fp8_max) / amax


def current_scale(amax: Tensor, recipe: FP8Recipe) -> Tensor:
    """Current scaling: ``fp8_max / amax`` as float32 [] (TE's rules: 1 for a zero / inf / NaN amax,
    float32 max where the quotient overflows)."""
    amax = amax.float()
    sf = _fp8_max_over(amax, recipe)
    sf = torch.where(torch.isinf(sf), torch.finfo(torch.float32).max, sf)
    return torch.where((amax > 0) & torch.isfinite(amax), sf, torch.ones_like(sf))


class CurrentScaling(nn.Module):
    """Current scaling of one tensor: the scale from its own amax on every call; no state, no buffers."""

    def __init__(self, recipe: FP8Recipe | None = None) -> None:
        super().__init__()
        self.recipe = recipe or FP8Recipe()

    def scale_for(self, amax: Tensor | float) -> Tensor:
        """The scale to quantize the current tensor with: `current_scale` of its amax (float32 [])."""
        return current_scale(torch.as_tensor(amax, dtype=torch.float32).reshape(()), self.recipe)

    def extra_repr(self) -> str:
        return f"format={self.recipe.format}, scaling=current"


class ScalingState(nn.Module):
    """Delayed scaling of one tensor: amax history and scale (non-persistent buffers: no state-dict keys).

    Always delayed, whatever ``recipe.scaling`` says (`make_scaling` picks the kind from the recipe).
    Buffers: ``amax_history`` float32 [amax_history_len], newest first, zero = "no entry";
    ``scale`` float32 [] (1 until a finite non-zero amax is seen). ``steps`` counts `update` calls.
    """

    def __init__(self, recipe: FP8Recipe | None = None, device: torch.device | str | None = None) -> None:
        super().__init__()
        self.recipe = recipe or FP8Recipe(scaling="delayed")
        self.register_buffer("amax_history", torch.zeros(self.recipe.amax_history_len, dtype=torch.float32,
                                                         device=device), persistent=False)
        self.register_buffer("scale", torch.ones((), dtype=torch.float32, device=device), persistent=False)
        self.steps = 0

    @torch.no_grad()
    def update(self, amax: Tensor | float) -> None:
        """Record one amax (roll the history) and recompute `scale` from the history."""
        hist, scale = self.amax_history, self.scale
        a = torch.as_tensor(amax, dtype=torch.float32, device=hist.device).reshape(())
        finite = torch.isfinite(a)
        rolled = torch.cat([a.reshape(1), hist[:-1].float()])  # [L], newest first
        new_hist = torch.where(finite, rolled, hist.float())  # inf/NaN: history unchanged
        hist.copy_(new_hist)
        ref = new_hist.max() if self.recipe.amax_compute_algo == "max" else new_hist[0]
        sf = _fp8_max_over(ref, self.recipe) / (2.0 ** self.recipe.margin)
        scale.copy_(torch.where((ref > 0) & torch.isfinite(sf), sf, scale.float()))
        self.steps += 1

    @torch.no_grad()
    def scale_for(self, amax: Tensor | float) -> Tensor:
        """The scale to quantize the current tensor with, then record its amax.

        Delayed scaling: the scale comes from the history *before* this amax, except on the very first
        call, which uses this amax itself (see the module docstring for why). Returns a float32 [] copy.
        """
        if self.steps == 0:
            self.update(amax)
            return self.scale.clone()
        s = self.scale.clone()
        self.update(amax)
        return s

    def reset(self) -> None:
        """Forget the history (the next call scales from its own amax again)."""
        self.amax_history.zero_()
        self.scale.fill_(1.0)
        self.steps = 0

    def extra_repr(self) -> str:
        return f"format={self.recipe.format}, scaling=delayed, history={self.recipe.amax_history_len}, " \
               f"algo={self.recipe.amax_compute_algo}, margin={self.recipe.margin}, steps={self.steps}"


def make_scaling(recipe: FP8Recipe, device: torch.device | str | None = None) -> CurrentScaling | ScalingState:
    """The per-tensor scaling object `recipe` asks for: `CurrentScaling` or (delayed) `ScalingState`."""
    return CurrentScaling(recipe) if recipe.scaling == "current" else ScalingState(recipe, device=device)


def amax_of(x: Tensor) -> Tensor:
    """max |x| as float32 [] (0 for an empty tensor), without autograd."""
    if x.numel() == 0:
        return torch.zeros((), dtype=torch.float32, device=x.device)
    return x.detach().abs().amax().float()


def cast_to_fp8(x: Tensor, scale: Tensor, recipe: FP8Recipe) -> Tensor:
    """clamp(x * scale, +-fp8_max) cast to the recipe's FP8 dtype (round to nearest even)."""
    m = recipe.fp8_max
    return (x.float() * scale).clamp(-m, m).to(recipe.dtype)


def fake_quantize(x: Tensor, scale: Tensor, recipe: FP8Recipe) -> Tensor:
    """Quantize to FP8 and back: ``cast_to_fp8(x) * (1/scale)`` in x's dtype.

    With autograd on x this is a straight-through estimator (identity gradient): casting gradients
    to FP8 without a scale would flush them to zero.
    """
    q = (cast_to_fp8(x, scale, recipe).float() * scale.reciprocal()).to(x.dtype)
    if x.requires_grad and torch.is_grad_enabled():
        return x + (q - x).detach()
    return q

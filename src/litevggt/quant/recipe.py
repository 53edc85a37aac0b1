"""The FP8 recipe shared by every backend, per-tensor delayed scaling, and the E4M3 cast.

`FP8Recipe` mirrors Transformer Engine's ``DelayedScaling`` (the paper: E4M3, amax history 80,
amax "max"); the TE backend converts it with `FP8Recipe.to_te`, the emulate and torch backends
keep one `ScalingState` per quantized tensor (the input activation and the weight of each Linear).

Scaling, per tensor (TE's delayed scaling):

    scale_t = fp8_max / amax_t / 2**margin,   amax_t = max(history)  ("max")  or  history[0]  ("most_recent")
    q = cast_e4m3(clamp(x * scale, -fp8_max, fp8_max)),   x ~ q * (1 / scale)

where the history holds the amax of the last ``amax_history_len`` forwards, newest first.
What `ScalingState` does at the edges (TE's rules where TE has one):

* **first step**: TE starts from scale 1 and an all-zero history, so its first forward quantizes
  with scale 1 and only the *next* forward uses the measured amax. That is harmless in training
  (thousands of steps) but not for inference, where the first call is often the only one: with
  scale 1, activations below 2**-9 flush to zero and values above 448 saturate. We therefore
  record the first amax *before* quantizing the first tensor (one step of "current scaling"),
  and use delayed scaling from the second call on. See `ScalingState.scale_for`.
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
from typing import Any

import torch
from torch import Tensor, nn

# forward-pass format -> (torch dtype name, largest finite value). "HYBRID" is TE's E4M3-forward /
# E5M2-backward format; at inference it is E4M3.
_FORMATS = {"E4M3": ("float8_e4m3fn", 448.0), "HYBRID": ("float8_e4m3fn", 448.0)}
_ALGOS = ("max", "most_recent")


@dataclass(frozen=True)
class FP8Recipe:
    """Delayed-scaling FP8 recipe (defaults: the paper's E4M3, amax history 80, amax "max").

    Args:
        format: "E4M3" (the paper) or "HYBRID" (TE's E4M3 forward / E5M2 backward; E4M3 at inference).
        margin: the scale is divided by ``2**margin`` (headroom against growth between updates).
        amax_history_len: forwards remembered per tensor.
        amax_compute_algo: "max" (over the history) or "most_recent".
    """

    format: str = "E4M3"
    margin: int = 0
    amax_history_len: int = 80
    amax_compute_algo: str = "max"

    def __post_init__(self) -> None:
        if self.format not in _FORMATS:
            raise ValueError(f"FP8Recipe.format must be one of {sorted(_FORMATS)}; got {self.format!r}")
        if not isinstance(self.margin, int) or isinstance(self.margin, bool) or self.margin < 0:
            raise ValueError(f"FP8Recipe.margin must be an int >= 0; got {self.margin!r}")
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

    def to_te(self) -> Any:
        """The equivalent ``transformer_engine.common.recipe.DelayedScaling`` (imports TE)."""
        from .te import to_te_recipe
        return to_te_recipe(self)


class ScalingState(nn.Module):
    """Amax history and current scale of one tensor (non-persistent buffers: no state-dict keys).

    Buffers: ``amax_history`` float32 [amax_history_len], newest first, zero = "no entry";
    ``scale`` float32 [] (1 until a finite non-zero amax is seen). ``steps`` counts `update` calls.
    """

    def __init__(self, recipe: FP8Recipe | None = None, device: torch.device | str | None = None) -> None:
        super().__init__()
        self.recipe = recipe or FP8Recipe()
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
        sf = self.recipe.fp8_max / ref / (2.0 ** self.recipe.margin)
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
        return f"format={self.recipe.format}, history={self.recipe.amax_history_len}, " \
               f"algo={self.recipe.amax_compute_algo}, margin={self.recipe.margin}, steps={self.steps}"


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

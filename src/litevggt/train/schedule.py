"""The learning-rate schedule: linear warm-up, then cosine decay (the paper's, upstream's shape).

Upstream VGGT evaluates its fvcore ``CompositeParamScheduler`` at ``where = step / total`` before every
optimiser step: a ``LinearParamScheduler`` over the first ``warmup`` fraction and a
``CosineParamScheduler`` over the rest, each on its own interval rescaled to [0, 1]. LiteVGGT's
fine-tuning uses 5% warm-up from 1e-6 to 4e-5 and a cosine decay to 7e-7.

`WarmupCosine` is that function of the step alone (no hidden state), so an exact resume only needs
the step number.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["WarmupCosine"]


@dataclass(frozen=True)
class WarmupCosine:
    """``lr(step)`` for ``step`` in ``[0, total)``.

    With ``w = step / total``: ``lr = start + (peak - start) * w / warmup`` for ``w < warmup``, else
    ``lr = end + (peak - end) * (1 + cos(pi * (w - warmup) / (1 - warmup))) / 2``.

    Args:
        total: number of optimiser steps of the run (>= 1).
        start, peak, end: learning rates at step 0, at the end of the warm-up, and at ``w = 1``.
        warmup: fraction of the run in the warm-up, in [0, 1].
    """

    total: int
    start: float = 1e-6
    peak: float = 4e-5
    end: float = 7e-7
    warmup: float = 0.05

    def __post_init__(self) -> None:
        if not (isinstance(self.total, int) and self.total >= 1):
            raise ValueError(f"total must be an int >= 1; got {self.total!r}")
        for name in ("start", "peak", "end"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite learning rate >= 0; got {v!r}")
        if not 0.0 <= self.warmup <= 1.0:
            raise ValueError(f"warmup must be a fraction in [0, 1]; got {self.warmup!r}")

    def where(self, step: int) -> float:
        """The progress ``step / total`` (upstream's ``where``)."""
        return step / self.total

    def __call__(self, step: int) -> float:
        if not (isinstance(step, int) and step >= 0):
            raise ValueError(f"step must be an int >= 0; got {step!r}")
        w = min(self.where(step), 1.0)
        if w < self.warmup:
            return self.start + (self.peak - self.start) * (w / self.warmup)
        if self.warmup >= 1.0:
            return self.peak
        t = (w - self.warmup) / (1.0 - self.warmup)
        return self.end + 0.5 * (self.peak - self.end) * (1.0 + math.cos(math.pi * t))

    @classmethod
    def from_optim(cls, optim, total: int) -> "WarmupCosine":
        """The schedule of an `OptimConfig` over ``total`` steps."""
        return cls(total=total, start=optim.lr_start, peak=optim.lr_peak, end=optim.lr_end, warmup=optim.warmup)

    def state_dict(self) -> dict:
        return {"kind": "warmup_cosine", "total": self.total, "start": self.start, "peak": self.peak,
                "end": self.end, "warmup": self.warmup}

"""FP8 emulation: an nn.Linear whose input and weight are rounded to E4M3 and back (runs anywhere).

`EmulatedFP8Linear` replaces one ``nn.Linear`` and changes exactly this in its forward:

    x_q = cast_e4m3(clamp(x * s_x, +-448)) / s_x,   W_q = cast_e4m3(clamp(W * s_W, +-448)) / s_W
    y   = x_q @ W_q^T + b          (in x's precision; the bias is not quantized)

with per-tensor scales s_x, s_W from the recipe: by default current scaling, s = 448 / amax of the
tensor itself on every call (so the output depends on x alone); with ``FP8Recipe(scaling="delayed")``
from an amax history (see `.recipe`). It reproduces the rounding of an FP8 GEMM with FP32
accumulation, not its speed: the FP8 operands are bit for bit those the torch and te backends
multiply (same amax, same float32 scale, same round-to-nearest-even cast).

Error bound of one Linear (derived; checked in tests/test_quant.py). With u = 2**-4 the unit
roundoff of E4M3 and no saturation (always true with current scaling, whose scale comes from the
tensor's own amax), every cast obeys |x_q - x| <= e_x := u|x| + t_x with t_x = 2**-10 / s_x (half
the subnormal spacing 2**-9, for values that land below the smallest normal 2**-6), likewise for W. Then

    |y_q - y| = |W (x_q - x) + (W_q - W) x_q|
             <= |W| e_x + e_W (|x| + e_x)                                  (componentwise)
             ~= (2u + u**2) |W||x|  + (subnormal terms t_x, t_W),

so the error of each output, relative to sum_j |W_ij x_j|, is at most 2u + u**2 = 0.1289.
"""

from __future__ import annotations

from torch import Tensor

from .base import FP8LinearBase


class EmulatedFP8Linear(FP8LinearBase):
    """``fp8="emulate"``: E4M3 rounding of input and weight, matmul in the input's precision."""

    backend = "emulate"

    def forward(self, x: Tensor) -> Tensor:
        """x [..., in_features] -> [..., out_features]."""
        return self.emulated(x)

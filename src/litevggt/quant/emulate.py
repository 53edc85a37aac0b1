"""FP8 emulation: an nn.Linear whose input and weight are rounded to E4M3 and back (runs anywhere).

`EmulatedFP8Linear` replaces one ``nn.Linear`` and changes exactly this in its forward:

    x_q = cast_e4m3(clamp(x * s_x, +-448)) / s_x,   W_q = cast_e4m3(clamp(W * s_W, +-448)) / s_W
    y   = x_q @ W_q^T + b          (in x's precision; the bias is not quantized)

with per-tensor scales s_x, s_W from one `ScalingState` each (the recipe's delayed scaling). It
reproduces the rounding of an FP8 GEMM with FP32 accumulation, not its speed.

Error bound of one Linear (derived; checked in tests/test_quant.py). With u = 2**-4 the unit
roundoff of E4M3 and no saturation (true on the first call, whose scale comes from the tensor's
own amax), every cast obeys |x_q - x| <= e_x := u|x| + t_x with t_x = 2**-10 / s_x (half the
subnormal spacing 2**-9, for values that land below the smallest normal 2**-6), likewise for W. Then

    |y_q - y| = |W (x_q - x) + (W_q - W) x_q|
             <= |W| e_x + e_W (|x| + e_x)                                  (componentwise)
             ~= (2u + u**2) |W||x|  + (subnormal terms t_x, t_W),

so the error of each output, relative to sum_j |W_ij x_j|, is at most 2u + u**2 = 0.1289.
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn

from .recipe import FP8Recipe, ScalingState, amax_of, fake_quantize

_ORIGINAL = "_litevggt_fp8_original"


class FP8LinearBase(nn.Linear):
    """Shared part of the emulate and torch backends: takes over an ``nn.Linear``'s own Parameters.

    State-dict keys stay ``weight`` / ``bias``; the two `ScalingState` submodules hold only
    non-persistent buffers. The replaced module is remembered (not registered) for `restore`.

    Args:
        linear: the module to replace (its Parameters are shared, not copied).
        recipe: the FP8 recipe (E4M3, history 80, "max" by default).
    """

    backend = "?"

    def __init__(self, linear: nn.Linear, recipe: FP8Recipe | None = None) -> None:
        if not isinstance(linear, nn.Linear):
            raise TypeError(f"linear must be an nn.Linear; got {type(linear).__name__}")
        nn.Module.__init__(self)  # no new weight: the Parameters below are the original ones
        self.in_features, self.out_features = linear.in_features, linear.out_features
        self.weight = linear.weight
        self.register_parameter("bias", linear.bias)
        self.recipe = recipe or FP8Recipe()
        dev = linear.weight.device
        self.input_scaling = ScalingState(self.recipe, device=dev)
        self.weight_scaling = ScalingState(self.recipe, device=dev)
        self.__dict__[_ORIGINAL] = linear

    def restore(self) -> nn.Module:
        """The original module, holding this module's current Parameters."""
        lin: nn.Linear = self.__dict__[_ORIGINAL]
        lin.weight = self.weight
        lin.register_parameter("bias", self.bias)
        return lin

    def restore_into(self, parent: nn.Module, attr: str) -> None:
        """Put the original module back at ``parent.<attr>``."""
        setattr(parent, attr, self.restore())

    def emulated(self, x: Tensor) -> Tensor:
        """x [..., in] -> [..., out] with fake-quantized input and weight (see the module docstring)."""
        s_x = self.input_scaling.scale_for(amax_of(x))
        s_w = self.weight_scaling.scale_for(amax_of(self.weight))
        return F.linear(fake_quantize(x, s_x, self.recipe), fake_quantize(self.weight, s_w, self.recipe), self.bias)

    def extra_repr(self) -> str:
        return f"{super().extra_repr()}, fp8={self.backend}, format={self.recipe.format}"


class EmulatedFP8Linear(FP8LinearBase):
    """``fp8="emulate"``: E4M3 rounding of input and weight, matmul in the input's precision."""

    backend = "emulate"

    def forward(self, x: Tensor) -> Tensor:
        """x [..., in_features] -> [..., out_features]."""
        return self.emulated(x)

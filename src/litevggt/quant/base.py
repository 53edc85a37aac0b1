"""What the FP8 backends share: the GPU requirement, the marker of a replaced module, and the
``nn.Linear`` subclass that the emulate and torch backends build on."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .recipe import FP8Recipe, amax_of, fake_quantize, make_scaling

MIN_CAPABILITY = (8, 9)  # FP8 tensor cores: Ada (8.9), Hopper (9.0) and newer
ORIGINAL_ATTR = "_litevggt_fp8_original"  # in a replacing module's __dict__: what it replaced (for remove_fp8)


def cuda_fp8_reason(device: torch.device | str, what: str) -> str | None:
    """Why `device` cannot run FP8 GEMMs (not a CUDA device, no CUDA, compute capability < 8.9), or None.

    Args:
        device: where the model is.
        what: the subject of the message, e.g. ``"torch._scaled_mm FP8 GEMMs"``.
    """
    device = torch.device(device)
    if device.type != "cuda":
        return f"{what} need a CUDA device; the model is on {device.type}"
    if not torch.cuda.is_available():
        return "CUDA is not available (torch.cuda.is_available() is False)"
    cap = tuple(torch.cuda.get_device_capability(device))
    if cap < MIN_CAPABILITY:
        return (f"FP8 needs GPU compute capability >= {MIN_CAPABILITY[0]}.{MIN_CAPABILITY[1]} (Ada / Hopper or "
                f"newer); {torch.cuda.get_device_name(device)} has {cap[0]}.{cap[1]}")
    return None


class FP8LinearBase(nn.Linear):
    """Shared part of the emulate and torch backends: takes over an ``nn.Linear``'s own Parameters.

    State-dict keys stay ``weight`` / ``bias``. ``input_scaling`` and ``weight_scaling`` scale the
    input activation and the weight: stateless `CurrentScaling` with the default recipe, or
    `ScalingState` (delayed scaling; non-persistent buffers only) with ``FP8Recipe(scaling="delayed")``.
    The replaced module is remembered (not registered) for `restore`.

    Args:
        linear: the module to replace (its Parameters are shared, not copied).
        recipe: the FP8 recipe (E4M3, current scaling by default).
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
        self.input_scaling = make_scaling(self.recipe, device=dev)
        self.weight_scaling = make_scaling(self.recipe, device=dev)
        self.__dict__[ORIGINAL_ATTR] = linear

    def restore(self) -> nn.Module:
        """The original module, holding this module's current Parameters."""
        lin: nn.Linear = self.__dict__[ORIGINAL_ATTR]
        lin.weight = self.weight
        lin.register_parameter("bias", self.bias)
        return lin

    def restore_into(self, parent: nn.Module, attr: str) -> None:
        """Put the original module back at ``parent.<attr>``."""
        setattr(parent, attr, self.restore())

    def scales(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """(input scale, weight scale), float32 [] each, for this call (delayed scaling: recorded too)."""
        return self.input_scaling.scale_for(amax_of(x)), self.weight_scaling.scale_for(amax_of(self.weight))

    def emulated(self, x: Tensor) -> Tensor:
        """x [..., in] -> [..., out] with fake-quantized input and weight (see `.emulate`)."""
        s_x, s_w = self.scales(x)
        return F.linear(fake_quantize(x, s_x, self.recipe), fake_quantize(self.weight, s_w, self.recipe), self.bias)

    def extra_repr(self) -> str:
        return f"{super().extra_repr()}, fp8={self.backend}, {self.recipe.describe()}"

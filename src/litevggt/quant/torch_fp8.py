"""``fp8="torch"``: real FP8 GEMMs with ``torch._scaled_mm`` (CUDA, compute capability >= 8.9).

`ScaledMMFP8Linear` replaces one ``nn.Linear``. Its forward (inference) does, with the same
per-tensor scaling as the emulate backend (current scaling by default, delayed where the recipe
says so; see `.recipe`):

    x_fp8 = cast_e4m3(clamp(x * s_x)),  W_fp8 = cast_e4m3(clamp(W * s_W))       # [M, K], [N, K]
    y = _scaled_mm(x_fp8, W_fp8.t(), scale_a=1/s_x, scale_b=1/s_W, out_dtype) + b

``torch._scaled_mm`` facts relied on (torch 2.3 - 2.14):
- torch 2.3: ``_scaled_mm(a, b, *, bias, out_dtype, scale_a, scale_b, scale_result, use_fast_accum)``
  returns ``(out, amax)``; from 2.4 ``scale_a`` and ``scale_b`` are required, the same names are
  accepted as keywords, and it returns ``out`` only. We pass keywords and accept both returns.
- ``scale_a`` / ``scale_b`` are float32 one-element tensors that *de*quantize (multiply the product);
  ``a`` must be row-major, ``b`` column-major (``W_fp8.t()`` of a contiguous [N, K] weight is), and
  K and N must be multiples of 16 (M is free). Layers that do not fit stay un-quantized.
- ``out_dtype`` float32 / bfloat16 / float16; the bias is added afterwards (some versions refuse a
  bias with a float32 output).
With autograd on (``model.train()``), the forward falls back to the emulated math: ``_scaled_mm``
has no backward.
"""

from __future__ import annotations

import logging

import torch
from torch import Tensor, nn

from .base import FP8LinearBase, cuda_fp8_reason
from .recipe import cast_to_fp8

logger = logging.getLogger(__name__)

_OUT_DTYPES = (torch.float32, torch.bfloat16, torch.float16)
_warned_grad = False


def unavailable_reason(device: torch.device | str) -> str | None:
    """None when ``fp8="torch"`` can run on `device`, else why not."""
    if not hasattr(torch, "_scaled_mm") or not hasattr(torch, "float8_e4m3fn"):
        return f"torch {torch.__version__} has no torch._scaled_mm / torch.float8_e4m3fn (needs torch >= 2.3)"
    return cuda_fp8_reason(device, "torch._scaled_mm FP8 GEMMs")


def layer_unsupported(linear: nn.Linear) -> str | None:
    """None if `linear` fits ``_scaled_mm`` (in and out features multiples of 16), else why not."""
    if linear.in_features % 16 or linear.out_features % 16:
        return f"in_features={linear.in_features}, out_features={linear.out_features} are not multiples of 16"
    return None


def _autocast_dtype(device_type: str) -> torch.dtype | None:
    try:
        enabled = torch.is_autocast_enabled(device_type)
    except TypeError:  # torch < 2.4: CUDA only
        enabled = device_type == "cuda" and torch.is_autocast_enabled()
    if not enabled:
        return None
    try:
        return torch.get_autocast_dtype(device_type)
    except AttributeError:  # torch < 2.4
        return torch.get_autocast_gpu_dtype()


def scaled_mm(a: Tensor, b: Tensor, scale_a: Tensor, scale_b: Tensor, out_dtype: torch.dtype) -> Tensor:
    """``torch._scaled_mm`` across torch versions: a [M, K] fp8 row-major, b [K, N] fp8 column-major."""
    out = torch._scaled_mm(a, b, scale_a=scale_a, scale_b=scale_b, out_dtype=out_dtype)
    return out[0] if isinstance(out, tuple) else out


class ScaledMMFP8Linear(FP8LinearBase):
    """``fp8="torch"``: FP8 E4M3 GEMM with FP32 accumulation, output in the input's (or autocast's) dtype."""

    backend = "torch"

    def forward(self, x: Tensor) -> Tensor:
        """x [..., in_features] -> [..., out_features]."""
        global _warned_grad
        if torch.is_grad_enabled() and (x.requires_grad or self.weight.requires_grad):
            if not _warned_grad:
                logger.warning("fp8='torch': autograd is on, so the FP8 Linear layers use the emulated "
                               "(differentiable) math; torch._scaled_mm has no backward")
                _warned_grad = True
            return self.emulated(x)
        K, N = self.in_features, self.out_features
        lead = x.shape[:-1]
        x2 = x.reshape(-1, K)  # [M, K]
        out_dtype = _autocast_dtype(x.device.type) or x.dtype
        if out_dtype not in _OUT_DTYPES:
            out_dtype = torch.float32
        s_x, s_w = self.scales(x2)
        x_fp8 = cast_to_fp8(x2, s_x, self.recipe).contiguous()  # [M, K] row-major
        w_fp8 = cast_to_fp8(self.weight, s_w, self.recipe).contiguous()  # [N, K]
        y = scaled_mm(x_fp8, w_fp8.t(), s_x.reciprocal(), s_w.reciprocal(), out_dtype)  # [M, N]
        if self.bias is not None:
            y = y + self.bias.to(y.dtype)
        return y.reshape(*lead, N)

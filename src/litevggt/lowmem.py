"""Low-memory inference: the aggregator's blocks in frame and token chunks, taps stored compactly.

This module holds the settings (`LowMemoryConfig`) and the tap storage (`TapStore`);
the chunked steps are `litevggt.engine.Runner`'s, the runner of every forward beyond the
plain one (so low memory combines with merging and with sequence parallelism).

A normal forward keeps, besides the residual stream ``x`` [B, N, C] (N = S*P tokens), every block's
temporaries over all N tokens at once (norm output, qkv, the MLP's 4C hidden) and the kept layers
(taps, 4 x [B, S, P, 2C]). `litevggt.VGGT.enable_low_memory` switches the model to the path in
chunks, where

* the patch embedding and the frame blocks run over chunks of ``frame_chunk`` frames, written back
  into the residual stream in place;
* a global block computes norm + qkv + q/k norms + RoPE in chunks of ``token_chunk`` tokens. Without
  merging (VGGT*) q, k and v of all tokens are kept ([B, N, C] each, as attention needs) and
  attention runs in query chunks; with merging (LiteVGGT) each chunk's q, k and v are summed straight
  into the plan's K slots (float32 sums), so only [B, K, C] x 3 exist; attention over the K slots
  runs in query chunks, then output projection, unmerge, LayerScale, the residual and the MLP run
  per token chunk, updating ``x`` in place. Peak temporaries are O(chunk), not O(N);
* taps are stored in ``tap_dtype`` (the residual stream's dtype by default) on the compute device
  or offloaded to host memory (pinned on CUDA); the last layer's global half is the final residual
  stream itself when dtype and device allow (no copy). The heads read taps per frame chunk and
  move the chunk to the device; with ``offload_outputs`` their outputs go to host memory per chunk.

In float32 the outputs equal the normal path's up to summation order (about 1e-6 relative). It is
inference only: with autograd enabled the forward refuses (wrap the call in
``torch.inference_mode()``). Host copies run on the compute stream (asynchronous for the host, not
overlapped with GPU compute); the aggregator waits for them before it returns offloaded taps.

`litevggt.costs.estimate` predicts the peak of each mode and `litevggt.costs.
plan_low_memory` picks the chunk sizes and tap placement that fit a memory budget.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import Tensor

_TAP_DEVICES = ("device", "cpu")


@dataclass(frozen=True)
class LowMemoryConfig:
    """How the low-memory forward chunks and where it keeps the taps.

    Attributes:
        frame_chunk: frames per patch-embedding / frame-block call (and per head call).
        token_chunk: tokens per chunk in the global blocks (norm, qkv, merge, unmerge, MLP).
        query_chunk: queries per attention call (None: ``token_chunk``); bounds the score matrix
            of kernels that build one.
        head_chunk: frames per depth/point head call (None: the model's ``frames_chunk_size``).
        tap_dtype: dtype of the stored taps (None: the residual stream's; ``torch.bfloat16`` or
            ``torch.float16`` halve a float32 model's taps).
        taps: ``"device"`` (on the compute device) or ``"cpu"`` (offloaded to host memory).
        offload_outputs: the heads' outputs (depth, points, confidences) go to host memory per chunk.
        pin_memory: pin host buffers when the compute device is CUDA (faster, asynchronous copies).
    """

    frame_chunk: int = 8
    token_chunk: int = 2048
    query_chunk: int | None = None
    head_chunk: int | None = None
    tap_dtype: torch.dtype | None = None
    taps: str = "device"
    offload_outputs: bool = False
    pin_memory: bool = True

    def __post_init__(self) -> None:
        for name in ("frame_chunk", "token_chunk"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"LowMemoryConfig.{name} must be a positive int; got {v!r}")
        for name in ("query_chunk", "head_chunk"):
            v = getattr(self, name)
            if v is not None and (not isinstance(v, int) or isinstance(v, bool) or v < 1):
                raise ValueError(f"LowMemoryConfig.{name} must be a positive int or None; got {v!r}")
        if self.tap_dtype is not None and (not isinstance(self.tap_dtype, torch.dtype) or not self.tap_dtype.is_floating_point):
            raise ValueError(f"LowMemoryConfig.tap_dtype must be a floating torch.dtype or None; got {self.tap_dtype!r}")
        if self.taps not in _TAP_DEVICES:
            raise ValueError(f"LowMemoryConfig.taps must be one of {_TAP_DEVICES}; got {self.taps!r}")

    @property
    def queries(self) -> int:
        return self.query_chunk or self.token_chunk

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["tap_dtype"] = None if self.tap_dtype is None else str(self.tap_dtype).replace("torch.", "")
        return d


# ---------------------------------------------------------------------------------------- tap storage
class TapStore:
    """The kept layers of one forward: [B, S, P, 2C] per kept layer (frame half | global half).

    A tap is allocated when its frame half is first written, except the last layer's, which is made
    up front when the residual stream can live in its global half (same dtype and device).
    """

    def __init__(
        self, kept: set[int], shape: tuple[int, int, int, int], dtype: torch.dtype, device: torch.device, pin: bool
    ) -> None:
        self.kept = kept
        self.shape = shape
        self.dtype, self.device = dtype, device
        self.pin = pin and device.type == "cpu"
        self.taps: dict[int, Tensor] = {}
        self.pending: torch.device | None = None  # the source device of asynchronous copies not yet waited for

    def tap(self, layer: int) -> Tensor:
        if layer not in self.taps:
            B, S, P, C = self.shape
            self.taps[layer] = torch.empty(B, S, P, 2 * C, dtype=self.dtype, device=self.device, pin_memory=self.pin)
        return self.taps[layer]

    def write(self, layer: int, half: int, x: Tensor) -> None:
        """Copy ``x`` [B, S, P, C] into the frame (0) or global (1) half of a kept layer's tap."""
        if layer not in self.kept:
            return
        C = x.shape[-1]
        dst = self.tap(layer)[..., half * C : (half + 1) * C]
        if dst.data_ptr() == x.data_ptr() and dst.stride() == x.stride():
            return  # the residual stream lives in this half already
        dst.copy_(x, non_blocking=self.pin)
        if self.pin and x.device.type == "cuda":
            self.pending = x.device

    def wait(self) -> None:
        """Block until the asynchronous copies into pinned host memory are done: the taps are returned to
        the caller, who may read them on the host at once (the heads' reads are stream-ordered anyway)."""
        if self.pending is not None:
            torch.cuda.current_stream(self.pending).synchronize()
            self.pending = None

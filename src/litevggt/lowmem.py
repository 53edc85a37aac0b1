"""Low-memory inference: the aggregator's blocks in frame and token chunks, taps stored compactly.

A normal forward keeps, besides the residual stream ``x`` [B, N, C] (N = S*P tokens), every block's
temporaries over all N tokens at once (norm output, qkv, the MLP's 4C hidden) and the kept layers
(taps, 4 x [B, S, P, 2C]). :meth:`litevggt.VGGT.enable_low_memory` switches the model to the path in
this module, where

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

:func:`litevggt.memory.estimate` predicts the peak of each mode and :func:`litevggt.memory.
plan_low_memory` picks the chunk sizes and tap placement that fit a memory budget.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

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
        if self.tap_dtype is not None and (not isinstance(self.tap_dtype, torch.dtype)
                                           or not self.tap_dtype.is_floating_point):
            raise ValueError(f"LowMemoryConfig.tap_dtype must be a floating torch.dtype or None; got {self.tap_dtype!r}")
        if self.taps not in _TAP_DEVICES:
            raise ValueError(f"LowMemoryConfig.taps must be one of {_TAP_DEVICES}; got {self.taps!r}")

    @property
    def queries(self) -> int:
        return self.query_chunk or self.token_chunk

    def run_aggregator(self, agg: nn.Module, images: Tensor,
                       keep_all_layers: bool | None) -> tuple[list[Tensor | None], int]:
        """The aggregator's forward with this configuration (:func:`aggregator_forward`): the aggregator
        calls it when it holds a low-memory configuration, without importing this module."""
        return aggregator_forward(agg, images, keep_all_layers, self)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["tap_dtype"] = None if self.tap_dtype is None else str(self.tap_dtype).replace("torch.", "")
        return d


def _chunks(n: int, size: int):
    for a in range(0, n, size):
        yield a, min(a + size, n)


# ---------------------------------------------------------------------------------------- tap storage
class TapStore:
    """The kept layers of one forward: [B, S, P, 2C] per kept layer (frame half | global half).

    A tap is allocated when its frame half is first written, except the last layer's, which is made
    up front when the residual stream can live in its global half (same dtype and device).
    """

    def __init__(self, kept: set[int], shape: tuple[int, int, int, int], dtype: torch.dtype, device: torch.device,
                 pin: bool) -> None:
        self.kept = kept
        self.shape = shape
        self.dtype, self.device = dtype, device
        self.pin = pin and device.type == "cpu"
        self.taps: dict[int, Tensor] = {}
        self.pending: torch.device | None = None  # the source device of asynchronous copies not yet waited for

    def tap(self, layer: int) -> Tensor:
        if layer not in self.taps:
            B, S, P, C = self.shape
            self.taps[layer] = torch.empty(B, S, P, 2 * C, dtype=self.dtype, device=self.device,
                                           pin_memory=self.pin)
        return self.taps[layer]

    def write(self, layer: int, half: int, x: Tensor) -> None:
        """Copy ``x`` [B, S, P, C] into the frame (0) or global (1) half of a kept layer's tap."""
        if layer not in self.kept:
            return
        C = x.shape[-1]
        dst = self.tap(layer)[..., half * C:(half + 1) * C]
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


# ---------------------------------------------------------------------------------------- the forward
def aggregator_forward(agg: nn.Module, images: Tensor, keep_all_layers: bool | None,
                       lm: LowMemoryConfig) -> tuple[list[Tensor | None], int]:
    """The low-memory version of :meth:`litevggt.models.aggregator.Aggregator.forward` (same outputs)."""
    if torch.is_grad_enabled():
        raise RuntimeError("low-memory mode is for inference only: run the model under torch.inference_mode() "
                           "(or torch.no_grad()), or call model.disable_low_memory() to train")
    from .layers import patch_positions
    from .models.aggregator import block_schedule, kept_layers

    cfg = agg.cfg
    B, S, _, H, W = images.shape
    device = images.device
    h, w = H // agg.patch_size, W // agg.patch_size
    T = agg.patch_start_idx
    P, C = T + h * w, cfg.embed_dim
    N = S * P
    kept = kept_layers(cfg, keep_all_layers)

    # Patch embedding in frame chunks, written into the residual stream x [B, S, P, C].
    x: Tensor | None = None
    store: TapStore | None = None
    for s0, s1 in _chunks(S, lm.frame_chunk):
        tok = agg.embed_frames(images[:, s0:s1], s0)  # [B, Sc, P, C]
        if x is None:
            tap_dtype = lm.tap_dtype or tok.dtype
            tap_device = device if lm.taps == "device" else torch.device("cpu")
            store = TapStore(kept, (B, S, P, C), tap_dtype, tap_device, lm.pin_memory and device.type == "cuda")
            last = cfg.depth - 1
            if last in kept and cfg.aa_order[-1] == "global" and tap_dtype == tok.dtype and tap_device == device:
                x = store.tap(last)[..., C:]  # the stream ends as the last global output: live in that half
            else:
                x = torch.empty(B, S, P, C, dtype=tok.dtype, device=device)
        x[:, s0:s1] = tok
        del tok
    assert x is not None and store is not None
    from .merge.patch import forward_plans

    ctx = forward_plans(agg)
    if ctx is not None and ctx.cfg.spec.official_compatible:  # the official GA map reads the patch-embed tokens
        ctx.offer_patch_tokens(x[:, :, T:].clone())  # a copy: the blocks update x in place
    pos = patch_positions(S, (h, w), T, device) if agg.rope is not None else None  # [S, P, 2]
    pos_global = None if pos is None else pos.reshape(1, N, 2).expand(B, N, 2)

    for kind, layer in block_schedule(cfg):
        if kind == "frame":
            _frame_block(agg.frame_blocks[layer], x, pos, lm)
        else:
            _global_block(agg.global_blocks[layer], x, pos_global, lm, layer)
        store.write(layer, int(kind == "global"), x)
    store.wait()
    outputs: list[Tensor | None] = [store.taps.get(i) for i in range(cfg.depth)]
    return outputs, agg.patch_start_idx


def _frame_block(block: nn.Module, x: Tensor, pos: Tensor | None, lm: LowMemoryConfig) -> None:
    """x [B, S, P, C] updated in place, ``frame_chunk`` frames (of every scene) per call."""
    B, S, P, C = x.shape
    for s0, s1 in _chunks(S, lm.frame_chunk):
        xc = x[:, s0:s1].reshape(B * (s1 - s0), P, C)
        pc = None if pos is None else pos[s0:s1].repeat(B, 1, 1)  # [B*Sc, P, 2], scene-major like xc
        x[:, s0:s1] = block(xc, pc).view(B, s1 - s0, P, C)


def _qkv(attn: nn.Module, y: Tensor, pos: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
    """q, k, v [B, h, c, d] of a chunk (projection, q/k norms, RoPE), for any VGGT-style attention."""
    from .layers import Attention

    return Attention.qkv_heads(attn, y, pos)


def _global_block(block: nn.Module, x4: Tensor, pos: Tensor | None, lm: LowMemoryConfig, layer: int) -> None:
    """One global block over x [B, S, P, C] (as [B, N, C]: a view even when x is a tap's half), in place."""
    from .merge.patch import forward_plans, plan_for

    B, S, P, C = x4.shape
    N = S * P
    x = x4.view(B, N, C)
    ctx = forward_plans(block)
    attn = block.attn
    h = attn.num_heads
    tc = lm.token_chunk
    if ctx is not None and ctx.cfg.merges_at(layer):
        metric = _normed(block, x, tc) if ctx.needs_metric(layer) else None  # only plan layers read it
        plan = plan_for(ctx, layer, metric)
        del metric
        _merged_attention_chunked(block, x, pos, plan, ctx.cfg, lm)
    else:
        q = k = v = None
        for a, b in _chunks(N, tc):
            qc, kc, vc = _qkv(attn, block.norm1(x[:, a:b]), None if pos is None else pos[:, a:b])  # [B, h, c, d]
            if q is None:
                q, k, v = (torch.empty(B, h, N, t.shape[-1], dtype=t.dtype, device=t.device) for t in (qc, kc, vc))
            q[:, :, a:b], k[:, :, a:b], v[:, :, a:b] = qc, kc, vc
            del qc, kc, vc
        for a, b in _chunks(N, lm.queries):
            o = F.scaled_dot_product_attention(q[:, :, a:b], k, v)  # [B, h, c, d]
            o = attn.proj(o.transpose(1, 2).reshape(B, b - a, C))
            x[:, a:b] = x[:, a:b] + block.ls1(o)
        del q, k, v
    for a, b in _chunks(N, tc):
        xc = x[:, a:b]
        x[:, a:b] = xc + block.ls2(block.mlp(block.norm2(xc)))


def _normed(block: nn.Module, x: Tensor, tc: int) -> Tensor:
    """norm1 of every token, [B, N, C] (the plan's metric), computed chunk by chunk."""
    B, N, C = x.shape
    y: Tensor | None = None
    for a, b in _chunks(N, tc):
        yc = block.norm1(x[:, a:b])
        if y is None:  # the norm's dtype (autocast may give float32 for a half stream)
            y = torch.empty(B, N, C, dtype=yc.dtype, device=yc.device)
        y[:, a:b] = yc
    assert y is not None
    return y


def _merged_attention_chunked(block: nn.Module, x: Tensor, pos: Tensor | None, plan: Any, cfg: Any,
                              lm: LowMemoryConfig) -> None:
    """Merged global attention plus the attention residual, in token chunks (see the module docstring).

    q, k and v of each chunk are summed into the plan's slots (in at least float32, as
    :func:`litevggt.merge.plan.merge` does), divided by the slot sizes and cast back one at a time;
    attention runs over the K slots in query chunks and writes its projected output over the merged
    queries; each token then reads its slot's row (unmerge).
    """
    from .merge import plan as plan_mod
    from .merge.attention import attend_slots

    B, N, C = x.shape
    attn = block.attn
    h = attn.num_heads
    K = plan.num_slots
    flat_assign = plan.flat_assign.view(B, N)  # [B, N] the flat slot (b * K + slot) of every token
    extra = None
    if plan.extra_pos is not None:  # tokens that also feed a second slot (official-compatible plans)
        extra = (plan.extra_pos // N, plan.extra_pos % N, plan.extra_slot)  # item, position, flat slot
    sums: list[Tensor] = []
    dtype = x.dtype
    for a, b in _chunks(N, lm.token_chunk):
        parts = _qkv(attn, block.norm1(x[:, a:b]), None if pos is None else pos[:, a:b])  # 3 x [B, h, c, d]
        if not sums:
            dtype = parts[0].dtype
            acc = plan_mod.accumulation_dtype(dtype)
            sums = [torch.zeros(B * K, C, dtype=acc, device=x.device) for _ in range(3)]
        idx = flat_assign[:, a:b].reshape(-1)  # [B*c]
        rows = [t.transpose(1, 2).reshape(B * (b - a), C).to(sums[0].dtype) for t in parts]  # 3 x [B*c, C]
        for s, t in zip(sums, rows):
            s.index_add_(0, idx, t)
        if extra is not None:
            item, n, slot = extra
            inside = (n >= a) & (n < b)
            src = item[inside] * (b - a) + (n[inside] - a)  # rows of this chunk
            for s, t in zip(sums, rows):
                s.index_add_(0, slot[inside], t.index_select(0, src))
        del parts, rows
    sizes = plan.sizes.reshape(B * K, 1).clamp_min(1)
    merged = []
    while sums:  # one float32 sum freed per cast
        s = sums.pop(0)
        merged.append(s.div_(sizes.to(s.dtype)).to(dtype).view(B, K, h, -1).transpose(1, 2))  # [B, h, K, d]
        del s
    qm, km, vm = merged
    del merged
    bias = plan_mod.attention_bias(plan, torch.float32, size_weighted=cfg.size_weighted)  # [B, 1, 1, K] or None
    out = qm.transpose(1, 2).reshape(B, K, C)  # aliases qm's storage: each query chunk overwrites itself
    for a, b in _chunks(K, lm.queries):
        o = attend_slots(qm[:, :, a:b], km, vm, bias, cfg.size_weighted_mode)  # [B, h, c, d]
        out[:, a:b] = attn.proj(o.transpose(1, 2).reshape(B, b - a, C))
    del km, vm
    flat_out = out.view(B * K, C)
    for a, b in _chunks(N, lm.token_chunk):
        idx = flat_assign[:, a:b].reshape(-1)
        x[:, a:b] = x[:, a:b] + block.ls1(flat_out.index_select(0, idx).view(B, b - a, C))

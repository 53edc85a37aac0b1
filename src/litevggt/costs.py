"""The cost model: compute, memory and communication of a forward, predicted before it runs.

Three parts, one module (issue 23: one cost model):

- **Compute** (`forward_cost`): FLOPs and bytes per stage of one forward pass.
- **Memory** (`estimate`, `plan_low_memory`): the peak memory of a forward and the
  low-memory settings that fit a budget.
- **Communication** (`predict`, `speedup_table`): time and traffic of the sequence-parallel
  forward over R ranks.

Compute
-------
Analytic cost model of a VGGT forward pass: FLOPs and memory traffic per stage.

Used by the benchmark to print, next to each measured speedup, the speedup that the token counts
allow. Peak memory is `litevggt.costs`'s.

Per transformer block over ``n`` sequences of ``L`` tokens, width C, MLP ratio r:

* matmul FLOPs   ``2 n L C^2 (4 + 2r)``           (qkv 3C^2, proj C^2, fc1/fc2 r C^2 each)
* attention FLOPs ``4 n L^2 C``                    (QK^T and AV)
* memory traffic ``n C (L * passes + K * 7)`` elements for the memory-bound ops (two LayerNorms,
  q/k norms, RoPE, GELU over rC, residual adds, LayerScales, reshapes; SDPA input/output on the K
  tokens that enter attention), counted op by op as reads + writes in the activation dtype.

Token merging changes only the global blocks: attention and the output projection run on K of
N = S*P tokens (K from `litevggt.merge.count_kept`), qkv, the MLP and norms still run on
all N, and each plan costs ``2 * N_src * N_abs * C`` FLOPs for the similarity search.
The time of a stage is ``matmul_flops / matmul_rate + attn_flops / attn_rate + bytes / bandwidth``
with machine rates that the benchmark measures at start-up.

Memory
------
Memory planner: the peak memory of a forward pass, predicted before it runs, and the low-memory
settings that fit a budget.

`estimate` adds up, for a configuration, frame count, resolution, precision and mode, the
bytes that are alive at the peak of each phase (patch embedding, the aggregator's last layers, the
heads) and returns the largest. The terms, counted from the code (``U = B*S*P*C`` elements, one
[B, N, C] tensor; ``r`` = MLP ratio; ``s``, ``a``, ``n`` = bytes per element of the residual stream,
of linear outputs and of LayerNorm outputs):

* weights: every parameter (built on the meta device), plus autocast's cached half copies of the
  linear weights under ``"autocast"``;
* images (the input, one normalised copy per embedded chunk);
* normal forward: taps 2U each (stream dtype; all ``depth`` layers with ``keep_all_layers``), and at
  the last kept global block the input, the post-attention stream, norm2 and the MLP's two hidden
  tensors ``U (2s + n + 2 r a)``; the patch embedding runs over all frames at once (the same
  formula for the DINO blocks);
* low-memory forward: the stream ``U s`` (inside the last tap when it can live there), taps ``2U t``
  (``t`` = tap bytes), the merged q/k/v sums ``3 K C`` in float32 (vanilla: q, k, v ``3U``), at
  plan layers the metric ``U n``, and per-chunk temporaries ``token_chunk * C * (2s + n + 2 r a + 6a)``;
* heads: the dense outputs (depth, points and their confidences, float32; zero on the device when
  offloaded) and per head chunk of frames the DPT's full-resolution temporaries.

`plan_low_memory` tries the settings from fastest to leanest (taps on the device, then
offloaded; head chunks 8, 4, 2, 1) and returns the first that fits, or None.

Communication
-------------
Communication + compute cost model of sequence-parallel inference over R ranks.

Compute per rank is `litevggt.costs.forward_cost`'s, split as the sharded forward splits it:
everything per frame (patch embedding, frame blocks, the depth/point heads, qkv/MLP of the global
blocks) over S/R frames; global attention ``4 (N/R) N C`` FLOPs (VGGT*) or ``4 (K/R) K C``
(LiteVGGT, attention split by slots); the similarity search of each plan split by sources; the
camera head and the partition run on every rank (tiny).

Bytes each rank receives per global layer (what `CommLog` logs),
with b the activation bytes (2 for bf16) and R ranks:

* VGGT*: keys and values of all tokens, all-gather: ``2 N C b (R-1)/R``;
* LiteVGGT: merged keys and values ``2 K C b (R-1)/R`` (all-gather) + the float32 partial sums of
  remote slots ``X 3C 4`` + their outputs ``X C b`` (all-to-all), X = ``remote * K/R`` rows;
  plan layers add every token's metric ``N C 4 (R-1)/R`` (each rank builds the whole plan).

Time of a layer = compute + bytes / link bandwidth + collectives x latency (no overlap: the
implementation waits for each collective). An all-gather moves the same bytes as a ring would,
and attention is O(N^2) against O(N) bytes, so overlap could hide at most the communication
share, which the table shows is a few percent at these sizes; a ring would matter for memory (no
[N, C] keys on each rank), not for time.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Any

import torch

from .config import VGGTConfig
from .lowmem import LowMemoryConfig
from .merge import MergeConfig
from .merge.attention_method import AttentionMethod
from .merge.methods import count_kept
from .validation import check_int

# Element passes (reads + writes, in units of one [L, C] tensor) of the memory-bound work of one
# block, counted op by op for our implementation: norm1 2, qkv output 3, q/k norms 4, RoPE on q and
# k 14 (per tensor and axis: four muls, an add and a sub on quarter-size views) + 2 for the cos/sin lookups, LayerScale and
# residual 6, norm2 2, fc1 output r, GELU 2r, fc2 input r, second LayerScale and residual 5.
def _passes_all(mlp_ratio: float) -> float:
    return 2 + 3 + 4 + 14 + 2 + 6 + 2 + 4 * mlp_ratio + 5


# Passes on the tokens that enter attention (K of L when merged): SDPA reads q, k, v and writes its
# output 4, the head transpose 2, the projection's output 1.
ATTN_IO_PASSES = 7.0
# Merge (index_add of q, k, v over N, a copy of v, the division over K) and unmerge (a gather).
MERGE_PASSES = 3 + 1 + 1 + 2


@dataclass(frozen=True)
class MachineRates:
    """Sustained rates of the machine (measured by the benchmark, or these CPU defaults)."""

    matmul_flops: float = 150e9
    attn_flops: float = 85e9
    bandwidth: float = 10e9  # bytes/s for elementwise work

    def time(self, c: "StageCost") -> float:
        return c.matmul_flops / self.matmul_flops + c.attn_flops / self.attn_flops + c.bytes / self.bandwidth


@dataclass
class StageCost:
    matmul_flops: float = 0.0
    attn_flops: float = 0.0
    bytes: float = 0.0

    def __iadd__(self, o: "StageCost") -> "StageCost":
        self.matmul_flops += o.matmul_flops
        self.attn_flops += o.attn_flops
        self.bytes += o.bytes
        return self

    @property
    def flops(self) -> float:
        return self.matmul_flops + self.attn_flops


def block_cost(n: int, L: int, C: int, mlp_ratio: float, dtype_bytes: int = 4, kept: int | None = None) -> StageCost:
    """One pre-norm block over n sequences of L tokens; `kept` = tokens per sequence in attention."""
    K = L if kept is None else kept
    mm = 2 * n * L * C * C * (3 + 2 * mlp_ratio) + 2 * n * K * C * C  # qkv + MLP on L, proj on K
    attn = 4 * n * K * K * C
    by = n * (L * _passes_all(mlp_ratio) + K * ATTN_IO_PASSES) * C * dtype_bytes
    if kept is not None and kept != L:
        by += n * L * C * MERGE_PASSES * dtype_bytes
    return StageCost(mm, attn, by)


@dataclass
class ForwardCost:
    stages: dict[str, StageCost] = field(default_factory=dict)
    tokens_global: int = 0  # tokens entering global attention per scene (merged layers)
    tokens_total: int = 0

    def total(self, names: tuple[str, ...] | None = None) -> StageCost:
        out = StageCost()
        for k, v in self.stages.items():
            if names is None or k in names:
                out += v
        return out

    def time(self, rates: MachineRates, names: tuple[str, ...] | None = None) -> float:
        return sum(rates.time(v) for k, v in self.stages.items() if names is None or k in names)

    def to_dict(self) -> dict:
        return {"stages": {k: asdict(v) for k, v in self.stages.items()}, "tokens_global": self.tokens_global,
                "tokens_total": self.tokens_total}


AGGREGATOR_STAGES = ("patch_embed", "frame_attention", "global_attention", "merge_plan")


def forward_cost(cfg: VGGTConfig, frames: int, height: int, width: int, merge: MergeConfig | None = None,
                 batch: int = 1, dtype_bytes: int = 4, attention: Any = None) -> ForwardCost:
    """FLOPs and bytes per stage of one forward pass (heads approximated by their dominant convs).

    ``attention``: a training-free method: an `AttentionMethod` (its
    ``attention_flops`` per global layer, over the kept slots where composed with merging) or Co-Me."""
    (h, w, P), T, C = cfg.tokens_per_frame(height, width), cfg.patch_start_idx, cfg.embed_dim
    S, B = frames, batch
    N = S * P
    merge = merge or MergeConfig.none()
    out = ForwardCost(tokens_total=N)
    d = cfg.dino
    dino = block_cost(B * S, 1 + d.num_register_tokens + h * w, d.embed_dim, d.mlp_ratio, dtype_bytes)
    for _ in range(d.depth - 1):
        dino += block_cost(B * S, 1 + d.num_register_tokens + h * w, d.embed_dim, d.mlp_ratio, dtype_bytes)
    dino.matmul_flops += 2 * B * S * h * w * 3 * cfg.patch_size ** 2 * C
    out.stages["patch_embed"] = dino
    frame = StageCost()
    glob = StageCost()
    plan = StageCost()
    K = count_kept(S, T, (h, w), merge) if merge.enabled else N
    out.tokens_global = K
    n_src = N - K
    n_abs = K - (S - 1) * merge.num_protected(h * w) if merge.enabled else 0
    # Co-Me (litevggt.merge.come): every frame and global block over R rows per frame (attention and MLP)
    if isinstance(attention, AttentionMethod):  # settings given per depth resolved
        attention = attention.at_depth(cfg.depth)
    come = getattr(attention, "config", attention)  # a CoMe or its CoMeConfig
    come = come if hasattr(come, "rows_per_frame") else None
    rows = come.rows_per_frame(T, h * w) if come is not None else None
    for layer in range(cfg.depth):
        frame += block_cost(B * S, rows if come is not None and come.frame_blocks else P, C, cfg.mlp_ratio, dtype_bytes)
        merged = merge.merges_at(layer)
        if come is not None and come.global_blocks:
            g = block_cost(B, S * rows, C, cfg.mlp_ratio, dtype_bytes)
        else:
            g = block_cost(B, N, C, cfg.mlp_ratio, dtype_bytes, kept=K if merged else None)
        if come is None and attention is not None:
            # composed with merging: over the K slots, K / S per frame (the specials among them)
            flops = attention.attention_flops(B, S, T, (1, K // S - T) if merged else (h, w), C, layer)
            if flops is not None:
                g.attn_flops = flops
        glob += g
        if merge.recompute_at(layer):
            plan += StageCost(2 * B * n_src * n_abs * C, 0.0, B * (N * C * 3 + n_src * n_abs) * 4)
    if come is not None and come.global_blocks:
        out.tokens_global = S * rows
    out.stages["frame_attention"] = frame
    out.stages["global_attention"] = glob
    out.stages["merge_plan"] = plan
    heads = StageCost()
    f = cfg.dpt.features
    n_dpt = int(cfg.enable_depth) + int(cfg.enable_point)
    # DPT: 4 projections of 2C tokens + fusion convs at up to 8x the patch grid, then full-resolution convs
    per_frame = (2 * h * w * 2 * C * sum(cfg.dpt.out_channels)
                 + 2 * 9 * f * f * 2 * (h * w) * (16 + 64 + 4 + 1) * 2
                 + 2 * 9 * f * (f // 2) * (8 * h) * (8 * w) + 2 * 9 * (f // 2) * 32 * height * width)
    heads.matmul_flops = n_dpt * B * S * per_frame
    heads.bytes = n_dpt * B * S * (height * width * (f // 2 + 32) * 2 * 4 + 64 * h * w * f * 4 * 6)
    if cfg.enable_camera:
        heads += block_cost(B, S, 2 * C, cfg.camera.mlp_ratio, dtype_bytes)
    out.stages["heads"] = heads
    return out


# ======================================================================================== memory
GIB = 2 ** 30

#: precision -> (weight bytes, stream bytes s, linear-output bytes a, norm-output bytes n, cached half weights)
PRECISIONS: dict[str, tuple[int, int, int, int, bool]] = {
    "fp32": (4, 4, 4, 4, False),
    "autocast": (4, 4, 2, 4, True),  # float32 weights under bf16/fp16 autocast (the CLI's CUDA default)
    "bf16": (2, 2, 2, 2, False),  # weights cast to bfloat16 (model.to(torch.bfloat16))
    "fp16": (2, 2, 2, 2, False),
}

# Per-chunk workspace of a global block in token units of C (norm, qkv, q/k norms and RoPE, merged rows).
_CHUNK_UNITS = 6


@dataclass(frozen=True)
class MemoryEstimate:
    """Predicted peak memory of one forward pass.

    Attributes:
        peak_bytes: the largest phase total (weights included).
        phase: where the peak is (``"patch_embed"``, ``"aggregator"`` or ``"heads"``).
        parts: bytes of each term at the peak phase.
        phases: every phase's total.
        host_bytes: what offloaded taps / outputs put in host memory.
        low_memory: the low-memory settings (None: the normal forward).
    """

    peak_bytes: int
    phase: str
    parts: dict[str, int]
    phases: dict[str, int]
    host_bytes: int = 0
    low_memory: LowMemoryConfig | None = None
    inputs: dict[str, Any] = field(default_factory=dict)

    @property
    def peak_gib(self) -> float:
        return self.peak_bytes / GIB

    def to_dict(self) -> dict[str, Any]:
        return {"peak_bytes": self.peak_bytes, "peak_gib": self.peak_gib, "phase": self.phase,
                "parts": dict(self.parts), "phases": dict(self.phases), "host_bytes": self.host_bytes,
                "low_memory": None if self.low_memory is None else self.low_memory.to_dict(),
                "inputs": dict(self.inputs)}

    def describe(self) -> str:
        unit, scale = ("GiB", GIB) if self.peak_bytes >= GIB else ("MiB", 2 ** 20)
        parts = ", ".join(f"{k} {v / scale:.2f}" for k, v in self.parts.items() if v)
        return f"predicted peak {self.peak_bytes / scale:.2f} {unit} at the {self.phase} ({parts} {unit})"


_PARAMS: dict[VGGTConfig, tuple[int, int]] = {}


def parameter_counts(cfg: VGGTConfig) -> tuple[int, int]:
    """(all parameters, parameters of linear layers in the aggregator) of `cfg`, built on the meta device."""
    if cfg not in _PARAMS:
        from .models.vggt import VGGTModel as VGGT

        with torch.device("meta"):
            model = VGGT(cfg)
        total = sum(p.numel() for p in model.parameters())
        linear = sum(m.weight.numel() for m in model.aggregator.modules() if isinstance(m, torch.nn.Linear))
        _PARAMS[cfg] = (total, linear)
    return _PARAMS[cfg]


def _dpt_chunk_bytes(cfg: VGGTConfig, frames: int, H: int, W: int) -> int:
    """The DPT head's temporaries for `frames` frames: full-resolution maps (interpolated features,
    the positional-embedding sum, the 32-channel conv) and the fusion maps at 8x the patch grid."""
    f = cfg.dpt.features
    h, w = H // cfg.patch_size, W // cfg.patch_size
    full = H * W * (2 * (f // 2) + 32)
    fusion = (8 * h) * (8 * w) * 4 * f
    return int(frames * (full + fusion) * 4)


def estimate(cfg: VGGTConfig, frames: int, height: int, width: int, merge: MergeConfig | None = None,
             batch: int = 1, *, precision: str = "fp32", low_memory: LowMemoryConfig | None = None,
             keep_all_layers: bool = False, include_weights: bool = True, on_cpu: bool = False) -> MemoryEstimate:
    """Predicted peak memory of ``model(images)`` on the compute device.

    Args:
        cfg: the architecture; frames, height, width, batch: the input ``[B, S, 3, H, W]``.
        merge: token merging (None or method ``"none"``: VGGT*).
        precision: ``"fp32"``, ``"autocast"`` (float32 weights, bf16 autocast), ``"bf16"`` or ``"fp16"``
            (weights cast).
        low_memory: the low-memory settings, or None for the normal forward.
        keep_all_layers: keep every aggregator layer (upstream VGGT's behaviour).
        include_weights: count the parameters.
        on_cpu: the compute device is the host: offloaded taps and outputs stay in the same memory
            (added to the peak of the phases that hold them).
    """
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {sorted(PRECISIONS)}; got {precision!r}")
    for name, v in (("frames", frames), ("height", height), ("width", width), ("batch", batch)):
        check_int(v, name)
    wb, s, a, n, cached = PRECISIONS[precision]
    (h, w, P), T, C = cfg.tokens_per_frame(height, width), cfg.patch_start_idx, cfg.embed_dim
    S, B = frames, batch
    N = S * P
    U = B * N * C  # elements of one [B, N, C] tensor
    r = cfg.mlp_ratio
    merge = merge if merge is not None and merge.enabled else None
    K = count_kept(S, T, (h, w), merge) if merge is not None else N
    n_taps = cfg.depth if keep_all_layers else len(cfg.kept_layers)
    total_params, linear_params = parameter_counts(cfg)
    weights = total_params * wb + (linear_params * 2 if cached else 0) if include_weights else 0
    images = B * S * 3 * height * width * wb  # the input, cast to the parameters' dtype
    out_ch = (2 if cfg.enable_depth else 0) + (4 if cfg.enable_point else 0)
    outputs = B * S * height * width * out_ch * 4  # float32 heads
    d = cfg.dino
    Ld = 1 + d.num_register_tokens + h * w
    block = lambda units: units * (2 * s + n + 2 * r * a)  # noqa: E731  (bytes per element-unit)
    lm = low_memory
    host = 0
    if lm is None:
        taps = n_taps * 2 * U * s
        embed = B * S * Ld * d.embed_dim * (2 * s + n + 2 * d.mlp_ratio * a) + images  # all frames at once
        agg_tmp = int(block(U))
        head_chunk = cfg.frames_chunk_size
        phases = {
            "patch_embed": {"weights": weights, "images": images, "block_temporaries": int(embed)},
            "aggregator": {"weights": weights, "images": images, "taps": taps, "block_temporaries": agg_tmp},
            "heads": {"weights": weights, "images": images, "taps": taps, "outputs": outputs,
                      "head_temporaries": _dpt_chunk_bytes(cfg, min(S, head_chunk or S) * B, height, width)},
        }
    else:
        t = _dtype_bytes(lm.tap_dtype) if lm.tap_dtype is not None else s
        taps_all = n_taps * 2 * U * t
        on_device = lm.taps == "device"
        aliased = on_device and t == s and cfg.aa_order[-1] == "global"
        stream = 0 if aliased else U * s
        taps_dev = taps_all if on_device else 0
        host += 0 if on_device else taps_all
        out_dev = 0 if lm.offload_outputs else outputs
        host += outputs if lm.offload_outputs else 0
        tc = min(lm.token_chunk, N)
        chunk = B * tc * C * (2 * s + n + 2 * r * a + _CHUNK_UNITS * a)
        if merge is not None:
            attn = 3 * B * K * C * 4  # q, k, v sums in float32
            plan = U * n + B * N * 8 * 4  # the metric + int64 plan tensors
            glob = max(attn, plan)
        else:
            glob = 3 * U * a
        fc = min(lm.frame_chunk, S)
        embed = B * fc * Ld * d.embed_dim * (2 * s + n + 2 * d.mlp_ratio * a) + B * fc * 3 * height * width * 4
        head_chunk = lm.head_chunk or cfg.frames_chunk_size
        phases = {
            "patch_embed": {"weights": weights, "images": images, "stream": U * s, "block_temporaries": int(embed)},
            "aggregator": {"weights": weights, "images": images, "stream": stream, "taps": taps_dev,
                           "block_temporaries": int(glob + chunk)},
            "heads": {"weights": weights, "images": images, "stream": 0, "taps": taps_dev, "outputs": out_dev,
                      "head_temporaries": _dpt_chunk_bytes(cfg, min(S, head_chunk or S) * B, height, width)},
        }
    if on_cpu and lm is not None:  # "offloaded" to the same memory
        if lm.taps == "cpu":
            for k in ("aggregator", "heads"):
                phases[k]["taps"] = taps_all
        if lm.offload_outputs:
            phases["heads"]["outputs"] = outputs
        host = 0
    totals = {k: int(sum(v.values())) for k, v in phases.items()}
    phase = max(totals, key=totals.get)
    inputs = dict(frames=S, height=height, width=width, batch=B, precision=precision, tokens=N, kept_tokens=K,
                  merge=None if merge is None else merge.method, keep_all_layers=keep_all_layers)
    return MemoryEstimate(peak_bytes=totals[phase], phase=phase, parts={k: int(v) for k, v in phases[phase].items()},
                          phases=totals, host_bytes=int(host), low_memory=lm, inputs=inputs)


def _dtype_bytes(dtype: torch.dtype) -> int:
    return torch.empty((), dtype=dtype).element_size()


def plan_low_memory(cfg: VGGTConfig, frames: int, height: int, width: int, budget_bytes: int,
                    merge: MergeConfig | None = None, batch: int = 1, *, precision: str = "fp32",
                    tap_dtype: torch.dtype | None = None, allow_offload: bool = True,
                    base: LowMemoryConfig | None = None, include_weights: bool = True,
                    on_cpu: bool = False) -> MemoryEstimate | None:
    """The fastest low-memory settings whose predicted peak fits `budget_bytes`, or None.

    Tried in order, each with head chunks of 8, 4, 2, 1 frames: taps and outputs on the device; taps
    on the device and outputs in host memory; then (if ``allow_offload``) taps offloaded too.

    Args:
        budget_bytes: free memory of the compute device.
        tap_dtype: dtype of the taps (None: the stream's).
        base: settings to start from (chunk sizes); the planner changes ``taps``, ``offload_outputs``
            and ``head_chunk``.
    """
    base = base or LowMemoryConfig(tap_dtype=tap_dtype)
    options = []
    placements = [("device", False)] if on_cpu else \
        [("device", False), ("device", True)] + ([("cpu", True)] if allow_offload else [])
    for taps, offload in placements:
        for hc in (8, 4, 2, 1):
            options.append(replace(base, taps=taps, offload_outputs=offload, head_chunk=hc))
    for lm in options:
        est = estimate(cfg, frames, height, width, merge, batch, precision=precision, low_memory=lm,
                       include_weights=include_weights, on_cpu=on_cpu)
        if est.peak_bytes <= budget_bytes:
            return est
    return None


def largest_fitting_frames(cfg: VGGTConfig, height: int, width: int, budget_bytes: int,
                           merge: MergeConfig | None = None, batch: int = 1, *, precision: str = "fp32",
                           low_memory: bool = True, tap_dtype: torch.dtype | None = None,
                           include_weights: bool = True, on_cpu: bool = False) -> int:
    """The largest frame count that fits `budget_bytes` (0 if not even one frame does)."""
    def fits(S: int) -> bool:
        if low_memory:
            return plan_low_memory(cfg, S, height, width, budget_bytes, merge, batch, precision=precision,
                                   tap_dtype=tap_dtype, include_weights=include_weights,
                                   on_cpu=on_cpu) is not None
        return estimate(cfg, S, height, width, merge, batch, precision=precision,
                        include_weights=include_weights, on_cpu=on_cpu).peak_bytes <= budget_bytes

    if not fits(1):
        return 0
    lo, hi = 1, 2
    while fits(hi) and hi < 10 ** 7:
        lo, hi = hi, hi * 2
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (mid, hi) if fits(mid) else (lo, mid)
    return lo


class InsufficientMemory(ValueError):
    """No mode fits the free memory; the message names the largest frame count that would."""


MODES = ("auto", "on", "off")


def choose(cfg: VGGTConfig, frames: int, height: int, width: int, merge: MergeConfig | None, free_bytes: int | None,
           mode: str = "auto", batch: int = 1, *, precision: str = "fp32", include_weights: bool = True,
           on_cpu: bool = False, where: str = "the device") -> MemoryEstimate:
    """The memory plan of a run: the estimate whose ``low_memory`` (None or settings) to use.

    Args:
        free_bytes: free memory of the compute device (None: unknown, nothing is refused).
        mode: ``"auto"`` (the normal forward where it fits, else the fastest low-memory settings that
            fit), ``"on"`` (low-memory always) or ``"off"`` (the normal forward).
        include_weights: False when the weights are on the device already (``free_bytes`` excludes them).

    Raises:
        InsufficientMemory: nothing allowed by `mode` fits; the message gives the largest frame count that does.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}; got {mode!r}")
    kw = dict(precision=precision, include_weights=include_weights, on_cpu=on_cpu)
    normal = estimate(cfg, frames, height, width, merge, batch, **kw)
    if free_bytes is None:  # unknown (e.g. MPS): low-memory on request, with its default settings
        return normal if mode != "on" else estimate(cfg, frames, height, width, merge, batch,
                                                    low_memory=LowMemoryConfig(), **kw)
    if mode != "on" and normal.peak_bytes <= free_bytes:
        return normal
    if mode != "off":
        low = plan_low_memory(cfg, frames, height, width, free_bytes, merge, batch, **kw)
        if low is not None:
            return low
    fit = largest_fitting_frames(cfg, height, width, free_bytes, merge, batch, low_memory=mode != "off", **kw)
    hint = ""
    if mode == "off":
        low_fit = largest_fitting_frames(cfg, height, width, free_bytes, merge, batch, **kw)
        hint = f"; --low-memory on would fit {low_fit} frames"
    what = "the normal forward" if mode == "off" else "even in low-memory mode"
    raise InsufficientMemory(f"predicted peak memory {normal.peak_bytes / GIB:.1f} GiB for {frames} frames at "
                             f"{height}x{width} ({what}) exceeds the {free_bytes / GIB:.1f} GiB free on {where}; at "
                             f"most {fit} frames fit{hint}")


# ======================================================================================== communication
@dataclass(frozen=True)
class ClusterSpec:
    """Rates of one rank and of the links between ranks.

    Attributes:
        matmul_flops: sustained dense matmul FLOP/s (H100 bf16: ~600e12 of 989e12 peak).
        attn_flops: sustained attention FLOP/s (flash attention on H100 bf16: ~400e12).
        bandwidth: device memory bytes/s for the elementwise work (H100 HBM3: ~2.5e12).
        link_bandwidth: bytes/s a rank receives in a collective (NVLink 4 in a node: ~360e9 measured
            all-gather bus bandwidth; InfiniBand NDR 400 Gb/s per GPU: ~45e9).
        latency: seconds per collective call.
        dtype_bytes: activation bytes (2: bf16 autocast).
        remote: remote slot rows per rank relative to its own slots (X = remote * K / R); measured by
            the benchmark (``remote_rows``), 1.0 is a conservative default.
    """

    matmul_flops: float = 600e12
    attn_flops: float = 400e12
    bandwidth: float = 2.5e12
    link_bandwidth: float = 360e9
    latency: float = 30e-6
    dtype_bytes: int = 2
    remote: float = 1.0

    @classmethod
    def nvlink(cls, **kw) -> "ClusterSpec":
        return cls(**kw)

    @classmethod
    def infiniband(cls, **kw) -> "ClusterSpec":
        return cls(**{"link_bandwidth": 45e9, "latency": 60e-6, **kw})

    def compute_time(self, c: StageCost) -> float:
        return c.matmul_flops / self.matmul_flops + c.attn_flops / self.attn_flops + c.bytes / self.bandwidth


@dataclass(frozen=True)
class Prediction:
    """Predicted per-forward figures for R ranks (R = 1: one device, no communication)."""

    ranks: int
    frames: int
    tokens: int  # N per scene
    kept: int  # K (N without merging)
    compute_s: float  # per rank
    comm_s: float
    comm_bytes_per_layer: float  # a global layer without a new plan, per rank
    comm_bytes_total: float
    kv_bytes_per_rank: float  # the gathered keys and values one global layer holds (memory)

    @property
    def time_s(self) -> float:
        return self.compute_s + self.comm_s

    def to_dict(self) -> dict:
        return {**asdict(self), "time_s": self.time_s}


def layer_bytes(N: int, K: int, C: int, R: int, spec: ClusterSpec, merged: bool) -> float:
    """Bytes a rank receives in one global layer (no plan) of the sharded forward."""
    if R == 1:
        return 0.0
    share = (R - 1) / R
    if not merged:
        return 2 * N * C * spec.dtype_bytes * share
    X = spec.remote * K / R
    return 2 * K * C * spec.dtype_bytes * share + X * 3 * C * 4 + X * C * spec.dtype_bytes


def plan_bytes(N: int, C: int, R: int) -> float:
    """Bytes a rank receives when a plan is built: every token's normalised metric (float32), so that every
    rank builds the whole single-process plan."""
    return 0.0 if R == 1 else N * C * 4 * (R - 1) / R


def predict(cfg: VGGTConfig, frames: int, height: int, width: int, ranks: int, merge: MergeConfig | None = None,
            spec: ClusterSpec | None = None) -> Prediction:
    """Time and traffic of one sharded forward of one scene over ``ranks`` ranks."""
    spec = spec or ClusterSpec()
    merge = merge if merge is not None and merge.enabled else None
    R, S = ranks, frames
    (h, w, P), T, C = cfg.tokens_per_frame(height, width), cfg.patch_start_idx, cfg.embed_dim
    N = S * P
    K = count_kept(S, T, (h, w), merge) if merge is not None else N
    b = spec.dtype_bytes
    full = forward_cost(cfg, S, height, width, merge, dtype_bytes=b)
    # per-frame work: 1/R of it
    local = StageCost()
    for name in ("patch_embed", "frame_attention", "heads"):
        c = full.stages[name]
        local += StageCost(c.matmul_flops / R, c.attn_flops / R, c.bytes / R)
    glob = StageCost()
    Nr, Kr = N / R, K / R
    for layer in range(cfg.depth):
        merged = merge is not None and merge.merges_at(layer)
        kept = K if merged else N
        blk = block_cost(1, int(Nr), C, cfg.mlp_ratio, b)  # qkv, MLP, norms on the local tokens
        q_rows = Kr if merged else Nr
        proj = 2 * q_rows * C * C
        blk.matmul_flops += proj - 2 * Nr * C * C
        blk.attn_flops = 4 * q_rows * kept * C
        glob += blk
    plan = full.stages["merge_plan"]
    local += StageCost(plan.matmul_flops / R, 0.0, plan.bytes / R)
    compute = spec.compute_time(local) + spec.compute_time(glob)
    per_layer = layer_bytes(N, K, C, R, spec, merge is not None)
    total = 0.0
    calls = 0
    for layer in range(cfg.depth):
        merged = merge is not None and merge.merges_at(layer)
        total += layer_bytes(N, K, C, R, spec, merged)
        calls += 3 if merged else 1
        if merge is not None and merge.recompute_at(layer):
            total += plan_bytes(N, C, R)
            calls += 1
    if R > 1:
        total += (S * h * w * 4 if merge is not None else 0) + S * 2 * C * 4  # scores, camera tokens
        calls += 2
    comm = total / spec.link_bandwidth + (calls * spec.latency if R > 1 else 0.0)
    kv = (2 * (K if merge is not None else N) * C * b) if R > 1 else 3 * N * C * b
    return Prediction(ranks=R, frames=S, tokens=N, kept=K, compute_s=compute, comm_s=comm,
                      comm_bytes_per_layer=per_layer, comm_bytes_total=total, kv_bytes_per_rank=kv)


def speedup_table(cfg: VGGTConfig, height: int = 392, width: int = 518, frames=(1000, 5000, 10000),
                  ranks=(2, 4, 8), spec: ClusterSpec | None = None) -> list[dict]:
    """Predicted speedups over one device for VGGT* and LiteVGGT (``MergeConfig()``), as the rows of docs/multi-gpu.md."""
    rows = []
    for name, merge in (("VGGT*", None), ("LiteVGGT", MergeConfig())):
        for S in frames:
            one = predict(cfg, S, height, width, 1, merge, spec)
            row = {"model": name, "frames": S, "time_1_s": one.time_s}
            for R in ranks:
                pr = predict(cfg, S, height, width, R, merge, spec)
                row[f"speedup_{R}"] = one.time_s / pr.time_s
                row[f"comm_share_{R}"] = pr.comm_s / pr.time_s
                row[f"layer_mib_{R}"] = pr.comm_bytes_per_layer / 2**20
            rows.append(row)
    return rows


__all__ = ['AGGREGATOR_STAGES', 'ATTN_IO_PASSES', 'ClusterSpec', 'ForwardCost', 'GIB', 'InsufficientMemory', 'MERGE_PASSES', 'MODES', 'PRECISIONS', 'MachineRates', 'MemoryEstimate', 'Prediction', 'StageCost', 'block_cost', 'choose', 'estimate', 'forward_cost', 'largest_fitting_frames', 'layer_bytes', 'parameter_counts', 'plan_bytes', 'plan_low_memory', 'predict', 'speedup_table']

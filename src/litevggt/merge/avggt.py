"""AVGGT-style global attention (Sun et al., "AVGGT: Rethinking Global Attention for Accelerating VGGT",
arXiv 2512.02541, CVPR 2026), training-free, on the engine's plug-in interface (issue 25).

The paper finds that VGGT's early global layers form no correspondences, and that the middle and late
ones align views by attending to the same regions of other frames. It then changes two things. What is
taken from its abstract and from public summaries checked against its PDF (the authors released no
code, and none is copied):

- **Early layers as frame attention**: the global layers before ``early_layers`` (9 of VGGT-1B's 24:
  global layers 0-8) run each frame's tokens alone through the global block's own weights. By default
  (``early_layers=None``) the 9 of 24 is scaled to the model's depth and rounded (4 of 12, 2 of 6).
- **K/V subsampling** on the remaining global layers:
  - every query is kept, and so are the keys and values of every special token;
  - of the patch tokens, only the first of every ``s_h x s_w`` window of the patch grid is kept
    (``stride``), at the same grid positions in every frame; the paper's factor is
    ``sigma = s_h * s_w``, with 2 -> (1, 2), 4 -> (2, 2), 6 -> (2, 3) and 9 -> (3, 3);
  - the first frame, VGGT's reference view, keeps all of its patches.
- **Diagonal preservation**: each query also sees its own key.
- **Mean-fill**: one extra key/value pair, the mean of the keys and values of every dropped patch
  token. The kept keys, the query's own key and the mean pair share one softmax.

Where the public material is silent (its supplement holds the exact formula), our reading:

- the self term is added only where the query's own key was dropped, since the paper's three parts are
  disjoint;
- the mean pair is one per scene and head, with no log-count bias;
- the default ``sigma`` is 4. The paper picks it per scene size: 2 at 10 frames, 4 at about 90, 9 at
  800. `AVGGTConfig.sigma` builds the others.

Computation: every path is one ``scaled_dot_product_attention``. The diagonal term, a key of its own
for every query, is added exactly after it: the attention also runs over a reference key whose value marks an
extra channel, which returns the softmax's normaliser, and the own key is folded in from that (see
`_with_own_key`). Where that is not accurate (logit spreads above ~80, or float16), the softmax is
written out in float32 query chunks (``query_chunk``).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, replace
from typing import Any, ClassVar

import torch
import torch.nn.functional as F
from torch import Tensor

from ..validation import is_plain_int
from .attention_method import AttentionMethod, LayerAttention

__all__ = ["AVGGTConfig", "kept_keys", "kept_index", "subsampled_attention", "sharded_subsampled_attention", "frame_attention"]

#: the paper's subsampling factors and their windows (s_h, s_w)
SIGMA_STRIDES: dict[int, tuple[int, int]] = {1: (1, 1), 2: (1, 2), 4: (2, 2), 6: (2, 3), 9: (3, 3)}

#: VGGT-1B's global layers and the paper's t_early on them (what `AVGGTConfig.at_depth` scales)
VGGT_DEPTH, VGGT_EARLY_LAYERS = 24, 9


@dataclass(frozen=True)
class AVGGTConfig(AttentionMethod):
    """AVGGT-style global attention; the defaults are the paper's for VGGT at sigma = 4 (see the module).

    Attributes:
        early_layers: global layers ``0 .. early_layers - 1`` run as frame attention; None: the paper's 9 of
            24 scaled to the model's depth, rounded (`at_depth`, which the engine calls).
        stride: ``(s_h, s_w)``: keep the first patch key of every ``s_h x s_w`` window (sigma = s_h * s_w).
        keep_first_frame: the first frame keeps every key (VGGT's reference view).
        diagonal: each query also attends to its own key where that key was dropped.
        mean_fill: one extra key/value pair, the mean of all dropped patch keys and values.
        query_chunk: queries per chunk where the diagonal softmax is written out (memory only, not results).
    """

    early_layers: int | None = None
    stride: tuple[int, int] = (2, 2)
    keep_first_frame: bool = True
    diagonal: bool = True
    mean_fill: bool = True
    query_chunk: int = 4096

    name: ClassVar[str] = "AVGGT"  # how errors name the method

    def __post_init__(self) -> None:
        if self.early_layers is not None and (not is_plain_int(self.early_layers) or self.early_layers < 0):
            raise ValueError(f"AVGGTConfig.early_layers must be None or an int >= 0; got {self.early_layers!r}")
        if not is_plain_int(self.query_chunk) or self.query_chunk < 1:
            raise ValueError(f"AVGGTConfig.query_chunk must be an int >= 1; got {self.query_chunk!r}")
        s = self.stride
        if not (isinstance(s, tuple) and len(s) == 2 and all(is_plain_int(x) and x >= 1 for x in s)):
            raise ValueError(f"AVGGTConfig.stride must be a tuple of two ints >= 1 (s_h, s_w); got {s!r}")
        for name in ("keep_first_frame", "diagonal", "mean_fill"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"AVGGTConfig.{name} must be a bool; got {getattr(self, name)!r}")

    @classmethod
    def sigma(cls, sigma: int, **kwargs) -> "AVGGTConfig":
        """The paper's AVGGT(sigma): 2 -> (1, 2), 4 -> (2, 2), 6 -> (2, 3), 9 -> (3, 3) (1: no subsampling)."""
        if sigma not in SIGMA_STRIDES:
            raise ValueError(f"AVGGT's sigma is one of {sorted(SIGMA_STRIDES)}; got {sigma!r} (or give stride=(s_h, s_w))")
        return cls(stride=SIGMA_STRIDES[sigma], **kwargs)

    def at_depth(self, depth: int) -> "AVGGTConfig":
        """With ``early_layers`` resolved for a model of ``depth`` global layers (None: 9 of 24, scaled, rounded)."""
        if self.early_layers is not None:
            return self
        if not is_plain_int(depth) or depth < 1:
            raise ValueError(f"depth must be an int >= 1; got {depth!r}")
        return replace(self, early_layers=round(VGGT_EARLY_LAYERS * depth / VGGT_DEPTH))

    def _early(self) -> int:
        if self.early_layers is None:
            raise ValueError("AVGGTConfig(early_layers=None) is resolved per model: call .at_depth(depth) first")
        return self.early_layers

    def attention_at(self, layer: int) -> LayerAttention | None:
        return frame_attention if layer < self._early() else self

    def is_frame_local(self, layer: int) -> bool:
        return layer < self._early()

    def sharded_attention(self, attend: LayerAttention) -> Any:
        """Sharded, the subsampled layers send only the kept keys (see `sharded_subsampled_attention`)."""
        return functools.partial(sharded_subsampled_attention, cfg=self) if attend is self else None

    def __call__(self, q: Tensor, k: Tensor, v: Tensor, num_frames: int, num_special: int, grid: tuple[int, int]) -> Tensor:
        return subsampled_attention(q, k, v, num_frames, num_special, grid, self)

    def attention_flops(
        self, batch: int, frames: int, num_special: int, grid: tuple[int, int], dim: int, layer: int
    ) -> float | None:
        """Frame attention: every frame over itself. Subsampled: every query over the kept keys, the mean
        pair, and its own key."""
        P = num_special + grid[0] * grid[1]
        if layer < self._early():
            return 4.0 * batch * dim * frames * P * P
        kept = self.count_kept(frames, num_special, grid)
        extra = int(self.mean_fill and kept < frames * P) + int(self.diagonal)
        return 4.0 * batch * dim * frames * P * (kept + extra)

    def count_kept(self, frames: int, num_special: int, grid: tuple[int, int]) -> int:
        """Keys kept per scene at a subsampled layer (`kept_keys`, counted)."""
        return sum(_kept_per_frame(frames, num_special, grid, self))


def kept_keys(
    num_frames: int, num_special: int, grid: tuple[int, int], cfg: AVGGTConfig, device: torch.device | str = "cpu"
) -> Tensor:
    """[N] bool: the keys a subsampled layer keeps (special tokens, the first frame, the grid's window corners)."""
    N = num_frames * (num_special + grid[0] * grid[1])
    return _mask(kept_index(num_frames, num_special, grid, cfg, device)[0], N)


def _mask(index: Tensor, n: int) -> Tensor:
    """[n] bool, True at ``index``."""
    return torch.zeros(n, dtype=torch.bool, device=index.device).index_fill_(0, index, True)


def _kept_in_frame(num_special: int, grid: tuple[int, int], stride: tuple[int, int]) -> tuple[list[int], list[int]]:
    """(kept, dropped) positions inside a subsampled frame, increasing: its specials, then the first patch of
    every ``stride`` window (the one rule of what AVGGT keeps; the first frame keeps every token)."""
    (Hp, Wp), (sh, sw) = grid, stride
    corner = {num_special + r * Wp + c for r in range(0, Hp, sh) for c in range(0, Wp, sw)}
    patches = range(num_special, num_special + Hp * Wp)
    return list(range(num_special)) + sorted(corner), [p for p in patches if p not in corner]


def _kept_per_frame(num_frames: int, num_special: int, grid: tuple[int, int], cfg: AVGGTConfig) -> list[int]:
    """Keys `kept_keys` keeps in each frame (host integers)."""
    P, kept = num_special + grid[0] * grid[1], len(_kept_in_frame(num_special, grid, cfg.stride)[0])
    return [P if f == 0 and cfg.keep_first_frame else kept for f in range(num_frames)]


def kept_index(
    num_frames: int,
    num_special: int,
    grid: tuple[int, int],
    cfg: AVGGTConfig,
    device: torch.device | str = "cpu",
    frames: range | None = None,
) -> tuple[Tensor, Tensor]:
    """The positions a subsampled layer keeps and drops (as indices; `kept_keys` as a mask), increasing,
    built by arithmetic from the layout: no boolean indexing, so no host synchronisation and no graph break
    under ``torch.compile``. ``frames``: only those frames' positions, counted from the first of them
    (default: all ``num_frames``)."""
    frames = range(num_frames) if frames is None else frames
    P = num_special + grid[0] * grid[1]
    kept, dropped = (torch.tensor(t, dtype=torch.long, device=device) for t in _kept_in_frame(num_special, grid, cfg.stride))
    whole = max(0, min(int(cfg.keep_first_frame), frames.stop) - frames.start)  # frames that keep every token
    start = torch.arange(whole, len(frames), device=device)[:, None] * P
    return torch.cat([torch.arange(whole * P, device=device), (start + kept).reshape(-1)]), (start + dropped).reshape(-1)


def _check_layout(q: Tensor, num_frames: int, num_special: int, grid: tuple[int, int]) -> int:
    P = num_special + grid[0] * grid[1]
    if num_frames * P != q.shape[2]:
        raise ValueError(
            f"q [B, h, N={q.shape[2]}, d] does not split into {num_frames} frames of {num_special} special + "
            f"{grid[0]}x{grid[1]} patch tokens"
        )
    return P


def frame_attention(q: Tensor, k: Tensor, v: Tensor, num_frames: int, num_special: int, grid: tuple[int, int]) -> Tensor:
    """Every frame's tokens over their own frame alone (a global layer run as a frame layer): [B, h, N, d]."""
    B, h, N, d = q.shape
    P = _check_layout(q, num_frames, num_special, grid)
    split = lambda t: t.reshape(B, h * num_frames, P, d)  # noqa: E731  (h, S, P order: frame-major tokens)
    return F.scaled_dot_product_attention(split(q), split(k), split(v)).reshape(B, h, N, d)


def subsampled_attention(
    q: Tensor, k: Tensor, v: Tensor, num_frames: int, num_special: int, grid: tuple[int, int], cfg: AVGGTConfig
) -> Tensor:
    """Every query over the kept keys, the mean pair of the dropped ones and its own key where that was
    dropped, in one softmax (see the module): q, k, v [B, h, N, d] -> [B, h, N, d]."""
    _check_layout(q, num_frames, num_special, grid)
    kept, dropped = kept_index(num_frames, num_special, grid, cfg, q.device)
    keys, values = k.index_select(2, kept), v.index_select(2, kept)  # [B, h, K, d]
    mean = None
    if dropped.numel():
        mean = k.index_select(2, dropped).mean(2, keepdim=True), v.index_select(2, dropped).mean(2, keepdim=True)
    return _attend(q, k, v, keys, values, mean, _mask(kept, q.shape[2]), cfg, dropped.numel() > 0)


def sharded_subsampled_attention(
    q: Tensor, k: Tensor, v: Tensor, shard: Any, layer: int, num_special: int, grid: tuple[int, int], cfg: AVGGTConfig
) -> Tensor:
    """`subsampled_attention` for this rank's queries in a sharded forward: q, k, v [B, h, Nr, d] of this
    rank's frames. Only the kept keys and values travel (gathered), and the sums of the dropped ones (one row
    per rank, added up); each rank's queries see their own keys locally. [B, h, Nr, d]."""
    frames = shard.frames
    P = num_special + grid[0] * grid[1]
    per_frame, starts = _kept_per_frame(frames.num_frames, num_special, grid, cfg), frames.starts
    counts = [sum(per_frame[a:b]) for a, b in zip(starts[:-1], starts[1:])]  # kept keys per rank
    own = range(frames.start, frames.stop)
    kept_at, dropped_at = kept_index(frames.num_frames, num_special, grid, cfg, q.device, own)  # this rank's frames
    rows = torch.stack([k.index_select(2, kept_at), v.index_select(2, kept_at)]).permute(3, 0, 1, 2, 4)  # [Kr, 2, B, h, d]
    rows = shard.comm.gather_rows(rows.contiguous(), counts, layer, "kv_kept")  # [K, 2, B, h, d]
    keys, values = rows[:, 0].permute(1, 2, 0, 3), rows[:, 1].permute(1, 2, 0, 3)
    n_dropped = frames.num_frames * P - sum(per_frame)
    mean = None
    if n_dropped:
        sums = torch.stack([t.index_select(2, dropped_at).float().sum(2) for t in (k, v)])[None]  # [1, 2, B, h, d]
        total = shard.comm.gather_rows(sums, [1] * frames.world_size, layer, "kv_dropped_sums").sum(0) / n_dropped
        mean = total[0, :, :, None].to(k.dtype), total[1, :, :, None].to(v.dtype)
    return _attend(q, k, v, keys, values, mean, _mask(kept_at, q.shape[2]), cfg, dropped_at.numel() > 0)


def _attend(
    q: Tensor,
    k: Tensor,
    v: Tensor,
    keys: Tensor,
    values: Tensor,
    mean: tuple[Tensor, Tensor] | None,
    kept: Tensor,
    cfg: AVGGTConfig,
    own_dropped: bool,
) -> Tensor:
    """q [B, h, N, d] over the kept ``keys``/``values`` [B, h, K, d], the ``mean`` pair of the dropped ones
    (None: nothing dropped) and, where ``kept`` [N] is False, the query's own key and value (k, v [B, h, N, d]);
    ``own_dropped``: whether ``kept`` has a False (known on the host)."""
    if cfg.mean_fill and mean is not None:
        keys = torch.cat([keys, mean[0]], dim=2)
        values = torch.cat([values, mean[1]], dim=2)
    if not (cfg.diagonal and own_dropped):
        return F.scaled_dot_product_attention(q, keys, values)
    scale = q.shape[-1] ** -0.5
    own = (q.float() * k.float()).sum(-1) * scale  # [B, h, N] each query's logit on its own key
    if q.dtype in (torch.float32, torch.bfloat16, torch.float64):
        out = _with_own_key(q, keys, values, v, own, ~kept)
        if out is not None:
            return out
    return _with_own_key_exact(q, keys, values, k, v, kept, scale, cfg.query_chunk)


def _with_own_key(q: Tensor, keys: Tensor, values: Tensor, v: Tensor, own: Tensor, add: Tensor) -> Tensor | None:
    """The shared softmax with each query's own key added where ``add`` [N], through one fused attention.

    The attention also runs over one reference key, the mean of the keys (its logit ``r``, each query's mean
    logit), whose value is a unit in an extra channel. That channel returns ``c = e^r / (Z + e^r)``, with
    ``Z`` the sum of the exponentiated logits, next to ``o' = Z o / (Z + e^r)``. Then ``(Z o + e^s v_i) /
    (Z + e^s)``, with ``s`` the own key's logit, is ``(o' + c e^(s - r) v_i) / (1 - c + c e^(s - r))``.
    ``c <= 1 / (K + 1)`` (``r`` is the mean logit), so ``1 - c`` loses nothing in bfloat16. None where ``c``
    underflows or ``e^(s - r)`` overflows (logit spreads above ~80): the caller then writes the softmax out."""
    B, h, K, d = keys.shape
    pad = lambda t: F.pad(t, (0, 1))  # noqa: E731  one more channel for all three: the fused kernels need equal widths
    keys1 = pad(torch.cat([keys, keys.mean(2, keepdim=True)], dim=2))  # [B, h, K+1, d+1], the reference key last
    vals1 = pad(F.pad(values, (0, 0, 0, 1)))
    vals1[:, :, K, d] = 1  # the reference key's value: a unit in the extra channel
    o = F.scaled_dot_product_attention(pad(q), keys1, vals1, scale=d**-0.5).float()
    c = o[..., d]  # [B, h, N]
    ref = (q.float() @ keys1[:, :, K, :d, None].float()).squeeze(-1) * d**-0.5  # [B, h, N] the reference logit
    ce = torch.where(add, c * torch.exp(own - ref), torch.zeros_like(c))  # c e^(s - r), zero where the key was kept
    if not bool(((c > 0) & torch.isfinite(ce)).all()):
        return None
    out = (o[..., :d] + ce[..., None] * v.float()) / (1 - c + ce)[..., None]
    return out.to(q.dtype)


def _with_own_key_exact(
    q: Tensor, keys: Tensor, values: Tensor, k: Tensor, v: Tensor, kept: Tensor, scale: float, chunk: int
) -> Tensor:
    """The same softmax written out in float32, in query chunks (any logits, any dtype)."""
    out = torch.empty_like(q)
    kf, vf = keys.float(), values.float()
    for a in range(0, q.shape[2], chunk):
        b = min(a + chunk, q.shape[2])
        qc = q[:, :, a:b].float()
        logits = (qc @ kf.transpose(-1, -2)) * scale  # [B, h, c, K]
        own = ((qc * k[:, :, a:b].float()).sum(-1) * scale).masked_fill(kept[a:b], float("-inf"))  # [B, h, c]
        top = torch.maximum(logits.amax(-1), own)
        w = torch.exp(logits - top[..., None])
        w_own = torch.exp(own - top)
        num = w @ vf + w_own[..., None] * v[:, :, a:b].float()
        out[:, :, a:b] = (num / (w.sum(-1) + w_own)[..., None]).to(q.dtype)
    return out

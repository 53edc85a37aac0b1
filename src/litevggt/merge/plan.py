"""Partition, matching and merge/unmerge for LiteVGGT's cached token merging (section 3.4).

Pure functions over two frozen dataclasses, in the style of ToMe's ``bipartite_soft_matching``:

    part = build_partition(scores, num_special, cfg)     # who is kept, who absorbs, who merges
    plan = match(part, metric, cfg)                      # each source -> its most similar absorber
    xm = merge(plan, x)                                  # [B, N, F] -> [B, K, F] (slot means)
    x = unmerge(plan, ym)                                # [B, K, F] -> [B, N, F] (copies)

A plan is built at the layers of ``cfg.recompute_layers`` and reused by the layers in between
(the "cache" lives with the caller, for one forward).

Token layout: ``x [B, N, C]`` with ``N = S * P`` frame-major and ``P = T + Hp * Wp`` per frame:
``T = num_special`` special tokens (camera + registers) then the patch grid row-major. Frame 0 is
the world anchor.

Partition, per frame (all vectorised over batch items and frames):
- protected ("GA tokens", method ga only): the top ``k = floor(protect_ratio * Hp * Wp)`` patch
  tokens by GA score (ties: lowest index). They are kept as themselves: they neither give nor
  absorb.
- destinations (absorbers): every special token (``cfg.specials_absorb``; else kept as
  themselves), every unprotected token of frame 0, and in frames >= 1 one token per cell of
  ``anchor_stride = (sr, sc)`` patches: the cell's lowest-GA unprotected token (ties: lowest
  index; naive: a uniformly random token of the cell). Cells cover rows ``r // sr`` and columns
  ``c // sc``; where ``sr`` or ``sc`` does not divide the grid, the last row/column of cells is
  partial (1x2, 2x1 or 1x1 at stride 2) and still gets one destination. A cell whose tokens are
  all protected has none.
- sources: every other patch token of frames >= 1.
Nothing is in two sets, so nothing enters attention twice.

Slots: the K kept tokens of a batch item (specials, frame 0, protected, destinations) in
increasing position order; items are padded to the largest K (a fully protected cell lowers K).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any
from enum import IntEnum

import torch
import torch.nn.functional as F

from ..validation import is_plain_int
from .config import MergeConfig
from .ga import ga_map

# Score elements ([chunk, K] per batch item) per similarity chunk when match_chunk_size is None:
# 2**20 float32 scores = 4 MiB (cache-sized: measured 25% faster than 32 MiB chunks on CPU).
MATCH_SCORE_BUDGET = 1 << 20


class TokenRole(IntEnum):
    """Role of a token position in a partition."""

    SOURCE = 0  # merged into its most similar destination
    DESTINATION = 1  # kept; absorbs sources
    KEPT = 2  # kept as itself; absorbs nothing (protected tokens; specials if not specials_absorb)


@dataclass(frozen=True, eq=False)
class Partition:
    """Which tokens are kept, which absorb, which are merged away. Tensors on the scores' device.

    Attributes:
        role: [B, N] int8 `TokenRole` of every position.
        protected: [B, S, Hp*Wp] bool, the GA-protected patch tokens.
        kept_idx: [B, K] long, positions of the kept tokens in increasing order (entries past
            ``kept_len`` are padding: arbitrary distinct positions, masked by ``kept_mask``).
        kept_mask: [B, K] bool, True for real slots.
        kept_len: [B] long, real slots per item.
        is_absorber: [B, K] bool, slots that sources may merge into (False for padding).
        src_idx: [B, M] long, positions of the sources in increasing order (padding past
            ``src_len``: arbitrary distinct non-source positions, masked by ``src_mask``).
        src_mask: [B, M] bool.
        src_len: [B] long.
        slot_of: [B, N] long, slot of each kept position, -1 for sources.
        num_frames, num_special, grid: S, T and (Hp, Wp).
    """

    role: torch.Tensor
    protected: torch.Tensor
    kept_idx: torch.Tensor
    kept_mask: torch.Tensor
    kept_len: torch.Tensor
    is_absorber: torch.Tensor
    src_idx: torch.Tensor
    src_mask: torch.Tensor
    src_len: torch.Tensor
    slot_of: torch.Tensor
    num_frames: int
    num_special: int
    grid: tuple[int, int]
    min_kept: int  # min over items of kept_len (padding exists iff min_kept < K)
    max_absorbers: int = -1  # the largest absorber count over items (known on the host); -1: unknown
    uniform: bool = False  # every item has the same slots and absorbers: no padding, no mask
    official: bool = False  # an official-compatible partition (merge/official.py): slots in the official
    # order, kept_idx not increasing, protected destinations in two slots

    @property
    def batch_size(self) -> int:
        return self.role.shape[0]

    @property
    def num_tokens(self) -> int:
        """N = S * P."""
        return self.role.shape[1]

    @property
    def tokens_per_frame(self) -> int:
        """P = T + Hp * Wp."""
        return self.num_special + self.grid[0] * self.grid[1]

    @property
    def num_slots(self) -> int:
        """K, the padded number of tokens entering attention."""
        return self.kept_idx.shape[1]

    @property
    def padded(self) -> bool:
        """Whether some item has fewer than K real slots (attention must then mask padding)."""
        return self.min_kept < self.num_slots


@dataclass(frozen=True)
class PlanStats:
    """Plain-number summary of a plan (computing it synchronises with the device)."""

    kept_tokens: tuple[int, ...]  # per batch item
    total_tokens: int  # N
    kept_fraction: float  # mean over items of kept / N
    num_sources: int  # over the batch
    num_absorbers: int
    mean_sources_per_absorber: float
    mean_cluster_size: float  # tokens per slot, over absorbers that took at least one source
    max_cluster_size: int
    frac_sources_to_first_frame: float  # sources whose destination lies in frame 0

    def as_dict(self) -> dict[str, object]:
        return dict(self.__dict__)


@dataclass(frozen=True, eq=False)
class MergePlan:
    """A partition plus the matching: everything merge/unmerge need, for one cache period.

    Attributes:
        partition: the `Partition` it was matched on.
        assign: [B, N] long, the slot (0..K-1) every position maps to: its own slot for kept
            tokens, its destination's slot for sources.
        sizes: [B, K] long, tokens per slot (0 for padding).
        flat_assign: [B*N] long, ``assign`` offset by ``b * K``: the single index of merge/unmerge.
        extra_pos, extra_slot: [E] long or None: further (flat position, flat slot) pairs that merge
            adds (counted in ``sizes``), for tokens that enter attention twice (official-compatible
            plans: a protected destination feeds its destination slot, while ``assign`` and unmerge
            use its protected slot). None for every other plan.
    """

    partition: Partition
    assign: torch.Tensor
    sizes: torch.Tensor
    flat_assign: torch.Tensor
    extra_pos: torch.Tensor | None = None
    extra_slot: torch.Tensor | None = None

    batch_size = property(lambda self: self.partition.batch_size, doc="B")
    num_tokens = property(lambda self: self.partition.num_tokens, doc="N = S * P")
    num_slots = property(lambda self: self.sizes.shape[1], doc="K, the slots per item (padded to the largest)")
    kept_idx = property(lambda self: self.partition.kept_idx, doc="The partition's kept positions")
    kept_mask = property(lambda self: self.partition.kept_mask, doc="The partition's kept-slot mask")
    kept_len = property(lambda self: self.partition.kept_len, doc="The partition's kept counts")
    is_absorber = property(lambda self: self.partition.is_absorber, doc="The partition's absorber flags")
    padded = property(lambda self: self.partition.padded, doc="Whether items have padding slots")

    def destination(self) -> torch.Tensor:
        """[B, N] long: the position whose slot each position maps to (itself for kept tokens)."""
        return self.partition.kept_idx.gather(1, self.assign)

    def stats(self) -> PlanStats:
        """Kept tokens, cluster sizes and where sources go (synchronises with the device)."""
        part = self.partition
        is_src = part.role == TokenRole.SOURCE  # [B, N]
        n_src = int(is_src.sum())
        absorbing = part.is_absorber  # [B, K]
        n_abs = int(absorbing.sum())
        clusters = self.sizes[absorbing & (self.sizes > 1)]
        dst_frame = self.destination() // part.tokens_per_frame  # [B, N]
        to_first = int((is_src & (dst_frame == 0)).sum())
        kept = tuple(int(k) for k in part.kept_len.tolist())
        N = self.num_tokens
        return PlanStats(
            kept_tokens=kept, total_tokens=N, kept_fraction=sum(kept) / (len(kept) * N),
            num_sources=n_src, num_absorbers=n_abs,
            mean_sources_per_absorber=n_src / max(n_abs, 1),
            mean_cluster_size=float(clusters.float().mean()) if clusters.numel() else 1.0,
            max_cluster_size=int(self.sizes.max()) if self.sizes.numel() else 0,
            frac_sources_to_first_frame=to_first / max(n_src, 1),
        )


# ---------------------------------------------------------------------------------- counting
def count_kept(num_frames: int, num_special: int, grid: tuple[int, int], cfg: MergeConfig) -> int:
    """Tokens per scene entering global attention when no cell is fully protected.

    In general, per scene: ``K = S*T + Hp*Wp + sum_{s>=1} (k + #cells of frame s with at least one
    unprotected token)``, with ``k = floor(protect_ratio * Hp*Wp)`` (0 for naive). With no fully
    protected cell this is ``K = S*T + Hp*Wp + (S-1) * (k + ceil(Hp/sr) * ceil(Wp/sc))``, the value
    returned. That holds whenever k is below the smallest cell's size (always for naive, k = 0; note
    that at grid sizes not divisible by the stride the partial cells are smaller, down to 1x1);
    otherwise it is an upper bound and ``Partition.kept_len`` holds the exact count per item. With
    ``protection="anchors_first"`` it is always exact (and the partition needs no host sync).
    Method ``"none"`` gives ``S * (T + Hp*Wp)``. This counts the built-in methods; a plug-in method
    (``"official"``) counts its own: `litevggt.merge.count_kept` answers for every method.

    Args:
        num_frames: S.
        num_special: T (special tokens per frame).
        grid: (Hp, Wp).
        cfg: merge configuration.
    """
    S, T, (Hp, Wp) = int(num_frames), int(num_special), (int(grid[0]), int(grid[1]))
    if S < 1 or T < 0 or Hp < 1 or Wp < 1:
        raise ValueError(f"need num_frames >= 1, num_special >= 0, grid >= (1, 1); got {S}, {T}, {(Hp, Wp)}")
    HW = Hp * Wp
    if not cfg.enabled:
        return S * (T + HW)
    if cfg.spec.official_compatible:
        raise ValueError("MergeConfig.method 'official' counts its slots in its own module: use "
                         "litevggt.merge.count_kept")
    sr, sc = cfg.anchor_stride
    cells = math.ceil(Hp / sr) * math.ceil(Wp / sc)
    k = cfg.num_protected(HW)
    if cfg.protection == "anchors_first":  # exact: every cell has its anchor, k among the rest
        k = min(k, HW - cells)
    return S * T + HW + (S - 1) * (k + cells)


# ---------------------------------------------------------------------------------- partition
def _cells(t: torch.Tensor, stride: tuple[int, int]) -> torch.Tensor:
    """[F, Hc*sr, Wc*sc] -> [F, Hc, Wc, sr*sc] (real 2-D cells: permute before flattening)."""
    Fn, Hg, Wg = t.shape
    sr, sc = stride
    t = t.view(Fn, Hg // sr, sr, Wg // sc, sc)  # [F, Hc, sr, Wc, sc]
    return t.permute(0, 1, 3, 2, 4).reshape(Fn, Hg // sr, Wg // sc, sr * sc)  # [F, Hc, Wc, sr*sc]


def _uncells(t: torch.Tensor, stride: tuple[int, int]) -> torch.Tensor:
    """Inverse of `_cells`: [F, Hc, Wc, sr*sc] -> [F, Hc*sr, Wc*sc]."""
    Fn, Hc, Wc, _ = t.shape
    sr, sc = stride
    t = t.view(Fn, Hc, Wc, sr, sc).permute(0, 1, 3, 2, 4)  # [F, Hc, sr, Wc, sc]
    return t.reshape(Fn, Hc * sr, Wc * sc)  # [F, Hc*sr, Wc*sc]


def _anchors(key: torch.Tensor, eligible: torch.Tensor, stride: tuple[int, int]) -> torch.Tensor:
    """One anchor per cell: the eligible token of lowest key (ties: lowest index in the cell).

    Args:
        key: [F, Hp, Wp] floating, finite.
        eligible: [F, Hp, Wp] bool.
        stride: (sr, sc).

    Returns:
        [F, Hp, Wp] bool, True at the anchors (none in a cell without eligible tokens).
    """
    Fn, Hp, Wp = key.shape
    sr, sc = stride
    ph, pw = (-Hp) % sr, (-Wp) % sc
    key = key.masked_fill(~eligible, math.inf)
    key = F.pad(key, (0, pw, 0, ph), value=math.inf)  # [F, Hc*sr, Wc*sc]
    elig = F.pad(eligible, (0, pw, 0, ph), value=False)  # [F, Hc*sr, Wc*sc]
    key_c, elig_c = _cells(key, stride), _cells(elig, stride)  # [F, Hc, Wc, sr*sc]
    local = key_c.argmin(dim=-1, keepdim=True)  # [F, Hc, Wc, 1], first minimum
    has = elig_c.any(dim=-1, keepdim=True)  # [F, Hc, Wc, 1]
    onehot = torch.zeros_like(elig_c).scatter_(-1, local, has)  # [F, Hc, Wc, sr*sc]
    return _uncells(onehot, stride)[:, :Hp, :Wp]  # [F, Hp, Wp]


def _score_key(scores, cfg, generator, shape, device) -> torch.Tensor:
    """GA: a cell's destination is its lowest-score unprotected token."""
    assert scores is not None
    fmax = torch.finfo(scores.dtype).max
    return scores.reshape(shape).clamp(-fmax, fmax)  # [B*S, Hp, Wp], inf -> finite


def _random_key(scores, cfg, generator, shape, device) -> torch.Tensor:
    """Naive: a uniformly random token of the cell."""
    gen = generator if generator is not None else torch.Generator().manual_seed(cfg.seed)
    return torch.rand(shape, generator=gen, device=gen.device).to(device)  # [B*S, Hp, Wp]


_ANCHOR_KEYS = {"score": _score_key, "random": _random_key}  # MethodSpec.anchor_key -> key of the cell minimum


def build_partition(scores: torch.Tensor | None, num_special: int, cfg: MergeConfig,
                    generator: torch.Generator | None = None, *,
                    shape: tuple[int, int, int, int] | None = None,
                    device: torch.device | str | None = None) -> Partition:
    """Partition every frame's tokens into kept (specials, frame 0, protected, destinations) and
    sources; see the module docstring for the rules.

    Args:
        scores: [B, S, Hp, Wp] GA map (higher = more important). Required for method ``"ga"``;
            for ``"naive"`` only its shape and device are used and it may be None.
        num_special: T, special tokens at the start of every frame.
        cfg: merge configuration (method, protect_ratio, anchor_stride, specials_absorb, seed).
        generator: naive only: the generator of the random anchors (drawn on its device, then
            moved); None = ``torch.Generator().manual_seed(cfg.seed)`` on the CPU.
        shape: (B, S, Hp, Wp) when ``scores`` is None.
        device: device of the partition when ``scores`` is None.

    Returns:
        A `Partition` on the scores' device.
    """
    B, S, Hp, Wp, device = _partition_shape(scores, num_special, cfg, shape, device)
    T, HW = num_special, Hp * Wp
    N, BS = S * (T + HW), B * S
    protected, anchor, k, cells = _protect_and_anchor(scores, cfg, generator, (BS, Hp, Wp), device)
    anchor = anchor.reshape(B, S, HW)  # [B, S, Hp*Wp]
    protected = protected.view(B, S, HW)  # [B, S, Hp*Wp]

    src, dst, keep = int(TokenRole.SOURCE), int(TokenRole.DESTINATION), int(TokenRole.KEPT)
    # torch.where, not boolean-mask assignment: no host sync.
    patch_role = torch.where(anchor, dst, src).to(torch.int8)  # [B, S, Hp*Wp]
    patch_role[:, 0] = dst  # the whole first frame
    patch_role = torch.where(protected, keep, patch_role).to(torch.int8)  # [B, S, Hp*Wp]
    special_role = torch.full((B, S, T), dst if cfg.specials_absorb else keep, dtype=torch.int8,
                              device=device)  # [B, S, T]
    role = torch.cat([special_role, patch_role], dim=2).view(B, N)  # [B, S*P]

    kept = role != src  # [B, N]
    kept_len = kept.sum(dim=1)  # [B]
    uniform = cfg.protection == "anchors_first" or k == 0  # every cell has an anchor: the closed form's counts
    if uniform:  # no host synchronisation
        K = min_kept = S * T + HW + (S - 1) * (k + cells)
        A = (S * T if cfg.specials_absorb else 0) + (HW - k) + (S - 1) * cells
    else:
        K, min_kept = int(kept_len.max()), int(kept_len.min())
        A = -1
    order = torch.argsort((~kept).to(torch.int8), dim=1, stable=True)  # kept first, [B, N]
    kept_idx = order[:, :K].contiguous()  # [B, K]
    kept_mask = torch.arange(K, device=device) < kept_len[:, None]  # [B, K]
    src_len = N - kept_len  # [B]
    M = N - min_kept
    src_idx = torch.argsort(kept.to(torch.int8), dim=1, stable=True)[:, :M].contiguous()  # [B, M]
    src_mask = torch.arange(M, device=device) < src_len[:, None]  # [B, M]
    slot_of = torch.where(kept, kept.cumsum(dim=1) - 1, -1)  # [B, N]
    is_absorber = (role.gather(1, kept_idx) == dst) & kept_mask  # [B, K]
    return Partition(role=role, protected=protected, kept_idx=kept_idx, kept_mask=kept_mask,
                     kept_len=kept_len, is_absorber=is_absorber, src_idx=src_idx, src_mask=src_mask,
                     src_len=src_len, slot_of=slot_of, num_frames=S, num_special=T, grid=(Hp, Wp),
                     min_kept=min_kept, max_absorbers=A, uniform=uniform)


def _partition_shape(scores: torch.Tensor | None, num_special: int, cfg: MergeConfig,
                     shape: tuple[int, int, int, int] | None, device: torch.device | str | None):
    """(B, S, Hp, Wp, device) of a partition, every argument checked (see `build_partition`)."""
    if not cfg.enabled:
        raise ValueError("MergeConfig.method 'none' builds no partition; got method='none'")
    if cfg.spec.official_compatible:
        raise ValueError("MergeConfig.method 'official' partitions and matches in one step; use "
                         "litevggt.merge.official.build_official_plan (or build_plan / ForwardPlans)")
    if not (isinstance(num_special, int) and num_special >= 0):
        raise ValueError(f"num_special must be an int >= 0; got {num_special!r}")
    if scores is not None:
        if scores.dim() != 4 or not scores.dtype.is_floating_point:
            raise ValueError(f"scores must be a floating [B, S, Hp, Wp] tensor; got {tuple(scores.shape)} "
                             f"{scores.dtype}")
        if shape is not None and tuple(shape) != tuple(scores.shape):
            raise ValueError(f"shape {tuple(shape)} does not match scores {tuple(scores.shape)}")
        B, S, Hp, Wp = scores.shape
        device = scores.device
    elif cfg.uses_scores:
        raise ValueError("scores (the GA map, [B, S, Hp, Wp]) are required for method 'ga'; got None")
    elif shape is None or len(shape) != 4:
        raise ValueError(f"shape=(B, S, Hp, Wp) is required when scores is None; got {shape!r}")
    else:
        B, S, Hp, Wp = (int(v) for v in shape)
    if min(B, S, Hp, Wp) < 1:
        raise ValueError(f"B, S, Hp, Wp must all be >= 1; got {(B, S, Hp, Wp)}")
    return B, S, Hp, Wp, device


def _protect_and_anchor(scores: torch.Tensor | None, cfg: MergeConfig, generator: torch.Generator | None,
                        shape: tuple[int, int, int], device) -> tuple[torch.Tensor, torch.Tensor, int, int]:
    """The protected patches [B*S, Hp*Wp] and the anchors [B*S, Hp, Wp] of every frame, the number
    protected per frame and the cells per frame (``shape`` = (B*S, Hp, Wp))."""
    BS, Hp, Wp = shape
    HW = Hp * Wp
    sr, sc = cfg.anchor_stride
    cells = math.ceil(Hp / sr) * math.ceil(Wp / sc)
    anchors_first = cfg.protection == "anchors_first"
    k = cfg.num_protected(HW)
    if anchors_first:
        k = min(k, HW - cells)
    key = _ANCHOR_KEYS[cfg.spec.anchor_key](scores, cfg, generator, (BS, Hp, Wp), device)  # [B*S, Hp, Wp]
    protected = torch.zeros(BS, HW, dtype=torch.bool, device=device)  # [B*S, Hp*Wp]
    if anchors_first:
        # Anchors first (the lowest key of every cell), then the top-k GA scores among the other
        # tokens: every frame keeps the same number of tokens, known on the host.
        anchor = _anchors(key, torch.ones_like(key, dtype=torch.bool), cfg.anchor_stride)  # [B*S, Hp, Wp]
        if k > 0:
            flat = scores.reshape(BS, HW).masked_fill(anchor.reshape(BS, HW), -math.inf)  # [B*S, Hp*Wp]
            top = torch.sort(flat, dim=1, descending=True, stable=True).indices[:, :k]  # [B*S, k]
            protected.scatter_(1, top, True)
    else:
        # The paper's order: protection (top-k GA scores per frame, ties to the lowest index), then the
        # lowest key among each cell's unprotected tokens (a fully protected cell has no anchor).
        if k > 0:
            assert scores is not None
            flat = scores.reshape(BS, HW)  # [B*S, Hp*Wp]
            top = torch.sort(flat, dim=1, descending=True, stable=True).indices[:, :k]  # [B*S, k]
            protected.scatter_(1, top, True)
        anchor = _anchors(key, ~protected.view(BS, Hp, Wp), cfg.anchor_stride)  # [B*S, Hp, Wp]
    return protected, anchor, k, cells


# ---------------------------------------------------------------------------------- matching
def match_chunk_size(cfg: MergeConfig, batch_size: int, num_slots: int) -> int:
    """Sources per similarity chunk: ``cfg.match_chunk_size``, or ``MATCH_SCORE_BUDGET // (B*K)``
    (at least 1)."""
    if cfg.match_chunk_size is not None:
        return cfg.match_chunk_size
    return max(1, MATCH_SCORE_BUDGET // max(1, batch_size * num_slots))


def match(partition: Partition, metric: torch.Tensor, cfg: MergeConfig,
          generator: torch.Generator | None = None) -> MergePlan:
    """Send every source to its most cosine-similar absorber of the same batch item.

    Scores are computed in chunks of sources (`match_chunk_size`) so memory stays bounded, in the
    metric's dtype: a float32 metric is the safe default; bfloat16/float16 metrics work but produce
    more near-ties (resolved deterministically, to the lowest slot). With ``cfg.frame_window = w``
    a source of frame f only considers absorbers of frames ``|f' - f| <= w`` and frame 0 (which
    always holds absorbers, as ``protect_ratio < 1``).

    Args:
        partition: from `build_partition`.
        metric: [B, N, C] features to compare (e.g. the tokens or keys of the layer).
        cfg: merge configuration (frame_window, match_chunk_size, matching).
        generator: CPU generator for ``cfg.matching == "random"`` (seeded from ``cfg.seed`` if None).

    Returns:
        A `MergePlan`.
    """
    part = partition
    B, N, K = part.batch_size, part.num_tokens, part.num_slots
    if metric.dim() != 3 or metric.shape[:2] != (B, N):
        raise ValueError(f"metric must be [B={B}, N={N}, C]; got {tuple(metric.shape)}")
    if not metric.dtype.is_floating_point:
        raise TypeError(f"metric must be floating point; got {metric.dtype}")
    device = part.role.device
    C = metric.shape[2]
    P = part.tokens_per_frame
    m = metric.to(device)  # [B, N, C]; rows are normalised as they are gathered (no [B, N, C] copy)
    # Compare sources with absorbers only (not all K slots): absorbers first, stable, padded to the
    # largest count; only padding and frame_window need a mask, so the default path has none.
    n_abs = part.is_absorber.sum(1)  # [B]
    A = part.max_absorbers if part.uniform else int(n_abs.max())  # uniform partitions: no host sync
    abs_slots = torch.sort((~part.is_absorber).to(torch.uint8), dim=1, stable=True).indices[:, :A]  # [B, A]
    abs_pos = part.kept_idx.gather(1, abs_slots)  # [B, A]
    abs_t = F.normalize(m.gather(1, abs_pos[..., None].expand(B, A, C)), dim=-1).transpose(1, 2)  # [B, C, A]
    abs_valid = part.is_absorber.gather(1, abs_slots)  # [B, A]
    need_mask = cfg.frame_window is not None or (not part.uniform and bool((n_abs != A).any()))
    abs_frame = abs_pos // P  # [B, A]
    first = (abs_frame == 0)[:, None, :]  # [B, 1, A]

    M = part.src_idx.shape[1]
    best = torch.empty(B, M, dtype=torch.long, device=device)  # [B, M], index into abs_slots
    chunk = match_chunk_size(cfg, B, A)
    if cfg.matching == "random":  # control: a uniformly random absorber of the same item
        g = generator if generator is not None else torch.Generator().manual_seed(cfg.seed)
        u = torch.rand(B, M, generator=g).to(device)  # [B, M]
        best = (u * n_abs[:, None]).long().clamp_max(n_abs[:, None] - 1)
    else:
        for start in range(0, M, chunk):
            idx = part.src_idx[:, start:start + chunk]  # [B, c]
            c = idx.shape[1]
            feats = F.normalize(m.gather(1, idx[..., None].expand(B, c, C)), dim=-1)  # [B, c, C]
            sim = torch.bmm(feats, abs_t)  # [B, c, A]
            if need_mask:
                allowed = abs_valid[:, None, :]  # [B, 1, A]
                if cfg.frame_window is not None:
                    near = ((idx // P)[:, :, None] - abs_frame[:, None, :]).abs() <= cfg.frame_window  # [B, c, A]
                    allowed = allowed & (near | first)
                sim = sim.masked_fill(~allowed, -math.inf)
            best[:, start:start + c] = sim.max(dim=-1).indices  # first maximum = lowest slot
    best = abs_slots.gather(1, best)  # [B, M] slot indices

    own = part.slot_of.gather(1, part.src_idx)  # [B, M], the padding entries' own slots
    values = torch.where(part.src_mask, best, own)  # [B, M]
    assign = part.slot_of.scatter(1, part.src_idx, values)  # [B, N]
    sizes = torch.zeros(B, K, dtype=torch.long, device=device).scatter_add_(
        1, assign, torch.ones_like(assign))  # [B, K]
    flat_assign = (assign + torch.arange(B, device=device)[:, None] * K).reshape(B * N)  # [B*N]
    return MergePlan(partition=part, assign=assign, sizes=sizes, flat_assign=flat_assign)


# ---------------------------------------------------------------------------------- merge / unmerge
def accumulation_dtype(dtype: torch.dtype) -> torch.dtype:
    """The dtype slot sums are accumulated in: at least float32 (half-precision tokens are summed in float32)."""
    if not dtype.is_floating_point:
        raise TypeError(f"merge needs floating-point tokens; got {dtype}")
    return torch.promote_types(dtype, torch.float32)


def merge(plan: MergePlan, x: torch.Tensor) -> torch.Tensor:
    """Mean of each slot's tokens: a destination becomes the mean of itself and its sources, other
    kept tokens stay themselves, padding slots are 0.

    One ``index_add`` over the flattened batch. Sums are accumulated in at least float32 (half
    inputs), then the result is cast back to ``x.dtype``.

    Args:
        plan: from `match`.
        x: [B, N, ...] tokens (e.g. [B, N, C], or q/k/v as [B, N, h*d]).

    Returns:
        [B, K, ...] with the dtype and device of ``x``.
    """
    B, N, K = plan.batch_size, plan.num_tokens, plan.num_slots
    acc = accumulation_dtype(x.dtype)
    flat, feat = _rows(x, "x", B, "N", N)
    flat = flat.to(acc)  # [B*N, F]
    out = torch.zeros(B * K, flat.shape[1], dtype=acc, device=x.device)  # [B*K, F]
    out = out.index_add(0, plan.flat_assign, flat)  # [B*K, F]
    if plan.extra_pos is not None:  # tokens in a second slot (official-compatible plans)
        out = out.index_add(0, plan.extra_slot, flat.index_select(0, plan.extra_pos))  # [B*K, F]
    out = out / plan.sizes.reshape(B * K, 1).clamp_min(1).to(acc)
    return out.to(x.dtype).view(B, K, *feat)  # [B, K, ...]


def _rows(t: torch.Tensor, name: str, B: int, dim: str, n: int) -> tuple[torch.Tensor, torch.Size]:
    """``t [B, n, ...]`` as ``[B*n, F]`` rows and its trailing shape; any other shape is an error naming it."""
    if t.dim() < 2 or t.shape[:2] != (B, n):
        raise ValueError(f"{name} must be [B={B}, {dim}={n}, ...]; got {tuple(t.shape)}")
    return t.reshape(B * n, -1), t.shape[2:]


def unmerge(plan: MergePlan, y: torch.Tensor) -> torch.Tensor:
    """Copy every slot's value back to all positions it stands for (one gather).

    Args:
        plan: from `match`.
        y: [B, K, ...].

    Returns:
        [B, N, ...] with the dtype and device of ``y``.
    """
    B, N, K = plan.batch_size, plan.num_tokens, plan.num_slots
    flat, feat = _rows(y, "y", B, "K", K)  # [B*K, F]
    return flat.index_select(0, plan.flat_assign).view(B, N, *feat)  # [B, N, ...]


def attention_bias(plan: MergePlan, dtype: torch.dtype, size_weighted: bool = True) -> torch.Tensor | None:
    """Additive key bias for attention over the K slots, or None where it would be all zeros.

    ``log(size)`` per slot with ``size_weighted`` (ToMe's proportional attention: a merged key
    counts as many times as the tokens it stands for), else 0; ``-inf`` on padding slots either
    way (``log 0``). Every row keeps finite entries, so softmax never sees an all ``-inf`` row.
    Without ``size_weighted`` and without padding the bias is zero and None is returned, so the
    caller's attention can stay on mask-free (flash) kernels.

    Args:
        plan: from `match`.
        dtype: dtype of the bias (that of the attention logits).
        size_weighted: add log(size).

    Returns:
        [B, 1, 1, K] (broadcastable to SDPA's ``attn_mask`` [B, h, K, K]) or None.
    """
    B, K = plan.batch_size, plan.num_slots
    if size_weighted:
        bias = plan.sizes.to(torch.float32).log()  # [B, K], -inf where size 0
    elif plan.padded:
        zero = torch.zeros((), dtype=torch.float32, device=plan.sizes.device)
        bias = torch.where(plan.kept_mask, zero, -math.inf)  # [B, K]
    else:
        return None
    return bias.to(dtype).view(B, 1, 1, K)  # [B, 1, 1, K]


# ---------------------------------------------------------------------------------- the pipeline
@dataclass
class ForwardStats:
    """What merging did in one forward pass (``last_merge_stats``; for benchmarks and notebooks)."""

    total_tokens: int = 0  # S*P per scene
    tokens_per_layer: dict[int, int] = field(default_factory=dict)  # global layer -> slots entering attention
    plan_layers: list[int] = field(default_factory=list)  # layers that built a plan
    plan_time_s: float = 0.0  # host wall time of GA map + partition + matching (on CUDA: up to the
    # plan's own host synchronisations, so asynchronous kernels may be undercounted)
    plans: dict[int, "MergePlan"] = field(default_factory=dict, repr=False)  # plan layer -> its plan
    num_layers: int | None = None  # global layers of the model (set when the forward ends)

    @property
    def plan_computations(self) -> int:
        return len(self.plan_layers)

    @property
    def plan_stats(self) -> dict[int, dict[str, object]]:
        """Per plan layer, `MergePlan.stats` (computed on access: it synchronises with the device)."""
        return {layer: plan.stats().as_dict() for layer, plan in self.plans.items()}

    def kept_fraction(self, layer: int) -> float:
        """Share of the tokens that entered global layer ``layer``'s attention (1.0 where it did not merge).

        Raises:
            ValueError: ``layer`` is not a global layer of the model (``0 <= layer < num_layers``).
        """
        if not is_plain_int(layer) or layer < 0 or (self.num_layers is not None and layer >= self.num_layers):
            where = f"[0, {self.num_layers})" if self.num_layers is not None else ">= 0"
            raise ValueError(f"layer must be a global layer of the model, an int in {where}; got {layer!r}")
        return self.tokens_per_layer.get(layer, self.total_tokens) / max(1, self.total_tokens)

    def to_dict(self) -> dict[str, object]:
        return {"total_tokens": self.total_tokens, "tokens_per_layer": dict(self.tokens_per_layer),
                "plan_layers": list(self.plan_layers), "plan_computations": self.plan_computations,
                "plan_time_s": self.plan_time_s, "plan_stats": self.plan_stats}


class BuiltinPlanner:
    """The planner of the built-in methods (``"ga"``, ``"naive"``): the GA map of `litevggt.merge.ga`
    per frame, `build_partition` once per forward (naive: at every plan) and `match`.

    A planner (this one, or a plug-in such as `litevggt.merge.official.OfficialPlanner`) has
    ``scores(plans, patch) -> [B, Sl, Hp, Wp]`` (per frame, for the frames the call holds),
    ``plan(plans, metric) -> MergePlan`` (from all frames' scores and metric), ``count_kept`` and
    ``reads_patch_tokens``."""

    reads_patch_tokens = False

    @staticmethod
    def count_kept(num_frames: int, num_special: int, grid: tuple[int, int], cfg: MergeConfig) -> int:
        return count_kept(num_frames, num_special, grid, cfg)

    @staticmethod
    def scores(plans: "ForwardPlans", patch: torch.Tensor) -> torch.Tensor:
        """The GA map [B, Sl, Hp, Wp] of the held frames from their normalised patch tokens [B, Sl, Hp*Wp, C]."""
        return ga_map(plans.images, patch, plans.cfg, plans.proj, patch_size=plans.patch_size)

    @staticmethod
    def plan(plans: "ForwardPlans", metric: torch.Tensor) -> MergePlan:
        """The plan from ``plans.scores`` and every frame's ``metric`` [B, N, C]."""
        cfg = plans.cfg
        B = metric.shape[0]
        if plans.partition is None or cfg.spec.redraw_partition:
            plans.partition = build_partition(plans.scores, plans.num_special, cfg, plans.generator,
                                              shape=(B, plans.S, *plans.grid), device=metric.device)
        return match(plans.partition, metric, cfg, plans.generator)


BUILTIN_PLANNER = BuiltinPlanner()


class ForwardPlans:
    """The merge plans of one forward pass: the only place plans are built (every forward, the adapter
    and `litevggt.merge.build_plan` use it).

    GA map -> partition -> matching. The GA map is computed once per forward, at the first plan (the
    Sobel part from the images, the variance part from that layer's normalised patch tokens); the
    partition is fixed for the forward unless the method redraws it per plan (naive); matching runs
    at every plan layer (``cfg.recompute_at``); layers in between reuse the latest plan. Plans are
    memoised per layer, so a block recomputed in backward (activation checkpointing) gets the very
    plan of its forward. Plans are built without autograd: they are indices and counts.

    The method's steps come from its *planner* (`BuiltinPlanner`, or a plug-in such as
    ``"official"``'s `litevggt.merge.official.OfficialPlanner`; `litevggt.merge.make_plans`
    picks it): this class keeps the schedule, the memo and the statistics.

    A call that holds only some frames (sequence parallel) hands in a communicator ``comm`` with
    ``num_frames``, ``gather_frames(t, purpose)`` (all frames' [B, S, ...] from the held [B, Sl, ...])
    and ``gather_tokens(t, purpose)`` (all tokens' [B, N, C] from the held [B, Nl, C]): the GA map is computed
    on the held frames and gathered, the metric gathered at plan layers, and every process builds the
    whole plan, equal to one process's.

    Args:
        cfg: the merge configuration.
        images: [B, Sl, 3, H, W] in [0, 1], the aggregator's input (the held frames).
        patch_size: pixels per patch side.
        num_special: special tokens per frame (camera + registers).
        proj: the variance projection ([C, d] tensor), a generator for it, or None (seeded from cfg).
        generator: naive's / random matching's generator (CPU); None = seeded from ``cfg.seed``
            when the method draws, and never built otherwise.
        planner: the method's plug-in, or None for the built-in methods.
        comm: the communicator of a sharded forward, or None.
    """

    def __init__(self, cfg: MergeConfig, images: torch.Tensor, patch_size: int, num_special: int,
                 proj: torch.Tensor | torch.Generator | None = None,
                 generator: torch.Generator | None = None, planner: Any = None, comm: Any = None) -> None:
        if images.dim() != 5:
            raise ValueError(f"images must be [B, S, 3, H, W]; got {tuple(images.shape)}")
        if planner is None and cfg.spec.official_compatible:
            raise ValueError(f"MergeConfig.method {cfg.method!r} builds its plans in its own module: make the plans "
                             "with litevggt.merge.make_plans(cfg, images, patch_size, num_special)")
        self.planner = BUILTIN_PLANNER if planner is None else planner
        B, Sl, _, H, W = images.shape
        self.cfg = cfg
        self.images = images
        self.patch_size = patch_size
        self.num_special = num_special
        self.grid = (H // patch_size, W // patch_size)
        self.comm = comm
        self.B, self.local_frames = B, Sl
        self.S = Sl if comm is None else int(comm.frames.num_frames)
        self.proj = proj
        self.generator = generator
        if self.generator is None and cfg.needs_generator:
            self.generator = torch.Generator(device="cpu").manual_seed(cfg.seed)
        self.scores: torch.Tensor | None = None
        self.partition: Partition | None = None
        self.current: MergePlan | None = None
        self.stats = ForwardStats(total_tokens=self.S * (num_special + self.grid[0] * self.grid[1]))
        self._slots: dict[int, int] = {}
        self.patch_tokens: torch.Tensor | None = None  # official-compatible GA map input, until used

    def offer_patch_tokens(self, tokens: torch.Tensor) -> None:
        """The aggregator's patch-embed output, before any block: the official GA map reads it
        (kept only for official-compatible plans, and dropped once the GA map is built).

        Args:
            tokens: [B*S, Hp*Wp, C] or [B, S, Hp*Wp, C].
        """
        if not getattr(self.planner, "reads_patch_tokens", False) or self.scores is not None:
            return
        HW = self.grid[0] * self.grid[1]
        Sl = self.local_frames
        if tokens.dim() not in (3, 4) or tokens.numel() != self.B * Sl * HW * tokens.shape[-1]:
            raise ValueError(f"patch tokens must be [B*S, Hp*Wp, C] with B*S={self.B}*{Sl}, "
                             f"Hp*Wp={self.grid[0]}*{self.grid[1]}; got {tuple(tokens.shape)}")
        self.patch_tokens = tokens.detach().reshape(self.B, Sl, HW, tokens.shape[-1])  # [B, Sl, Hp*Wp, C]

    def check_metric(self, metric: torch.Tensor) -> None:
        """Refuse a metric whose shape does not fit the images (ValueError naming both)."""
        P = self.num_special + self.grid[0] * self.grid[1]
        Sl = self.local_frames
        if metric.dim() != 3 or metric.shape[0] != self.B or metric.shape[1] != Sl * P:
            raise ValueError(f"x {tuple(metric.shape)} does not match images {tuple(self.images.shape)}: expected "
                             f"[B={self.B}, S*P={Sl}*{P}, C] with P = {self.num_special} + "
                             f"{self.grid[0]}*{self.grid[1]}")

    def needs_metric(self, layer: int) -> bool:
        """Whether `plan_for` builds a new plan at `layer` (the only case that reads the metric)."""
        return (self.cfg.merges_at(layer) and layer not in self.stats.tokens_per_layer
                and (self.current is None or self.cfg.recompute_at(layer)))

    def plan_for(self, layer: int, metric: torch.Tensor | None) -> MergePlan | None:
        """The plan for global layer `layer` (built, reused or recalled), or None if it does not merge.

        Args:
            metric: [B, N, C] the block's normalised input; the GA variance map and the cosine
                matching read it. Only layers where `needs_metric` is True read it (None elsewhere is fine).
        """
        cfg = self.cfg
        if not cfg.merges_at(layer):
            return None
        if layer in self.stats.tokens_per_layer:  # recomputation in backward: the same plan
            return self._recall(layer)
        if self.needs_metric(layer):
            self.check_metric(metric)
            with torch.no_grad():
                self.current = self.build(metric)
            self.stats.plan_layers.append(layer)
            self.stats.plans[layer] = self.current
        self._slots[layer] = self.stats.plan_layers[-1]
        self.stats.tokens_per_layer[layer] = self.current.num_slots  # K: known on the host, no sync
        return self.current

    def _recall(self, layer: int) -> MergePlan:
        return self.stats.plans[self._slots[layer]]

    def build(self, metric: torch.Tensor) -> MergePlan:
        """A new plan from ``metric`` [B, Nl, C] (the held tokens) now (no schedule, no memo): `plan_for`
        and `litevggt.merge.build_plan` call it."""
        t0 = time.perf_counter()
        B, Nl, C = metric.shape
        if self.cfg.uses_scores and self.scores is None:  # once per forward, per frame
            patch = metric.view(B, self.local_frames, -1, C)[:, :, self.num_special:]  # [B, Sl, Hp*Wp, C]
            local = self.planner.scores(self, patch)  # [B, Sl, Hp, Wp]
            self.patch_tokens = None
            self.scores = local if self.comm is None else self.comm.gather_frames(local.contiguous(), "scores")
        if self.comm is not None:
            metric = self.comm.gather_tokens(metric, "plan_metric")  # [B, N, C]: every process builds the whole plan
        plan = self.planner.plan(self, metric)
        self.stats.plan_time_s += time.perf_counter() - t0
        return plan

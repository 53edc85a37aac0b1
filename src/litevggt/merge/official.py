"""Official-compatible plans: the official LiteVGGT merging, reproduced token for token, bugs included.

``MergeConfig.official()`` (method ``"official"``) selects this module. It exists for the only trained
LiteVGGT weights, the official Transformer-Engine checkpoint: they were fine-tuned with the official
code's plans, so they should see those plans. Our own and the paper's weights use the default
``MergeConfig()`` (`litevggt.merge.ga` and `litevggt.merge.plan`). The facts below were
taken from the official repository (GarlicBa/LiteVGGT-repo, MIT: ``merging/merge.py``,
``vggt/models/aggregator.py``, ``vggt/layers/block.py``) and checked against vectors produced by
running it unmodified (``tests/data/official_litevggt/``). What the official code does, and so what
this module does:

GA map (`official_ga_map`), per frame, from the ImageNet-normalised images cast to bf16 and the DINO
patch tokens (the patch-embed output, cast to bf16), both taken back to float32:
- variance: the tokens projected to ``var_proj_dim`` channels by an *orthogonal* matrix (the
  official one is drawn with ``orthogonal_`` from the global RNG: pass it in, or see
  `official_projection`), local mean and mean of squares over a ``var_window`` window whose border
  windows average only the pixels inside (zero padding, ``count_include_pad=False``), variance
  clamped at 0 and *summed* over channels;
- gradient: Sobel on the luma of the normalised images with *zero* padding (edges appear along the
  image border), ``sqrt(gx^2 + gy^2 + 1e-12)``, averaged over each patch;
- ``norm01(x) = (x - min) / (max - min + 1e-8)`` per frame; the score is
  ``norm01(var_weight * norm01(var) + grad_weight * norm01(grad)) ** 1.4``, cast to bf16 (many ties).

Plan (`build_official_plan`), per batch item:
- protected: ``k = max(1, int(Hp * Wp * protect_ratio))`` patch tokens per frame, the bf16 score's
  ``topk`` (its tie order), frame 0 included;
- destinations: every token of frame 0 and every special token; in frames >= 1 the argmin of the
  score over *1x4 row strips* (the cell reshape lacks a permute: strip ``(hc, wc)`` holds the 4
  consecutive elements from ``hc * 2 * Wv + 4 * wc`` of the ``Hv x Wv`` score block, ``Hv, Wv`` the
  grid cut to multiples of the stride), whose index ``j`` then marks token ``(sr*hc + j // sc,
  sc*wc + j % sc)`` of the real cell; the marked ``Hv x Wv`` block is written into the frame with row
  stride ``Wv``, not ``Wp`` (with an odd width the marks drift and the last rows get none);
- the destination and source lists are the two halves of an *unstable* ``argsort`` of that buffer
  (its order decides similarity ties and the slot order); protected tokens stay in both lists, so a
  protected destination enters attention twice (as destination and as itself: all k of frame 0 and
  the protected anchors);
- matching: the metric (the block's ``norm1(x)``) cast to bf16, divided by its bf16 norm, bf16
  ``bmm`` in chunks of 5000 sources, ``max`` over destinations (ties: the first destination *in the
  official list order*); ``r = int(0.9 * N)`` sources by descending best similarity, protected
  sources skipped (in practice every unprotected source is merged; the rest would stay unmerged);
- slots: ``[unmerged sources | destinations | protected]`` in the official orders; a destination slot
  is the mean of the destination and its sources, a protected slot the token itself;
- unmerge: sources read their destination's slot, protected tokens their protected slot.

No size weighting and no mask: the official attention is plain. Batch items are planned
independently, each as the official code plans a one-item batch (the official block only supports
B = 1). The official code's single-frame case (no sources) fails; here it gives a plan with no
merging (the frame-0 duplicates only).
"""

from __future__ import annotations

import logging

import torch
import torch.nn.functional as F

from .config import MergeConfig
from .plan import ForwardPlans, MergePlan, Partition, TokenRole

logger = logging.getLogger(__name__)

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
LUMA_WEIGHTS = (0.299, 0.587, 0.114)
GAMMA = 1.4  # the official score exponent
MERGE_RATIO = 0.9  # r = int(MERGE_RATIO * N) sources requested per plan
SIMILARITY_CHUNK = 5000  # sources per bf16 similarity chunk
NORM_EPS = 1e-8  # norm01's denominator offset
GRAD_EPS = 1e-12  # under the Sobel square root


def normalize_images(images: torch.Tensor) -> torch.Tensor:
    """ImageNet normalisation in float32, then the official cast to bf16.

    Args:
        images: [..., 3, H, W] in [0, 1].

    Returns:
        [..., 3, H, W] bfloat16.
    """
    if images.dim() < 3 or images.shape[-3] != 3 or not images.dtype.is_floating_point:
        raise ValueError(f"images must be a floating [..., 3, H, W] tensor; got {tuple(images.shape)} {images.dtype}")
    shape = (3, 1, 1)
    mean = torch.tensor(IMAGENET_MEAN, dtype=torch.float32, device=images.device).view(shape)
    std = torch.tensor(IMAGENET_STD, dtype=torch.float32, device=images.device).view(shape)
    return ((images.float() - mean) / std).to(torch.bfloat16)


def official_projection(channels: int, dim: int, generator: torch.Generator | None = None, *, seed: int = 0,
                        device: torch.device | str | None = None) -> torch.Tensor:
    """An orthogonal [C, D] projection drawn as ``torch.nn.init.orthogonal_`` draws it.

    With a fresh generator seeded ``seed`` on ``device`` this equals the official matrix of a program
    that called ``torch.manual_seed(seed)`` and drew nothing else on that device before the GA map
    (the official code draws from the global RNG of the tokens' device: pass its matrix in when the
    state differs).

    Args:
        channels: C.
        dim: D.
        generator: draws the Gaussian matrix; None = ``torch.Generator(device).manual_seed(seed)``.
        seed: seed of that generator.
        device: where it is drawn (CPU by default; CUDA draws differ from CPU draws).

    Returns:
        [C, D] float32 with orthonormal columns (rows when C < D), on the generator's device.
    """
    if not (isinstance(channels, int) and channels >= 1 and isinstance(dim, int) and dim >= 1):
        raise ValueError(f"channels and dim must be ints >= 1; got {channels!r}, {dim!r}")
    if generator is None:
        generator = torch.Generator(device=torch.device("cpu") if device is None else device).manual_seed(int(seed))
    gauss = torch.empty(channels, dim, device=generator.device).normal_(0, 1, generator=generator)  # [C, D]
    wide = channels < dim
    if wide:
        gauss = gauss.t()
    q, r = torch.linalg.qr(gauss)
    q = q * torch.diag(r, 0).sign()  # the unique Q with a positive-diagonal R
    return (q.t() if wide else q).contiguous()


def _norm01(t: torch.Tensor) -> torch.Tensor:
    """[F, 1, Hp, Wp] -> per-frame (t - min) / (max - min + 1e-8)."""
    lo = t.amin(dim=(-2, -1), keepdim=True)
    hi = t.amax(dim=(-2, -1), keepdim=True)
    return (t - lo) / (hi - lo + NORM_EPS)


def official_ga_parts(images_normed: torch.Tensor, patch_tokens: torch.Tensor, proj: torch.Tensor,
                      cfg: MergeConfig, *, patch_size: int) -> dict[str, torch.Tensor]:
    """The official GA map and its intermediates (see the module docstring).

    Args:
        images_normed: [B, S, 3, H, W] ImageNet-normalised images (`normalize_images`; the official
            code hands bf16 values), H and W multiples of ``patch_size``.
        patch_tokens: [B, S, Hp*Wp, C] the patch-embed (DINO) tokens (bf16 in the official code).
        proj: [C, D] the variance projection (`official_projection`).
        cfg: ``var_window``, ``var_weight``, ``grad_weight``.
        patch_size: pixels per patch side.

    Returns:
        ``var_map``, ``grad_map``, ``score_fp32`` (after the power) as [B, S, Hp, Wp] float32, and
        ``ga_map`` [B, S, Hp, Wp] bfloat16, the score the plan ranks.
    """
    if images_normed.dim() != 5 or images_normed.shape[2] != 3:
        raise ValueError(f"images_normed must be [B, S, 3, H, W]; got {tuple(images_normed.shape)}")
    if not (isinstance(patch_size, int) and patch_size >= 1):
        raise ValueError(f"patch_size must be an int >= 1; got {patch_size!r}")
    B, S, _, H, W = images_normed.shape
    if H % patch_size or W % patch_size:
        raise ValueError(f"images_normed must have H and W multiples of patch_size={patch_size}; "
                         f"got {tuple(images_normed.shape)}")
    Hp, Wp = H // patch_size, W // patch_size
    if patch_tokens.dim() != 4 or patch_tokens.shape[:3] != (B, S, Hp * Wp):
        raise ValueError(f"patch_tokens must be [B={B}, S={S}, Hp*Wp={Hp}*{Wp}, C]; got {tuple(patch_tokens.shape)}")
    C = patch_tokens.shape[3]
    if proj.dim() != 2 or proj.shape[0] != C:
        raise ValueError(f"proj must be [C={C}, D]; got {tuple(proj.shape)}")
    Fn = B * S
    tok = patch_tokens.reshape(Fn, Hp, Wp, C).float().permute(0, 3, 1, 2).contiguous()  # [F, C, Hp, Wp]
    x = torch.einsum("nchw,cd->ndhw", tok, proj.float().to(tok.device))  # [F, D, Hp, Wp]
    win = cfg.var_window
    mean = F.avg_pool2d(x, win, stride=1, padding=win // 2, count_include_pad=False)  # [F, D, Hp, Wp]
    mean_sq = F.avg_pool2d(x * x, win, stride=1, padding=win // 2, count_include_pad=False)
    var = (mean_sq - mean * mean).clamp_min(0.0).sum(dim=1, keepdim=True)  # [F, 1, Hp, Wp]

    img = images_normed.reshape(Fn, 3, H, W).float()  # [F, 3, H, W]
    wr, wg, wb = LUMA_WEIGHTS
    gray = wr * img[:, 0:1] + wg * img[:, 1:2] + wb * img[:, 2:3]  # [F, 1, H, W]
    sobel_x = torch.tensor([[-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0], [-1.0, 0.0, 1.0]], device=img.device)
    gx = F.conv2d(gray, sobel_x.view(1, 1, 3, 3), padding=1)  # [F, 1, H, W], zero padding
    gy = F.conv2d(gray, sobel_x.t().contiguous().view(1, 1, 3, 3), padding=1)
    grad = torch.sqrt(gx * gx + gy * gy + GRAD_EPS)  # [F, 1, H, W]
    grad_tok = F.adaptive_avg_pool2d(grad, (Hp, Wp))  # [F, 1, Hp, Wp]

    mixed = cfg.var_weight * _norm01(var) + cfg.grad_weight * _norm01(grad_tok)  # [F, 1, Hp, Wp]
    score = _norm01(mixed) ** GAMMA
    parts = {"var_map": var, "grad_map": grad_tok, "score_fp32": score, "ga_map": score.to(torch.bfloat16)}
    return {name: t.reshape(B, S, Hp, Wp) for name, t in parts.items()}


def official_ga_map(images_normed: torch.Tensor, patch_tokens: torch.Tensor, proj: torch.Tensor,
                    cfg: MergeConfig, *, patch_size: int) -> torch.Tensor:
    """The official GA map, [B, S, Hp, Wp] bfloat16 (see `official_ga_parts` for the arguments)."""
    return official_ga_parts(images_normed, patch_tokens, proj, cfg, patch_size=patch_size)["ga_map"]


def num_protected(num_patches: int, cfg: MergeConfig) -> int:
    """The official protected count per frame: ``max(1, int(num_patches * protect_ratio))``."""
    return max(1, int(num_patches * cfg.protect_ratio))


def count_kept(num_frames: int, num_special: int, grid: tuple[int, int], cfg: MergeConfig) -> int:
    """Slots of an official plan when no source stays unmerged (every realistic shape: the requested
    ``int(0.9 * N)`` exceeds the source list): ``S*T + Hp*Wp + (S-1) * (Hp//sr) * (Wp//sc)``
    destinations plus ``S * k`` protected slots (duplicates included). Otherwise a lower bound."""
    S, T, (Hp, Wp) = int(num_frames), int(num_special), (int(grid[0]), int(grid[1]))
    sr, sc = cfg.anchor_stride
    return S * T + Hp * Wp + (S - 1) * (Hp // sr) * (Wp // sc) + S * num_protected(Hp * Wp, cfg)


def _destination_buffer(scores: torch.Tensor, num_special: int, cfg: MergeConfig) -> torch.Tensor:
    """The official int64 buffer: -1 at destinations, 0 elsewhere.

    Args:
        scores: [B, S, Hp, Wp] GA map.

    Returns:
        [B, N] int64.
    """
    B, S, Hp, Wp = scores.shape
    T, sr, sc = num_special, *cfg.anchor_stride
    P = T + Hp * Wp
    buf = torch.zeros(B, S, P, dtype=torch.int64, device=scores.device)  # [B, S, P]
    buf[:, 0] = -1  # all of frame 0
    buf[:, :, :T] = -1  # every special token
    Hc, Wc = Hp // sr, Wp // sc
    if S > 1 and Hc > 0 and Wc > 0:
        Hv, Wv = Hc * sr, Wc * sc
        Fo = B * (S - 1)
        block = scores[:, 1:, :Hv, :Wv].reshape(Fo, Hv, Wv)  # [Fo, Hv, Wv]
        # The official reshape without a permute: each "cell" is a 1 x (sr*sc) run of the row-major block.
        strip_min = block.reshape(Fo, Hc, Wc, sr * sc).argmin(dim=-1)  # [Fo, Hc, Wc]
        mark = torch.zeros(Fo, Hc, Wc, sr * sc, dtype=torch.int64, device=scores.device)
        mark.scatter_(3, strip_min.unsqueeze(-1), -1)  # [Fo, Hc, Wc, sr*sc]
        mark = mark.view(Fo, Hc, Wc, sr, sc).transpose(2, 3).reshape(Fo, Hv * Wv)  # real cells, row stride Wv
        buf[:, 1:, T:T + Hv * Wv] = mark.view(B, S - 1, Hv * Wv)
    return buf.view(B, S * P)


def build_official_plan(scores: torch.Tensor, metric: torch.Tensor, num_special: int,
                        cfg: MergeConfig) -> MergePlan:
    """The official partition, matching and slot layout, as a `MergePlan` for `merge` / `unmerge`.

    Slots follow the official order ``[unmerged | destinations | protected]``; ``kept_idx`` holds
    the token of every slot, so a protected destination appears twice: its position maps to its
    protected slot (``assign``, what unmerge reads) and also feeds its destination slot
    (``extra_pos``/``extra_slot``, what merge adds).

    Args:
        scores: [B, S, Hp, Wp] the official GA map (bf16, `official_ga_map`); ranks protection and
            anchors with the official ops (``topk``, ``argmin``) in its dtype.
        metric: [B, N, C] the block's normalised input, N = S * (T + Hp*Wp); cast to bf16.
        num_special: T, special tokens per frame.
        cfg: ``protect_ratio``, ``anchor_stride``.

    Returns:
        A `MergePlan` (``partition.official`` is True).
    """
    _check_plan_inputs(scores, metric, num_special)
    (B, S, Hp, Wp), T = scores.shape, num_special
    HW, P, N = Hp * Wp, T + Hp * Wp, S * (T + Hp * Wp)
    device = scores.device
    ar = lambda n: torch.arange(n, device=device)  # noqa: E731

    # Protection: topk of the score per frame (frame 0 too), as flat positions in frame-major order.
    k = num_protected(HW, cfg)
    top = scores.reshape(B * S, HW).topk(k, dim=1).indices.view(B, S, k)  # [B, S, k]
    prot_pos = (top + (ar(S) * P + T)[None, :, None]).reshape(B, S * k)  # [B, S*k]
    is_prot = torch.zeros(B, N, dtype=torch.bool, device=device).scatter_(1, prot_pos, True)  # [B, N]

    # Destinations and the official list orders (an unstable argsort of the buffer).
    buf = _destination_buffer(scores, T, cfg)  # [B, N]
    order = buf.view(B, N, 1).argsort(dim=1).view(B, N)  # [B, N]
    D = S * T + HW + (S - 1) * (Hp // cfg.anchor_stride[0]) * (Wp // cfg.anchor_stride[1])
    dst_pos, pool_pos = order[:, :D], order[:, D:]  # [B, D], [B, n_pool]
    n_pool = N - D
    best_sim, best_dst = _best_destinations(metric, dst_pos, pool_pos)  # [B, n_pool] each
    edges, n_valid = _edge_order(best_sim, is_prot.gather(1, pool_pos))  # [B, n_pool], [B]
    n_merged, n_unm, U = _merge_counts(n_valid, N, n_pool)  # [B], [B], max unmerged
    K_item = n_unm + D + S * k  # [B]
    K = U + D + S * k

    # Slots [unmerged | destinations | protected]; index N (positions) and K (slots) are trash.
    first_dst = n_unm  # [B], slot of the first destination
    i = ar(n_pool)[None]  # [1, n_pool]
    edge_pos = pool_pos.gather(1, edges)  # [B, n_pool], positions in edge order
    merged = i < n_merged[:, None]  # [B, n_pool]
    unm = (i >= n_merged[:, None]) & (i < n_valid[:, None])
    dst_slot = first_dst[:, None] + ar(D)[None]  # [B, D]
    prot_slot = first_dst[:, None] + D + ar(S * k)[None]  # [B, S*k]
    src_slot = torch.where(merged, first_dst[:, None] + best_dst.gather(1, edges),
                           torch.where(unm, i - n_merged[:, None], K))  # [B, n_pool]

    assign, kept_idx = _slot_tables(N, K, (dst_pos, dst_slot), (torch.where(merged | unm, edge_pos, N), src_slot),
                                    (prot_pos, prot_slot), (torch.where(unm, i - n_merged[:, None], K), edge_pos))
    kept_mask = ar(K)[None] < K_item[:, None]  # [B, K]

    # Protected destinations also feed their destination slot (the duplicate entering attention).
    b_of, j_of = is_prot.gather(1, dst_pos).nonzero(as_tuple=True)  # [E] each
    extra_pos, extra_slot = b_of * N + dst_pos[b_of, j_of], b_of * K + dst_slot[b_of, j_of]  # flat positions, slots
    sizes = torch.zeros(B, K, dtype=torch.long, device=device).scatter_add_(1, assign, torch.ones_like(assign))
    sizes.view(-1).index_add_(0, extra_slot, torch.ones_like(extra_slot))  # [B, K]

    role = torch.full((B, N + 1), int(TokenRole.KEPT), dtype=torch.int8, device=device)
    role.scatter_(1, dst_pos, int(TokenRole.DESTINATION))
    role.scatter_(1, torch.where(merged, edge_pos, N), int(TokenRole.SOURCE))
    role = role[:, :N].contiguous()  # [B, N]
    M = int(n_merged.max()) if B > 0 and n_pool > 0 else 0
    part = Partition(role=role, protected=is_prot.view(B, S, P)[:, :, T:].contiguous(), kept_idx=kept_idx,
                     kept_mask=kept_mask, kept_len=K_item,
                     is_absorber=(ar(K)[None] >= first_dst[:, None]) & (ar(K)[None] < first_dst[:, None] + D),
                     src_idx=edge_pos[:, :M].contiguous(),  # [B, M], merged sources in the official order
                     src_mask=ar(M)[None] < n_merged[:, None], src_len=n_merged,
                     slot_of=torch.where(role == int(TokenRole.SOURCE), -1, assign), num_frames=S, num_special=T,
                     grid=(Hp, Wp), min_kept=int(K_item.min()) if U > 0 else K, max_absorbers=D,
                     uniform=(int(K_item.min()) if U > 0 else K) == K, official=True)
    flat_assign = (assign + ar(B)[:, None] * K).reshape(B * N)  # [B*N]
    return MergePlan(partition=part, assign=assign, sizes=sizes, flat_assign=flat_assign,
                     extra_pos=extra_pos, extra_slot=extra_slot)


def _merge_counts(n_valid: torch.Tensor, N: int, n_pool: int) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Merged and unmerged sources per item [B] (the official ratio of N, at most the unprotected ones) and
    the largest unmerged count; without a host sync when every unprotected source is merged."""
    r = min(int(N * MERGE_RATIO), n_pool)
    n_merged = n_valid.clamp_max(r)  # [B]
    if n_pool <= r:  # every unprotected source is merged (always, in practice)
        return n_merged, torch.zeros_like(n_valid), 0
    n_unm = n_valid - n_merged
    return n_merged, n_unm, int(n_unm.max())


def _check_plan_inputs(scores: torch.Tensor, metric: torch.Tensor, num_special: int) -> None:
    if scores.dim() != 4 or not scores.dtype.is_floating_point:
        raise ValueError(f"scores must be a floating [B, S, Hp, Wp] tensor; got {tuple(scores.shape)} {scores.dtype}")
    if not (isinstance(num_special, int) and num_special >= 0):
        raise ValueError(f"num_special must be an int >= 0; got {num_special!r}")
    B, S, Hp, Wp = scores.shape
    N = S * (num_special + Hp * Wp)
    if metric.dim() != 3 or metric.shape[:2] != (B, N):
        raise ValueError(f"metric must be [B={B}, N=S*(T+Hp*Wp)={N}, C]; got {tuple(metric.shape)}")
    if not metric.dtype.is_floating_point:
        raise TypeError(f"metric must be floating point; got {metric.dtype}")


def _edge_order(best_sim: torch.Tensor, pool_protected: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The official edge order over the pool [B, n_pool]: by similarity, descending (an unstable sort, as the
    official code's), then the unprotected first (stable); and the unprotected count per item [B]."""
    edges = best_sim.argsort(dim=-1, descending=True)  # [B, n_pool]
    edge_prot = pool_protected.gather(1, edges)  # [B, n_pool]
    edges = edges.gather(1, torch.sort(edge_prot.to(torch.uint8), dim=1, stable=True).indices)  # unprotected first
    return edges, best_sim.shape[1] - edge_prot.sum(dim=1)


def _slot_tables(N: int, K: int, dst: tuple, src: tuple, prot: tuple, unmerged: tuple
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """``assign`` [B, N] (the slot every position reads) and ``kept_idx`` [B, K] (the token of every slot;
    padding: position 0) from (positions, slots) of the destinations, the pool (merged and unmerged; position
    N is trash), the protected tokens, and (slots, positions) of the unmerged ones (slot K is trash)."""
    B = dst[0].shape[0]
    device = dst[0].device
    assign = torch.full((B, N + 1), K, dtype=torch.long, device=device)
    assign.scatter_(1, dst[0], dst[1])
    assign.scatter_(1, src[0], src[1])
    assign.scatter_(1, prot[0], prot[1])  # protected tokens read their protected slot
    kept_idx = torch.zeros(B, K + 1, dtype=torch.long, device=device)
    kept_idx.scatter_(1, dst[1], dst[0])
    kept_idx.scatter_(1, unmerged[0], unmerged[1])
    kept_idx.scatter_(1, prot[1], prot[0])
    return assign[:, :N].contiguous(), kept_idx[:, :K].contiguous()


def _best_destinations(metric: torch.Tensor, dst_pos: torch.Tensor, pool_pos: torch.Tensor
                       ) -> tuple[torch.Tensor, torch.Tensor]:
    """Matching: bf16 cosine similarity of every pool token [B, n_pool] (positions) with the destinations
    [B, D], the first maximum in the official destination order. Returns (similarity, index into dst_pos)."""
    B, D = dst_pos.shape
    n_pool = pool_pos.shape[1]
    m = metric.to(device=dst_pos.device, dtype=torch.bfloat16)
    m = m / m.norm(dim=-1, keepdim=True)  # [B, N, C], bf16 arithmetic
    C = m.shape[2]
    best_sim = torch.empty(B, n_pool, dtype=torch.bfloat16, device=dst_pos.device)  # [B, n_pool]
    best_dst = torch.empty(B, n_pool, dtype=torch.long, device=dst_pos.device)  # index into dst_pos
    if n_pool > 0:
        dst_t = m.gather(1, dst_pos[..., None].expand(B, D, C)).transpose(1, 2)  # [B, C, D]
        pool = m.gather(1, pool_pos[..., None].expand(B, n_pool, C))  # [B, n_pool, C]
        chunk = min(SIMILARITY_CHUNK, n_pool)
        for start in range(0, n_pool, chunk):
            sim = torch.bmm(pool[:, start:start + chunk], dst_t)  # [B, c, D]
            best_sim[:, start:start + chunk], best_dst[:, start:start + chunk] = sim.max(dim=2)
    return best_sim, best_dst


def ga_tokens_fallback(patch: torch.Tensor) -> torch.Tensor:
    """The first plan layer's patch tokens [B, S, Hp*Wp, C], for aggregators that do not hand over their
    patch-embed output (foreign modules): the official GA map reads the DINO tokens, so plans may then
    differ from the official ones (a warning per call)."""
    logger.warning("official-compatible merging: this aggregator does not hand its patch-embed tokens to "
                   "the plans; the GA map's variance term uses the first global block's input instead, so "
                   "plans can differ from the official code's")
    return patch


def projection_for(proj: torch.Tensor | torch.Generator | None, channels: int, cfg: MergeConfig,
                   device: torch.device) -> torch.Tensor:
    """The variance projection of an official-compatible forward: a given [C, D] tensor, drawn from a
    given generator, or `official_projection` seeded ``cfg.seed`` on ``device``."""
    dim = cfg.var_proj_dim
    if isinstance(proj, torch.Tensor):
        return proj
    if dim == 0:
        return torch.eye(channels, device=device)
    if isinstance(proj, torch.Generator):
        return official_projection(channels, dim, proj)
    if proj is None:
        return official_projection(channels, dim, seed=cfg.seed, device=device)
    raise TypeError(f"proj must be a Tensor, a torch.Generator or None; got {type(proj).__name__}")


class OfficialPlanner:
    """The official method as a plug-in of `ForwardPlans` (see
    `litevggt.merge.make_plans`): the official GA map once per forward, from the images and the
    patch-embed tokens the aggregator hands over (rounded to bf16, as the official aggregator does,
    whatever the model's dtype), then the whole official plan at every plan layer."""

    reads_patch_tokens = True  # ForwardPlans keeps the aggregator's patch-embed tokens for build()

    @staticmethod
    def count_kept(num_frames: int, num_special: int, grid: tuple[int, int], cfg: MergeConfig) -> int:
        return count_kept(num_frames, num_special, grid, cfg)

    @staticmethod
    def scores(plans: "ForwardPlans", patch: torch.Tensor) -> torch.Tensor:
        """The official GA map [B, Sl, Hp, Wp] (bf16) of the held frames, once per forward, from the patch-embed
        tokens the aggregator handed over (``patch``, the first plan layer's, when it did not)."""
        tokens = plans.patch_tokens
        if tokens is None:
            tokens = ga_tokens_fallback(patch)
        # the official aggregator rounds the DINO patch tokens to bf16 before its GA map (aggregator.py:230),
        # whatever the model's dtype: a float32 model must round them too, or ties and the ranking move
        tokens = tokens.to(torch.bfloat16)
        proj = projection_for(plans.proj, tokens.shape[-1], plans.cfg, tokens.device)
        return official_ga_map(normalize_images(plans.images), tokens, proj, plans.cfg, patch_size=plans.patch_size)

    @staticmethod
    def plan(plans: "ForwardPlans", metric: torch.Tensor) -> MergePlan:
        """The plan at a plan layer. ``metric``: [B, N, C] the block's normalised input (every frame)."""
        return build_official_plan(plans.scores, metric, plans.num_special, plans.cfg)


PLANNER = OfficialPlanner()

__all__ = ["OfficialPlanner", "PLANNER", "GAMMA", "IMAGENET_MEAN", "IMAGENET_STD", "MERGE_RATIO", "SIMILARITY_CHUNK", "build_official_plan",
           "count_kept", "ga_tokens_fallback", "normalize_images", "num_protected", "official_ga_map",
           "official_ga_parts", "official_projection", "projection_for"]

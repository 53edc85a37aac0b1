"""Properties of the merging math (litevggt.merge): config, GA map, partition, matching, merge.

Brute-force references are plain Python loops over frames, cells and sources on small problems.

The tests taking ``device`` build partitions, plans and merges on that device (``pytest -m device``) and
hold them to the CPU's claims: integer results (roles, assignments, sizes, tie-breaks) exactly, float64
means and gradients to the same 1e-12 / default tolerances (float64 sums in another order differ by
~1e-16 relative), bfloat16 / float32 merges to the rounding of their result as on the CPU.
"""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from conftest import needs_float64
from litevggt.merge import (
    MergeConfig,
    TokenRole,
    attention_bias,
    build_partition,
    build_plan,
    count_kept,
    ga_map,
    gradient_map,
    make_projection,
    match,
    merge,
    normalize_per_frame,
    unmerge,
    variance_map,
)

SRC, DST, KEEP = int(TokenRole.SOURCE), int(TokenRole.DESTINATION), int(TokenRole.KEPT)


def _distinct_scores(B, S, Hp, Wp, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    n = B * S * Hp * Wp
    return (torch.randperm(n, generator=g).to(dtype) / n).view(B, S, Hp, Wp)


def _metric(B, N, C, seed=1, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(B, N, C, generator=g, dtype=dtype)


def _cells(Hp, Wp, stride):
    sr, sc = stride
    for r0 in range(0, Hp, sr):
        for c0 in range(0, Wp, sc):
            yield [(r, c) for r in range(r0, min(r0 + sr, Hp)) for c in range(c0, min(c0 + sc, Wp))]


def _reference_roles(scores, T, cfg):
    """Brute-force roles [B, N] for method ga, from the paper's rules."""
    B, S, Hp, Wp = scores.shape
    HW = Hp * Wp
    k = cfg.num_protected(HW)
    roles = []
    for b in range(B):
        row = []
        for s in range(S):
            sc = scores[b, s].reshape(-1).tolist()
            prot = set(sorted(range(HW), key=lambda i: (-sc[i], i))[:k])
            patch = [SRC] * HW
            if s == 0:
                patch = [DST] * HW
            else:
                for cell in _cells(Hp, Wp, cfg.anchor_stride):
                    free = [r * Wp + c for r, c in cell if r * Wp + c not in prot]
                    if free:
                        patch[min(free, key=lambda i: (sc[i], i))] = DST
            for i in prot:
                patch[i] = KEEP
            row += [DST if cfg.specials_absorb else KEEP] * T + patch
        roles.append(row)
    return torch.tensor(roles, dtype=torch.int8)


# ---------------------------------------------------------------------------------------- config
def test_config_defaults_and_presets():
    cfg = MergeConfig()
    assert cfg == MergeConfig.paper(protection="anchors_first") == MergeConfig.preset("default")
    assert MergeConfig.paper().protection == "protect_first"
    assert (cfg.method, cfg.grad_weight, cfg.var_weight, cfg.protect_ratio) == ("ga", 0.7, 0.3, 0.1)
    assert cfg.anchor_stride == (2, 2) and cfg.recompute_layers == (0, 6, 12, 18)
    assert [layer for layer in range(24) if cfg.recompute_at(layer)] == [0, 6, 12, 18]
    assert cfg.plan_layer(5) == 0 and cfg.plan_layer(6) == 6 and cfg.plan_layer(23) == 18
    assert MergeConfig.official().recompute_layers == (0, 6, 15, 20)
    every = MergeConfig.every_layer()
    assert all(every.recompute_at(i) for i in range(24)) and every.method == "ga"
    once = MergeConfig.once()
    assert [i for i in range(24) if once.recompute_at(i)] == [0] and all(once.merges_at(i) for i in range(24))
    late = MergeConfig.once(start_layer=3)
    assert late.recompute_layers == (3,) and not late.merges_at(2) and late.plan_layer(2) is None
    naive = MergeConfig.naive()
    assert naive.method == "naive" and naive.effective_protect_ratio == 0 and naive.recompute_at(7)
    none = MergeConfig.none()
    assert not none.enabled and not any(none.merges_at(i) or none.recompute_at(i) for i in range(24))
    assert MergeConfig(anchor_stride=[2, 3]).anchor_stride == (2, 3)
    assert MergeConfig(recompute_layers=[0, 4]).recompute_layers == (0, 4)
    assert MergeConfig.preset("official") == MergeConfig.official()
    with pytest.raises(Exception):
        cfg.method = "none"  # frozen


@pytest.mark.parametrize("kwargs, field", [
    ({"method": "tome"}, "method"),
    ({"grad_weight": -0.1}, "grad_weight"),
    ({"var_weight": float("nan")}, "var_weight"),
    ({"grad_weight": 0.0, "var_weight": 0.0}, "grad_weight"),
    ({"var_window": 0}, "var_window"),
    ({"var_window": 4}, "var_window"),
    ({"var_proj_dim": -1}, "var_proj_dim"),
    ({"protect_ratio": 1.0}, "protect_ratio"),
    ({"protect_ratio": -0.01}, "protect_ratio"),
    ({"anchor_stride": (0, 2)}, "anchor_stride"),
    ({"anchor_stride": (2,)}, "anchor_stride"),
    ({"anchor_stride": (2, 2.5)}, "anchor_stride"),
    ({"recompute_layers": (0, 6, 6)}, "recompute_layers"),
    ({"recompute_layers": (6, 0)}, "recompute_layers"),
    ({"recompute_layers": ()}, "recompute_layers"),
    ({"recompute_layers": (2, 6)}, "recompute_layers"),  # does not contain start_layer 0
    ({"recompute_layers": (0, 6), "start_layer": 2}, "recompute_layers"),
    ({"start_layer": -1}, "start_layer"),
    ({"size_weighted": 1}, "size_weighted"),
    ({"seed": -3}, "seed"),
    ({"match_chunk_size": 0}, "match_chunk_size"),
    ({"frame_window": -1}, "frame_window"),
])
def test_config_rejects_bad_values(kwargs, field):
    with pytest.raises(ValueError, match=field):
        MergeConfig(**kwargs)


def test_config_layer_queries_reject_bad_layers():
    with pytest.raises(ValueError, match="layer"):
        MergeConfig().recompute_at(-1)


# ---------------------------------------------------------------------------------------- GA map
def _images_from_gray(gray):  # [B, S, H, W] -> [B, S, 3, H, W]
    return gray[:, :, None].expand(-1, -1, 3, -1, -1).contiguous()


def test_gradient_map_constant_is_zero_and_ramps_are_uniform():
    H, W, ps = 28, 42, 14
    const = torch.full((2, 3, 3, H, W), 0.37, dtype=torch.float64)
    assert torch.equal(gradient_map(const, ps), torch.zeros(2, 3, H // ps, W // ps, dtype=torch.float64))
    yy, xx = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64),
                            indexing="ij")
    for ramp in (xx / W, yy / H, 0.3 * xx / W + 0.5 * yy / H):
        g = gradient_map(_images_from_gray(ramp[None, None]), ps)[0, 0]  # [Hp, Wp]
        assert g.min() > 0
        torch.testing.assert_close(g, torch.full_like(g, float(g.mean())))  # no border peak or dip
    # A vertical step: the patches touching it score highest, the others 0.
    step = (xx >= 21).double()
    g = gradient_map(_images_from_gray(step[None, None]), 7)[0, 0]  # [4, 6], edge between cols 2 and 3
    assert torch.all(g[:, 2:4] > 0) and torch.all(g[:, [0, 1, 4, 5]] == 0)


def test_gradient_map_matches_conv_sobel():
    g = torch.Generator().manual_seed(0)
    img = torch.rand(1, 2, 3, 9, 11, generator=g, dtype=torch.float64)
    got = gradient_map(img, 1)  # patch 1: the per-pixel magnitude
    gray = (img * torch.tensor([0.299, 0.587, 0.114], dtype=torch.float64).view(1, 1, 3, 1, 1)).sum(2)
    kx = torch.tensor([[-1, 0, 1], [-2, 0, 2], [-1, 0, 1]], dtype=torch.float64)
    gx = F.conv2d(gray.view(2, 1, 9, 11), kx.view(1, 1, 3, 3))
    gy = F.conv2d(gray.view(2, 1, 9, 11), kx.t().reshape(1, 1, 3, 3))
    mag = (gx ** 2 + gy ** 2).sqrt().view(1, 2, 7, 9)
    torch.testing.assert_close(got[:, :, 1:-1, 1:-1], mag)
    torch.testing.assert_close(got[:, :, 0, 1:-1], mag[:, :, 0])  # replicated border
    torch.testing.assert_close(got[:, :, :, 0], got[:, :, :, 1])


def _reference_variance(tok, window):  # tok [Hp, Wp, D]; replicate (clamped) neighbourhood
    Hp, Wp, _ = tok.shape
    r = window // 2
    out = torch.zeros(Hp, Wp, dtype=tok.dtype)
    for i in range(Hp):
        for j in range(Wp):
            vals = torch.stack([tok[min(max(i + di, 0), Hp - 1), min(max(j + dj, 0), Wp - 1)]
                                for di in range(-r, r + 1) for dj in range(-r, r + 1)])  # [w*w, D]
            out[i, j] = vals.var(dim=0, unbiased=False).mean()
    return out


@pytest.mark.parametrize("grid, window", [((5, 7), 3), ((4, 3), 5), ((3, 4), 1)])
def test_variance_map_matches_brute_force(grid, window):
    Hp, Wp = grid
    g = torch.Generator().manual_seed(3)
    tok = torch.randn(2, 2, Hp, Wp, 6, generator=g, dtype=torch.float64)
    got = variance_map(tok, window)
    for b in range(2):
        for s in range(2):
            torch.testing.assert_close(got[b, s], _reference_variance(tok[b, s], window))
    flat = variance_map(tok.reshape(2, 2, Hp * Wp, 6), window, grid=grid)
    torch.testing.assert_close(flat, got)
    proj = make_projection(6, 3, seed=5, dtype=torch.float64)
    torch.testing.assert_close(variance_map(tok, window, proj), variance_map(tok @ proj, window))


def test_variance_map_constant_tokens_have_zero_variance_at_borders_too():
    tok = torch.full((1, 2, 5, 6, 4), 3.0) + torch.arange(4.0)  # constant per channel
    assert torch.allclose(variance_map(tok, 3), torch.zeros(1, 2, 5, 6), atol=1e-6)


def test_normalize_per_frame():
    m = torch.stack([torch.full((3, 4), 2.5), torch.arange(12.0).view(3, 4)])[None]  # [1, 2, 3, 4]
    n = normalize_per_frame(m)
    assert torch.equal(n[0, 0], torch.zeros(3, 4))
    assert n[0, 1].min() == 0 and n[0, 1].max() == 1 and not torch.isnan(n).any()


def test_make_projection_is_seeded_and_leaves_global_rng_alone():
    state = torch.get_rng_state()
    a = make_projection(16, 4, seed=7)
    assert torch.equal(torch.get_rng_state(), state)
    assert torch.equal(a, make_projection(16, 4, seed=7)) and not torch.equal(a, make_projection(16, 4, seed=8))
    assert a.shape == (16, 4) and make_projection(16, 0, seed=7) is None
    assert make_projection(16, 4, seed=7, dtype=torch.float64).dtype == torch.float64


def test_ga_map_fuses_normalised_maps_and_is_deterministic():
    g = torch.Generator().manual_seed(0)
    imgs = torch.rand(1, 2, 3, 28, 42, generator=g)
    tok = torch.randn(1, 2, 6, 64, generator=g)
    cfg = MergeConfig()
    a = ga_map(imgs, tok, cfg, patch_size=14)
    assert a.shape == (1, 2, 2, 3) and torch.equal(a, ga_map(imgs, tok, cfg, patch_size=14))
    proj = make_projection(64, cfg.var_proj_dim, cfg.seed)
    want = 0.7 * normalize_per_frame(gradient_map(imgs, 14)) + \
        0.3 * normalize_per_frame(variance_map(tok, 3, proj, grid=(2, 3)))
    torch.testing.assert_close(a, want)
    only_var = ga_map(None, tok.view(1, 2, 2, 3, 64), MergeConfig(grad_weight=0.0))
    assert only_var.shape == (1, 2, 2, 3)
    with pytest.raises(ValueError, match="images"):
        ga_map(None, tok, cfg, patch_size=14)


def test_ga_map_on_the_device_equals_the_cpu(device):
    """The GA map (Sobel gradients, windowed variance of projected tokens, per-frame normalisation) on the
    device. float32 on both sides: the maps lie in [0, 1] and other summation orders move them by ~1e-7;
    atol 1e-5 is what an error in padding, the projection or the normalisation would exceed by far."""
    g = torch.Generator().manual_seed(2)
    imgs = torch.rand(2, 3, 3, 42, 56, generator=g)
    tok = torch.randn(2, 3, 12, 64, generator=g)
    cfg = MergeConfig()
    want = ga_map(imgs, tok, cfg, patch_size=14)
    got = ga_map(imgs.to(device), tok.to(device), cfg, patch_size=14)
    assert got.device.type == device.type and got.shape == want.shape == (2, 3, 3, 4)
    torch.testing.assert_close(got.cpu(), want, rtol=1e-5, atol=1e-5)


# ---------------------------------------------------------------------------------------- partition
@pytest.mark.parametrize("grid, stride", [((4, 6), (2, 2)), ((5, 7), (2, 2)), ((28, 37), (2, 2)),
                                          ((5, 4), (3, 2)), ((3, 5), (1, 1))])
def test_partition_matches_brute_force(grid, stride, device):
    needs_float64(device)
    Hp, Wp = grid
    B, S, T = 2, 3 if Hp * Wp < 200 else 2, 5
    scores = _distinct_scores(B, S, Hp, Wp, seed=Hp * Wp)
    cfg = MergeConfig.paper(anchor_stride=stride, protect_ratio=0.2)  # the paper's order (brute force below)
    part = build_partition(scores.to(device), T, cfg)
    assert part.role.device.type == device.type
    assert torch.equal(part.role.cpu(), _reference_roles(scores, T, cfg))
    P = T + Hp * Wp
    role = part.role.view(B, S, P)
    assert torch.all(role[:, :, :T] != SRC) and torch.all(role[:, 0] != SRC)  # specials, first frame
    assert torch.all(role[:, :, T:][part.protected] == KEEP)  # protected: never sources, never absorb
    assert int(part.protected.sum()) == B * S * cfg.num_protected(Hp * Wp)


@pytest.mark.parametrize("grid", [(6, 8), (28, 37)])
def test_anchor_is_true_cell_minimum_not_a_1x4_strip(grid):
    """Scores whose cell minimum lies in the cell's second row: a reshape without permute (the
    official code's 1x4 strips) picks other tokens."""
    Hp, Wp = grid
    B, S, T = 1, 2, 5
    g = torch.Generator().manual_seed(1)
    scores = 0.5 + 0.5 * torch.rand(B, S, Hp, Wp, generator=g, dtype=torch.float64)
    scores[:, :, 1::2, :] -= 0.5  # each full cell's minimum sits in its second row
    cfg = MergeConfig(protect_ratio=0.0)
    part = build_partition(scores, T, cfg)
    role = part.role.view(B, S, T + Hp * Wp)[0, 1, T:].view(Hp, Wp)
    n_cells = 0
    for cell in _cells(Hp, Wp, (2, 2)):
        want = min(cell, key=lambda rc: float(scores[0, 1, rc[0], rc[1]]))
        got = [rc for rc in cell if role[rc] == DST]
        assert got == [want], (cell, got, want)
        n_cells += 1
    assert int((role == DST).sum()) == n_cells == math.ceil(Hp / 2) * math.ceil(Wp / 2)
    # The buggy strip layout really differs on these scores (so this test can fail).
    if Wp % 4 == 0:
        strip = scores[0, 1].reshape(Hp // 2, Wp // 2, 4).argmin(-1)  # official: 4 consecutive tokens
        rows = (torch.arange(Hp // 2)[:, None] * 2 * Wp + torch.arange(Wp // 2)[None] * 4 + strip) // Wp
        assert torch.any(rows % 2 == 0)  # some strip minima land in a first row


def test_fully_protected_cell_has_no_destination_and_count_formula():
    B, S, T, Hp, Wp = 2, 3, 5, 5, 7
    scores = _distinct_scores(B, S, Hp, Wp, seed=4)
    scores[1, 2, 0:2, 0:2] += 10.0  # item 1, frame 2: the top-4 tokens fill cell (0, 0)
    cfg = MergeConfig.paper(protect_ratio=0.12)  # k = floor(0.12 * 35) = 4; protection first
    assert cfg.num_protected(35) == 4
    part = build_partition(scores, T, cfg)
    role = part.role.view(B, S, T + Hp * Wp)[:, :, T:].view(B, S, Hp, Wp)
    assert torch.all(role[1, 2, 0:2, 0:2] == KEEP)
    # General formula: S*T + HW + sum_{s>=1} (k + cells with an unprotected token).
    for b in range(B):
        want = S * T + Hp * Wp
        for s in range(1, S):
            prot = part.protected[b, s].view(Hp, Wp)
            want += 4 + sum(any(not prot[r, c] for r, c in cell) for cell in _cells(Hp, Wp, (2, 2)))
        assert int(part.kept_len[b]) == want
    closed = count_kept(S, T, (Hp, Wp), cfg)
    assert closed == S * T + Hp * Wp + (S - 1) * (4 + 3 * 4)
    assert int(part.kept_len.max()) <= closed and part.num_slots == int(part.kept_len.max())
    assert part.padded == (int(part.kept_len.min()) < part.num_slots)


@pytest.mark.parametrize("grid", [(4, 4), (5, 7), (28, 37)])
def test_count_kept_equals_plan_without_protected_cells(grid):
    Hp, Wp = grid
    S, T = 3, 5
    for cfg in (MergeConfig(protect_ratio=0.0), MergeConfig.naive(), MergeConfig(anchor_stride=(3, 2))):
        part = build_partition(_distinct_scores(1, S, Hp, Wp) if cfg.uses_scores else None, T, cfg,
                               shape=(1, S, Hp, Wp))
        sr, sc = cfg.anchor_stride
        smallest_cell = min(len(cell) for cell in _cells(Hp, Wp, (sr, sc)))
        full_cells = sum(all(bool(part.protected[0, s].view(Hp, Wp)[r, c]) for r, c in cell)
                         for s in range(1, S) for cell in _cells(Hp, Wp, (sr, sc)))
        if cfg.num_protected(Hp * Wp) < smallest_cell:
            assert full_cells == 0
        assert int(part.kept_len[0]) == count_kept(S, T, grid, cfg) - full_cells
    assert count_kept(S, T, grid, MergeConfig.none()) == S * (T + Hp * Wp)


def test_specials_absorb_off_keeps_specials_out_of_matching():
    scores = _distinct_scores(1, 2, 4, 4)
    part = build_partition(scores, 3, MergeConfig(specials_absorb=False))
    role = part.role.view(1, 2, 19)
    assert torch.all(role[:, :, :3] == KEEP)
    plan = match(part, _metric(1, 38, 8), MergeConfig(specials_absorb=False))
    assert torch.all(plan.sizes[0][part.slot_of[0, [0, 1, 2, 19, 20, 21]]] == 1)


# ---------------------------------------------------------------------------------------- matching
def _brute_force_destinations(part, metric, window=None):
    B, N = part.role.shape
    P = part.tokens_per_frame
    want = torch.full((B, N), -1, dtype=torch.long)
    for b in range(B):
        absorbers = [int(part.kept_idx[b, j]) for j in range(part.num_slots) if part.is_absorber[b, j]]
        for i in range(N):
            if part.role[b, i] != SRC:
                want[b, i] = i
                continue
            fi = i // P
            cand = [d for d in absorbers if window is None or d // P == 0 or abs(d // P - fi) <= window]
            sims = [float(F.cosine_similarity(metric[b, i], metric[b, d], dim=0)) for d in cand]
            want[b, i] = cand[max(range(len(cand)), key=lambda j: (sims[j], -j))]
    return want


@pytest.mark.parametrize("chunk", [None, 1, 7])
def test_match_equals_brute_force_cosine_argmax(chunk, device):
    needs_float64(device)
    B, S, T, Hp, Wp, C = 2, 3, 2, 3, 5, 6
    N = S * (T + Hp * Wp)
    cfg = MergeConfig(match_chunk_size=chunk)
    part = build_partition(_distinct_scores(B, S, Hp, Wp), T, cfg)  # the brute force reads it on the CPU
    metric = _metric(B, N, C)
    plan = match(build_partition(_distinct_scores(B, S, Hp, Wp).to(device), T, cfg), metric.to(device), cfg)
    assert plan.assign.device.type == device.type
    assert torch.equal(plan.destination().cpu(), _brute_force_destinations(part, metric))


def test_match_breaks_ties_to_the_lowest_slot(device):
    needs_float64(device)
    B, S, T, Hp, Wp = 1, 2, 1, 2, 2
    N = S * (T + Hp * Wp)
    part = build_partition(_distinct_scores(B, S, Hp, Wp).to(device), T, MergeConfig(protect_ratio=0.0))
    metric = torch.ones(B, N, 4, device=device)  # every similarity equal (max(dim).indices: the first maximum)
    plan = match(part, metric, MergeConfig())
    src = part.role[0] == SRC
    assert src.any() and torch.all(plan.assign[0][src] == 0)


def test_frame_window_is_respected():
    B, S, T, Hp, Wp, C = 1, 6, 1, 2, 4, 5
    P, N = T + Hp * Wp, S * (T + Hp * Wp)
    cfg = MergeConfig(frame_window=1, match_chunk_size=3)
    part = build_partition(_distinct_scores(B, S, Hp, Wp), T, cfg)
    metric = _metric(B, N, C, seed=9)
    plan = match(part, metric, cfg)
    dst = plan.destination()[0]
    src = (part.role[0] == SRC).nonzero().flatten()
    df, sf = dst[src] // P, src // P
    assert torch.all((df == 0) | ((df - sf).abs() <= 1))
    assert torch.equal(plan.destination(), _brute_force_destinations(part, metric, window=1))
    unrestricted = match(part, metric, MergeConfig())
    assert not torch.equal(unrestricted.assign, plan.assign)  # the window really changed something


# ---------------------------------------------------------------------------------------- merge / unmerge
def _plan(B=2, S=3, T=5, Hp=5, Wp=7, C=8, cfg=None, dtype=torch.float64, device="cpu"):
    cfg = cfg or MergeConfig.paper(protect_ratio=0.12)  # k = 4 on a 5x7 grid; the paper's order (padding)
    scores = _distinct_scores(B, S, Hp, Wp)
    scores[:, :, -1] -= 1.0  # keep the partial cells (last row / column) unprotected ...
    scores[:, :, :, -1] -= 1.0
    scores[-1, -1, 0:2, 0:2] += 10.0  # ... and fully protect one cell of the last item: its K is smaller
    part = build_partition(scores.to(device), T, cfg)
    return match(part, _metric(B, S * (T + Hp * Wp), C, dtype=dtype).to(device), cfg)


def test_assign_is_a_valid_cover_and_merge_is_the_slot_mean(device):
    needs_float64(device)
    plan = _plan(device=device)
    part = plan.partition
    B, N, K = plan.batch_size, plan.num_tokens, plan.num_slots
    assert part.padded and int(part.kept_len[1]) < K
    # every position maps to exactly one real slot; kept tokens to their own slot
    assert torch.all((plan.assign >= 0) & (plan.assign < part.kept_len[:, None]))
    kept = part.role != SRC
    assert torch.equal(plan.assign[kept], part.slot_of[kept])
    assert torch.all(part.is_absorber.gather(1, plan.assign)[~kept])  # sources land on absorbers
    assert torch.equal(plan.sizes.sum(1), torch.full((B,), N, device=device))
    assert torch.all(plan.sizes[~part.kept_mask] == 0) and torch.all(plan.sizes[part.kept_mask] >= 1)
    assert torch.all(plan.sizes[~part.is_absorber & part.kept_mask] == 1)  # protected absorb nothing
    # kept_idx lists each kept position once, in increasing order
    for b in range(B):
        idx = part.kept_idx[b, : int(part.kept_len[b])]
        assert torch.equal(idx, kept[b].nonzero().flatten())
    x = torch.randn(B, N, 3, 4, dtype=torch.float64).to(device)
    y = merge(plan, x)
    assert y.shape == (B, K, 3, 4)
    for b in range(B):
        for j in range(int(part.kept_len[b])):
            members = (plan.assign[b] == j).nonzero().flatten()
            torch.testing.assert_close(y[b, j], x[b, members].mean(0))
    assert torch.all(y[~part.kept_mask] == 0)
    back = unmerge(plan, y)
    single = plan.sizes.gather(1, plan.assign) == 1  # [B, N]
    assert torch.equal(back[single], x[single])
    assert torch.equal(back, y[torch.arange(B, device=device)[:, None], plan.assign])
    const = torch.full((B, N, 5), 1.25, dtype=torch.float64, device=device)
    assert torch.equal(merge(plan, const)[part.kept_mask], torch.full((int(part.kept_len.sum()), 5), 1.25,
                                                                       dtype=torch.float64, device=device))


@pytest.mark.parametrize("protection", ["protect_first", "anchors_first"])
def test_batch_equals_items_one_by_one(protection, device):
    needs_float64(device)
    B, S, T, Hp, Wp, C = 3, 3, 5, 5, 7, 8
    N = S * (T + Hp * Wp)
    cfg = MergeConfig(match_chunk_size=5, protection=protection)
    scores = _distinct_scores(B, S, Hp, Wp)
    scores[1, 2, 0:2, 0:2] += 10.0  # item 1 has a smaller K
    scores, metric = scores.to(device), _metric(B, N, C).to(device)
    x = torch.randn(B, N, C, dtype=torch.float64).to(device)
    plan = match(build_partition(scores, T, cfg), metric, cfg)
    # the paper's order: the fully protected cell of item 1 lowers its K (padding); anchors first: one K
    assert len(set(plan.kept_len.tolist())) == (2 if protection == "protect_first" else 1)
    ym, yu = merge(plan, x), unmerge(plan, merge(plan, x))
    for b in range(B):
        one = match(build_partition(scores[b:b + 1], T, cfg), metric[b:b + 1], cfg)
        Kb = one.num_slots
        assert Kb == int(plan.kept_len[b])
        assert torch.equal(one.kept_idx[0], plan.kept_idx[b, :Kb])
        assert torch.equal(one.assign[0], plan.assign[b])
        assert torch.equal(one.sizes[0], plan.sizes[b, :Kb])
        torch.testing.assert_close(merge(one, x[b:b + 1])[0], ym[b, :Kb], rtol=0, atol=1e-12)
        torch.testing.assert_close(unmerge(one, merge(one, x[b:b + 1]))[0], yu[b], rtol=0, atol=1e-12)


def test_naive_partition_is_seeded_random_one_per_cell():
    B, S, T, Hp, Wp = 2, 3, 5, 5, 7
    cfg = MergeConfig.naive()
    shape = (B, S, Hp, Wp)
    a = build_partition(None, T, cfg, shape=shape)
    b = build_partition(None, T, cfg, shape=shape)
    c = build_partition(None, T, cfg.replace(seed=1), shape=shape)
    g = build_partition(None, T, cfg, torch.Generator().manual_seed(1), shape=shape)
    assert torch.equal(a.role, b.role) and not torch.equal(a.role, c.role) and torch.equal(c.role, g.role)
    assert not a.protected.any()
    role = a.role.view(B, S, T + Hp * Wp)[:, :, T:].view(B, S, Hp, Wp)
    assert torch.all(role[:, 0] == DST)
    for bb in range(B):
        for s in range(1, S):
            for cell in _cells(Hp, Wp, (2, 2)):
                assert sum(int(role[bb, s, r, cc] == DST) for r, cc in cell) == 1
    # over many draws, every token of a full cell is chosen sometimes
    gen = torch.Generator().manual_seed(0)
    hits = torch.zeros(4)
    for _ in range(40):
        r = build_partition(None, 0, cfg, gen, shape=(1, 2, 2, 2)).role.view(2, 4)[1]
        hits += (r == DST).double()
    assert torch.all(hits > 0)


@pytest.mark.parametrize("dtype", [torch.float64, torch.bfloat16, torch.float32])
def test_merge_unmerge_preserve_dtype_and_device(dtype, device):
    needs_float64(device)
    plan = _plan(dtype=dtype, device=device)
    x = torch.randn(plan.batch_size, plan.num_tokens, 6).to(device, dtype)
    y = merge(plan, x)
    z = unmerge(plan, y)
    assert y.dtype == z.dtype == dtype and y.device == z.device == x.device
    # reference: slot means computed in float64 from the float64 values of x, with explicit loops
    xd, assign = x.double().cpu(), plan.assign.cpu()
    ref = torch.zeros(plan.batch_size, plan.num_slots, x.shape[-1], dtype=torch.float64)
    for b in range(plan.batch_size):
        for n in range(plan.num_tokens):
            ref[b, assign[b, n]] += xd[b, n]
    ref = ref / plan.sizes.cpu().clamp_min(1)[..., None].double()
    tol = {torch.float64: 1e-12, torch.float32: 1e-6, torch.bfloat16: 1e-2}[dtype]  # rounding of the result
    torch.testing.assert_close(y.double().cpu(), ref, rtol=tol, atol=tol)
    torch.testing.assert_close(z.double().cpu(), ref.gather(1, assign[..., None].expand(-1, -1, x.shape[-1])),
                               rtol=tol, atol=tol)
    bias = attention_bias(plan, dtype)
    assert bias.dtype == dtype and bias.device == x.device


def test_attention_bias(device):
    needs_float64(device)
    plan = _plan(device=device)
    bias = attention_bias(plan, torch.float32)  # size-weighted
    assert bias.device.type == device.type
    assert bias.shape == (plan.batch_size, 1, 1, plan.num_slots)
    b = bias[:, 0, 0]
    assert torch.all(torch.isinf(b[~plan.kept_mask]) & (b[~plan.kept_mask] < 0))
    torch.testing.assert_close(b[plan.kept_mask], plan.sizes[plan.kept_mask].float().log())
    assert plan.padded
    flat = attention_bias(plan, torch.float32, size_weighted=False)[:, 0, 0]
    assert torch.all(flat[plan.kept_mask] == 0) and torch.all(torch.isinf(flat[~plan.kept_mask]))
    unpadded = _plan(B=1, device=device)
    assert not unpadded.padded and attention_bias(unpadded, torch.float32, size_weighted=False) is None


def test_stats_and_build_plan_end_to_end():
    B, S, T, ps, C = 1, 3, 5, 14, 16
    g = torch.Generator().manual_seed(0)
    images = torch.rand(B, S, 3, 4 * ps, 5 * ps, generator=g)
    x = torch.randn(B, S * (T + 20), C, generator=g)
    plan = build_plan(x, images, T, ps, MergeConfig())
    st = plan.stats()
    assert st.kept_tokens == (int(plan.kept_len[0]),) and st.total_tokens == S * (T + 20)
    assert st.num_sources == S * (T + 20) - st.kept_tokens[0]
    assert 0 <= st.frac_sources_to_first_frame <= 1 and st.max_cluster_size >= 2
    assert st.kept_tokens[0] == count_kept(S, T, (4, 5), MergeConfig())
    assert set(st.as_dict()) >= {"kept_fraction", "mean_cluster_size", "max_cluster_size"}
    naive = build_plan(x, images, T, ps, MergeConfig.naive())
    assert naive.num_slots == count_kept(S, T, (4, 5), MergeConfig.naive())
    with pytest.raises(ValueError, match="does not match"):
        build_plan(x[:, :-1], images, T, ps, MergeConfig())
    with pytest.raises(ValueError, match="none"):
        build_partition(None, T, MergeConfig.none(), shape=(1, 1, 2, 2))
    with pytest.raises(ValueError, match="scores"):
        build_partition(None, T, MergeConfig(), shape=(1, 1, 2, 2))


def test_merge_and_unmerge_are_differentiable(device):
    needs_float64(device)
    plan = _plan(device=device)
    x = torch.randn(plan.batch_size, plan.num_tokens, 3, dtype=torch.float64, device=device, requires_grad=True)
    merge(plan, x).sum().backward()
    size_of = plan.sizes.gather(1, plan.assign).double()  # [B, N]
    torch.testing.assert_close(x.grad, (1 / size_of)[..., None].expand_as(x))
    y = torch.randn(plan.batch_size, plan.num_slots, 3, dtype=torch.float64, device=device, requires_grad=True)
    unmerge(plan, y).sum().backward()
    torch.testing.assert_close(y.grad, plan.sizes.double()[..., None].expand_as(y))


@pytest.mark.parametrize("grid", [(4, 4), (5, 7), (28, 37), (3, 1)])
@pytest.mark.parametrize("absorb", [True, False])
def test_anchors_first_is_constant_size_and_exact(grid, absorb):
    """protection='anchors_first': every frame keeps k + cells tokens; K and the absorber count are
    known on the host and equal the counts in the partition, for every batch item, even when the
    highest scores fill whole cells (which removes anchors under the paper's order)."""
    Hp, Wp = grid
    B, S, T = 3, 4, 5
    cfg = MergeConfig(protection="anchors_first", specials_absorb=absorb, protect_ratio=0.3)
    g = torch.Generator().manual_seed(Hp * 100 + Wp)
    scores = torch.rand(B, S, Hp, Wp, generator=g)
    scores[0, :, :2, :2] += 5.0  # a fully "protectable" cell
    part = build_partition(scores, T, cfg)
    assert part.uniform
    K = count_kept(S, T, grid, cfg)
    assert part.num_slots == K and part.min_kept == K
    assert (part.kept_len == K).all()
    assert (part.is_absorber.sum(1) == part.max_absorbers).all()
    k = min(cfg.num_protected(Hp * Wp), Hp * Wp - math.ceil(Hp / 2) * math.ceil(Wp / 2))
    assert (part.protected.sum(-1) == k).all()
    # the anchors are still the lowest score of their cell
    anchors = (part.role.view(B, S, -1)[:, 1:, T:] == DST).view(B, S - 1, Hp, Wp)
    for b in range(B):
        for s_ in range(S - 1):
            for r in range(0, Hp, 2):
                for c in range(0, Wp, 2):
                    cell = scores[b, s_ + 1, r:r + 2, c:c + 2]
                    a = anchors[b, s_, r:r + 2, c:c + 2]
                    assert int(a.sum()) == 1 and cell[a].item() == cell.min().item()
    plan = match(part, _metric(B, S * (T + Hp * Wp), 8), cfg)
    x = torch.randn(B, S * (T + Hp * Wp), 8, dtype=torch.float64)
    assert merge(plan, x).shape == (B, K, 8)
    assert attention_bias(plan, torch.float32, size_weighted=False) is None  # nothing to mask


# ---------------------------------------------------------------------------------------- found by cosmic-ray
# A sampled cosmic-ray run over merge/ (benchmarks/mutation_cosmic_ray.json) left these behaviours untested.
def test_ga_map_infers_the_patch_size_from_grid_tokens():
    from litevggt.merge import ga_map

    images = torch.rand(1, 2, 3, 28, 42, generator=torch.Generator().manual_seed(0))
    tokens = torch.randn(1, 2, 2, 3, 16, generator=torch.Generator().manual_seed(1))  # [B, S, Hp, Wp, C]
    cfg = MergeConfig(var_proj_dim=0)  # 0 = every channel (a documented value)
    inferred = ga_map(images, tokens, cfg)  # patch size 14 from 28 / 2 and 42 / 3
    assert torch.equal(inferred, ga_map(images, tokens.flatten(2, 3), cfg, patch_size=14))
    with pytest.raises(ValueError, match="patch_size is required"):
        ga_map(images, tokens[:, :, :, :2], cfg)  # 28 / 2 != 42 / 2: no single square patch size


def test_naive_protects_nothing_and_keeps_the_counted_tokens():
    from litevggt.merge import build_plan

    S, T, Hp, Wp = 3, 5, 4, 6
    x = torch.randn(1, S * (T + Hp * Wp), 8, generator=torch.Generator().manual_seed(2))
    images = torch.rand(1, S, 3, 14 * Hp, 14 * Wp, generator=torch.Generator().manual_seed(3))
    # the preset, and the method with the default protect_ratio (0.1), which naive ignores
    for cfg in (MergeConfig.naive(), MergeConfig(method="naive", recompute_layers=None)):
        plan = build_plan(x, images, T, 14, cfg)
        assert int(plan.partition.protected.sum()) == 0
        assert plan.num_slots == S * T + Hp * Wp + (S - 1) * (Hp // 2) * (Wp // 2) == count_kept(S, T, (Hp, Wp), cfg)


def test_patch_refuses_an_aggregator_without_global_blocks():
    import litevggt
    from litevggt import VGGT, VGGTConfig

    model = VGGT(VGGTConfig.tiny(enable_track=False))
    model.aggregator.global_blocks = torch.nn.ModuleList()
    with pytest.raises(ValueError, match="contains no module"):
        litevggt.patch(model, MergeConfig())


def test_plan_stats_equal_a_brute_force_count():
    from litevggt.merge import build_plan

    S, T, Hp, Wp = 3, 2, 4, 5
    N, P = S * (T + Hp * Wp), T + Hp * Wp
    x = torch.randn(2, N, 8, generator=torch.Generator().manual_seed(4))
    images = torch.rand(2, S, 3, 14 * Hp, 14 * Wp, generator=torch.Generator().manual_seed(5))
    plan = build_plan(x, images, T, 14, MergeConfig())
    st = plan.stats()
    role, assign, kept_idx = plan.partition.role.tolist(), plan.assign.tolist(), plan.kept_idx.tolist()
    n_src = to_first = 0
    members: dict = {}
    for b in range(2):
        for n in range(N):
            dst = kept_idx[b][assign[b][n]]
            members.setdefault((b, dst), []).append(n)
            if role[b][n] == 0:
                n_src += 1
                to_first += dst // P == 0
    n_abs = int(plan.partition.is_absorber.sum())
    sizes = [len(v) for (b, d), v in members.items() if len(v) > 1]
    assert st.total_tokens == N and st.num_sources == n_src and st.num_absorbers == n_abs
    assert st.kept_tokens == tuple(len({kept_idx[b][a] for a in assign[b]}) for b in range(2))
    assert st.kept_fraction == pytest.approx(sum(st.kept_tokens) / (2 * N))
    assert st.mean_sources_per_absorber == pytest.approx(n_src / n_abs)
    assert st.mean_cluster_size == pytest.approx(sum(sizes) / len(sizes)) and st.max_cluster_size == max(sizes)
    assert st.frac_sources_to_first_frame == pytest.approx(to_first / n_src)


def test_forward_stats_count_tokens_and_plan_time_on_a_non_square_grid():
    import time

    from litevggt import LiteVGGT, VGGTConfig
    from litevggt.testing import randomize_weights

    model = randomize_weights(LiteVGGT(VGGTConfig.tiny(enable_track=False), MergeConfig()), 0).eval()
    images = torch.rand(1, 3, 3, 28, 70, generator=torch.Generator().manual_seed(6))
    t0 = time.perf_counter()
    with torch.inference_mode():
        model(images)
    wall = time.perf_counter() - t0
    st = model.last_merge_stats
    assert st.total_tokens == 3 * (model.config.patch_start_idx + 2 * 5)
    assert 0 < st.plan_time_s < wall

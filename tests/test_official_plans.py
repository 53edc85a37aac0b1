"""Official-compatible plans (MergeConfig.official()) against vectors made by the official LiteVGGT code.

The vectors (tests/data/official_litevggt/, README.md there) come from running the official merging code
unmodified. Two stages are tested apart, as its README asks: the GA map from the stored inputs, and the
plan from the stored GA map and metric (so backend rounding in the GA map cannot hide a plan error).
"""

import logging
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from litevggt import LiteVGGT, MergeConfig, VGGT, VGGTConfig, patch
from litevggt.merge import TokenRole, build_partition, build_plan, count_kept, merge, unmerge
from litevggt.merge.official import (build_official_plan, normalize_images, official_ga_map, official_ga_parts,
                                     official_projection, projection_for)
from litevggt.merge import make_plans
from litevggt.testing import randomize_weights

DATA = Path(__file__).parent / "data" / "official_litevggt"
T = 5  # camera + 4 registers (the official code's hard-coded count)
# case -> (S, H, W, tokens entering attention at every layer: the official N_m)
CASES = {"case_S4_224x224": (4, 224, 224, 568), "case_S3_168x224": (3, 168, 224, 360),
         "case_S3_224x210": (3, 224, 210, 439)}
LAYERS = {"case_S4_224x224": (0, 6, 15, 20), "case_S3_168x224": (0, 15), "case_S3_224x210": (0, 20)}
GA_CASES = ("case_S3_168x224", "case_S3_224x210")
# Merged sources whose best bf16 similarity is tied between destinations (index.json): the official
# tie order (first in its destination list) must be reproduced for them.
TIED = {("case_S4_224x224", 0): 9, ("case_S4_224x224", 6): 10, ("case_S4_224x224", 15): 9,
        ("case_S4_224x224", 20): 11, ("case_S3_168x224", 0): 1, ("case_S3_168x224", 15): 1,
        ("case_S3_224x210", 0): 0, ("case_S3_224x210", 20): 0}
# Protected tokens that are also destinations (enter attention twice), per plan: k in frame 0 + anchors.
DUPLICATED = {"case_S4_224x224": 41, "case_S3_168x224": 29, "case_S3_224x210": 36}
CFG = MergeConfig.official()


@pytest.fixture(scope="module")
def vectors():
    return {name: load_file(str(DATA / f"{name}.safetensors")) for name in CASES}


def official_plan(d, layer):
    return build_official_plan(d["ga_map"][:, 0][None], d[f"L{layer}_metric"][None], T, CFG)


PLAN_CASES = [(name, layer) for name, layers in LAYERS.items() for layer in layers]


# ---------------------------------------------------------------------------------------- GA map
@pytest.mark.parametrize("name", GA_CASES)
def test_ga_map_matches_official(vectors, name):
    """The bf16 GA map from the official inputs equals theirs. Allowed: the one-step rounding case the
    vectors' README documents (a CPU conv backend variant of the Sobel map, up to 1.6e-4, changed one
    bf16 entry by one step): at most 1 entry per case, by at most one bf16 step."""
    d = vectors[name]
    images = normalize_images(d["images_u8"].float() / 255)  # [S, 3, H, W] bf16, as the official code gets it
    parts = official_ga_parts(images[None], d["dino_patch_tokens"][None], d["ga_Pmat"], CFG, patch_size=14)
    ours, theirs = parts["ga_map"][0], d["ga_map"][:, 0]
    assert ours.dtype == torch.bfloat16 and ours.shape == theirs.shape
    diff = ours != theirs
    assert int(diff.sum()) <= 1
    if diff.any():  # one bf16 step: the neighbouring representable value
        a, b = ours[diff].float(), theirs[diff].float()
        assert torch.equal(torch.nextafter(b.bfloat16(), a.bfloat16()), a.bfloat16())
    torch.testing.assert_close(parts["var_map"][0], d["ga_var_map"][:, 0], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(parts["grad_map"][0], d["ga_grad_map_tok"][:, 0], rtol=0, atol=2e-4)
    torch.testing.assert_close(parts["score_fp32"][0], d["ga_info_fp32"][:, 0], rtol=0, atol=1e-3)


@pytest.mark.parametrize("name", GA_CASES)
def test_ga_map_quirks_matter(vectors, name):
    """Controls: each official quirk changes the map here, so the test above would catch its loss."""
    d = vectors[name]
    images = normalize_images(d["images_u8"].float() / 255)[None]
    tokens = d["dino_patch_tokens"][None]
    theirs = d["ga_map"][:, 0][None].float()
    ours = official_ga_map(images, tokens, d["ga_Pmat"], CFG, patch_size=14).float()
    # [0, 1] images instead of the normalised ones; a random instead of the orthogonal projection.
    raw = official_ga_map((d["images_u8"].float() / 255)[None], tokens, d["ga_Pmat"], CFG, patch_size=14).float()
    other = official_ga_map(images, tokens, torch.randn(64, 32, generator=torch.Generator().manual_seed(1)), CFG,
                            patch_size=14).float()
    assert int((ours != theirs).sum()) <= 1
    assert int((raw != theirs).sum()) > 10 and int((other != theirs).sum()) > 10
    assert ours.max() == 1 and ours.min() == 0  # norm01 ** 1.4 spans [0, 1]


def test_projection_is_the_official_draw(vectors):
    """The official matrix is orthogonal_ on the CPU RNG after torch.manual_seed(0): our seeded draw."""
    proj = official_projection(64, 32, seed=0)
    torch.testing.assert_close(proj, vectors["case_S3_168x224"]["ga_Pmat"], rtol=0, atol=1e-6)
    torch.testing.assert_close(proj.t() @ proj, torch.eye(32), rtol=0, atol=1e-5)
    assert not torch.allclose(official_projection(64, 32, seed=1), proj)
    g = torch.Generator().manual_seed(0)
    torch.testing.assert_close(projection_for(g, 64, CFG, torch.device("cpu")), proj, rtol=0, atol=0)
    wide = official_projection(8, 16, seed=0)
    torch.testing.assert_close(wide @ wide.t(), torch.eye(8), rtol=0, atol=1e-5)


# ---------------------------------------------------------------------------------------- plans
@pytest.mark.parametrize("name,layer", PLAN_CASES)
def test_plan_matches_official(vectors, name, layer):
    """Fed the stored GA map and metric, the plan equals the official one exactly.

    Exact on every processor: the partition is integer work on the stored bf16 map, and the matching's
    bf16 norms and similarities, although float32 sums whose order depends on the kernel, give the same
    best value and first best destination for every source in any summation order
    (test_plan_inputs_do_not_depend_on_the_summation_order)."""
    d = vectors[name]
    S, H, W, Nm = CASES[name]
    Hp, Wp = H // 14, W // 14
    P = T + Hp * Wp
    N = S * P
    plan = official_plan(d, layer)
    part = plan.partition
    assert part.official and not part.padded
    # Tokens entering attention and the slot -> token list (official order, duplicates included).
    assert plan.num_slots == Nm == count_kept(S, T, (Hp, Wp), CFG)
    assert torch.equal(part.kept_idx[0].int(), d[f"L{layer}_attn_slot_token_flat"])
    # Destinations in the official list order (unstable argsort), right after the (empty) unmerged slots.
    dst = d[f"L{layer}_dst_idx_flat"]
    assert torch.equal(part.kept_idx[0, part.is_absorber[0]].int(), dst)
    # Protected set (frame 0 included), as the official topk picks it, ties included.
    prot = d[f"L{layer}_protected_idx"].long()  # [S, k] flat positions
    ours_prot = torch.nonzero(part.protected[0].reshape(-1)).flatten()
    assert torch.equal(ours_prot, torch.sort(((prot // P) * (P - T) + prot % P - T).flatten()).values)
    # Sources and the src -> dst assignment, in the official src order.
    src = part.src_idx[0][part.src_mask[0]]
    assert torch.equal(src.int(), d[f"L{layer}_merged_src_flat"])
    assert torch.equal(plan.destination()[0, src].int(), d[f"L{layer}_merged_dst_flat"])
    # Unmerge: the slot every token reads (protected tokens: their protected slot).
    assert torch.equal(plan.assign[0].int(), d[f"L{layer}_unmerge_slot_of_token"])
    # Roles: 0 merged src, 1 dst, 2 protected not dst, 3 protected and dst (two slots), 4 unmerged src.
    role = d[f"L{layer}_role"].long()
    ours_role = part.role[0].long()
    is_prot = torch.zeros(N, dtype=torch.bool)
    is_prot[prot.flatten()] = True
    assert torch.equal(role == 0, ours_role == int(TokenRole.SOURCE))
    assert torch.equal((role == 1) | (role == 3), ours_role == int(TokenRole.DESTINATION))
    assert torch.equal((role == 2) | (role == 3), is_prot) and not (role == 4).any()
    twice = torch.bincount(part.kept_idx[0], minlength=N) == 2
    assert torch.equal(twice, role == 3) and int(twice.sum()) == DUPLICATED[name]


def _sums_in_orders(p: torch.Tensor) -> dict[str, torch.Tensor]:
    """float32 sums over the last dim (64) of ``p`` (exact float32 terms) in fixed orders, with elementwise
    adds only (so each order rounds the same on every machine): sequential, reversed, pairwise, and
    4 / 8 / 16 / 32 interleaved lanes folded pairwise (how SIMD kernels of those widths sum)."""
    C = p.shape[-1]
    out = {"sequential": p[..., 0].clone(), "reversed": p[..., C - 1].clone()}
    for k in range(1, C):
        out["sequential"] = out["sequential"] + p[..., k]
        out["reversed"] = out["reversed"] + p[..., C - 1 - k]

    def fold(x):
        while x.shape[-1] > 1:
            x = x[..., 0::2] + x[..., 1::2]
        return x[..., 0]

    out["pairwise"] = fold(p)
    for lanes in (4, 8, 16, 32):
        x = p.reshape(p.shape[:-1] + (C // lanes, lanes))
        acc = x[..., 0, :].clone()
        for k in range(1, C // lanes):
            acc = acc + x[..., k, :]
        out[f"{lanes} lanes"] = fold(acc)
    return out


@pytest.mark.parametrize("name,layer", PLAN_CASES)
def test_plan_inputs_do_not_depend_on_the_summation_order(vectors, name, layer):
    """Why test_plan_matches_official may be exact on every processor.

    The matching rounds float32 sums to bf16: the metric's norm (64 squares) and the similarities (64
    products; bf16 x bf16 products and squares are exact in float32). The kernel decides the summation
    order (SIMD width, blocking, threads), and some similarities do change by one bf16 step between orders
    (3 to 18 of some 10^5 per plan here, counted over the orders). Summed in 7 orders, no norm changes, and every source keeps its best
    similarity and its first best destination in the official order, which is the official assignment.
    Only destinations within 2^-5 (4 bf16 steps at [1, 2)) of a source's float64 best are summed: float32
    sums of 64 terms of magnitude <= 1 are within 64 * 2^-24 = 3.8e-6 of the exact value, so no other
    destination can reach the maximum in any order."""
    d = vectors[name]
    metric = d[f"L{layer}_metric"]  # [N, C] bf16
    assert metric.dtype == torch.bfloat16 and metric.shape[1] == 64
    sq = metric.float() ** 2  # exact
    norms = {o: s.sqrt().bfloat16() for o, s in _sums_in_orders(sq).items()}
    assert all(torch.equal(n, norms["sequential"]) for n in norms.values()), "a bf16 norm depends on the order"
    assert torch.equal(metric.norm(dim=-1), norms["sequential"])  # this machine's kernel: one of them
    m = metric / norms["sequential"][:, None]  # bf16 elementwise, as the official code
    src, dst = d[f"L{layer}_merged_src_flat"].long(), d[f"L{layer}_dst_idx_flat"].long()
    exact = m[src].double() @ m[dst].double().t()  # [n_src, D], float64 (error ~1e-16)
    cand = exact >= exact.max(dim=1, keepdim=True).values - 2.0 ** -5
    rows, cols = cand.nonzero(as_tuple=True)
    assert 0 < len(rows) <= 20 * len(src)
    sums = _sums_in_orders(m[src[rows]].float() * m[dst[cols]].float())  # [n_pairs] per order
    chosen = {}
    for order, s in sums.items():
        sim = torch.full(exact.shape, -float("inf"), dtype=torch.bfloat16)
        sim[rows, cols] = s.bfloat16()
        best = sim.max(dim=1).values
        first = (sim == best[:, None]).int().argmax(dim=1)  # the first maximum in the official order
        chosen[order] = (best, first)
    ref_best, ref_first = chosen["sequential"]
    for order, (best, first) in chosen.items():
        assert torch.equal(best, ref_best) and torch.equal(first, ref_first), order
    assert torch.equal(dst[ref_first].int(), d[f"L{layer}_merged_dst_flat"])


@pytest.mark.parametrize("name,layer", [("case_S4_224x224", 0), ("case_S4_224x224", 20)])
def test_tie_order_is_the_official_list_order(vectors, name, layer):
    """Control: resolving the bf16 ties by the lowest flat index instead (what a sorted destination
    list would give) changes some assignments, so the exact test above does check the tie order."""
    d = vectors[name]
    plan = official_plan(d, layer)
    part = plan.partition
    src = part.src_idx[0][part.src_mask[0]]
    m = d[f"L{layer}_metric"]
    m = m / m.norm(dim=-1, keepdim=True)  # bf16, as the official code
    dst = part.kept_idx[0, part.is_absorber[0]]
    lowest = torch.sort(dst).values
    sim = m[src] @ m[lowest].t()  # [n_src, D] bf16
    best = sim.max(dim=1)
    assert int(((sim == best.values[:, None]).sum(1) > 1).sum()) == TIED[(name, layer)]  # index.json's count
    alt = lowest[best.indices]  # first maximum in ascending position order
    official = plan.destination()[0, src]
    n_diff = int((alt != official).sum())
    assert 0 < n_diff <= TIED[(name, layer)]


@pytest.mark.parametrize("name,layer", [("case_S4_224x224", 6), ("case_S3_224x210", 0)])
def test_merge_and_unmerge_as_official(vectors, name, layer):
    """Slot values: a destination slot is the mean of the destination and its sources, a protected
    slot the token itself (so a protected destination counts in two slots); unmerge reads the slot the
    official unmerge reads."""
    d = vectors[name]
    plan = official_plan(d, layer)
    N = plan.num_tokens
    x = torch.randn(1, N, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    y = merge(plan, x)[0]  # [K, 6]
    slots = d[f"L{layer}_attn_slot_token_flat"].long()
    src, dst = d[f"L{layer}_merged_src_flat"].long(), d[f"L{layer}_merged_dst_flat"].long()
    n_dst = len(d[f"L{layer}_dst_idx_flat"])
    ref = x[0, slots].clone()  # [K, 6]
    for j in range(n_dst):  # destination slots (no unmerged sources here: they come first)
        members = torch.cat([slots[j:j + 1], src[dst == slots[j]]])
        ref[j] = x[0, members].mean(0)
    torch.testing.assert_close(y, ref, rtol=1e-12, atol=1e-12)
    back = unmerge(plan, y[None])[0]
    assert torch.equal(back, y[d[f"L{layer}_unmerge_slot_of_token"].long()])
    assert int(plan.sizes.sum()) == N + DUPLICATED[name]


def test_metric_norm_is_bf16(vectors):
    # A float32 reduction rounded to bf16, exact here: no norm of these vectors changes with the summation
    # order (test_plan_inputs_do_not_depend_on_the_summation_order sums them in 7 orders).
    d = vectors["case_S4_224x224"]
    assert torch.equal(d["L0_metric"].norm(dim=-1), d["L0_metric_norm"])


# ---------------------------------------------------------------------------------------- properties
def test_batch_equals_items_and_single_frame():
    g = torch.Generator().manual_seed(0)
    B, S, Hp, Wp, C = 2, 3, 4, 5, 8
    N = S * (T + Hp * Wp)
    scores = torch.rand(B, S, Hp, Wp, generator=g).bfloat16()
    metric = torch.randn(B, N, C, generator=g)
    both = build_official_plan(scores, metric, T, CFG)
    for b in range(B):
        one = build_official_plan(scores[b:b + 1], metric[b:b + 1], T, CFG)
        assert torch.equal(both.assign[b], one.assign[0]) and torch.equal(both.partition.kept_idx[b],
                                                                          one.partition.kept_idx[0])
    assert not torch.equal(both.assign[0], both.assign[1])
    # Odd width (Wp = 5): the row-stride bug leaves the last (Hp * Wp - Hv * Wv) = 4 patches of frames >= 1
    # without destinations; an even grid would give one destination in every 2x2 cell.
    dst = both.partition.role.view(B, S, -1)[:, 1:, T:] == int(TokenRole.DESTINATION)
    assert not dst[..., Hp * Wp - 4:].any()
    # A single frame has no sources (the official code fails there): only frame 0's duplicates.
    single = build_official_plan(scores[:, :1], metric[:, :T + Hp * Wp], T, CFG)
    k = CFG.num_protected(Hp * Wp)
    assert single.num_slots == T + Hp * Wp + k and single.partition.src_idx.shape[1] == 0
    x = torch.randn(B, T + Hp * Wp, C, generator=g)
    torch.testing.assert_close(unmerge(single, merge(single, x)), x)


def test_config_and_counts():
    cfg = MergeConfig.official()
    assert cfg.method == "official" and cfg.spec.official_compatible and cfg.recompute_layers == (0, 6, 15, 20)
    assert not MergeConfig().spec.official_compatible and MergeConfig().method == "ga"
    assert [cfg.num_protected(n) for n in (256, 192, 240, 4)] == [25, 19, 24, 1]
    assert MergeConfig.preset("official") == cfg
    for bad in ({"specials_absorb": False}, {"frame_window": 1}, {"matching": "random"}):
        with pytest.raises(ValueError, match="method 'official'"):
            MergeConfig.official(**bad)


def test_bad_inputs_give_clear_errors(vectors):
    d = vectors["case_S3_224x210"]
    scores, metric = d["ga_map"][:, 0][None], d["L0_metric"][None]
    with pytest.raises(ValueError, match="metric must be"):
        build_official_plan(scores, metric[:, :-1], T, CFG)
    with pytest.raises(ValueError, match="scores must be"):
        build_official_plan(scores[0], metric, T, CFG)
    with pytest.raises(TypeError, match="metric must be floating"):
        build_official_plan(scores, metric.long(), T, CFG)
    with pytest.raises(ValueError, match="num_special"):
        build_official_plan(scores, metric, -1, CFG)
    with pytest.raises(ValueError, match="build_official_plan"):
        build_partition(scores, T, CFG)
    images = normalize_images(d["images_u8"].float() / 255)[None]
    tokens = d["dino_patch_tokens"][None]
    with pytest.raises(ValueError, match="patch_tokens must be"):
        official_ga_parts(images, tokens[:, :, :-1], d["ga_Pmat"], CFG, patch_size=14)
    with pytest.raises(ValueError, match="proj must be"):
        official_ga_parts(images, tokens, d["ga_Pmat"][:-1], CFG, patch_size=14)
    with pytest.raises(ValueError, match="multiples of patch_size"):
        official_ga_parts(images, tokens, d["ga_Pmat"], CFG, patch_size=13)
    with pytest.raises(ValueError, match="images must be"):
        normalize_images(images[:, :, :2])
    with pytest.raises(TypeError, match="proj must be"):
        projection_for("orthogonal", 64, CFG, torch.device("cpu"))
    plans = make_plans(CFG, torch.rand(1, 3, 3, 224, 210), 14, T)
    with pytest.raises(ValueError, match="patch tokens must be"):
        plans.offer_patch_tokens(torch.zeros(3, 239, 64))


# ---------------------------------------------------------------------------------------- the model
@pytest.fixture(scope="module")
def model_and_images():
    cfg = VGGTConfig.tiny(depth=24, intermediate_layer_idx=(4, 11, 17, 23))
    model = randomize_weights(LiteVGGT(cfg, MergeConfig.official()), seed=0).eval()
    images = torch.rand(1, 3, 3, 56, 70, generator=torch.Generator().manual_seed(0))  # 4x5 grid, odd width
    return model, images


def test_model_runs_official_plans(model_and_images, caplog):
    """A tiny random-weight model built with MergeConfig.official() runs the official plans in its
    global blocks: plans at 0, 6, 15, 20, the official token count at every layer, a GA map from the
    patch-embed tokens (no fallback), and the plans equal build_official_plan on the blocks' inputs."""
    model, images = model_and_images
    seen: dict[str, torch.Tensor] = {}
    hooks = [model.aggregator.patch_embed.register_forward_hook(lambda m, i, o: seen.setdefault("patch", o))]
    for layer in (0, 15):
        blk = model.aggregator.global_blocks[layer]
        hooks.append(blk.norm1.register_forward_hook(lambda m, i, o, layer=layer: seen.setdefault(f"L{layer}", o)))
    with caplog.at_level(logging.WARNING, logger="litevggt.merge.official"), torch.no_grad():
        out = model(images)
    for h in hooks:
        h.remove()
    assert not caplog.records  # the patch-embed tokens were handed over
    assert torch.isfinite(out["depth"]).all()
    stats = model.last_merge_stats
    S, Hp, Wp = 3, 4, 5
    K = 3 * T + Hp * Wp + (S - 1) * 2 * 2 + S * 2  # D = S*T + HW + (S-1)*(Hp//2)*(Wp//2), then S*k, k = 2
    assert K == count_kept(S, T, (Hp, Wp), MergeConfig.official())
    assert stats.plan_layers == [0, 6, 15, 20]
    assert stats.tokens_per_layer == {i: K for i in range(24)}
    assert all(p.partition.official and p.extra_pos is not None for p in stats.plans.values())
    proj = official_projection(64, 32, seed=0)
    patch = seen["patch"].view(1, S, Hp * Wp, -1).to(torch.bfloat16)  # the official aggregator's rounding
    scores = official_ga_map(normalize_images(images), patch, proj,
                             MergeConfig.official(), patch_size=14)
    for layer in (0, 15):
        ref = build_official_plan(scores, seen[f"L{layer}"], T, MergeConfig.official())
        assert torch.equal(stats.plans[layer].assign, ref.assign)
        assert torch.equal(stats.plans[layer].partition.kept_idx, ref.partition.kept_idx)
    # The paper's method on the same model gives other plans.
    model.merge_config = MergeConfig()
    with torch.no_grad():
        model(images)
    assert model.last_merge_stats.tokens_per_layer[0] != K
    model.merge_config = MergeConfig.official()


def test_patched_vggt_and_build_plan(model_and_images, caplog):
    """patch() on our VGGT gets the same official plans; build_plan reads x's patch tokens."""
    model, images = model_and_images
    base = VGGT(model.config)
    base.load_state_dict(model.state_dict())
    patch(base.eval(), MergeConfig.official())
    with torch.no_grad():
        model(images)
        base(images)
    for layer, plan in model.last_merge_stats.plans.items():
        assert torch.equal(base.aggregator.last_merge_stats.plans[layer].assign, plan.assign)
    x = torch.randn(1, 3 * (T + 20), 64, generator=torch.Generator().manual_seed(2))
    plan = build_plan(x, images, T, 14, MergeConfig.official())
    assert plan.partition.official and plan.num_slots == count_kept(3, T, (4, 5), MergeConfig.official())

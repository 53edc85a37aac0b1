"""Every merging and attention method on every layout (issue 31): property sweeps over frame counts, patch
grids (odd, 1 x N, N x 1, smaller than a block, a window or a cell), special-token counts and the methods'
own block sizes and ratios, each method against an independent float64 reference (the brute-force ones of
its own tests) and its structural invariants.

- HTTM: no patch token shares a merged token (a slot) with a special token or with another merging block,
  the merged groups are the reference's, the attention equals the reference, the sharded form equals the
  whole, and the cost counts exactly the merged queries and keys the reference attends. Before issue 31 a
  block whose kept count rounded to zero gave its tokens the next block's (or a special token's) slot.
- AVGGT, block-sparse attention and Co-Me: equal to their references on the same layouts.
- GA merging: the partition's roles equal the brute-force rules (both orders), every token is covered by
  exactly one slot, special, first-frame and protected tokens are never sources, sources go to their most
  similar absorber, and the merged attention equals the loop reference.

Hypothesis runs derandomized (the same examples on every run) with a small number of examples per sweep:
each test stays within a few seconds on two cores.
"""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import example, given, settings
from hypothesis import strategies as st

from conftest import OneProcessShard
from litevggt.merge.httm import HTTMConfig, block_layout, filter_outliers, head_wise_merge, httm_attention, sharded_httm_attention
from test_httm import _blocks, _counts, _groups
from test_httm import _reference as httm_reference

SWEEP = dict(deadline=None, derandomize=True, database=None)
RATIOS = st.sampled_from([0.0, 0.1, 0.3, 0.5, 0.7, 0.9, 0.95])


def _qkv(shape, seed, scale=1.0):
    g = torch.Generator().manual_seed(seed)
    return tuple(torch.randn(*shape, generator=g) * scale for _ in range(3))


# ---------------------------------------------------------------------------------------------------- HTTM
@st.composite
def httm_layouts(draw):
    """(S, T, grid, cfg): up to 4 frames of 0-2 special tokens and up to 4 x 5 patches, blocks of 1 to more
    patches than a frame and of 1 to more frames than the scene, any ratios."""
    S, T = draw(st.integers(1, 4)), draw(st.integers(0, 2))
    grid = (draw(st.integers(1, 4)), draw(st.integers(1, 5)))
    cfg = HTTMConfig(
        spatial_block=draw(st.integers(1, 24)),
        temporal_frames=draw(st.integers(1, 5)),
        query_merge=draw(RATIOS),
        kv_merge=draw(RATIOS),
        query_outliers=draw(st.sampled_from([0.0, 0.1, 0.25, 0.5])),  # 0.5: more than some blocks can give back
        dst_fraction=draw(st.sampled_from([0.1, 0.25, 0.5, 0.9])),
    )
    return S, T, grid, cfg


# the layouts found wrong before issue 31: blocks of 1-4 patches at 90% merging (the kept count rounds to 0)
SMALL_BLOCKS = [
    (2, 1, (4, 5), HTTMConfig(spatial_block=19, temporal_frames=1)),  # a frame's last run holds one patch
    (3, 2, (1, 1), HTTMConfig(temporal_frames=1)),  # one patch per frame, one frame per block
    (1, 1, (1, 3), HTTMConfig()),  # the whole scene is one block of 3
    (3, 1, (2, 2), HTTMConfig(spatial_block=4, temporal_frames=1)),
]


def _with_examples(cases):
    def wrap(f):
        for case in cases:
            f = example(case, 0)(f)
        return f

    return wrap


@settings(max_examples=150, **SWEEP)
@_with_examples(SMALL_BLOCKS)
@given(httm_layouts(), st.integers(0, 2**16))
def test_httm_slots_are_never_shared_and_the_groups_are_the_references(layout, seed):
    """Per head, for the queries' and the keys' merges: every special token has a merged token of its own,
    the merged tokens of different blocks are different, every merged token is used, and the groups of
    patch tokens are the reference's."""
    S, T, grid, cfg = layout
    HW, h = grid[0] * grid[1], 2
    P = T + HW
    x = torch.randn(1, h, S * P, 4, generator=torch.Generator().manual_seed(seed))
    tok = lambda p: (p // HW) * P + T + p % HW  # noqa: E731  patch index -> token index
    blocks = _blocks(S, HW, cfg)
    for ratio in (cfg.query_merge, cfg.kv_merge):
        m = head_wise_merge(x, S, T, grid, ratio, cfg)
        for hh in range(h):
            slot = m.slot[0, hh].tolist()
            owner: dict[int, object] = {}
            for f in range(S):
                for t in range(T):
                    assert slot[f * P + t] not in owner, f"special token {t} of frame {f} shares slot {slot[f * P + t]}"
                    owner[slot[f * P + t]] = ("special", f, t)
            for j, block in enumerate(blocks):
                for s in {slot[tok(p)] for p in block}:
                    assert owner.setdefault(s, j) == j, f"a patch token of block {j} shares slot {s} with {owner[s]}"
            assert sorted(owner) == list(range(m.num_slots)), "merged tokens unused or out of range"
            members: dict[int, set[int]] = {}
            for p in range(S * HW):
                members.setdefault(slot[tok(p)], set()).add(tok(p))
            patches = x[0, hh, [tok(p) for p in range(S * HW)]].double()
            want = {frozenset(tok(p) for p in g) for g in _groups(patches, S, HW, ratio, cfg)}
            assert {frozenset(g) for g in members.values()} == want


@settings(max_examples=60, **SWEEP)
@_with_examples(SMALL_BLOCKS)
@given(httm_layouts(), st.integers(0, 2**16))
def test_httm_attention_equals_the_reference_on_every_layout(layout, seed):
    """The attention against the float64 reference; sharded over two ranks (a boundary inside the blocks),
    each rank's rows of the whole attention."""
    S, T, grid, cfg = layout
    P, h = T + grid[0] * grid[1], 2
    q, k, v = _qkv((1, h, S * P, 8), seed)
    got = httm_attention(q, k, v, S, T, grid, cfg)
    torch.testing.assert_close(got.double(), httm_reference(q, k, v, S, T, grid, cfg), rtol=1e-5, atol=1e-6)
    cut = S // 2
    for frames in (range(0, cut), range(cut, S)) if cut else ():
        mine = slice(frames.start * P, frames.stop * P)
        shard = OneProcessShard(q, k, v, frames)
        part = sharded_httm_attention(q[:, :, mine], k[:, :, mine], v[:, :, mine], shard, 0, T, grid, cfg)
        torch.testing.assert_close(part, got[:, :, mine], rtol=1e-4, atol=1e-5)  # float32, another batching


@settings(max_examples=100, **SWEEP)
@_with_examples(SMALL_BLOCKS)
@given(httm_layouts(), st.integers(0, 2**16))
def test_httm_cost_counts_the_merged_queries_and_keys_it_attends(layout, seed):
    """attention_flops (one head: its outliers are counted per head) against the reference's counts: the
    merged queries (groups, outliers, special tokens) times the merged keys, the sources scored against the
    destinations in both merges, the outliers' distances. The outliers the cost counts are at most the
    tokens that are surely in merged groups (each block's merged sources and one destination): where the
    scene asks for more, the cost is a lower bound."""
    S, T, grid, cfg = layout
    HW = grid[0] * grid[1]
    P, L, batch, dim = T + HW, S * HW, 2, 8
    x = torch.randn(2, S * P, dim, generator=torch.Generator().manual_seed(seed)).double()
    patches = lambda t: t[[(p // HW) * P + T + p % HW for p in range(L)]]  # noqa: E731  [L, dim]
    qg, kg = (_groups(patches(x[i]), S, HW, r, cfg) for i, r in ((0, cfg.query_merge), (1, cfg.kv_merge)))
    asked = math.floor(cfg.query_outliers * L)
    outliers = min(asked, sum(len(g) for g in qg if len(g) > 1))
    pairs, sure = 0, 0
    for block in _blocks(S, HW, cfg):
        for i, ratio in enumerate((cfg.query_merge, cfg.kv_merge)):
            n_dst, merged = _counts(len(block), ratio, cfg)
            pairs += (len(block) - n_dst) * n_dst
            sure += (merged + (merged > 0)) if i == 0 else 0  # the queries' merged sources and a destination
    Mq, Mk = len(qg) + outliers + S * T, len(kg) + S * T
    flops = lambda n_q: 4.0 * batch * dim * n_q * Mk + 2.0 * batch * dim * pairs + 3.0 * batch * dim * L  # noqa: E731
    got = cfg.attention_flops(batch, S, T, grid, dim, layer=0)
    if asked <= sure:
        assert got == pytest.approx(flops(Mq), rel=1e-12)
    else:  # the outliers counted: the tokens surely in merged groups
        assert got == pytest.approx(flops(Mq - outliers + sure), rel=1e-12) and got <= flops(Mq)
    # and the merges themselves use those counts (one head)
    mq = head_wise_merge(x[0].float()[None, None], S, T, grid, cfg.query_merge, cfg)
    mk = head_wise_merge(x[1].float()[None, None], S, T, grid, cfg.kv_merge, cfg)
    assert (mq.num_slots, mk.num_slots) == (len(qg) + S * T, Mk)
    filtered = filter_outliers(x[0].float()[None, None], mq, S, grid, cfg.query_outliers)
    assert filtered.num_slots == Mq
    assert len(block_layout(S, grid, cfg).sizes) == len(_blocks(S, HW, cfg))


# ---------------------------------------------------------------------------------------------------- AVGGT
@st.composite
def avggt_layouts(draw):
    """(S, T, grid, cfg, scale): windows of 1 to more than the grid in each direction; logits of a few units
    or spreads past ~80 (scale 6: where the fused path hands over to the written-out softmax)."""
    from litevggt.merge.avggt import AVGGTConfig

    S, T = draw(st.integers(1, 4)), draw(st.integers(0, 2))
    grid = (draw(st.integers(1, 5)), draw(st.integers(1, 5)))
    cfg = AVGGTConfig(
        early_layers=0,
        stride=(draw(st.integers(1, 6)), draw(st.integers(1, 6))),
        keep_first_frame=draw(st.booleans()),
        diagonal=draw(st.booleans()),
        mean_fill=draw(st.booleans()),
        query_chunk=draw(st.integers(1, 9)),
    )
    return S, T, grid, cfg, draw(st.sampled_from([1.0, 2.0, 6.0]))


@settings(max_examples=80, **SWEEP)
@given(avggt_layouts(), st.integers(0, 2**16))
def test_avggt_equals_the_reference_on_every_layout(layout, seed):
    """The kept keys (mask, indices, a rank's frames, their count) and the attention against the float64
    reference; frame attention is every frame over itself."""
    from litevggt.merge.avggt import frame_attention, kept_index, kept_keys, subsampled_attention
    from test_avggt import _kept
    from test_avggt import _reference as avggt_reference

    S, T, grid, cfg, scale = layout
    P = T + grid[0] * grid[1]
    want = _kept(S, T, grid, cfg)
    assert kept_keys(S, T, grid, cfg).tolist() == want and cfg.count_kept(S, T, grid) == sum(want)
    for frames in (range(0, S), range(S // 2, S)):
        kept, dropped = kept_index(S, T, grid, cfg, frames=frames)
        mine = want[frames.start * P : frames.stop * P]
        assert kept.tolist() == [i for i, w in enumerate(mine) if w]
        assert dropped.tolist() == [i for i, w in enumerate(mine) if not w]
    q, k, v = _qkv((1, 2, S * P, 8), seed)
    q, k = q * scale, k * scale
    got = subsampled_attention(q, k, v, S, T, grid, cfg)
    # float32 logits of up to ~150 (scale 6) round to ~1e-5: a key missing or counted twice moves O(0.01-1)
    torch.testing.assert_close(got.double(), avggt_reference(q, k, v, S, T, grid, cfg), rtol=1e-4, atol=1e-4)
    frames = frame_attention(q, k, v, S, T, grid)
    for f in range(S):
        sl = slice(f * P, (f + 1) * P)
        qf, kf, vf = (t[:, :, sl].double() for t in (q, k, v))
        dense = torch.softmax(qf @ kf.transpose(-1, -2) / math.sqrt(8), -1) @ vf
        torch.testing.assert_close(frames[:, :, sl].double(), dense, rtol=1e-4, atol=1e-5)


# ---------------------------------------------------------------------------------------------------- block-sparse
@st.composite
def block_sparse_layouts(draw):
    """(S, T, grid, cfg): query and key blocks of 1 to more than all the patch tokens, every selection rule."""
    from litevggt.merge.sparse import BlockSparseConfig

    S, T = draw(st.integers(1, 4)), draw(st.integers(0, 2))
    grid = (draw(st.integers(1, 4)), draw(st.integers(1, 5)))
    ratio = draw(st.sampled_from([None, 0.0, 0.3, 0.5, 0.9, 1.0]))
    cdf = draw(st.sampled_from([0.3, 0.6, 0.97, 1.0] + ([None] if ratio is not None else [])))
    cfg = BlockSparseConfig(
        query_block=draw(st.integers(1, 24)),
        key_block=draw(st.integers(1, 24)),
        sparse_ratio=ratio,
        cdf_threshold=cdf,
        impl="gather",
    )
    return S, T, grid, cfg


@settings(max_examples=80, **SWEEP)
@given(block_sparse_layouts(), st.integers(0, 2**16))
def test_block_sparse_equals_the_reference_on_every_layout(layout, seed):
    """The attention against the float64 reference; sharded over two ranks (a boundary inside a query
    block), each rank's rows of the whole attention."""
    from litevggt.merge.sparse import block_sparse_attention, sharded_block_sparse_attention
    from test_block_sparse import _reference as sparse_reference

    S, T, grid, cfg = layout
    P = T + grid[0] * grid[1]
    q, k, v = _qkv((1, 2, S * P, 8), seed, 2.0)
    got = block_sparse_attention(q, k, v, S, T, cfg)
    torch.testing.assert_close(got.double(), sparse_reference(q, k, v, S, T, cfg), rtol=1e-4, atol=1e-5)
    cut = S // 2
    for frames in (range(0, cut), range(cut, S)) if cut else ():
        mine = slice(frames.start * P, frames.stop * P)
        shard = OneProcessShard(q, k, v, frames)
        part = sharded_block_sparse_attention(q[:, :, mine], k[:, :, mine], v[:, :, mine], shard, 0, T, grid, cfg)
        torch.testing.assert_close(part, got[:, :, mine], rtol=1e-4, atol=1e-5)  # float32, another batching


# ---------------------------------------------------------------------------------------------------- Co-Me
@st.composite
def come_layouts(draw):
    """(F, T, grid, cfg): grids of 1 x N, N x 1 and odd sides whose patch count is a multiple of the group
    (groups that wrap rows), every fraction."""
    from litevggt.merge.come import CoMeConfig

    grid = (draw(st.integers(1, 5)), draw(st.integers(1, 5)))
    L = grid[0] * grid[1]
    G = draw(st.sampled_from([g for g in range(1, L + 1) if L % g == 0]))
    cfg = CoMeConfig(
        group_size=G,
        merge_fraction=draw(st.sampled_from([0.0, 0.25, 0.3, 0.5, 0.75, 1.0])),
        attention_bias=draw(st.booleans()),
        mlp=draw(st.booleans()),
    )
    return draw(st.integers(1, 3)), draw(st.integers(0, 3)), grid, cfg


_TINY: dict[str, torch.nn.Module] = {}


def _tiny_aggregator():
    """The random tiny model's aggregator, in float64 (built once)."""
    from conftest import random_tiny

    if "agg" not in _TINY:
        _TINY["agg"] = random_tiny().aggregator.double()
    return _TINY["agg"]


@settings(max_examples=40, **SWEEP)
@given(come_layouts(), st.booleans(), st.integers(0, 2**16))
def test_come_equals_the_reference_on_every_layout(layout, scene, seed):
    """The group plan against the loops (with ties), and a merged frame or global block against the float64
    reference block (positions the truncated means of the members')."""
    from litevggt.layers import patch_positions
    from litevggt.merge.come import come_block, group_plan, merged_positions
    from test_come import reference_block, reference_plan

    S, T, grid, cfg = layout
    L, B = grid[0] * grid[1], 2
    g = torch.Generator().manual_seed(seed)
    conf = torch.rand(B * S, L, generator=g)
    conf[0] = 0.5  # a frame of ties: the lowest group indices merge
    plan = group_plan(conf, T, cfg)
    index, sizes, merged = reference_plan(conf, T, cfg.group_size, cfg.merge_fraction)
    assert torch.equal(plan.index, index) and torch.equal(plan.sizes, sizes) and torch.equal(plan.merged, merged)
    assert plan.rows == cfg.rows_per_frame(T, L) == int(index.max()) + 1
    agg = _tiny_aggregator()
    block = (agg.global_blocks if scene else agg.frame_blocks)[0]
    x = torch.randn(B * S, T + L, block.norm1.normalized_shape[0], dtype=torch.float64, generator=g)
    pos = patch_positions(S, grid, T, "cpu").repeat(B, 1, 1)  # [B*S, P, 2]
    scenes = B if scene else None
    with torch.no_grad():
        got = come_block(block, x, plan, merged_positions(plan, pos), cfg, scenes)
        want = reference_block(block, x, plan.index, plan.sizes, pos, scenes, cfg.attention_bias, cfg.mlp)
    torch.testing.assert_close(got, want, rtol=0, atol=1e-10)


@pytest.mark.parametrize("grid", [(1, 8), (8, 1), (1, 1)])
def test_the_come_predictor_refuses_a_grid_with_a_side_of_one_patch_by_name(grid):
    """Its reflect-padded convolutions need two patches per side: refused by name, not a padding error."""
    from litevggt.merge.come import ConfidencePredictor

    predictor = ConfidencePredictor(16, 8)
    with pytest.raises(ValueError, match="at least 2x2; got {}x{}".format(*grid)):
        predictor(torch.randn(1, 2, grid[0] * grid[1], 16), grid)
    assert predictor(torch.randn(1, 2, 15, 16), (3, 5)).shape == (1, 2, 15)  # odd sides run


# ---------------------------------------------------------------------------------------------------- GA merging
@st.composite
def ga_layouts(draw):
    """(B, S, T, grid, cfg): cells of 1 x 1 to larger than the grid, every protection ratio (up to cells fully
    protected), both orders, naive, special tokens absorbing or not, frame windows."""
    from litevggt.merge import MergeConfig

    grid = (draw(st.integers(1, 5)), draw(st.integers(1, 6)))
    kwargs = dict(
        anchor_stride=(draw(st.integers(1, 6)), draw(st.integers(1, 6))),
        protect_ratio=draw(st.sampled_from([0.0, 0.1, 0.3, 0.6, 0.9])),
        specials_absorb=draw(st.booleans()),
        frame_window=draw(st.sampled_from([None, 0, 1])),
        match_chunk_size=draw(st.sampled_from([None, 1, 3])),
    )
    protection = draw(st.sampled_from(["protect_first", "anchors_first", "naive"]))
    cfg = MergeConfig.naive(**kwargs) if protection == "naive" else MergeConfig(protection=protection, **kwargs)
    return draw(st.integers(1, 2)), draw(st.integers(1, 4)), draw(st.integers(0, 2)), grid, cfg


def _anchors_first_roles(scores, T, cfg):
    """The anchors-first rules by loops: each cell's lowest score (ties: lowest index) is its destination,
    then the top k = min(floor(ratio * HW), HW - cells) scores among the other tokens are protected; frame 0
    keeps every token (its protected ones as themselves)."""
    from test_merge_math import DST, KEEP, SRC, _cells

    B, S, Hp, Wp = scores.shape
    HW = Hp * Wp
    cells = list(_cells(Hp, Wp, cfg.anchor_stride))
    k = min(cfg.num_protected(HW), HW - len(cells))
    roles = []
    for b in range(B):
        row = []
        for s in range(S):
            sc = scores[b, s].reshape(-1).tolist()  # [Hp*Wp] raster order
            anchors = {min((r * Wp + c for r, c in cell), key=lambda i: (sc[i], i)) for cell in cells}
            prot = set(sorted((i for i in range(HW) if i not in anchors), key=lambda i: (-sc[i], i))[:k])
            patch = [DST if s == 0 or i in anchors else SRC for i in range(HW)]
            row += [DST if cfg.specials_absorb else KEEP] * T + [KEEP if i in prot else patch[i] for i in range(HW)]
        roles.append(row)
    return torch.tensor(roles, dtype=torch.int8)


def _check_plan(plan, metric, S, T, grid, cfg):
    """A plan's structure on its layout: every token in exactly one real slot (kept tokens in their own),
    special, first-frame and protected tokens never sources, protected tokens absorbing nothing, naive's one
    destination per cell of every later frame, the sources on their most similar allowed absorber, and the
    closed-form count where it is exact."""
    from litevggt.merge import TokenRole, count_kept
    from test_merge_math import _brute_force_destinations, _cells

    part = plan.partition
    B, N = part.role.shape
    P, HW = T + grid[0] * grid[1], grid[0] * grid[1]
    role = part.role.view(B, S, P)  # [B, S, P]
    src = part.role == int(TokenRole.SOURCE)
    assert not src.view(B, S, P)[:, :, :T].any() and not src.view(B, S, P)[:, 0].any()  # specials, first frame
    assert not (src.view(B, S, P)[:, :, T:] & part.protected).any()  # protected
    assert torch.equal(plan.sizes.sum(1), torch.full((B,), N))  # every token counted once
    assert ((plan.assign >= 0) & (plan.assign < part.kept_len[:, None])).all()  # in a real slot
    assert torch.equal(plan.assign[~src], part.slot_of[~src])  # kept tokens in their own slot
    assert (plan.sizes[part.kept_mask & ~part.is_absorber] == 1).all() and (plan.sizes[~part.kept_mask] == 0).all()
    for b in range(B):
        assert part.kept_idx[b, : int(part.kept_len[b])].tolist() == (~src[b]).nonzero().flatten().tolist()
    if not cfg.spec.protects:  # naive: one destination per cell of every later frame
        dst = (role[:, 1:, T:] == int(TokenRole.DESTINATION)).view(B, S - 1, *grid)  # [B, S-1, Hp, Wp]
        for cell in _cells(*grid, cfg.anchor_stride):
            assert (sum(dst[:, :, r, c].long() for r, c in cell) == 1).all()
    assert torch.equal(plan.destination(), _brute_force_destinations(part, metric, cfg.frame_window))
    if part.uniform or cfg.num_protected(HW) < min(len(c) for c in _cells(*grid, cfg.anchor_stride)):
        assert (part.kept_len == count_kept(S, T, grid, cfg)).all()


@settings(max_examples=100, **SWEEP)
@given(ga_layouts(), st.integers(0, 2**16))
def test_ga_merging_partition_and_matching_on_every_layout(layout, seed):
    """The partition's roles against the brute-force rules of either order, the plan's structure, and the
    merged tokens the means of their slots."""
    from litevggt.merge import build_partition, match, merge
    from test_merge_math import _distinct_scores, _metric, _reference_roles

    B, S, T, grid, cfg = layout
    N = S * (T + grid[0] * grid[1])
    scores = _distinct_scores(B, S, *grid, seed=seed)
    part = build_partition(scores, T, cfg, shape=(B, S, *grid))
    if cfg.protection == "protect_first" and cfg.spec.protects:
        assert torch.equal(part.role, _reference_roles(scores, T, cfg))
    elif cfg.spec.protects:
        assert torch.equal(part.role, _anchors_first_roles(scores, T, cfg))
    metric = _metric(B, N, 5, seed=seed + 1)
    plan = match(part, metric, cfg)
    _check_plan(plan, metric, S, T, grid, cfg)
    x = torch.randn(B, N, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(seed))
    y = merge(plan, x)
    for b in range(B):
        for j in range(int(part.kept_len[b])):
            torch.testing.assert_close(y[b, j], x[b, plan.assign[b] == j].mean(0))


@settings(max_examples=25, **SWEEP)
@given(ga_layouts(), st.integers(0, 2**16))
def test_ga_merged_attention_from_the_images_on_every_layout(layout, seed):
    """The plan a forward builds (GA map from the images and the block input, 1 x N grids included) has the
    plan's structure, and the merged attention over it equals the loop reference."""
    from litevggt.layers import patch_positions
    from litevggt.merge import build_plan, merged_attention
    from test_merge_reference import reference_attention

    B, S, T, grid, cfg = layout
    attn = _tiny_aggregator().global_blocks[0].attn
    C, P, patch = attn.qkv.in_features, T + grid[0] * grid[1], 3
    g = torch.Generator().manual_seed(seed)
    images = torch.rand(B, S, 3, grid[0] * patch, grid[1] * patch, generator=g, dtype=torch.float64)
    x = torch.randn(B, S * P, C, generator=g, dtype=torch.float64)
    plan = build_plan(x, images, T, patch, cfg, proj=make_proj(C))
    _check_plan(plan, x, S, T, grid, cfg)
    pos = patch_positions(S, grid, T, "cpu").reshape(1, S * P, 2).expand(B, -1, -1)  # [B, S*P, 2]
    with torch.no_grad():
        got = merged_attention(attn, x, pos, plan, size_weighted=cfg.size_weighted)
        want = reference_attention(attn, x, pos, plan)
    torch.testing.assert_close(got, want, rtol=1e-9, atol=1e-10)


def make_proj(C):  # the variance projection, in float64
    from litevggt.merge import make_projection

    return make_projection(C, 4, seed=0, dtype=torch.float64)

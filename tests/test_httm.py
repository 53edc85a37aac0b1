"""HTTM-style head-wise temporal merging (litevggt.merge.httm, issue 25): against a brute-force reference.

The reference follows the method's description with Python lists in float64, head by head: the temporal
blocks (runs of n_s raster patches in n_t consecutive frames, frame-major), evenly spread destinations,
each source to its most cosine-similar destination, the r most similar sources merged (means), the
outlier queries (largest L2 distance to their merged token, counted over all heads) taken back out, values
following the keys, attention per head over the merged sequences and each token's output copied from its
merged query.
"""

from __future__ import annotations

import math

import pytest
import torch

from litevggt import MergeConfig, VGGTConfig
from litevggt.costs import forward_cost
from litevggt.engine import set_global_attention
from litevggt.merge import httm
from litevggt.merge.httm import HTTMConfig, block_layout, head_wise_merge, httm_attention, sharded_httm_attention
from conftest import OneProcessShard, random_tiny


def _blocks(S, HW, cfg):
    ns, nt = min(cfg.spatial_block, HW), min(cfg.temporal_frames, S)
    out = []
    for f0 in range(0, S, nt):
        for p0 in range(0, HW, ns):
            out.append([f * HW + p for f in range(f0, min(f0 + nt, S)) for p in range(p0, min(p0 + ns, HW))])
    return out


def _counts(n, ratio, cfg):
    """(destinations, sources merged) of a block of n tokens at ratio: round(ratio * n) merged, at most every
    source (a block of a few tokens merges into one)."""
    r = round(ratio * n)
    n_dst = max(min(math.ceil(cfg.dst_fraction * n), n - r), 1)
    return n_dst, min(r, n - n_dst)


def _groups(x, S, HW, ratio, cfg):
    """One head's patch tokens x [S*HW, d] (float64) -> merged groups (lists of patch indices)."""
    groups = []
    for block in _blocks(S, HW, cfg):
        n = len(block)
        n_dst, r = _counts(n, ratio, cfg)
        dst = [j for j in range(n) if (j * n_dst) % n < n_dst]
        src = [j for j in range(n) if j not in dst]
        xn = torch.nn.functional.normalize(x[block], dim=-1)
        best = {}
        for j in src:
            sims = [float(xn[j] @ xn[i]) for i in dst]
            best[j] = (max(sims), dst[sims.index(max(sims))])
        merged = sorted(src, key=lambda j: (-best[j][0], j))[:r]
        members = {i: [block[i]] for i in dst}
        for j in merged:
            members[best[j][1]].append(block[j])
        groups += list(members.values()) + [[block[j]] for j in src if j not in merged]
    return groups


def _reference(q, k, v, S, T, grid, cfg):
    q, k, v = q.double(), k.double(), v.double()
    B, h, N, d = q.shape
    HW, P = grid[0] * grid[1], T + grid[0] * grid[1]
    tok = lambda p: (p // HW) * P + T + p % HW  # noqa: E731  patch index -> token index
    specials = [[f * P + t] for f in range(S) for t in range(T)]
    out = torch.zeros_like(q)
    for b in range(B):
        qg, kg = [], []
        for hh in range(h):
            qg.append([[tok(p) for p in g] for g in _groups(q[b, hh][[tok(p) for p in range(S * HW)]], S, HW, cfg.query_merge, cfg)])
            kg.append([[tok(p) for p in g] for g in _groups(k[b, hh][[tok(p) for p in range(S * HW)]], S, HW, cfg.kv_merge, cfg)])
        # outliers: the largest distances to their merged query over all heads (ties: lower head, then token)
        dev = []
        for hh in range(h):
            for g in qg[hh]:
                if len(g) > 1:
                    m = q[b, hh, g].mean(0)
                    dev += [(-float((q[b, hh, n] - m).norm()), hh * N + n) for n in g]
        outliers = {key for _, key in sorted(dev)[: math.floor(cfg.query_outliers * h * S * HW)]}
        for hh in range(h):
            groups = []
            for g in qg[hh]:
                rest = [n for n in g if hh * N + n not in outliers]
                groups += ([rest] if rest else []) + [[n] for n in g if hh * N + n in outliers]
            groups += specials
            keys = kg[hh] + specials
            km = torch.stack([k[b, hh, g].mean(0) for g in keys])
            vm = torch.stack([v[b, hh, g].mean(0) for g in keys])
            for g in groups:
                w = torch.softmax(km @ q[b, hh, g].mean(0) / math.sqrt(d), 0)
                out[b, hh, g] = w @ vm
    return out


CASES = {
    "defaults": HTTMConfig(),  # blocks bigger than the sequence: one block of all frames' patches
    "small_blocks": HTTMConfig(spatial_block=7, temporal_frames=2),  # remainders in both directions
    "kv_only": HTTMConfig(spatial_block=6, temporal_frames=2, query_merge=0.0, query_outliers=0.0),
    "no_outliers": HTTMConfig(spatial_block=5, temporal_frames=3, query_outliers=0.0),
    "mild": HTTMConfig(spatial_block=10, temporal_frames=1, query_merge=0.5, kv_merge=0.3, query_outliers=0.2),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_httm_attention_equals_the_reference(name):
    """B = 2, 3 heads, 3 frames of 2 special + a 4x5 patch grid."""
    g = torch.Generator().manual_seed(0)
    S, T, grid, h, d = 3, 2, (4, 5), 3, 8
    q, k, v = (torch.randn(2, h, S * (T + 20), d, generator=g) for _ in range(3))
    cfg = CASES[name]
    got = httm_attention(q, k, v, S, T, grid, cfg)
    torch.testing.assert_close(got.double(), _reference(q, k, v, S, T, grid, cfg), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("name", sorted(CASES))
def test_a_rank_attends_only_the_merged_queries_of_its_tokens(name, monkeypatch):
    """Sharded, each rank's outputs are its frames' rows of the whole attention (merging blocks and outliers
    crossing the ranks' boundaries), and it attends fewer merged queries than all of them."""
    g = torch.Generator().manual_seed(0)
    S, T, grid, h, d = 5, 2, (4, 5), 3, 8
    P = T + 20
    q, k, v = (torch.randn(2, h, S * P, d, generator=g) for _ in range(3))
    cfg = CASES[name]
    whole = httm_attention(q, k, v, S, T, grid, cfg)
    rows = []
    real = httm.F.scaled_dot_product_attention
    monkeypatch.setattr(httm.F, "scaled_dot_product_attention", lambda qq, *a: rows.append(qq.shape[2]) or real(qq, *a))
    merged_queries = httm.filter_outliers(q, httm._merges(q, k, S, T, grid, cfg)[0], S, grid, cfg.query_outliers).num_slots
    for frames in (range(0, 2), range(2, 3), range(3, 5)):
        mine = slice(frames.start * P, frames.stop * P)
        got = sharded_httm_attention(q[:, :, mine], k[:, :, mine], v[:, :, mine], OneProcessShard(q, k, v, frames),
                                     0, T, grid, cfg)
        torch.testing.assert_close(got, whole[:, :, mine], rtol=1e-5, atol=1e-6)
        assert rows[-1] < merged_queries  # not every merged query
    assert sum(rows) < 2 * merged_queries  # three ranks attend about one sequence's merged queries, not three


def test_the_blocks_the_counts_and_head_wise_merges():
    cfg = HTTMConfig(spatial_block=7, temporal_frames=2)
    layout = block_layout(3, (4, 5), cfg)
    want = _blocks(3, 20, cfg)
    assert [row[row >= 0].tolist() for row in layout.patches] == want
    assert list(layout.sizes) == [len(b) for b in want] == [14, 14, 12, 7, 7, 6]
    x = torch.randn(1, 4, 3 * 22, 8, generator=torch.Generator().manual_seed(1))
    m = head_wise_merge(x, 3, 2, (4, 5), 0.7, cfg)
    keep = sum(n - round(0.7 * n) for n in layout.sizes)
    assert m.num_slots == keep + 3 * 2
    for hh in range(4):  # every head has exactly num_slots merged tokens, all used
        assert sorted(set(m.slot[0, hh].tolist())) == list(range(m.num_slots))
    assert len({tuple(m.slot[0, hh].tolist()) for hh in range(4)}) > 1  # the heads merge differently


def test_merging_nothing_is_dense_attention():
    g = torch.Generator().manual_seed(2)
    q, k, v = (torch.randn(1, 2, 3 * 14, 8, generator=g) for _ in range(3))
    cfg = HTTMConfig(query_merge=0.0, kv_merge=0.0, query_outliers=0.0)
    got = httm_attention(q, k, v, 3, 2, (3, 4), cfg)
    torch.testing.assert_close(got, torch.nn.functional.scaled_dot_product_attention(q, k, v), rtol=1e-5, atol=1e-6)


def test_a_model_with_httm_attention():
    """Through the engine on a non-square grid: merging nothing is the dense model; the paper's settings
    change the outputs; a batch equals its items; from start_layer on only; dense again with None."""
    images = torch.rand(2, 3, 3, 56, 70, generator=torch.Generator().manual_seed(0))
    model = random_tiny()
    with torch.inference_mode():
        ref = model(images)
        same = set_global_attention(model, HTTMConfig(query_merge=0.0, kv_merge=0.0, query_outliers=0.0))(images)
        out = set_global_attention(model, HTTMConfig())(images)
        items = [model(images[b : b + 1]) for b in range(2)]
        late = set_global_attention(model, HTTMConfig(start_layer=2))(images)
        back = set_global_attention(model, None)(images)
    for key in ("depth", "pose_enc", "world_points"):
        torch.testing.assert_close(same[key], ref[key], rtol=1e-5, atol=1e-6)
        assert torch.isfinite(out[key]).all()
        assert torch.equal(back[key], ref[key])
        for b in range(2):
            torch.testing.assert_close(items[b][key], out[key][b : b + 1], rtol=1e-4, atol=1e-5)
    assert (out["depth"] - ref["depth"]).abs().max() > 1e-4
    assert 0 < (late["depth"] - ref["depth"]).abs().max() < (out["depth"] - ref["depth"]).abs().max()


def test_the_cost_model_counts_httm():
    """VGGT-1B at 100 frames of 392x518: 20% of the queries (plus the specials) over 30% of the keys."""
    cfg = VGGTConfig(enable_track=False)
    dense = forward_cost(cfg, 100, 392, 518).stages["global_attention"].attn_flops
    got = forward_cost(cfg, 100, 392, 518, attention=HTTMConfig()).stages["global_attention"].attn_flops / dense
    N, ST = 100 * 1041, 100 * 5
    attn = (0.2 * (N - ST) + ST) * (0.3 * (N - ST) + ST) / N ** 2
    assert attn < got < attn * 1.5  # plus the block matching (3840-token blocks)


def test_httm_is_refused_where_it_does_not_run():
    with pytest.raises(ValueError, match="HTTM with token merging"):
        set_global_attention(random_tiny(MergeConfig()), HTTMConfig())
    # low-memory mode runs it and sharding refuses it: tests/test_attention_methods.py
    for bad in (dict(spatial_block=0), dict(query_merge=1.0), dict(kv_merge=-0.1), dict(dst_fraction=0.0),
                dict(start_layer=-1), dict(query_outliers=True)):
        with pytest.raises(ValueError, match="HTTMConfig"):
            HTTMConfig(**bad)
    q = torch.zeros(1, 1, 11, 4)
    with pytest.raises(ValueError, match="does not split"):
        httm_attention(q, q, q, 2, 1, (2, 2), HTTMConfig())

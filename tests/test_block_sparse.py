"""Block-sparse global attention (litevggt.merge.sparse, issue 25): against a brute-force reference.

The reference follows the method's description token by token in float64: pooled block scores per head,
the selection rule (ratio floor, cumulative-probability threshold, the larger of the two), and a softmax
of every patch query over exactly the keys of its selected blocks plus every special token; special
queries attend to everything.
"""

from __future__ import annotations

import math

import pytest
import torch

from litevggt import MergeConfig
from litevggt.engine import set_global_attention
from litevggt.merge import sparse
from litevggt.merge.sparse import BlockSparseConfig, block_selection, block_sparse_attention, sharded_block_sparse_attention
from conftest import OneProcessShard, random_tiny


def _reference(q, k, v, S, T, cfg, special_positions=None):
    q, k, v = q.double(), k.double(), v.double()
    B, h, N, d = q.shape
    P = N // S if S else 0
    special = [n for n in range(N) if n % P < T] if special_positions is None else list(special_positions)
    patch = [n for n in range(N) if n not in special]
    out = torch.zeros_like(q)
    for b in range(B):
        for hh in range(h):
            qq, kk, vv = q[b, hh], k[b, hh], v[b, hh]
            for n in special:
                out[b, hh, n] = torch.softmax(qq[n] @ kk.T / math.sqrt(d), 0) @ vv
            qp, kp = qq[patch], kk[patch]
            qblocks = [list(range(i, min(i + cfg.query_block, len(patch)))) for i in range(0, len(patch), cfg.query_block)]
            kblocks = [list(range(i, min(i + cfg.key_block, len(patch)))) for i in range(0, len(patch), cfg.key_block)]
            pk = torch.stack([kp[blk].mean(0) for blk in kblocks])
            for qb in qblocks:
                prob = torch.softmax(qp[qb].mean(0) @ pk.T / math.sqrt(d), 0)
                order = torch.argsort(prob, descending=True)
                n_sel = 0
                if cfg.cdf_threshold is not None:
                    n_sel = int((prob[order].cumsum(0) <= cfg.cdf_threshold + 1e-5).sum())
                if cfg.sparse_ratio is not None:
                    n_sel = max(n_sel, int(len(kblocks) * (1 - cfg.sparse_ratio)))
                if not special:  # no special keys: at least the most likely block
                    n_sel = max(n_sel, 1)
                keys = [patch[i] for blk in order[:n_sel].tolist() for i in kblocks[blk]] + special
                for i in qb:
                    w = torch.softmax(qq[patch[i]] @ kk[keys].T / math.sqrt(d), 0)
                    out[b, hh, patch[i]] = w @ vv[keys]
    return out


CASES = {
    "defaults_small_blocks": BlockSparseConfig(query_block=8, key_block=4),
    "ratio_only": BlockSparseConfig(query_block=8, key_block=4, sparse_ratio=0.7, cdf_threshold=None),
    "cdf_only": BlockSparseConfig(query_block=5, key_block=3, sparse_ratio=None, cdf_threshold=0.6),
    "partial_blocks": BlockSparseConfig(query_block=7, key_block=5, sparse_ratio=0.5, cdf_threshold=0.5),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_block_sparse_attention_equals_the_reference(name):
    """B = 2, 3 frames of 2 special + 12 patch tokens (36 patch tokens: blocks that do not divide them)."""
    g = torch.Generator().manual_seed(0)
    S, T, HW, h, d = 3, 2, 12, 2, 8
    q, k, v = (torch.randn(2, h, S * (T + HW), d, generator=g) * 2 for _ in range(3))
    cfg = CASES[name]
    got = block_sparse_attention(q, k, v, S, T, cfg)
    # float32 against float64 (sharp softmaxes: logits up to ~20): a wrong selection would be off by O(1)
    torch.testing.assert_close(got.double(), _reference(q, k, v, S, T, cfg), rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("name", sorted(CASES))
@pytest.mark.parametrize("T", [2, 0])
def test_a_rank_attends_only_the_query_blocks_of_its_frames(name, T, monkeypatch):
    """Sharded, each rank's outputs are its frames' rows of the whole attention, for ranks whose boundaries
    cut query blocks, and it attends only the query blocks holding its patch queries (not all of them)."""
    g = torch.Generator().manual_seed(0)
    S, HW, h, d, P = 5, 12, 2, 8, T + 12
    q, k, v = (torch.randn(2, h, S * P, d, generator=g) * 2 for _ in range(3))
    cfg = CASES[name]
    whole = block_sparse_attention(q, k, v, S, T, cfg)
    attended = []
    real = sparse._attend_selected
    monkeypatch.setattr(sparse, "_attend_selected", lambda qp, *a: attended.append(qp.shape[2]) or real(qp, *a))
    for frames in (range(0, 2), range(2, 3), range(3, 5), range(0, 5)):
        mine = slice(frames.start * P, frames.stop * P)
        shard = OneProcessShard(q, k, v, frames)
        got = sharded_block_sparse_attention(q[:, :, mine], k[:, :, mine], v[:, :, mine], shard, 0, T, (3, 4), cfg)
        torch.testing.assert_close(got, whole[:, :, mine], rtol=1e-5, atol=1e-6)
        qb = cfg.query_block
        lo, hi = frames.start * HW // qb, -(-frames.stop * HW // qb)
        assert attended[-1] == min(hi * qb, S * HW) - lo * qb  # whole query blocks around its own rows
    assert sum(attended[:3]) < 2 * S * HW  # three ranks attend about one sequence, not three


def test_the_selection_is_sparse_and_keeps_the_most_likely_blocks():
    g = torch.Generator().manual_seed(1)
    q, k = torch.randn(1, 2, 64, 8, generator=g) * 3, torch.randn(1, 2, 64, 8, generator=g) * 3
    sel = block_selection(q, k, BlockSparseConfig(query_block=8, key_block=8, sparse_ratio=0.75, cdf_threshold=None))
    assert sel.shape == (1, 2, 8, 8) and bool((sel.sum(-1) == 2).all())  # floor(8 * 0.25) blocks each
    dense = block_selection(q, k, BlockSparseConfig(query_block=8, key_block=8, sparse_ratio=0.0, cdf_threshold=None))
    assert bool(dense.all())


def test_keeping_every_block_is_dense_attention():
    g = torch.Generator().manual_seed(2)
    q, k, v = (torch.randn(1, 2, 3 * 14, 8, generator=g) for _ in range(3))
    cfg = BlockSparseConfig(query_block=4, key_block=4, sparse_ratio=0.0, cdf_threshold=None)
    torch.testing.assert_close(block_sparse_attention(q, k, v, 3, 2, cfg),
                               torch.nn.functional.scaled_dot_product_attention(q, k, v), rtol=1e-5, atol=1e-6)


def test_a_model_with_block_sparse_global_attention():
    """Through the engine: every global layer from start_layer on is block-sparse; dense again with None.
    Keeping every block gives the dense model; the defaults on tiny inputs change the outputs."""
    images = torch.rand(1, 3, 3, 56, 70, generator=torch.Generator().manual_seed(0))
    model = random_tiny()
    with torch.inference_mode():
        ref = model(images)
        set_global_attention(model, BlockSparseConfig(query_block=8, key_block=8, sparse_ratio=0.0, cdf_threshold=None))
        same = model(images)
        set_global_attention(model, BlockSparseConfig(query_block=8, key_block=8, sparse_ratio=0.8, cdf_threshold=0.3,
                                                      start_layer=1))
        sparse = model(images)
        set_global_attention(model, None)
        back = model(images)
    for key in ("depth", "pose_enc", "world_points"):
        torch.testing.assert_close(same[key], ref[key], rtol=1e-4, atol=1e-5)
        assert torch.isfinite(sparse[key]).all()
        assert torch.equal(back[key], ref[key])
    assert (sparse["depth"] - ref["depth"]).abs().max() > 1e-4


def test_block_sparse_attention_is_refused_where_it_does_not_run_yet():
    with pytest.raises(ValueError, match="takes no size-weighted bias"):
        set_global_attention(random_tiny(MergeConfig(size_weighted=True)), BlockSparseConfig())
    # low-memory mode runs it (tests/test_attention_methods.py), not over merged slots (refused there)
    with pytest.raises(TypeError, match="BlockSparseConfig"):
        set_global_attention(random_tiny(), MergeConfig())
    for bad in (dict(query_block=0), dict(sparse_ratio=None, cdf_threshold=None), dict(cdf_threshold=1.5),
                dict(start_layer=-1)):
        with pytest.raises(ValueError):
            BlockSparseConfig(**bad)


def test_the_flex_attention_path_equals_the_gather_path():
    """FlexAttention (the GPU path: a block mask, no custom CUDA) computes the same attention; on a CPU it
    runs unfused (FlexAttention warns), which is enough to check the mask."""
    import warnings

    g = torch.Generator().manual_seed(3)
    S, T, HW, h, d = 3, 2, 40, 2, 8
    q, k, v = (torch.randn(2, h, S * (T + HW), d, generator=g) for _ in range(3))
    base = dict(query_block=16, key_block=8, sparse_ratio=0.6, cdf_threshold=0.5)
    gather = block_sparse_attention(q, k, v, S, T, BlockSparseConfig(**base, impl="gather"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        flex = block_sparse_attention(q, k, v, S, T, BlockSparseConfig(**base, impl="flex"))
    torch.testing.assert_close(flex, gather, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="impl"):
        BlockSparseConfig(impl="cuda")


def test_block_sparse_attention_with_special_tokens_anywhere_equals_the_reference():
    """The layout-free form (merged slots): specials given as a mask, at arbitrary positions."""
    g = torch.Generator().manual_seed(5)
    q, k, v = (torch.randn(1, 2, 29, 8, generator=g) * 2 for _ in range(3))
    special = torch.zeros(29, dtype=torch.bool)
    special[[0, 1, 9, 17, 18]] = True
    for cfg in CASES.values():
        got = block_sparse_attention(q, k, v, 0, 0, cfg, special=special)
        want = _reference(q, k, v, 0, 0, cfg, special_positions=special.nonzero().flatten().tolist())
        torch.testing.assert_close(got.double(), want, rtol=1e-4, atol=1e-5)


def test_ga_merging_composed_with_block_sparse_attention_over_the_slots():
    """GA merging + block-sparse attention over the kept slots: one merged layer against a reference built
    from the plan (slot means of q, k, v, the float64 block-sparse reference over the slots with the slots of
    special tokens dense, copied back to every token); keeping every block is GA merging alone; a batch equals
    its items (per-item slots, padding); size-weighted merging is refused by name."""
    from litevggt.engine.runner import merged_block
    from litevggt.layers import patch_positions
    from litevggt.merge.attention import qkv_tokens
    from litevggt.merge.methods import build_plan
    from litevggt.merge.sparse import sparse_slot_attention

    images = torch.rand(2, 4, 3, 56, 70, generator=torch.Generator().manual_seed(3))
    lite = random_tiny(MergeConfig())
    sparse = BlockSparseConfig(query_block=8, key_block=4, sparse_ratio=0.6, cdf_threshold=None)
    with torch.inference_mode():
        ref = lite(images)
        keep_all = BlockSparseConfig(query_block=8, key_block=4, sparse_ratio=0.0, cdf_threshold=None)
        same = set_global_attention(random_tiny(MergeConfig()), keep_all)(images)
        composed = set_global_attention(random_tiny(MergeConfig()), sparse)
        out = composed(images)
        items = [composed(images[b : b + 1]) for b in range(2)]
    for key in ("depth", "pose_enc"):
        torch.testing.assert_close(same[key], ref[key], rtol=1e-4, atol=1e-5)
        assert (out[key] - ref[key]).abs().max() > 1e-4
        for b in range(2):
            torch.testing.assert_close(items[b][key], out[key][b : b + 1], rtol=1e-4, atol=1e-5)
    # one merged global block against the reference, on the plan the model builds
    agg = lite.aggregator
    block = agg.global_blocks[1]
    T, P = agg.patch_start_idx, 1 + 4 + 20  # 4x5 grid
    x = torch.randn(2, 4 * P, block.norm1.normalized_shape[0], generator=torch.Generator().manual_seed(4))
    pos = patch_positions(4, (4, 5), T, "cpu").reshape(1, -1, 2).expand(2, -1, 2)
    with torch.inference_mode():
        plan = build_plan(block.norm1(x), images, T, 14, MergeConfig())
        got = merged_block(block, x, pos, plan, MergeConfig(), sparse_slot_attention(sparse, plan, T, P))
        y = block.norm1(x).double()
        attn = block.attn.double()
        q, k, v = (t.transpose(1, 2) for t in qkv_tokens(attn, y, pos))  # [B, h, N, d]
        want = torch.zeros_like(y)
        for b in range(2):
            n = int(plan.kept_len[b])
            assign = plan.assign[b]
            slot = [[i for i in range(4 * P) if int(assign[i]) == s] for s in range(n)]
            qm, km, vm = (torch.stack([t[b, :, ids].mean(1) for ids in slot], 1)[None] for t in (q, k, v))
            special = [s for s in range(n) if int(plan.kept_idx[b, s]) % P < T]
            o = _reference(qm, km, vm, 0, 0, sparse, special_positions=special)[0]  # [h, n, d]
            proj = attn.proj(o.transpose(0, 1).reshape(n, -1))  # [n, C]
            want[b] = proj[assign[: 4 * P]]
        block = block.double()
        want = x.double() + block.ls1(want)
        want = want + block.ls2(block.mlp(block.norm2(want)))
    torch.testing.assert_close(got.double(), want, rtol=1e-4, atol=1e-4)

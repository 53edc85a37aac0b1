"""torch.compile (inductor, CPU) of the aggregator, vanilla and LiteVGGT, and of one merged global block.

Tolerance: compiled kernels fuse and reorder reductions (LayerNorm, matmul, softmax sums), so compiled
outputs equal eager ones to float32 rounding, not bitwise: atol 1e-5, rtol 1e-5 on tokens of magnitude
~1 (observed: max abs difference ~1e-6 on the tiny model).

On CUDA / MPS (``pytest -m device``: the merged global block, fullgraph) the same tolerance: float32
with TF32 off (inductor follows torch.backends.cuda.matmul.allow_tf32), and Triton's fused kernels reorder
the same reductions; one block's tokens are O(1), so 1e-5 is ~100x float32's unit roundoff there and
far below what a wrong merge, bias or RoPE would move (the block's output changes by > 1e-3).

Whatever in the library stops a compile is marked ``xfail(strict=True)`` with its cause, so a fix shows
up as an XPASS. Every test here is ``slow`` (inductor compiles C++; tens of seconds each on 2 cores).
"""

from __future__ import annotations

import pytest
import torch
import torch._dynamo
from torch import Tensor

import litevggt
from litevggt import VGGT, MergeConfig, VGGTConfig
from litevggt.merge import merged_attention
from litevggt.merge import build_plan

pytestmark = pytest.mark.slow

TOL = dict(atol=1e-5, rtol=1e-5)

@pytest.fixture(scope="module", autouse=True)
def inductor() -> None:
    """Skip the module where inductor cannot build CPU kernels (no C++ compiler, unsupported platform)."""
    torch._dynamo.reset()
    try:
        f = torch.compile(lambda x: torch.nn.functional.gelu(x) * 2 + 1, backend="inductor", fullgraph=True)
        x = torch.randn(8, 16)
        torch.testing.assert_close(f(x), torch.nn.functional.gelu(x) * 2 + 1)
    except Exception as e:  # noqa: BLE001 - any failure means "cannot compile here"
        pytest.skip(reason=f"inductor cannot compile on this machine: {type(e).__name__}: {e}")
    yield
    torch._dynamo.reset()


def _images(seed: int, S: int = 3, H: int = 28, W: int = 42) -> Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(1, S, 3, H, W, generator=g)


def _assert_outputs_close(ref: list[Tensor | None], out: list[Tensor | None]) -> None:
    assert len(ref) == len(out)
    for i, (a, b) in enumerate(zip(ref, out)):
        assert (a is None) == (b is None), i
        if a is not None:
            torch.testing.assert_close(b, a, **TOL, msg=lambda m: f"layer {i}: {m}")


def _tiny_models() -> dict[str, torch.nn.Module]:
    torch.manual_seed(0)
    base = VGGT(VGGTConfig.tiny()).eval()
    lite = litevggt.LiteVGGT(VGGTConfig.tiny(), merge=MergeConfig()).eval()
    lite.load_state_dict(base.state_dict())
    return {"vggt": base, "lite": lite}


#: VGGT-1B's 24 global layers at the tiny width: three times dynamo's default recompile limit (8)
TINY_24 = VGGTConfig.tiny(depth=24, intermediate_layer_idx=(4, 11, 17, 23), enable_track=False)


def _compile_twice_and_compare(agg: torch.nn.Module, dynamic: bool | None) -> tuple[int, int]:
    """Compile ``agg`` (dynamo with a graph-counting backend), run it on two images with recompiles an error
    on the second, check both outputs against eager; (graphs after the first call, graphs in all)."""
    graphs = []

    def counting(gm, example_inputs):
        graphs.append(gm)
        return gm.forward

    torch._dynamo.reset()
    compiled = torch.compile(agg, backend=counting, dynamic=dynamic)
    with torch.no_grad(), torch._dynamo.config.patch(fail_on_recompile_limit_hit=True):
        out = compiled(_images(0))
        first = len(graphs)
        with torch.compiler.set_stance("fail_on_recompile"):
            out1 = compiled(_images(1))
        ref, ref1 = agg(_images(0)), agg(_images(1))
    _assert_outputs_close(ref[0], out[0])
    _assert_outputs_close(ref1[0], out1[0])
    return first, len(graphs)


@pytest.mark.parametrize("name", ["vggt", "lite"])
def test_compiled_aggregator_equals_eager(name):
    """torch.compile(model.aggregator) with graph breaks allowed (the default): same outputs, two inputs."""
    model = _tiny_models()[name]
    agg = model.aggregator
    torch._dynamo.reset()
    compiled = torch.compile(agg, backend="inductor")
    with torch.no_grad():
        for seed in (0, 1):
            x = _images(seed)
            ref, idx = agg(x)
            ref_stats = getattr(agg, "last_merge_stats", None)
            out, idx_c = compiled(x)
            assert idx_c == idx
            _assert_outputs_close(ref, out)
            if name == "lite":  # the compiled forward reports what merging did, as eager does
                stats = agg.last_merge_stats
                assert stats is not None and stats.tokens_per_layer == ref_stats.tokens_per_layer
                assert stats.plan_layers == ref_stats.plan_layers
                assert max(stats.tokens_per_layer.values()) < stats.total_tokens


def test_compiled_conv_patch_embed_aggregator_equals_eager():
    torch.manual_seed(0)
    agg = VGGT(VGGTConfig.tiny(patch_embed="conv", enable_track=False)).eval().aggregator
    torch._dynamo.reset()
    compiled = torch.compile(agg, backend="inductor")
    with torch.no_grad():
        x = _images(0)
        _assert_outputs_close(agg(x)[0], compiled(x)[0])


@pytest.mark.parametrize("name", ["vggt", "lite"])
def test_compiled_aggregator_does_not_recompile_for_new_images(name):
    """For LiteVGGT, plan building runs outside the graph (torch.compiler.disable), so new images do not
    recompile either."""
    agg = _tiny_models()[name].aggregator
    torch._dynamo.reset()
    compiled = torch.compile(agg, backend="inductor")
    with torch.no_grad():
        compiled(_images(0))
        with torch.compiler.set_stance("fail_on_recompile"):
            out = compiled(_images(1))
        ref = agg(_images(1))
    _assert_outputs_close(ref[0], out[0])


@pytest.mark.parametrize("dynamic", [None, False])
def test_a_24_global_block_lite_aggregator_compiles_to_a_few_graphs_without_recompiling(dynamic):
    """24 global layers (VGGT-1B's depth), three times dynamo's default recompile limit (8). The block
    forward does not read its layer index (engine.Runner.prepare does, outside the graph), so every
    frame and global block reuses the graphs of the first: the graph count is independent of depth,
    a second call with new images compiles nothing, and the outputs equal eager's. Dynamo only (backend
    "eager" with a counter): the limit is dynamo's, whatever the backend. ``dynamic=False`` too, which
    specialises every integer: a layer index reaching compiled code would recompile per layer there."""
    torch.manual_seed(0)
    agg = litevggt.LiteVGGT(TINY_24, merge=MergeConfig()).eval().aggregator
    first, total = _compile_twice_and_compare(agg, dynamic)
    # graphs: the aggregator up to its first block, a frame block, the global block before and after the
    # plan (plan building is a graph break), and what follows the loop; not one per layer
    assert first <= 6, f"{first} graphs for 24 layers"
    assert total == first  # the second call compiled nothing (fail_on_recompile would have raised)
    assert agg.last_merge_stats is not None and len(agg.last_merge_stats.plan_layers) == 4


@pytest.mark.parametrize("method", ["avggt", "httm", "block_sparse"])
def test_a_24_global_block_aggregator_with_a_peers_method_compiles_without_recompiling(method):
    """The peers' methods (issue 25) through the same loop: the layer index reaches only the runner's
    prepare (outside compiled code), so 24 global layers reuse a few graphs and new images compile nothing."""
    from litevggt.engine import set_global_attention
    from litevggt.merge.avggt import AVGGTConfig
    from litevggt.merge.httm import HTTMConfig
    from litevggt.merge.sparse import BlockSparseConfig

    # HTTM without outliers here: the outlier count is data dependent (its merged-token count is a size, so a new
    # image whose largest per-head outlier count differs compiles once more; the HTTM module says so)
    cfg = {"avggt": AVGGTConfig(), "httm": HTTMConfig(spatial_block=4, temporal_frames=2, query_outliers=0.0),
           "block_sparse": BlockSparseConfig(query_block=8, key_block=4, sparse_ratio=0.5, cdf_threshold=None)}[method]
    torch.manual_seed(0)
    agg = set_global_attention(VGGT(TINY_24).eval(), cfg).aggregator
    first, total = _compile_twice_and_compare(agg, dynamic=False)
    # measured: 11 (AVGGT, block-sparse), 12 (HTTM); each method's layouts are built by host arithmetic, and the
    # one data-dependent step left per layer (AVGGT's accuracy check of its fused path, HTTM's outlier count,
    # block-sparse's most selected blocks) is a graph break
    assert first <= 12, f"{first} graphs for 24 layers"
    assert total == first


# ------------------------------------------------------------------ one global block, fixed plan, fullgraph
def _block_and_plan(device="cpu"):
    """A tiny LiteVGGT's global block 0 with its input, positions and the plan of its first plan layer."""
    torch.manual_seed(0)
    agg = litevggt.LiteVGGT(VGGTConfig.tiny(), merge=MergeConfig()).eval().aggregator.to(device)
    images = _images(0).to(device)
    with torch.no_grad():
        tokens, pos, _ = agg.embed(images)  # [B*S, P, C], [B*S, P, 2]
        BS, P, C = tokens.shape
        x = tokens.reshape(1, BS * P, C)  # [B, S*P, C]
        pos = pos.reshape(1, BS * P, 2)  # [B, S*P, 2]
        blk = agg.global_blocks[0]
        plan = build_plan(blk.norm1(x), images, agg.patch_start_idx, agg.patch_size, MergeConfig())
    assert plan.num_slots < plan.num_tokens
    return blk, x, pos, plan


class GraphBreaks(Exception):
    """A fullgraph compile failed; the message lists every graph break (torch._dynamo.explain)."""


def _compile_fullgraph(fn, x: Tensor, expected_in: str) -> Tensor:
    """``torch.compile(fn, fullgraph=True)(x)``; on failure raise GraphBreaks naming the breaks, after
    checking that they all lie in `expected_in` (a break elsewhere is a new failure, not the known one)."""
    torch._dynamo.reset()
    try:
        return torch.compile(fn, backend="inductor", fullgraph=True)(x)
    except torch._dynamo.exc.Unsupported as e:
        torch._dynamo.reset()
        ex = torch._dynamo.explain(fn)(x)
        where = [(r.reason.splitlines()[0], f"{r.user_stack[-1].filename}:{r.user_stack[-1].lineno}")
                 for r in ex.break_reasons if r.user_stack]
        assert where and all(expected_in in w for _, w in where), f"unexpected graph breaks: {where}"
        raise GraphBreaks("; ".join(f"{r} at {w}" for r, w in where)) from e


def test_merged_global_block_attention_compiles_fullgraph():
    blk, x, pos, plan = _block_and_plan()

    def fn(x: Tensor) -> Tensor:
        return merged_attention(blk.attn, blk.norm1(x), pos, plan, False, "mask")

    with torch.no_grad():
        ref = fn(x)
        out = _compile_fullgraph(fn, x, expected_in="layers/rope.py")
    torch.testing.assert_close(out, ref, **TOL)


def test_vanilla_global_block_compiles_fullgraph():
    blk, x, pos, _ = _block_and_plan()
    parent = type(blk)._litevggt_parent  # the unpatched Block class, as in vanilla VGGT
    with torch.no_grad():
        ref = parent.forward(blk, x, pos)
        out = _compile_fullgraph(lambda x: parent.forward(blk, x, pos), x, expected_in="layers/rope.py")
    torch.testing.assert_close(out, ref, **TOL)


def test_merged_global_block_compiles_fullgraph_on_every_device(device):
    """The merged layer has no graph break (RoPE's angles per token, nothing in merge/) on every device;
    the size-weighted variant uses the device's default bias form (``auto``: the extra head channel on
    CUDA, the SDPA mask elsewhere)."""
    if device.type == "mps":
        pytest.skip(reason="inductor's MPS backend is a prototype; the library does not compile there")
    blk, x, pos, plan = _block_and_plan(device)

    def fn(x: Tensor) -> Tensor:
        return merged_attention(blk.attn, blk.norm1(x), pos, plan, False, "mask")

    with torch.no_grad():
        ref = fn(x)  # eager
        torch._dynamo.reset()
        out = torch.compile(fn, backend="inductor", fullgraph=True)(x)
        sized = torch.compile(lambda x: merged_attention(blk.attn, blk.norm1(x), pos, plan, True, "auto"),
                              backend="inductor", fullgraph=True)(x)
        sized_ref = merged_attention(blk.attn, blk.norm1(x), pos, plan, True, "auto")
    assert out.device.type == sized.device.type == device.type
    torch.testing.assert_close(out, ref, **TOL)
    torch.testing.assert_close(sized, sized_ref, **TOL)

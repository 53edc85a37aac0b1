"""FP8 (litevggt.quant): the recipe, current and delayed scaling, the emulated E4M3 Linear (against a
hand-written E4M3 reference) and its error bound, determinism (images A, B, A on every backend),
the scope (aggregator only), the switch and its errors, the torch._scaled_mm path, and the
Transformer-Engine wiring (against a stub here; against TE itself where it is installed on a GPU).
The GPU backends are compared with the emulate backend layer by layer, on the same inputs
(`layerwise_vs_emulate`, `LAYER_TOL`).

Error bounds (u = 2**-4, the unit roundoff of E4M3; derivation in litevggt/quant/emulate.py):
- one Linear, componentwise: |y_q - y| <= |W| e_x + e_W (|x| + e_x), e_x = u|x| + 2**-10/s_x (likewise W),
  hence sum-normwise <= (2u + u**2) = 0.129 relative to |W||x|;
- the model (stated, not derived: LayerNorm / softmax / GELU have no useful a-priori Lipschitz
  constant for random weights): every output's relative L2 error <= MODEL_BOUND = 0.25, about
  twice the worst case of a single quantized GEMM.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import enum
import functools
import importlib.machinery
import logging
import sys
import types

import pytest
import torch
import torch.nn.functional as F
from torch import nn

import litevggt
from litevggt import MergeConfig, VGGT
from litevggt.quant import (
    CurrentScaling, EmulatedFP8Linear, FP8Recipe, ScaledMMFP8Linear, ScalingState, apply_fp8, available_backends,
    cast_to_fp8, current_scale, fake_quantize, fp8_backend, remove_fp8, resolve_backend, target_layers,
)
from litevggt.quant import te as te_backend
from litevggt.quant.base import ORIGINAL_ATTR
from conftest import needs_float64
from conftest import optional_import

KEYS = ("depth", "depth_conf", "world_points", "world_points_conf", "pose_enc")
U = 2.0 ** -4
LINEAR_BOUND = 2 * U + U * U
MODEL_BOUND = 0.25
CUDA_FP8 = torch.cuda.is_available() and torch.cuda.get_device_capability() >= (8, 9)
NO_CUDA_FP8 = "needs a CUDA GPU with compute capability >= 8.9 (FP8 tensor cores)"
DELAYED = FP8Recipe(scaling="delayed")
# Tolerance of one FP8 Linear of a GPU backend against the emulate backend on the very same input
# (relative L2 over the layer's output; `layerwise_vs_emulate`). Both quantize to the same FP8
# operands (same amax, same float32 scale, same round-to-nearest-even cast), so they differ only in
# how the GEMM accumulates. Per layer of the tiny model (K = 64 and 256), measured on CPU:
#   FP32 accumulation in another order (torch._scaled_mm, use_fast_accum=False):          <= 3e-7
#   a pessimistic model of Hopper's fast accumulation (TE's forward-GEMM default; its accumulator
#   keeps about 14 bits, DeepSeek-V3 technical report, "Increasing Accumulation Precision"):
#   13 bits, truncated after each of the K additions:                                     <= 1.8e-3
#   wrong paths: E5M2 >= 7.5e-2; the input scale off by x0.7 (stale or mis-computed) >= 3.3e-2;
#   no FP8 rounding at all >= 3.3e-2.
# LAYER_TOL = 1e-2 sits 5x above the worst accumulation model and 3x below the nearest wrong path;
# test_layer_tolerance_separates_accumulation_noise_from_wrong_fp8 re-measures all of this on CPU.
# (The model's *outputs* cannot be compared as tightly: a last-bit difference in one layer flips
# FP8 roundings in the next, and the flips cascade; float64 instead of float32 accumulation alone
# moves the tiny model's pose_enc by 3.6% and depth by 0.5% relative L2, the size of FP8's own error.)
LAYER_TOL = 1e-2


def outputs(model, images):
    out = model(images)
    return {k: out[k] for k in KEYS}


def rel(a, b):
    return ((a.float() - b.float()).norm() / b.float().norm()).item()


@pytest.fixture()
def model(tiny_model):
    return copy.deepcopy(tiny_model)


@pytest.fixture(scope="module")
def images():
    g = torch.Generator().manual_seed(0)
    return torch.rand(1, 2, 3, 56, 56, generator=g)


def images_a_b(device="cpu"):
    """Two different inputs, A and B (B: more frames, another size, brighter: other amaxes everywhere)."""
    g = torch.Generator().manual_seed(5)
    a = torch.rand(1, 2, 3, 56, 56, generator=g)
    b = torch.rand(1, 3, 3, 56, 70, generator=g) ** 0.25
    return a.to(device), b.to(device)


def run_a_b_a(model, a, b):
    with torch.no_grad():
        first = outputs(model, a)
        outputs(model, b)
        again = outputs(model, a)
    return first, again


# ------------------------------------------------------------------------------------ recipe
def test_recipe_defaults_and_validation():
    r = FP8Recipe()
    assert (r.format, r.scaling, r.margin, r.amax_history_len, r.amax_compute_algo) == ("E4M3", "current", 0, 80, "max")
    assert r.fp8_max == 448.0 and r.dtype == torch.float8_e4m3fn and r.unit_roundoff == U
    assert r.describe() == "E4M3, current scaling"
    assert DELAYED.describe() == "E4M3, delayed scaling (amax history 80, max)"
    with pytest.raises(dataclasses.FrozenInstanceError):
        r.margin = 1  # type: ignore[misc]
    for bad, match in [(dict(format="E5M2"), "format"), (dict(margin=-1), "margin"),
                       (dict(scaling="dynamic"), "scaling must be one of"),
                       (dict(margin=2), "margin applies to delayed scaling only"),
                       (dict(amax_history_len=0), "amax_history_len"),
                       (dict(amax_compute_algo="mean"), "amax_compute_algo")]:
        with pytest.raises(ValueError, match=match):
            FP8Recipe(**bad)
    assert FP8Recipe(scaling="delayed", margin=2).margin == 2


def test_current_scale_follows_te_rules():
    r = FP8Recipe()
    amax = torch.tensor([2.0, 3.0, 0.0, float("inf"), float("nan"), 1e-45])
    s = torch.stack([current_scale(a, r) for a in amax])
    f32max = torch.finfo(torch.float32).max
    assert s.tolist() == [224.0, torch.tensor(448.0 / 3.0, dtype=torch.float32).item(), 1.0, 1.0, 1.0, f32max]
    # one correctly rounded float32 division, as TE does (448 * (1/amax) differs in the last bit)
    a = torch.rand(4096, generator=torch.Generator().manual_seed(0)) * 10 + 1e-3
    want = (torch.full_like(a.double(), 448) / a.double()).float()  # float64 quotient, rounded once more: exact
    assert torch.equal(torch.stack([current_scale(x, r) for x in a]), want)
    c = CurrentScaling(r)
    assert c.scale_for(4.0).item() == 112.0 and c.scale_for(8.0).item() == 56.0  # no memory between calls
    assert dict(c.state_dict()) == {} and not list(c.buffers())


def test_history_rolls_newest_first_and_drops_the_oldest():
    s = ScalingState(FP8Recipe(amax_history_len=3))
    for a in (10.0, 1.0, 2.0):
        s.update(a)
    assert s.amax_history.tolist() == [2.0, 1.0, 10.0]
    assert s.scale.item() == pytest.approx(448 / 10)  # max over the history
    s.update(1.0)  # 10 falls out of the window
    assert s.amax_history.tolist() == [1.0, 2.0, 1.0]
    assert s.scale.item() == pytest.approx(448 / 2)
    assert s.steps == 4 and dict(s.state_dict()) == {}  # non-persistent: no state-dict keys


def test_scale_most_recent_and_margin():
    s = ScalingState(FP8Recipe(scaling="delayed", amax_compute_algo="most_recent", margin=2))
    s.update(8.0)
    s.update(2.0)
    assert s.scale.item() == pytest.approx(448 / 2 / 4)


def test_zero_amax_keeps_scale():
    s = ScalingState()
    s.update(0.0)
    assert s.scale.item() == 1.0 and s.amax_history[0].item() == 0.0
    s.update(4.0)
    s.update(0.0)  # recorded, but the max over the history is still 4
    assert s.scale.item() == pytest.approx(112.0) and s.amax_history[:2].tolist() == [0.0, 4.0]
    r = ScalingState(FP8Recipe(scaling="delayed", amax_compute_algo="most_recent"))
    r.update(4.0)
    r.update(0.0)
    assert r.scale.item() == pytest.approx(112.0)  # most recent amax 0: previous scale kept
    tiny = ScalingState()
    tiny.update(1e-45)  # 448 / 1e-45 overflows float32: ignored
    assert tiny.scale.item() == 1.0


def test_inf_and_nan_amax_are_ignored():
    s = ScalingState()
    s.update(float("inf"))
    assert s.scale.item() == 1.0 and s.amax_history.abs().sum().item() == 0.0
    s.update(4.0)
    before = s.amax_history.clone()
    s.update(float("inf"))
    s.update(float("nan"))
    assert torch.equal(s.amax_history, before) and s.scale.item() == pytest.approx(112.0)


def test_first_step_uses_current_amax_then_delayed():
    s = ScalingState()
    assert s.scale_for(2.0).item() == pytest.approx(224.0)  # no history yet: the tensor's own amax
    assert s.scale_for(8.0).item() == pytest.approx(224.0)  # delayed: from the history before this call
    assert s.scale.item() == pytest.approx(56.0)  # ready for the next call
    s.reset()
    assert s.steps == 0 and s.scale_for(7.0).item() == pytest.approx(64.0)


def test_cast_saturates_instead_of_overflowing():
    r = FP8Recipe()
    x = torch.tensor([1000.0, -1000.0, 1.0, 0.0, float("inf")])
    q = cast_to_fp8(x, torch.tensor(1.0), r).float()
    assert q.tolist() == [448.0, -448.0, 1.0, 0.0, 448.0]
    assert torch.isnan(cast_to_fp8(torch.tensor([float("nan")]), torch.tensor(1.0), r).float()).all()


# ------------------------------------------------------------------------------------ one Linear
def _linear(g, in_f=64, out_f=192):
    lin = nn.Linear(in_f, out_f)
    with torch.no_grad():
        lin.weight.copy_(torch.randn(out_f, in_f, generator=g) * 0.1)
        lin.bias.copy_(torch.randn(out_f, generator=g) * 0.1)
    return lin


def test_linear_error_within_the_e4m3_bound():
    g = torch.Generator().manual_seed(0)
    lin = _linear(g)
    # a wide dynamic range, so that some scaled values land in the E4M3 subnormal range
    x = torch.randn(4, 33, 64, generator=g) * torch.exp(2 * torch.randn(4, 33, 64, generator=g))
    ref = lin(x)
    q = EmulatedFP8Linear(copy.deepcopy(lin))
    y = q(x)
    W = lin.weight.detach()
    s_x, s_w = 448 / x.abs().max(), 448 / W.abs().max()  # current scaling: from the tensors' own amax
    e_x = U * x.abs() + 2.0 ** -10 / s_x
    e_w = U * W.abs() + 2.0 ** -10 / s_w
    bound = e_x @ W.abs().T + (x.abs() + e_x) @ e_w.T  # [4, 33, 192]
    err = (y - ref).abs()
    assert (err <= bound * (1 + 1e-4) + 1e-6).all(), (err / bound).max()
    mag = x.abs() @ W.abs().T  # |x||W|, the natural scale of the rounding error
    assert err.sum() / mag.sum() <= LINEAR_BOUND
    assert rel(y, ref) > 1e-3  # the rounding really happens
    # the forward is exactly fake-quantize(x), fake-quantize(W), then F.linear
    r = q.recipe
    manual = F.linear(fake_quantize(x, torch.tensor(s_x.item()), r), fake_quantize(W, torch.tensor(s_w.item()), r), lin.bias)
    assert torch.allclose(y, manual, rtol=1e-6, atol=1e-6)


def e4m3_reference(v: torch.Tensor) -> torch.Tensor:
    """Round float64 values to the E4M3 grid by hand (no torch float8): saturate at +-448, 3 mantissa
    bits, exponents down to -6, subnormal spacing 2**-9, ties to even, signs (and -0) kept."""
    v = v.double().clamp(-448.0, 448.0)
    a = v.abs()
    _, e = torch.frexp(a)  # a = m * 2**e with m in [0.5, 1): the leading bit is 2**(e - 1)
    step = torch.ldexp(torch.ones_like(a), (e - 1).clamp(min=-6) - 3)  # [...] grid spacing at a
    return torch.copysign((torch.round(a / step) * step).clamp(max=448.0), v)  # torch.round: half to even


def reference_fake_quantize(x: torch.Tensor) -> torch.Tensor:
    """Current scaling and E4M3 quantize-dequantize of one float32 tensor, written out independently."""
    amax = float(x.abs().max())
    s = torch.tensor(448.0 / amax if amax > 0 else 1.0, dtype=torch.float32)  # float32(448 / amax), one rounding
    q = e4m3_reference((x * s).double())  # the float32 product x * s, then the E4M3 rounding
    inv = torch.tensor(1.0 / float(s), dtype=torch.float32)
    return q.float() * inv


def test_e4m3_reference_grid():
    vals = torch.tensor([0.0, -0.0, 1.0, 1.0625, 1.1875, -1.1875, 2.0 ** -6, 2.0 ** -9, 1.5 * 2.0 ** -9,
                         2.0 ** -10, 0.75 * 2.0 ** -9, 240.0, 464.0, 447.0, 1000.0, -1000.0, 3.3])
    want = [0.0, -0.0, 1.0, 1.0, 1.25, -1.25, 2.0 ** -6, 2.0 ** -9, 2.0 ** -8,
            0.0, 2.0 ** -9, 240.0, 448.0, 448.0, 448.0, -448.0, 3.25]
    got = e4m3_reference(vals)
    assert got.tolist() == want and torch.signbit(got[1])


@pytest.mark.parametrize("case", ["unit_scale_ties", "random_scale"])
def test_emulate_equals_a_hand_written_e4m3_reference(case):
    # the emulate side of every GPU comparison: one Linear, bit for bit against the reference
    g = torch.Generator().manual_seed(6)
    lin = _linear(g, 64, 48)
    x = torch.randn(3, 11, 64, generator=g) * torch.exp(3 * torch.randn(3, 11, 64, generator=g))
    if case == "unit_scale_ties":  # amax 448: scale exactly 1, so exact ties and subnormals reach the cast
        ties = torch.tensor([448.0, 1.0625, 1.1875, -3.125, 1.5 * 2.0 ** -9, 2.0 ** -10, -0.0, 0.0, 2.0 ** -12])
        x = x.clamp(-400, 400)
        x.view(-1)[: ties.numel()] = ties
    with torch.no_grad():
        lin.weight.view(-1)[:4] = torch.tensor([0.0, 1e-9, -1e-9, 2.0 ** -20])  # below the weight's E4M3 range
        y = EmulatedFP8Linear(lin)(x)
        want = F.linear(reference_fake_quantize(x), reference_fake_quantize(lin.weight), lin.bias)
    assert torch.equal(y, want), (y - want).abs().max()
    assert not torch.equal(y, lin(x))  # the rounding really happened


def test_linear_shares_parameters_and_keeps_keys():
    lin = nn.Linear(16, 32)
    q = EmulatedFP8Linear(lin)
    assert q.weight is lin.weight and q.bias is lin.bias
    assert list(q.state_dict()) == ["weight", "bias"]
    assert sum(p.numel() for p in q.parameters()) == sum(p.numel() for p in lin.parameters())
    assert q.restore() is lin


def test_repeated_forwards_update_the_amax_history():
    g = torch.Generator().manual_seed(1)
    q = EmulatedFP8Linear(_linear(g, 16, 32), DELAYED)
    xs = [torch.randn(5, 16, generator=g) * s for s in (1.0, 3.0, 0.5)]
    for x in xs:
        q(x)
    amaxes = [x.abs().max().item() for x in xs]
    assert q.input_scaling.steps == 3
    assert q.input_scaling.amax_history[:4].tolist() == pytest.approx(amaxes[::-1] + [0.0])
    assert q.input_scaling.scale.item() == pytest.approx(448 / max(amaxes))
    w_amax = q.weight.abs().max().item()
    assert q.weight_scaling.amax_history[:3].tolist() == pytest.approx([w_amax] * 3)
    # delayed scaling: a larger input than the history has seen saturates at +-448 / scale
    big = torch.full((1, 16), 10 * max(amaxes))
    x_q = fake_quantize(big, q.input_scaling.scale.clone(), q.recipe)
    assert torch.allclose(x_q, torch.full_like(big, max(amaxes)))


def test_emulated_linear_has_gradients():
    g = torch.Generator().manual_seed(2)
    q = EmulatedFP8Linear(_linear(g, 16, 32))
    x = torch.randn(3, 16, generator=g, requires_grad=True)
    q(x).square().sum().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0
    assert q.weight.grad is not None and torch.isfinite(q.weight.grad).all()


# ------------------------------------------------------------------------------------ the model
def test_scope_is_the_aggregator_blocks_only(model, images):
    ref = outputs(model, images)
    names = target_layers(model)
    cfg = model.config
    blocks = 2 * cfg.depth + cfg.dino.depth
    assert len(names) == 4 * blocks
    assert {n.rsplit(".", 2)[0].rsplit(".", 1)[0] for n in names} == {
        "aggregator.patch_embed.blocks", "aggregator.frame_blocks", "aggregator.global_blocks"}
    before = dict(model.named_modules())
    params = {n: p for n, p in model.named_parameters()}
    keys = list(model.state_dict())
    assert apply_fp8(model, "emulate") == "emulate" and fp8_backend(model) == "emulate"
    after = dict(model.named_modules())
    replaced = {n for n in before if n in after and after[n] is not before[n]}
    assert replaced == set(names)
    assert all(type(after[n]) is EmulatedFP8Linear for n in names)
    # heads (camera trunk included) and everything else: the same module objects and Parameters
    for n, m in before.items():
        if n.startswith(("camera_head", "depth_head", "point_head", "track_head")):
            assert after[n] is m and type(m) is type(after[n]), n
    assert all(isinstance(after[f"camera_head.trunk.{i}.attn.qkv"], nn.Linear) and
               type(after[f"camera_head.trunk.{i}.attn.qkv"]) is nn.Linear for i in range(cfg.camera.trunk_depth))
    assert {n: p for n, p in model.named_parameters()}.keys() == params.keys()
    assert all(p is params[n] for n, p in model.named_parameters())
    assert list(model.state_dict()) == keys
    out = outputs(model, images)
    for k in KEYS:
        assert 1e-4 < rel(out[k], ref[k]) <= MODEL_BOUND, (k, rel(out[k], ref[k]))


def test_state_dict_loads_strictly_both_ways(model, images):
    sd = {k: v.clone() for k, v in model.state_dict().items()}
    apply_fp8(model, "emulate")
    model.load_state_dict(sd, strict=True)
    again = VGGT.from_pretrained(model.state_dict(), config=model.config).eval()
    assert list(again.state_dict()) == list(sd)


def test_off_is_bit_identical_and_remove_restores(model, tiny_model, images):
    ref = outputs(tiny_model, images)
    assert apply_fp8(model, "off") == "off"
    assert all(torch.equal(a, b) for a, b in zip(outputs(model, images).values(), ref.values()))
    linears = {n: model.get_submodule(n) for n in target_layers(model)}
    apply_fp8(model, "emulate")
    once = outputs(model, images)
    apply_fp8(model, "emulate")  # idempotent: the earlier patch is removed first (fresh histories)
    assert all(type(model.get_submodule(n)) is EmulatedFP8Linear for n in linears)
    assert not any(isinstance(m.weight, EmulatedFP8Linear) for m in model.modules() if hasattr(m, "weight"))
    assert all(torch.equal(a, b) for a, b in zip(outputs(model, images).values(), once.values()))
    assert apply_fp8(model, "off") == "off" and fp8_backend(model) == "off"
    assert all(model.get_submodule(n) is m for n, m in linears.items())
    assert all(torch.equal(a, b) for a, b in zip(outputs(model, images).values(), ref.values()))
    assert not any(k.startswith("_litevggt_fp8") for m in model.modules() for k in m.__dict__)


def test_works_with_token_merging(model):
    g = torch.Generator().manual_seed(3)
    images = torch.rand(1, 4, 3, 56, 56, generator=g)
    litevggt.patch(model, MergeConfig(recompute_layers=(0,)))
    merged_ref = outputs(model, images)
    apply_fp8(model, "emulate")
    out = outputs(model, images)
    qkv = model.aggregator.global_blocks[1].attn.qkv
    assert isinstance(qkv, EmulatedFP8Linear) and isinstance(qkv.input_scaling, CurrentScaling)
    assert model.aggregator.last_merge_stats is not None and model.aggregator.last_merge_stats.plan_layers == [0]
    for k in KEYS:
        assert torch.isfinite(out[k]).all() and 0 < rel(out[k], merged_ref[k]) <= MODEL_BOUND
    remove_fp8(model)
    litevggt.unpatch(model)


# ------------------------------------------------------------------------------------ determinism
@pytest.mark.device  # the torch and te cases run on CUDA (skipped with the reason elsewhere)
@pytest.mark.parametrize("backend", ["emulate", "torch", "te"])
def test_inference_is_deterministic_a_b_a(model, backend):
    # issue 11: with delayed scaling, A's outputs depended on what ran before (B). The torch backend's
    # module is also checked on CPU, one layer (test_scaled_mm_linear_matches_emulation_on_cpu).
    device = "cpu" if backend == "emulate" else "cuda"
    reason = available_backends(device)[backend]
    if reason is not None:
        pytest.skip(f"fp8={backend!r} cannot run here: {reason}")
    if backend == "te":
        te_backend._classes.cache_clear()
    model = model.to(device)
    assert apply_fp8(model, backend) == backend
    first, again = run_a_b_a(model, *images_a_b(device))
    for k in KEYS:
        assert torch.equal(first[k], again[k]), (k, (first[k] - again[k]).abs().max().item())


def test_delayed_scaling_when_selected_remembers_history(model):
    a, b = images_a_b()
    fresh = copy.deepcopy(model)
    assert apply_fp8(model, "emulate", DELAYED) == "emulate"
    first, again = run_a_b_a(model, a, b)
    assert any(not torch.equal(first[k], again[k]) for k in KEYS)  # B's amaxes changed A's scales
    apply_fp8(fresh, "emulate")  # current scaling
    now = outputs(fresh, a)
    assert all(torch.equal(first[k], now[k]) for k in KEYS)  # a delayed first call scales like current scaling
    # the third call scaled each input with the history of the two calls before it, not with its own amax
    layers = [m for m in model.modules() if isinstance(m, EmulatedFP8Linear)]
    assert all(isinstance(m.input_scaling, ScalingState) and m.input_scaling.steps == 3 for m in layers)
    first_layer = model.aggregator.patch_embed.blocks[0].attn.qkv.input_scaling.amax_history
    assert first_layer[0] == first_layer[2] != first_layer[1]  # its input is A, B, A itself
    influenced = 0
    for m in layers:
        h = m.input_scaling.amax_history  # [80]: A, B, A newest first
        assert (h[:3] > 0).all() and (h[3:] == 0).all()
        used = torch.full((), 448.0) / torch.maximum(h[1], h[2])  # the scale the third call quantized A with
        influenced += bool(used != torch.full((), 448.0) / h[0])
    assert influenced > len(layers) // 2


# ------------------------------------------------------------------------------------ the switch
def test_auto_on_cpu_is_off_and_says_so(model, images, caplog):
    ref = outputs(model, images)
    with caplog.at_level(logging.INFO, logger="litevggt.quant"):
        assert resolve_backend("auto", "cpu") == "off"
        assert apply_fp8(model) == "off"
    assert "FP8 is off" in caplog.text
    assert all(torch.equal(a, b) for a, b in zip(outputs(model, images).values(), ref.values()))


def test_backend_errors_name_what_is_missing(monkeypatch):
    with pytest.raises(ValueError, match=r"fp8 must be one of 'auto', 'te', 'torch', 'emulate', 'off'; got 'fp16'"):
        resolve_backend("fp16", "cpu")
    with pytest.raises(ValueError, match="fp8='torch' cannot run on cpu: .*CUDA device"):
        resolve_backend("torch", "cpu")
    assert resolve_backend("emulate", "cpu") == "emulate"
    avail = available_backends("cpu")
    assert avail["emulate"] is None and avail["off"] is None and avail["torch"] and avail["te"]
    # a CUDA GPU below compute capability 8.9 (simulated: we only read its properties)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "get_device_capability", lambda device=None: (8, 6))
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda device=None: "RTX 3090")
    with pytest.raises(ValueError, match=r"compute capability >= 8\.9.*RTX 3090 has 8\.6"):
        resolve_backend("torch", "cuda")
    assert resolve_backend("auto", "cuda") == "off"


@pytest.mark.skipif(te_backend.is_installed(), reason="checks the message shown when Transformer Engine is missing")
def test_te_missing_is_an_import_error_with_the_install_hint(model):
    with pytest.raises(ImportError, match=r"pip install 'litevggt\[fp8\]'"):
        resolve_backend("te", "cpu")
    with pytest.raises(ImportError, match="Transformer Engine"):
        apply_fp8(model, "te")
    assert fp8_backend(model) == "off"  # untouched


def test_bad_arguments(model):
    with pytest.raises(TypeError, match="recipe must be an FP8Recipe"):
        apply_fp8(model, "emulate", recipe={"format": "E4M3"})
    with pytest.raises(ValueError, match="layers must be"):
        apply_fp8(model, "emulate", layers=("attn.qkv", "norm1"))
    with pytest.raises(ValueError, match="no VGGT aggregator"):
        apply_fp8(nn.Linear(2, 2), "emulate")


def test_layers_subset_matches_the_fork(model):
    apply_fp8(model, "emulate", layers=("attn.qkv", "mlp.fc1", "mlp.fc2"))
    assert type(model.aggregator.frame_blocks[0].attn.proj) is nn.Linear
    assert type(model.aggregator.frame_blocks[0].attn.qkv) is EmulatedFP8Linear


# ------------------------------------------------------------------------------------ torch._scaled_mm
def _cpu_scaled_mm_works() -> bool:
    try:
        a = torch.ones(16, 16).to(torch.float8_e4m3fn)
        torch._scaled_mm(a, a.t(), scale_a=torch.tensor(1.0), scale_b=torch.tensor(1.0), out_dtype=torch.float32)
        return True
    except Exception:
        return False


@pytest.mark.skipif(not _cpu_scaled_mm_works(), reason="this torch build has no CPU torch._scaled_mm for float8")
@pytest.mark.parametrize("recipe", [FP8Recipe(), DELAYED], ids=["current", "delayed"])
def test_scaled_mm_linear_matches_emulation_on_cpu(recipe):
    # apply_fp8(fp8="torch") insists on CUDA >= 8.9; the module itself runs wherever _scaled_mm does
    g = torch.Generator().manual_seed(4)
    lin = _linear(g, 64, 256)
    x = torch.randn(2, 7, 64, generator=g)
    emu, mm = EmulatedFP8Linear(copy.deepcopy(lin), recipe), ScaledMMFP8Linear(copy.deepcopy(lin), recipe)
    with torch.no_grad():
        for scale in (1.0, 2.0):  # second call: delayed scaling from the history, or current again
            a, b = emu(x * scale), mm(x * scale)
            assert b.shape == (2, 7, 256) and b.dtype == torch.float32
            assert torch.allclose(a, b, rtol=1e-5, atol=1e-5), (a - b).abs().max()
    if recipe.scaling == "delayed":
        assert torch.equal(emu.input_scaling.amax_history, mm.input_scaling.amax_history)
    with torch.no_grad():  # x, then 3x, then x again: the same output only with current scaling
        first = mm(x)
        mm(3 * x)
        assert torch.equal(mm(x), first) == (recipe.scaling == "current")


# ------------------------------------------------------------------------------------ GPU backends against emulate
def layerwise_vs_emulate(model, images) -> dict[str, float]:
    """Run `model` (FP8 applied, current scaling) once; for every FP8 Linear of any backend, the relative
    L2 distance between its output and the emulate backend's on the very same input and weights. The
    emulate side runs in float64: the same FP8 operands, no accumulation error of its own."""
    seen = []

    def hook(mod, args, out, name):
        seen.append((name, mod, args[0].detach(), out.detach()))

    fp8_linears = [(n, m) for n, m in model.named_modules()  # TE's fused LayerNormMLP (no .weight) left out
                   if ORIGINAL_ATTR in m.__dict__ and isinstance(getattr(m, "weight", None), torch.Tensor)]
    handles = [m.register_forward_hook(functools.partial(hook, name=n)) for n, m in fp8_linears]
    try:
        with torch.no_grad():
            model(images)
    finally:
        for h in handles:
            h.remove()
    out = {}
    for name, m, x, y in seen:
        b = m.bias if isinstance(m.bias, torch.Tensor) and m.bias.numel() else None  # TE: empty when absent
        lin = nn.Linear(m.in_features, m.out_features, bias=b is not None, dtype=torch.float64, device=x.device)
        with torch.no_grad():
            lin.weight.copy_(m.weight)
            if b is not None:
                lin.bias.copy_(b)
            want = EmulatedFP8Linear(lin)(x.double())
        out[name] = rel(y, want)
    return out


def _e4m3_operands(layer, x):
    """(x [M, K], W [N, K]) as float64 E4M3 values (unscaled), and 1 / (s_x s_w), as the FP8 GEMM sees them."""
    s_x, s_w = layer.scales(x)
    x2 = x.reshape(-1, x.shape[-1])  # [M, K]
    return (cast_to_fp8(x2, s_x, layer.recipe).double(), cast_to_fp8(layer.weight, s_w, layer.recipe).double(),
            s_x.double().reciprocal() * s_w.double().reciprocal())


class _Accumulate13Bits(EmulatedFP8Linear):
    """The E4M3 GEMM with a 13-bit accumulator that truncates after each of the K additions (a pessimistic
    model of Hopper's fast accumulation)."""

    def forward(self, x):
        qx, qw, inv = _e4m3_operands(self, x)
        keep = torch.tensor(-(1 << (52 - 13)), dtype=torch.int64)  # sign, exponent and the top 13 mantissa bits
        acc = torch.zeros(qx.shape[0], qw.shape[0], dtype=torch.float64)  # [M, N]
        for k in range(qx.shape[1]):
            acc = ((acc + qx[:, k:k + 1] * qw[:, k]).view(torch.int64) & keep).view(torch.float64)  # truncated
        y = (acc * inv).float() + self.bias
        return y.reshape(*x.shape[:-1], -1)


class _E5M2(EmulatedFP8Linear):
    """The wrong format: E5M2 (current scaling to its own maximum, 57344)."""

    def forward(self, x):
        def fq(t):
            s = torch.full((), 57344.0) / t.detach().abs().amax()
            return (t * s).clamp(-57344, 57344).to(torch.float8_e5m2).float() / s
        return F.linear(fq(x), fq(self.weight), self.bias)


class _StaleInputScale(EmulatedFP8Linear):
    """The right format with a wrong input scale (0.7x the current one, as a stale history could give)."""

    def forward(self, x):
        s_x, s_w = self.scales(x)
        x_q = fake_quantize(x, s_x * 0.7, self.recipe)
        return F.linear(x_q, fake_quantize(self.weight, s_w, self.recipe), self.bias)


class _NoRounding(EmulatedFP8Linear):
    def forward(self, x):
        return F.linear(x, self.weight, self.bias)


def test_layer_tolerance_separates_accumulation_noise_from_wrong_fp8(model, images):
    # what the GPU tests below rely on, checked here: LAYER_TOL admits the emulate backend itself and a
    # pessimistic accumulator, and rejects every wrong FP8 path by a margin
    apply_fp8(model, "emulate")
    n_layers = len(target_layers(model))
    layers = [m for m in model.modules() if type(m) is EmulatedFP8Linear]
    found = {}
    for fake in (EmulatedFP8Linear, _Accumulate13Bits, _E5M2, _StaleInputScale, _NoRounding):
        for m in layers:
            m.__class__ = fake
        rels = layerwise_vs_emulate(model, images)
        assert len(rels) == n_layers
        found[fake.__name__] = (min(rels.values()), max(rels.values()))
    for m in layers:
        m.__class__ = EmulatedFP8Linear
    assert found["EmulatedFP8Linear"][1] <= 1e-6, found  # float32 against float64 accumulation
    assert found["_Accumulate13Bits"][1] <= LAYER_TOL / 3, found
    for wrong in ("_E5M2", "_StaleInputScale", "_NoRounding"):
        assert found[wrong][0] >= 2 * LAYER_TOL, (wrong, found)


def test_emulate_backend_on_the_device_equals_float64_emulation_per_layer(model, images, device):
    """fp8='emulate' runs on any device: every FP8 Linear's output on the device against the float64
    emulation of the same input. The E4M3 operands and their products are exact in float32; what is left
    is float32 accumulation over K <= 256: measured <= 1e-6 on the CPU (asserted there, as in
    test_layer_tolerance_...); off the CPU (TF32 off) 1e-5, 100x the float32 accumulation error of such
    sums, still 1000x below any wrong FP8 path (>= 3.3e-2, see LAYER_TOL)."""
    needs_float64(device)  # the reference emulation runs in float64
    model, images = model.to(device), images.to(device)
    assert apply_fp8(model, "emulate") == "emulate"
    rels = layerwise_vs_emulate(model, images)
    assert len(rels) == len(target_layers(model))
    assert max(rels.values()) <= (1e-6 if device.type == "cpu" else 1e-5), rels
    out = outputs(model, images)
    assert all(out[k].device.type == device.type and torch.isfinite(out[k]).all() for k in KEYS)


@pytest.mark.device  # FP8 on CUDA against the emulation, layer by layer (scripts/gpu_check.sh runs it first)
@pytest.mark.skipif(not CUDA_FP8, reason=NO_CUDA_FP8)
def test_torch_backend_on_gpu(model, images):
    model = model.cuda()
    images = images.cuda()
    ref = outputs(model, images)
    assert apply_fp8(model, "torch") == "torch"
    assert resolve_backend("auto", "cuda") in ("te", "torch")
    rels = layerwise_vs_emulate(model, images)  # every layer, on the same inputs as emulate: see LAYER_TOL
    assert len(rels) == len(target_layers(model)) and max(rels.values()) <= LAYER_TOL, rels
    out = outputs(model, images)
    for k in KEYS:  # smoke only: model outputs cannot be compared tightly (see LAYER_TOL)
        assert torch.isfinite(out[k]).all() and 0 < rel(out[k], ref[k]) <= MODEL_BOUND, k
    with torch.autocast("cuda", dtype=torch.bfloat16):
        tokens, _ = model.aggregator(images)
    assert all(t is None or torch.isfinite(t).all() for t in tokens)


# ------------------------------------------------------------------------------------ Transformer Engine
class _StubTE:
    """Just enough of Transformer Engine's documented API (te.Linear, te.LayerNormMLP, fp8_autocast,
    DelayedScaling, Float8CurrentScaling (left out with ``current=False``, as in TE 1.x), Format) to run
    our wiring on CPU. It checks our code, not TE."""

    def __init__(self, current: bool = True) -> None:
        self.depth = 0
        self.recipes: list = []
        self.inside = self.outside = 0
        stub = self

        class Format(enum.Enum):
            E4M3 = "E4M3"
            HYBRID = "HYBRID"

        @dataclasses.dataclass
        class DelayedScaling:
            margin: int = 0
            fp8_format: Format = Format.HYBRID
            amax_history_len: int = 1024
            amax_compute_algo: str = "max"

        @dataclasses.dataclass
        class Float8CurrentScaling:
            fp8_format: Format = Format.HYBRID

        class Linear(nn.Linear):
            def __init__(self, in_features, out_features, bias=True, params_dtype=None, device=None):
                super().__init__(in_features, out_features, bias=bias, dtype=params_dtype, device=device)

            def forward(self, x):
                assert x.dim() == 2 and x.shape[0] % 8 == 0 and x.shape[1] % 16 == 0  # TE's FP8 GEMM rule
                if stub.depth:
                    stub.inside += 1
                else:
                    stub.outside += 1
                return super().forward(x)

        class LayerNormMLP(nn.Module):
            def __init__(self, hidden_size, ffn_hidden_size, eps=1e-5, bias=True, activation="gelu",
                         params_dtype=None, device=None):
                super().__init__()
                assert activation == "gelu" and bias
                kw = dict(dtype=params_dtype, device=device)
                self.eps = eps
                self.layer_norm_weight = nn.Parameter(torch.ones(hidden_size, **kw))
                self.layer_norm_bias = nn.Parameter(torch.zeros(hidden_size, **kw))
                self.fc1_weight = nn.Parameter(torch.zeros(ffn_hidden_size, hidden_size, **kw))
                self.fc1_bias = nn.Parameter(torch.zeros(ffn_hidden_size, **kw))
                self.fc2_weight = nn.Parameter(torch.zeros(hidden_size, ffn_hidden_size, **kw))
                self.fc2_bias = nn.Parameter(torch.zeros(hidden_size, **kw))

            def forward(self, x):
                assert x.dim() == 2 and x.shape[0] % 8 == 0 and stub.depth
                stub.inside += 1
                y = F.layer_norm(x, x.shape[-1:], self.layer_norm_weight, self.layer_norm_bias, self.eps)
                y = F.gelu(F.linear(y, self.fc1_weight, self.fc1_bias), approximate="tanh")
                return F.linear(y, self.fc2_weight, self.fc2_bias)

        @contextlib.contextmanager
        def fp8_autocast(enabled=True, calibrating=False, fp8_recipe=None, fp8_group=None):
            stub.recipes.append(fp8_recipe)
            stub.depth += 1
            try:
                yield
            finally:
                stub.depth -= 1

        def module(name, **attrs):
            m = types.ModuleType(name)
            m.__spec__ = importlib.machinery.ModuleSpec(name, None)
            m.__dict__.update(attrs)
            return m

        recipe = module("transformer_engine.common.recipe", Format=Format, DelayedScaling=DelayedScaling,
                        **({"Float8CurrentScaling": Float8CurrentScaling} if current else {}))
        common = module("transformer_engine.common", recipe=recipe)
        pytorch = module("transformer_engine.pytorch", Linear=Linear, LayerNormMLP=LayerNormMLP,
                         fp8_autocast=fp8_autocast)
        root = module("transformer_engine", pytorch=pytorch, common=common)
        self.modules = {m.__name__: m for m in (root, pytorch, common, recipe)}
        self.Linear, self.LayerNormMLP, self.Format = Linear, LayerNormMLP, Format
        self.DelayedScaling, self.Float8CurrentScaling = DelayedScaling, Float8CurrentScaling


def _install_stub(monkeypatch, stub):
    for name, mod in stub.modules.items():
        monkeypatch.setitem(sys.modules, name, mod)
    monkeypatch.setattr(te_backend, "device_reason", lambda device: None)  # pretend the CPU is an FP8 GPU
    te_backend._classes.cache_clear()
    return stub


@pytest.fixture()
def stub_te(monkeypatch):
    yield _install_stub(monkeypatch, _StubTE())
    te_backend._classes.cache_clear()


def test_te_wiring_against_a_stub(model, images, stub_te):
    ref = outputs(model, images)
    names = target_layers(model)
    keys = list(model.state_dict())
    shared = model.aggregator.frame_blocks[0].attn.qkv.weight  # e.g. shared with another model
    kept = shared.detach().clone()
    assert resolve_backend("auto", "cuda") == "te"
    assert apply_fp8(model, "te") == "te" and fp8_backend(model) == "te"
    assert all(isinstance(model.get_submodule(n), stub_te.Linear) for n in names)
    assert type(model.camera_head.trunk[0].attn.qkv) is nn.Linear
    assert list(model.state_dict()) == keys  # te.Linear names its parameters weight / bias too
    assert shared.device.type == "cpu" and torch.equal(shared, kept)  # copied, never moved to meta in place
    assert torch.equal(model.aggregator.frame_blocks[0].attn.qkv.weight, kept)
    out = outputs(model, images)
    assert stub_te.outside == 0 and stub_te.inside == len(names)  # every TE GEMM ran under fp8_autocast
    assert stub_te.depth == 0 and len(stub_te.recipes) == 1  # entered once per aggregator forward, left again
    assert stub_te.recipes[0] == stub_te.Float8CurrentScaling(fp8_format=stub_te.Format.E4M3)  # current scaling
    for k in KEYS:  # the stub computes exactly; padding rows must not leak into the outputs
        assert torch.allclose(out[k], ref[k], rtol=1e-5, atol=1e-5), k
    remove_fp8(model)
    assert all(type(model.get_submodule(n)) is nn.Linear for n in names)
    assert not model.aggregator._forward_pre_hooks and not model.aggregator._forward_hooks
    assert all(torch.equal(a, b) for a, b in zip(outputs(model, images).values(), ref.values()))
    assert not any(k.startswith("_litevggt_fp8") for m in model.modules() for k in m.__dict__)


def test_te_delayed_recipe_and_old_te_against_stubs(model, images, stub_te, monkeypatch):
    assert apply_fp8(model, "te", DELAYED) == "te"
    outputs(model, images)
    r = stub_te.recipes[-1]
    assert type(r) is stub_te.DelayedScaling
    assert (r.fp8_format, r.amax_history_len, r.amax_compute_algo, r.margin) == (stub_te.Format.E4M3, 80, "max", 0)
    remove_fp8(model)
    old = _install_stub(monkeypatch, _StubTE(current=False))  # TE 1.x: no Float8CurrentScaling
    keys = list(model.state_dict())
    with pytest.raises(ImportError, match=r"Float8CurrentScaling.*pass recipe=FP8Recipe\(scaling='delayed'\)"):
        apply_fp8(model, "te")
    assert fp8_backend(model) == "off" and list(model.state_dict()) == keys  # untouched
    assert type(model.aggregator.frame_blocks[0].attn.qkv) is nn.Linear
    assert apply_fp8(model, "te", DELAYED) == "te"  # delayed scaling still works there
    outputs(model, images)
    assert type(old.recipes[-1]) is old.DelayedScaling
    remove_fp8(model)
    te_backend._classes.cache_clear()


def test_te_layernorm_mlp_fusion_against_a_stub(model, images, stub_te, caplog):
    with caplog.at_level(logging.WARNING, logger="litevggt.quant"):
        apply_fp8(model, "te", fuse_layernorm_mlp=True)  # exact-erf GELU: not fused, te.Linear instead
    assert "not fused" in caplog.text and isinstance(model.aggregator.frame_blocks[0].mlp.fc1, stub_te.Linear)
    remove_fp8(model)
    for n, m in model.aggregator.named_modules():
        if isinstance(m, nn.GELU):
            m.approximate = "tanh"  # as when loading the official TE checkpoint
    ref = outputs(model, images)
    apply_fp8(model, "te", fuse_layernorm_mlp=True)
    blk = model.aggregator.global_blocks[0]
    assert isinstance(blk.mlp, stub_te.LayerNormMLP) and isinstance(blk.norm2, nn.Identity)
    assert any(k.endswith("global_blocks.0.mlp.fc1_weight") for k in model.state_dict())
    out = outputs(model, images)
    for k in KEYS:
        assert torch.allclose(out[k], ref[k], rtol=1e-5, atol=1e-5), k
    remove_fp8(model)
    assert type(blk.norm2) is nn.LayerNorm and type(blk.mlp.fc1) is nn.Linear
    assert all(torch.equal(a, b) for a, b in zip(outputs(model, images).values(), ref.values()))


@pytest.mark.device  # Transformer Engine on CUDA against the emulation, layer by layer
@pytest.mark.skipif(not CUDA_FP8, reason=NO_CUDA_FP8)
def test_te_backend_on_gpu(model, images):
    optional_import("transformer_engine", "pip install 'litevggt[fp8]'")
    te_backend._classes.cache_clear()
    model = model.cuda()
    images = images.cuda()
    ref = outputs(model, images)
    weights = {n: p.detach().clone() for n, p in model.named_parameters()}
    assert apply_fp8(model, "te") == "te"
    # current scaling: calibrated from the first call on; every layer against emulate, see LAYER_TOL
    rels = layerwise_vs_emulate(model, images)
    assert len(rels) == len(target_layers(model)) and max(rels.values()) <= LAYER_TOL, rels
    out = outputs(model, images)
    for k in KEYS:  # smoke only: model outputs cannot be compared tightly (see LAYER_TOL)
        assert torch.isfinite(out[k]).all() and 0 < rel(out[k], ref[k]) <= MODEL_BOUND, k
    remove_fp8(model)
    assert all(torch.equal(p, weights[n]) for n, p in model.named_parameters())  # values copied back exactly
    back = outputs(model, images)
    for k in KEYS:
        assert torch.allclose(back[k], ref[k], rtol=1e-6, atol=1e-6), k


def test_from_vggt_and_from_pretrained_take_fp8(tiny_config, tiny_state_dict):
    import litevggt
    from litevggt.quant import fp8_backend
    base = litevggt.VGGT.from_pretrained(tiny_state_dict, config=tiny_config, fp8="emulate")
    assert fp8_backend(base) == "emulate"
    plain = litevggt.VGGT.from_pretrained(tiny_state_dict, config=tiny_config)  # CPU default: off
    assert fp8_backend(plain) in (None, "off")
    lite = litevggt.LiteVGGT.from_vggt(tiny_state_dict, config=tiny_config, fp8="emulate")
    assert fp8_backend(lite) == "emulate"
    with pytest.raises(ValueError, match="fp8"):
        litevggt.LiteVGGT.from_vggt(tiny_state_dict, config=tiny_config, fp8="fp4")

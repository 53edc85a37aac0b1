"""FP8 (litevggt.quant): the recipe and delayed scaling, the emulated E4M3 Linear and its error bound,
the scope (aggregator only), the switch and its errors, the torch._scaled_mm path, and the
Transformer-Engine wiring (against a stub here; against TE itself where it is installed on a GPU).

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
    EmulatedFP8Linear, FP8Recipe, ScaledMMFP8Linear, ScalingState, apply_fp8, available_backends, cast_to_fp8,
    fake_quantize, fp8_backend, remove_fp8, resolve_backend, target_layers,
)
from litevggt.quant import te as te_backend

KEYS = ("depth", "depth_conf", "world_points", "world_points_conf", "pose_enc")
U = 2.0 ** -4
LINEAR_BOUND = 2 * U + U * U
MODEL_BOUND = 0.25
CUDA_FP8 = torch.cuda.is_available() and torch.cuda.get_device_capability() >= (8, 9)
NO_CUDA_FP8 = "needs a CUDA GPU with compute capability >= 8.9 (FP8 tensor cores)"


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


# ------------------------------------------------------------------------------------ recipe
def test_recipe_defaults_and_validation():
    r = FP8Recipe()
    assert (r.format, r.margin, r.amax_history_len, r.amax_compute_algo) == ("E4M3", 0, 80, "max")
    assert r.fp8_max == 448.0 and r.dtype == torch.float8_e4m3fn and r.unit_roundoff == U
    with pytest.raises(dataclasses.FrozenInstanceError):
        r.margin = 1  # type: ignore[misc]
    for bad, match in [(dict(format="E5M2"), "format"), (dict(margin=-1), "margin"),
                       (dict(amax_history_len=0), "amax_history_len"), (dict(amax_compute_algo="mean"), "amax_compute_algo")]:
        with pytest.raises(ValueError, match=match):
            FP8Recipe(**bad)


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
    s = ScalingState(FP8Recipe(amax_compute_algo="most_recent", margin=2))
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
    r = ScalingState(FP8Recipe(amax_compute_algo="most_recent"))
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
    s_x, s_w = 448 / x.abs().max(), 448 / W.abs().max()  # first call: scales from the tensors' own amax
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


def test_linear_shares_parameters_and_keeps_keys():
    lin = nn.Linear(16, 32)
    q = EmulatedFP8Linear(lin)
    assert q.weight is lin.weight and q.bias is lin.bias
    assert list(q.state_dict()) == ["weight", "bias"]
    assert sum(p.numel() for p in q.parameters()) == sum(p.numel() for p in lin.parameters())
    assert q.restore() is lin


def test_repeated_forwards_update_the_amax_history():
    g = torch.Generator().manual_seed(1)
    q = EmulatedFP8Linear(_linear(g, 16, 32))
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
    assert isinstance(qkv, EmulatedFP8Linear) and qkv.input_scaling.steps == 1
    assert model.aggregator.last_merge_stats is not None and model.aggregator.last_merge_stats.plan_layers == [0]
    for k in KEYS:
        assert torch.isfinite(out[k]).all() and 0 < rel(out[k], merged_ref[k]) <= MODEL_BOUND
    remove_fp8(model)
    litevggt.unpatch(model)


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
def test_scaled_mm_linear_matches_emulation_on_cpu():
    # apply_fp8(fp8="torch") insists on CUDA >= 8.9; the module itself runs wherever _scaled_mm does
    g = torch.Generator().manual_seed(4)
    lin = _linear(g, 64, 256)
    x = torch.randn(2, 7, 64, generator=g)
    emu, mm = EmulatedFP8Linear(copy.deepcopy(lin)), ScaledMMFP8Linear(copy.deepcopy(lin))
    with torch.no_grad():
        for scale in (1.0, 2.0):  # second call: delayed scaling from the history
            a, b = emu(x * scale), mm(x * scale)
            assert b.shape == (2, 7, 256) and b.dtype == torch.float32
            assert torch.allclose(a, b, rtol=1e-5, atol=1e-5), (a - b).abs().max()
    assert torch.equal(emu.input_scaling.amax_history, mm.input_scaling.amax_history)


@pytest.mark.skipif(not CUDA_FP8, reason=NO_CUDA_FP8)
def test_torch_backend_on_gpu(model, images):
    model = model.cuda()
    images = images.cuda()
    ref = outputs(model, images)
    emu = copy.deepcopy(model)
    assert apply_fp8(model, "torch") == "torch" and apply_fp8(emu, "emulate") == "emulate"
    assert resolve_backend("auto", "cuda") in ("te", "torch")
    out, out_emu = outputs(model, images), outputs(emu, images)
    for k in KEYS:
        assert 0 < rel(out[k], ref[k]) <= MODEL_BOUND
        assert rel(out[k], out_emu[k]) <= 1e-2  # same rounding; only the accumulation order differs
    with torch.autocast("cuda", dtype=torch.bfloat16):
        tokens, _ = model.aggregator(images)
    assert all(t is None or torch.isfinite(t).all() for t in tokens)


# ------------------------------------------------------------------------------------ Transformer Engine
class _StubTE:
    """Just enough of Transformer Engine's documented API (te.Linear, te.LayerNormMLP, fp8_autocast,
    DelayedScaling, Format) to run our wiring on CPU. It checks our code, not TE."""

    def __init__(self) -> None:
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

        recipe = module("transformer_engine.common.recipe", Format=Format, DelayedScaling=DelayedScaling)
        common = module("transformer_engine.common", recipe=recipe)
        pytorch = module("transformer_engine.pytorch", Linear=Linear, LayerNormMLP=LayerNormMLP,
                         fp8_autocast=fp8_autocast)
        root = module("transformer_engine", pytorch=pytorch, common=common)
        self.modules = {m.__name__: m for m in (root, pytorch, common, recipe)}
        self.Linear, self.LayerNormMLP, self.Format = Linear, LayerNormMLP, Format


@pytest.fixture()
def stub_te(monkeypatch):
    stub = _StubTE()
    for name, mod in stub.modules.items():
        monkeypatch.setitem(sys.modules, name, mod)
    monkeypatch.setattr(te_backend, "device_reason", lambda device: None)  # pretend the CPU is an FP8 GPU
    te_backend._classes.cache_clear()
    yield stub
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
    r = stub_te.recipes[0]
    assert (r.fp8_format, r.amax_history_len, r.amax_compute_algo, r.margin) == (stub_te.Format.E4M3, 80, "max", 0)
    for k in KEYS:  # the stub computes exactly; padding rows must not leak into the outputs
        assert torch.allclose(out[k], ref[k], rtol=1e-5, atol=1e-5), k
    remove_fp8(model)
    assert all(type(model.get_submodule(n)) is nn.Linear for n in names)
    assert not model.aggregator._forward_pre_hooks and not model.aggregator._forward_hooks
    assert all(torch.equal(a, b) for a, b in zip(outputs(model, images).values(), ref.values()))
    assert not any(k.startswith("_litevggt_fp8") for m in model.modules() for k in m.__dict__)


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


@pytest.mark.skipif(not CUDA_FP8, reason=NO_CUDA_FP8)
def test_te_backend_on_gpu(model, images):
    pytest.importorskip("transformer_engine", reason="Transformer Engine is not installed (pip install 'litevggt[fp8]')")
    te_backend._classes.cache_clear()
    model = model.cuda()
    images = images.cuda()
    ref = outputs(model, images)
    weights = {n: p.detach().clone() for n, p in model.named_parameters()}
    assert apply_fp8(model, "te") == "te"
    outputs(model, images)  # TE's first forward quantizes with scale 1 (empty history); the second is calibrated
    out = outputs(model, images)
    for k in KEYS:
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

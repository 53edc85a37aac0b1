"""Parity with the upstream code: every stored output of every case, float32, on every device.

Tolerance on the CPU: rtol = atol = 5e-5. The vectors' README recommends 1e-5 (15x the 1-vs-4-thread noise
it saw), but the CPU kernels' summation orders depend on the processor and the thread count: across the
kernel and thread variations of README's "Numerical portability" (AMD EPYC, AVX2), the worst deviation is
1.7x the 1e-5 tolerance on vis (the track head's sigmoid output: 1.2x with one thread alone, 1.7x with one
thread and the generic x86 kernels of MKL / oneDNN / ATen) and at most 0.74x on every other output. 5e-5
leaves 3x over the worst, is 20x tighter than the GPU tolerance below, and is still below float32's own
error on vis (1.3e-4 from the exact result). The aggregator tokens and camera outputs were bit-identical
on some machines; that is not asserted.

On CUDA / MPS (float32, TF32 off, see conftest.strict_fp32): rtol = atol = 1e-3. The vectors were made
on a CPU; GPU kernels sum in other orders (blocked GEMMs, split reductions, fused attention), so the
two agree to float32's own error, not to the CPU's summation order. That error, measured as the
distance of a float64 forward from the vectors (tests/data, all cases): at most 1.3e-4 (vis, a
sigmoid output), 4.7e-5 on track (pixels, |x| <= 62), <= 2.8e-5 elsewhere. Two float32 forwards in
different orders are each within that of the exact result, so within 2.6e-4 of each other; 1e-3 leaves
4x on top, and is still 10x below what bf16 moves (below) and far below any wrong computation.

bf16 autocast (its own test): relative L2 error per output <= 0.05 (vis, conf: 0.15). Measured with CPU
autocast on all cases: <= 6.6e-3 on every output but vis (3.2e-2, the track head's visibility after
iterative refinement); bf16's unit roundoff is 2**-8 = 3.9e-3, about the size of most of these.
"""

import copy

import pytest
import torch

from conftest import CASES, load_case, to_device

TOL = dict(rtol=5e-5, atol=5e-5)  # float32 on the CPU, any kernels and thread count: see the module docstring
DEVICE_TOL = dict(rtol=1e-3, atol=1e-3)  # float32 on CUDA / MPS, TF32 off: see the module docstring
BF16_REL = {"vis": 0.15, "conf": 0.15}  # relative L2 under bf16 autocast; 0.05 for the other outputs
BF16_REL_DEFAULT = 0.05

_ON_DEVICE: dict = {}


def _model_on(tiny_model, device):
    """The tiny model on ``device`` (a copy per device; the CPU one is the session's model itself)."""
    if device.type == "cpu":
        return tiny_model
    if device.type not in _ON_DEVICE:
        _ON_DEVICE[device.type] = copy.deepcopy(tiny_model).to(device)
    return _ON_DEVICE[device.type]


def _tol(device):
    return TOL if device.type == "cpu" else DEVICE_TOL


def _outputs_by_key(out, expected):
    for key in expected:
        if key.startswith("pose_enc_list."):
            yield key, out["pose_enc_list"][int(key.split(".")[1])]
        else:
            yield key, out[key]


@pytest.mark.parametrize("case", CASES)
def test_full_model_reproduces_upstream(tiny_model, case, device):
    model = _model_on(tiny_model, device)
    inputs, _, expected = load_case(case)
    inputs = to_device(inputs, device)
    with torch.no_grad():
        out = model(inputs["images"], inputs.get("query_points"))
    keys = {k.split(".")[0] for k in expected}
    assert set(out) == keys, f"output keys {sorted(out)} != upstream {sorted(keys)}"
    for key, got in _outputs_by_key(out, expected):
        ref = expected[key]
        assert got.shape == ref.shape, key
        assert got.device.type == device.type, key
        torch.testing.assert_close(got.cpu(), ref, **_tol(device), msg=lambda m: f"{case}:{key}: {m}")
    assert out["pose_enc"] is out["pose_enc_list"][-1]


@pytest.mark.parametrize("case", CASES)
def test_aggregator_tokens_reproduce_upstream(tiny_model, case, device):
    model = _model_on(tiny_model, device)
    inputs, agg, _ = load_case(case)
    with torch.no_grad():
        tokens, psi = model.aggregator(inputs["images"].to(device))
    assert psi == 5
    kept = model.config.kept_layers
    for i in range(model.config.depth):
        if i in kept:
            torch.testing.assert_close(tokens[i].cpu(), agg[f"aggregated_tokens.{i}"], **_tol(device))
        else:
            assert tokens[i] is None


@pytest.mark.parametrize("case", ["rect", "b2"])
def test_full_model_under_bf16_autocast_stays_close(tiny_model, case, device):
    """bf16 autocast on the device (what the CLI runs on CUDA): every output finite and within BF16_REL."""
    if device.type == "mps":
        pytest.skip(reason="bf16 autocast on MPS is not a path the library uses (the CLI runs float32 there)")
    model = _model_on(tiny_model, device)
    inputs, _, expected = load_case(case)
    inputs = to_device(inputs, device)
    with torch.no_grad(), torch.autocast(device.type, dtype=torch.bfloat16):
        out = model(inputs["images"], inputs.get("query_points"))
    worst = {}
    for key, got in _outputs_by_key(out, expected):
        got, ref = got.float().cpu(), expected[key]
        assert got.shape == ref.shape and torch.isfinite(got).all(), key
        worst[key] = float((got - ref).norm() / ref.norm().clamp_min(1e-12))
    for key, rel in worst.items():
        assert rel <= BF16_REL.get(key, BF16_REL_DEFAULT), (key, worst)


def test_unbatched_input_gets_batch_dim(tiny_model):
    inputs, _, expected = load_case("sq")
    with torch.no_grad():
        out = tiny_model(inputs["images"][0], inputs["query_points"][0])
    torch.testing.assert_close(out["depth"], expected["depth"], **TOL)
    torch.testing.assert_close(out["track"], expected["track"], **TOL)

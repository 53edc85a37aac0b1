"""Golden outputs of every merging method (issue 23): what a refactor of the engine must not change.

``tests/data/golden_methods.safetensors`` was written by ``scripts/record_golden.py`` before the engine
was moved (the tiny parity model, float32, one thread; methods and inputs are listed there). Here
every method is recomputed and compared, and the low-memory forward is held to the same outputs.

Tolerance. The comparison runs with one torch thread (the thread count changes float32 reduction
order: 2.7e-5 absolute on world points of magnitude 17 with two threads). With one thread the outputs
were identical here with AVX-512 and AVX2 kernels (``ONEDNN_MAX_CPU_ISA``, ``MKL_ENABLE_INSTRUCTIONS``)
and differed by 1.6e-6 of the tensor's largest magnitude with SSE4.2 kernels, so the bound is
4e-6 of ``max(1, max|ref|)``. Methods differ from each other by far more (asserted below), so the
bound cannot hide a change of method.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "tests" / "data" / "golden_methods.safetensors"
REL = 4e-6  # of max(1, max|ref|): see the module docstring


def _recorder():
    spec = importlib.util.spec_from_file_location("record_golden", ROOT / "scripts" / "record_golden.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("record_golden", mod)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def golden():
    return load_file(str(GOLDEN))


def _close(new: torch.Tensor, ref: torch.Tensor, what: str) -> None:
    assert new.shape == ref.shape, f"{what}: shape {tuple(new.shape)} != {tuple(ref.shape)}"
    err = (new - ref).abs().max().item()
    bound = REL * max(1.0, ref.abs().max().item())
    assert err <= bound, f"{what}: max |new - golden| = {err:.3g} > {bound:.3g}"


METHOD_NAMES = ["vanilla", "vggt_star", "ga_cache", "ga_default", "every_layer", "naive", "official", "random",
                "size_weighted", "paper"]


def test_the_golden_file_lists_every_method(golden):
    rg = _recorder()
    assert list(rg.methods()) == METHOD_NAMES
    stored = {k.split("/")[0] for k in golden if not k.startswith("input/")}
    assert stored == set(METHOD_NAMES)
    for case, images in rg.inputs().items():  # the script still makes these inputs (the tests use the stored ones:
        # the 5x5 average pooling of "six" is a float32 sum whose order the processor's SIMD kernel decides)
        torch.testing.assert_close(images, golden[f"input/{case}"], rtol=0, atol=1e-6, msg=case)


@pytest.mark.parametrize("name", METHOD_NAMES)
def test_every_method_reproduces_its_golden_outputs(name, golden, one_thread):
    rg = _recorder()
    model = rg.build(rg.methods()[name])
    for case in rg.inputs():
        images = golden[f"input/{case}"]
        for key, value in rg.outputs(model, images, keep_all=name == "vanilla").items():
            _close(value, golden[f"{name}/{case}/{key}"], f"{name}/{case}/{key}")


def test_the_methods_are_told_apart_by_far_more_than_the_tolerance(golden):
    """Every merging method's last layer differs from vanilla's (and GA's cached plan from every-layer
    plans) by orders of magnitude more than the bound: the golden test can see a change of method."""
    for case in ("rect", "b2", "six"):
        ref = golden[f"vanilla/{case}/last_layer"]
        bound = REL * max(1.0, ref.abs().max().item())
        assert torch.equal(golden[f"vggt_star/{case}/last_layer"], ref)  # lean layers change no value
        for name in METHOD_NAMES[2:]:
            gap = (golden[f"{name}/{case}/last_layer"] - ref).abs().max().item()
            assert gap > 100 * bound, f"{name}/{case}: only {gap:.3g} from vanilla"
        gap = (golden[f"ga_cache/{case}/last_layer"] - golden[f"every_layer/{case}/last_layer"]).abs().max().item()
        assert gap > 100 * bound, case


LOW_MEMORY = ["vggt_star", "ga_cache", "naive", "official", "size_weighted", "paper"]


@pytest.mark.parametrize("name", LOW_MEMORY)
def test_low_memory_forward_matches_the_golden_outputs(name, golden, one_thread):
    """Low-memory inference (frame chunks of 2, token chunks of 64) against the same golden outputs,
    within 1e-5 relative as the low-memory forward promises."""
    rg = _recorder()
    model = rg.build(rg.methods()[name])
    model.enable_low_memory(frame_chunk=2, token_chunk=64, query_chunk=64)
    for case in rg.inputs():
        with torch.inference_mode():
            pred = model(golden[f"input/{case}"])
        ref = golden[f"{name}/{case}/pose_enc"]
        err = (pred["pose_enc"].float() - ref).abs().max().item()
        assert err <= 1e-5 * max(1.0, ref.abs().max().item()), f"{name}/{case}: pose_enc off by {err:.3g}"
        ref = golden[f"{name}/{case}/depth"]
        err = (pred["depth"][:, :, ::3, ::3].float() - ref).abs().max().item()
        assert err <= 1e-5 * max(1.0, ref.abs().max().item()), f"{name}/{case}: depth off by {err:.3g}"

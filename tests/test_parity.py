"""Parity with the upstream code: every stored output of every case, float32 on CPU.

Tolerance: rtol = atol = 1e-5 (the vectors' README recommendation, 15x the thread-count noise);
the aggregator tokens and camera outputs are in fact bit-identical here.
"""

import pytest
import torch

from conftest import CASES, load_case

TOL = dict(rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("case", CASES)
def test_full_model_reproduces_upstream(tiny_model, case):
    inputs, _, expected = load_case(case)
    with torch.no_grad():
        out = tiny_model(inputs["images"], inputs.get("query_points"))
    keys = {k.split(".")[0] for k in expected}
    assert set(out) == keys, f"output keys {sorted(out)} != upstream {sorted(keys)}"
    for key, ref in expected.items():
        if key.startswith("pose_enc_list."):
            got = out["pose_enc_list"][int(key.split(".")[1])]
        else:
            got = out[key]
        assert got.shape == ref.shape, key
        torch.testing.assert_close(got, ref, **TOL, msg=lambda m: f"{case}:{key}: {m}")
    assert out["pose_enc"] is out["pose_enc_list"][-1]


@pytest.mark.parametrize("case", CASES)
def test_aggregator_tokens_reproduce_upstream(tiny_model, case):
    inputs, agg, _ = load_case(case)
    with torch.no_grad():
        tokens, psi = tiny_model.aggregator(inputs["images"])
    assert psi == 5
    kept = tiny_model.config.kept_layers
    for i in range(tiny_model.config.depth):
        if i in kept:
            torch.testing.assert_close(tokens[i], agg[f"aggregated_tokens.{i}"], **TOL)
        else:
            assert tokens[i] is None


def test_unbatched_input_gets_batch_dim(tiny_model):
    inputs, _, expected = load_case("sq")
    with torch.no_grad():
        out = tiny_model(inputs["images"][0], inputs["query_points"][0])
    torch.testing.assert_close(out["depth"], expected["depth"], **TOL)
    torch.testing.assert_close(out["track"], expected["track"], **TOL)

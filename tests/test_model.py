import pytest
import torch

from litevggt import VGGT, VGGTConfig
from conftest import load_case


def test_tiny_forward_shapes_and_finite():
    torch.manual_seed(0)
    model = VGGT(VGGTConfig.tiny()).eval()
    images = torch.rand(2, 3, 3, 28, 42)
    q = torch.rand(2, 5, 2) * 20
    out = model(images, q)
    assert out["pose_enc"].shape == (2, 3, 9)
    assert len(out["pose_enc_list"]) == 4
    assert out["depth"].shape == (2, 3, 28, 42, 1) and out["depth_conf"].shape == (2, 3, 28, 42)
    assert out["world_points"].shape == (2, 3, 28, 42, 3)
    assert out["track"].shape == (2, 3, 5, 2) and out["vis"].shape == (2, 3, 5) and out["conf"].shape == (2, 3, 5)
    assert out["images"] is not None
    for k, v in out.items():
        if isinstance(v, torch.Tensor) and v.is_floating_point():
            assert torch.isfinite(v).all(), k
    assert (out["depth"] > 0).all() and (out["depth_conf"] > 1).all()


def test_the_caller_decides_the_grad_mode():
    model = VGGT(VGGTConfig.tiny(enable_track=False)).eval()
    x = torch.rand(1, 2, 3, 28, 28)
    with torch.inference_mode():
        inf = model(x)
    assert inf["depth"].is_inference()
    out = model(x)  # eval mode with autograd on: differentiable (e.g. for test-time optimisation)
    assert out["depth"].requires_grad and not out["depth"].is_inference()
    out["depth"].mean().backward()
    assert model.aggregator.camera_token.grad is not None
    torch.testing.assert_close(out["depth"].detach(), inf["depth"], rtol=0, atol=0)


def test_every_parameter_gets_a_gradient():
    torch.manual_seed(0)
    model = VGGT(VGGTConfig.tiny()).train()
    out = model(torch.rand(1, 3, 3, 28, 28), torch.rand(1, 4, 2) * 27)
    assert "images" not in out
    loss = sum(out[k].float().mean() for k in ("pose_enc", "depth", "depth_conf", "world_points",
                                                "world_points_conf", "track", "vis", "conf"))
    loss = loss + sum(p.mean() for p in out["pose_enc_list"])
    loss.backward()
    no_grad = [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None]
    assert no_grad == []


def test_lean_equals_keep_all_layers(tiny_config, tiny_state_dict):
    cfg = tiny_config.replace(intermediate_layer_idx=(0, 1, 1, 3))  # layer 2 now unused
    model = VGGT(cfg).eval()
    model.load_state_dict(tiny_state_dict)
    images = load_case("rect")[0]["images"]
    lean_tokens, _ = model.aggregator(images)
    all_tokens, _ = model.aggregator(images, keep_all_layers=True)
    assert lean_tokens[2] is None and all_tokens[2] is not None
    lean, full = model(images), model(images, keep_all_layers=True)
    for k in ("depth", "world_points", "pose_enc"):
        assert torch.equal(lean[k], full[k])


def test_disabled_heads_have_no_outputs():
    model = VGGT(VGGTConfig.tiny(enable_track=False, enable_point=False, enable_camera=False)).eval()
    out = model(torch.rand(1, 2, 3, 28, 28))
    assert set(out) == {"depth", "depth_conf", "images"}
    with pytest.raises(ValueError, match="track head is disabled"):
        model(torch.rand(1, 2, 3, 28, 28), torch.rand(1, 3, 2))


@pytest.mark.parametrize("images, err, msg", [
    (torch.rand(2, 3, 3, 30, 28), ValueError, "multiples of 14"),
    (torch.rand(1, 2, 4, 28, 28), ValueError, "3 RGB channels"),
    (torch.rand(28, 28), ValueError, r"got shape \(28, 28\)"),
    (torch.rand(1, 0, 3, 28, 28), ValueError, "empty"),
    (torch.full((1, 1, 3, 28, 28), float("nan")), ValueError, "NaN"),
    (torch.rand(1, 1, 3, 28, 28) * 255, ValueError, r"\[0, 1\]"),
    (torch.randint(0, 255, (1, 1, 3, 28, 28)), TypeError, "floating-point"),
    ([[1.0]], TypeError, "got list"),
])
def test_bad_images_rejected_clearly(images, err, msg):
    model = VGGT(VGGTConfig.tiny(enable_track=False))
    with pytest.raises(err, match=msg):
        model(images)


@pytest.mark.parametrize("q, msg", [
    (torch.rand(1, 3, 3), r"\[B,N,2\]"),
    (torch.rand(2, 3, 2), "batch 2"),
    (torch.full((1, 3, 2), float("inf")), "NaN or inf"),
])
def test_bad_query_points_rejected(q, msg):
    model = VGGT(VGGTConfig.tiny()).eval()
    with pytest.raises(ValueError, match=msg):
        model(torch.rand(1, 2, 3, 28, 28), q)


def test_bf16_autocast_on_cpu_keeps_heads_float32():
    model = VGGT(VGGTConfig.tiny(enable_track=False)).eval()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(torch.rand(1, 2, 3, 28, 28))
    assert out["depth"].dtype == torch.float32
    assert out["pose_enc"].dtype == torch.float32

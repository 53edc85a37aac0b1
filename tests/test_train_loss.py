"""Upstream parity of the training loss and the ground-truth normalisation (tests/data/loss_vectors).

The vectors (copied from shared/vggt/loss_vectors; see their README) were computed by upstream VGGT's
``MultitaskLoss`` on the batch as stored (``extrinsics``, ``depths``, ``world_points`` un-normalised) and by
upstream's ``normalize_camera_extrinsics_and_points_batch`` for the ``norm_*`` tensors. Tolerance: scalars
and normalised tensors rtol = atol = 1e-5; gradients within 1e-5 of their largest magnitude.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from litevggt.train import (
    CameraLossConfig,
    DenseLossConfig,
    MultitaskLoss,
    normalize_camera_extrinsics_and_points_batch,
)
from litevggt.train.loss import gradient_loss, normal_loss

VECTORS = Path(__file__).parent / "data" / "loss_vectors"
CASES = json.loads((VECTORS / "cases.json").read_text())["cases"]
TOL = 1e-5
PRED_KEYS = ("depth", "depth_conf", "world_points", "world_points_conf")
BATCH_KEYS = ("images", "extrinsics", "intrinsics", "depths", "cam_points", "world_points", "point_masks")
GRADS = {  # vector key -> prediction it is the gradient of
    "grad_pose_enc_last": "pose_enc_last",
    "grad_depth": "depth",
    "grad_depth_conf": "depth_conf",
    "grad_world_points": "world_points",
}


def _load(name: str, dtype: torch.dtype = torch.float32):
    t = load_file(str(VECTORS / f"{name}.safetensors"))
    cast = {k: (v.to(dtype) if v.is_floating_point() else v) for k, v in t.items()}
    return t, cast


def _inputs(t: dict, requires_grad: bool = True):
    enc = [t[f"pred_pose_enc_{i}"].clone().requires_grad_(requires_grad) for i in range(4)]
    preds = {k: t[f"pred_{k}"].clone().requires_grad_(requires_grad) for k in PRED_KEYS}
    preds["pose_enc_list"] = enc
    batch = {k: t[k] for k in BATCH_KEYS}
    return preds, batch


def _run(name: str, dtype: torch.dtype = torch.float32):
    ref, t = _load(name, dtype)
    preds, batch = _inputs(t)
    out = MultitaskLoss(**CASES[name]["config"])(preds, batch)
    out["objective"].backward()
    grads = {
        "pose_enc_last": preds["pose_enc_list"][-1].grad,
        **{k: preds[k].grad for k in ("depth", "depth_conf", "world_points")},
    }
    return ref, out, grads


@pytest.mark.parametrize("name", sorted(CASES))
def test_scalars_match_upstream(name):
    _, out, _ = _run(name)
    expected = CASES[name]["losses"]
    point_on = CASES[name]["config"]["point"] is not None
    assert set(out) == set(expected)
    assert any(k.endswith("_point") for k in out) == point_on
    for key, value in expected.items():
        got = out[key].detach()
        assert got.ndim == 0 and torch.isfinite(got), key
        torch.testing.assert_close(got, torch.tensor(value), rtol=TOL, atol=TOL, msg=lambda m: f"{name} {key}: {m}")


@pytest.mark.parametrize("name", sorted(CASES))
def test_gradients_match_upstream(name):
    ref, _, grads = _run(name)
    present = [k for k in GRADS if k in ref]
    assert {"grad_pose_enc_last", "grad_depth", "grad_depth_conf"} <= set(present)
    for key in present:
        expected = ref[key]
        got = grads[GRADS[key]]
        got = torch.zeros_like(expected) if got is None else got
        scale = float(expected.abs().max())
        err = float((got - expected).abs().max())
        assert err <= TOL * max(scale, 1e-12) or (scale == 0 and err == 0), f"{name} {key}: {err} vs max {scale}"


@pytest.mark.parametrize("name", sorted(CASES))
def test_normalisation_matches_upstream(name):
    t = load_file(str(VECTORS / f"{name}.safetensors"))
    outs = normalize_camera_extrinsics_and_points_batch(
        t["extrinsics"], t["cam_points"], t["world_points"], t["depths"],
        scale_by_points=True, point_masks=t["point_masks"],
    )
    for key, got in zip(("extrinsics", "cam_points", "world_points", "depths"), outs):
        expected = t[f"norm_{key}"]
        assert got.shape == expected.shape and got.dtype == expected.dtype
        torch.testing.assert_close(got, expected, rtol=TOL, atol=TOL, msg=lambda m: f"{name} norm_{key}: {m}")


def test_normalisation_first_camera_identity_and_unscaled_mode():
    t = load_file(str(VECTORS / "default.safetensors"))
    E, cam, world, depths = normalize_camera_extrinsics_and_points_batch(
        t["extrinsics"], t["cam_points"], t["world_points"], t["depths"], scale_by_points=False,
    )
    eye = torch.eye(3, 4).expand(E.shape[0], 3, 4)
    torch.testing.assert_close(E[:, 0], eye, atol=1e-6, rtol=0)
    assert cam is t["cam_points"] and depths is t["depths"]  # unchanged without scaling, as upstream
    # Each frame's camera points equal its world points seen from that frame, in the new frame too.
    R, tr = E[:, :, :, :3], E[:, :, :, 3]
    seen = torch.einsum("bsij,bshwj->bshwi", R, world) + tr[:, :, None, None]
    mask = t["point_masks"]
    torch.testing.assert_close(seen[mask], cam[mask], atol=1e-4, rtol=1e-4)


def test_nearly_empty_is_finite_zero_and_differentiable():
    _, t = _load("nearly_empty")
    assert int(t["point_masks"].sum()) < 100
    preds, batch = _inputs(t)
    out = MultitaskLoss(**CASES["nearly_empty"]["config"])(preds, batch)
    for key, value in out.items():
        assert torch.isfinite(value) and float(value.detach()) == 0.0, key
    assert out["objective"].requires_grad
    out["objective"].backward()
    for p in (*preds["pose_enc_list"], preds["depth"]):
        assert p.grad is not None and torch.isfinite(p.grad).all() and not p.grad.any()


def test_float64_agrees_with_float32_vectors():
    """The loss follows the input dtype; float64 lands within float32 rounding of upstream's values."""
    _, out, grads = _run("with_point", torch.float64)
    assert out["objective"].dtype == torch.float64 and grads["depth"].dtype == torch.float64
    for key, value in CASES["with_point"]["losses"].items():
        assert abs(float(out[key].detach()) - value) <= 1e-4 * max(1.0, abs(value)), key


def _tiny(seed: int, channels: int):
    g = torch.Generator().manual_seed(seed)
    N, H, W = 2, 5, 6
    pred = torch.randn(N, H, W, channels, generator=g, dtype=torch.float64)
    target = torch.randn(N, H, W, channels, generator=g, dtype=torch.float64)
    mask = torch.rand(N, H, W, generator=g) > 0.2
    conf = 1 + torch.rand(N, H, W, generator=g, dtype=torch.float64)
    return pred.requires_grad_(), target, mask, conf.requires_grad_()


@pytest.mark.parametrize("fn,channels", [(gradient_loss, 1), (gradient_loss, 3), (normal_loss, 3)])
def test_gradient_losses_gradcheck(fn, channels):
    pred, target, mask, conf = _tiny(channels, channels)
    assert torch.autograd.gradcheck(lambda p, c: fn(p, target, mask, conf=c), (pred, conf))
    assert torch.autograd.gradcheck(lambda p: fn(p, target, mask), (pred,))


@pytest.mark.parametrize("term,config", [
    ("camera", {"weight": 5.0, "loss_typ": "l1"}),
    ("depth", {"weight": 1.0, "gradient_loss": "grad"}),
    ("point", {"weight": 1.0, "validrange": 0.98}),
])
def test_unknown_config_key_is_refused(term, config):
    with pytest.raises(ValueError, match=repr(next(k for k in config if k != "weight"))):
        MultitaskLoss(**{term: config})


@pytest.mark.parametrize("kwargs,match", [
    ({"camera": {"loss_type": "l1"}}, "weight"),
    ({"camera": {"weight": 1.0, "loss_type": "huber"}}, "loss_type"),
    ({"depth": {"weight": 1.0, "gradient_loss_fn": "normal"}}, "gradient_loss_fn"),
    ({"point": {"weight": 1.0, "gradient_loss_fn": "grad+normal"}}, "gradient_loss_fn"),
    ({"depth": {"weight": 1.0, "valid_range": 1.5}}, "valid_range"),
    ({"depth": {"weight": float("nan")}}, "weight"),
    ({}, "at least one"),
    ({"depth": {"weight": 1.0}, "track": {"weight": 1.0}}, "track"),
])
def test_invalid_config_is_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        MultitaskLoss(**kwargs)


def test_dataclass_configs_equal_dicts():
    _, t = _load("l2_conf_grad")
    cfg = CASES["l2_conf_grad"]["config"]
    a = MultitaskLoss(**cfg)
    b = MultitaskLoss(camera=CameraLossConfig(**cfg["camera"]), depth=DenseLossConfig(**cfg["depth"]),
                      point=DenseLossConfig(**cfg["point"]))
    preds, batch = _inputs(t, requires_grad=False)
    assert a(preds, batch)["objective"] == b(preds, batch)["objective"]


def test_switched_off_term_ignores_its_predictions():
    _, t = _load("default")
    preds, batch = _inputs(t, requires_grad=False)
    del preds["world_points"], preds["world_points_conf"]
    del batch["world_points"]
    out = MultitaskLoss(depth={"weight": 1.0})(preds, batch)
    assert set(out) == {"loss_conf_depth", "loss_reg_depth", "loss_grad_depth", "objective"}


@pytest.mark.parametrize("where,key,shape_text", [
    ("predictions", "pose_enc_list", "[B, S, 9]"),
    ("predictions", "depth", "[B, S, H, W, 1]"),
    ("predictions", "depth_conf", "[B, S, H, W]"),
    ("predictions", "world_points", "[B, S, H, W, 3]"),
    ("predictions", "world_points_conf", "[B, S, H, W]"),
    ("batch", "images", "[B, S, 3, H_img, W_img]"),
    ("batch", "extrinsics", "[B, S, 3, 4]"),
    ("batch", "intrinsics", "[B, S, 3, 3]"),
    ("batch", "depths", "[B, S, H, W]"),
    ("batch", "world_points", "[B, S, H, W, 3]"),
    ("batch", "point_masks", "[B, S, H, W]"),
])
def test_missing_or_misshapen_input_names_key_and_shape(where, key, shape_text):
    _, t = _load("with_point")
    loss = MultitaskLoss(**CASES["with_point"]["config"])
    for mode in ("missing", "shape"):
        preds, batch = _inputs(t, requires_grad=False)
        target = preds if where == "predictions" else batch
        if mode == "missing":
            del target[key]
        elif key == "pose_enc_list":
            target[key] = [x[:, :, :7] for x in target[key]]
        elif key == "point_masks":  # the reference for B, S, H, W: drop a dimension
            target[key] = target[key][0]
        else:
            target[key] = target[key][:1]
        with pytest.raises(ValueError, match=key) as info:
            loss(preds, batch)
        assert shape_text in str(info.value), str(info.value)


def test_point_masks_must_be_bool():
    _, t = _load("default")
    preds, batch = _inputs(t, requires_grad=False)
    batch["point_masks"] = batch["point_masks"].float()
    with pytest.raises(TypeError, match="point_masks"):
        MultitaskLoss(**CASES["default"]["config"])(preds, batch)


def test_non_finite_ground_truth_is_zeroed_not_propagated():
    _, t = _load("with_point")
    preds, batch = _inputs(t)
    batch["depths"] = batch["depths"].clone()
    batch["depths"][0, 0, :2] = float("nan")
    batch["world_points"] = batch["world_points"].clone()
    batch["world_points"][1, 1, 3] = float("inf")
    out = MultitaskLoss(**CASES["with_point"]["config"])(preds, batch)
    assert all(torch.isfinite(v) for v in out.values())
    out["objective"].backward()
    assert torch.isfinite(preds["depth"].grad).all() and torch.isfinite(preds["world_points"].grad).all()

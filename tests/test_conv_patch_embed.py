"""Upstream's ``patch_embed="conv"`` aggregator option: a plain Conv2d patch embed."""

import copy
import json
from pathlib import Path

import pytest
import torch

from litevggt import VGGT, VGGTConfig
from litevggt.layers import ConvPatchEmbed

RAW = json.loads((Path(__file__).parent / "data" / "tiny_config.json").read_text())


def conv_upstream_config() -> dict:
    """The parity vectors' tiny config with the aggregator switched to ``patch_embed="conv"``."""
    raw = copy.deepcopy(RAW)
    raw["modules"]["aggregator"]["args"]["patch_embed"] = "conv"
    del raw["modules"]["patch_embed_dinov2"]
    return raw


def test_from_upstream_builds_conv_model_with_upstream_keys():
    cfg = VGGTConfig.from_upstream(conv_upstream_config())
    assert cfg.patch_embed == "conv"
    assert cfg == VGGTConfig.tiny(patch_embed="conv", dino=cfg.dino)  # only the patch embed differs
    with torch.device("meta"):
        model = VGGT(cfg)
    sd = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    pe = {k: v for k, v in sd.items() if k.startswith("aggregator.patch_embed.")}
    p, C = cfg.patch_size, cfg.embed_dim
    assert pe == {"aggregator.patch_embed.proj.weight": (C, 3, p, p), "aggregator.patch_embed.proj.bias": (C,)}
    assert not any(k.startswith("aggregator.patch_embed.blocks") for k in sd)
    # everything outside the patch embed is the DINOv2 model's, key for key and shape for shape
    with torch.device("meta"):
        dino_sd = VGGT(VGGTConfig.tiny()).state_dict()
    rest = {k: tuple(v.shape) for k, v in dino_sd.items() if not k.startswith("aggregator.patch_embed.")}
    assert {k: v for k, v in sd.items() if not k.startswith("aggregator.patch_embed.")} == rest


def test_conv_model_forward_on_tiny_config():
    torch.manual_seed(0)
    model = VGGT(VGGTConfig.tiny(patch_embed="conv")).eval()
    images = torch.rand(1, 2, 3, 28, 42)
    with torch.no_grad():
        out = model(images)
    assert out["depth"].shape == (1, 2, 28, 42, 1) and out["pose_enc"].shape == (1, 2, 9)
    assert all(torch.isfinite(v).all() for v in out.values() if isinstance(v, torch.Tensor))


def test_conv_embed_is_a_conv_of_the_normalised_images():
    """Aggregator.embed's contract: the ImageNet normalisation, then the patch embed, [B*S, h*w, C]."""
    torch.manual_seed(0)
    agg = VGGT(VGGTConfig.tiny(patch_embed="conv")).aggregator.eval()
    assert isinstance(agg.patch_embed, ConvPatchEmbed)
    images = torch.rand(2, 3, 3, 28, 42)
    tokens, pos, grid = agg.embed(images)
    assert grid == (2, 3) and tokens.shape == (6, 5 + 6, 64) and pos.shape == (6, 11, 2)
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    x = (images.reshape(6, 3, 28, 42) - mean) / std
    expected = torch.nn.functional.conv2d(x, agg.patch_embed.proj.weight, agg.patch_embed.proj.bias, stride=14)
    expected = expected.permute(0, 2, 3, 1).reshape(6, 6, 64)  # row-major patch grid
    torch.testing.assert_close(tokens[:, 5:], expected, rtol=1e-6, atol=1e-6)


def test_conv_patch_embed_equals_the_dino_inner_patch_projection():
    """Same layer as the DINOv2 encoder's own ``patch_embed`` (upstream's PatchEmbed with no norm)."""
    torch.manual_seed(0)
    dino = VGGT(VGGTConfig.tiny()).aggregator.patch_embed.patch_embed
    conv = ConvPatchEmbed(14, 64)
    conv.load_state_dict(dino.state_dict(), strict=True)
    x = torch.randn(3, 3, 28, 56)
    torch.testing.assert_close(conv(x), dino(x), rtol=0, atol=0)
    with pytest.raises(ValueError, match="multiples of 14"):
        conv(torch.randn(1, 3, 28, 30))


def test_conv_model_loads_a_conv_state_dict_strictly_and_every_parameter_learns():
    torch.manual_seed(0)
    cfg = VGGTConfig.tiny(patch_embed="conv", enable_track=False)
    sd = VGGT(cfg).state_dict()
    model = VGGT.from_pretrained(sd, config=cfg).train()
    out = model(torch.rand(1, 2, 3, 28, 28))
    (out["depth"].mean() + out["world_points"].mean() + out["pose_enc"].mean()).backward()
    assert [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None] == []
    with pytest.raises(Exception, match="patch_embed"):  # a DINOv2 checkpoint does not fit
        VGGT.from_pretrained(VGGT(VGGTConfig.tiny(enable_track=False)).state_dict(), config=cfg)


@pytest.mark.parametrize("name", ["conv", "conv_patch"])
def test_from_upstream_accepts_conv_names_as_upstream_does(name):
    raw = conv_upstream_config()
    raw["modules"]["aggregator"]["args"]["patch_embed"] = name
    assert VGGTConfig.from_upstream(raw).patch_embed == "conv"


@pytest.mark.parametrize("name", ["dinov3_vitl16", "linear", "", "DINOV2_VITL14_REG"])
def test_from_upstream_refuses_unknown_patch_embed(name):
    raw = copy.deepcopy(RAW)
    raw["modules"]["aggregator"]["args"]["patch_embed"] = name
    with pytest.raises(ValueError, match=r"unknown aggregator patch_embed .*expected 'conv' or one of"):
        VGGTConfig.from_upstream(raw)


def test_from_upstream_refuses_conv_with_a_dino_module_and_non_string_kinds():
    raw = copy.deepcopy(RAW)
    raw["modules"]["aggregator"]["args"]["patch_embed"] = "conv"
    with pytest.raises(ValueError, match="patch_embed_dinov2"):
        VGGTConfig.from_upstream(raw)
    raw["modules"]["aggregator"]["args"]["patch_embed"] = 3
    with pytest.raises(ValueError, match="must be a string"):
        VGGTConfig.from_upstream(raw)


def test_from_upstream_dino_variant_without_its_arguments_is_refused():
    raw = copy.deepcopy(RAW)
    raw["modules"]["aggregator"]["args"]["patch_embed"] = "dinov2_vitb14_reg"
    assert VGGTConfig.from_upstream(raw).patch_embed == "dinov2"  # with its patch_embed_dinov2 module
    del raw["modules"]["patch_embed_dinov2"]
    with pytest.raises(ValueError, match="needs a 'patch_embed_dinov2' module"):
        VGGTConfig.from_upstream(raw)

import json
from pathlib import Path

import pytest
import torch

from litevggt import VGGT, VGGTConfig

MANIFEST = Path(__file__).parent / "data" / "vggt1b_params.tsv"


def read_manifest() -> dict[str, tuple[int, ...]]:
    rows = MANIFEST.read_text().splitlines()[1:]
    out = {}
    for row in rows:
        name, shape, dtype = row.split("\t")
        assert dtype == "float32"
        out[name] = tuple(int(s) for s in shape.split("x"))
    return out


def test_default_state_dict_equals_manifest_on_meta():
    with torch.device("meta"):
        model = VGGT()
    sd = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    manifest = read_manifest()
    assert sorted(set(manifest) - set(sd)) == []
    assert sorted(set(sd) - set(manifest)) == []
    assert {k: v for k, v in sd.items() if manifest[k] != v} == {}
    assert list(sd) == list(manifest), "key order differs from the official checkpoint"
    assert sum(p.numel() for p in model.parameters()) == 1_256_537_516
    assert not model.aggregator.patch_embed.mask_token.requires_grad


def test_heads_can_be_disabled_and_keys_vanish():
    with torch.device("meta"):
        model = VGGT(VGGTConfig(enable_track=False, enable_point=False))
    keys = model.state_dict().keys()
    assert not any(k.startswith(("track_head.", "point_head.")) for k in keys)
    assert any(k.startswith("depth_head.") for k in keys)


def test_from_upstream_mirrors_tiny_config(tiny_config):
    assert tiny_config == VGGTConfig.tiny()
    raw = json.loads((Path(__file__).parent / "data" / "tiny_config.json").read_text())
    assert VGGTConfig.from_upstream(raw) == tiny_config  # dict form
    assert VGGTConfig.from_upstream(raw["modules"]) == tiny_config  # bare modules mapping


def test_from_upstream_rejects_inconsistent_taps():
    raw = json.loads((Path(__file__).parent / "data" / "tiny_config.json").read_text())
    raw["modules"]["point_head"]["args"]["intermediate_layer_idx"] = [0, 1, 2, 2]
    with pytest.raises(ValueError, match="different aggregator layers"):
        VGGTConfig.from_upstream(raw)


def test_from_upstream_missing_head_disables_it():
    raw = json.loads((Path(__file__).parent / "data" / "tiny_config.json").read_text())
    del raw["modules"]["track_head"]
    assert VGGTConfig.from_upstream(raw).enable_track is False


@pytest.mark.parametrize("kw, msg", [
    (dict(embed_dim=100, num_heads=16), "divisible"),
    (dict(intermediate_layer_idx=(4, 11, 17, 30)), "intermediate_layer_idx"),
    (dict(intermediate_layer_idx=(4, 11)), "4 layers"),
    (dict(aa_order=("frame", "frame")), "aa_order"),
    (dict(depth=0), "depth"),
    (dict(patch_embed="vit"), "patch_embed must be one of 'dinov2', 'conv'"),
])
def test_invalid_config_rejected(kw, msg):
    with pytest.raises(ValueError, match=msg):
        VGGTConfig(**kw)


def test_patch_embed_field():
    assert VGGTConfig().patch_embed == "dinov2" and VGGTConfig.tiny().patch_embed == "dinov2"
    assert VGGTConfig.from_upstream(json.loads((Path(__file__).parent / "data" / "tiny_config.json")
                                               .read_text())).patch_embed == "dinov2"
    # the conv embed has no DINOv2 encoder, so the (unused) dino config need not match embed_dim
    cfg = VGGTConfig(embed_dim=64, num_heads=2, patch_embed="conv")
    assert cfg.dino.embed_dim == 1024
    with pytest.raises(ValueError, match="DinoConfig.embed_dim"):
        VGGTConfig(embed_dim=64, num_heads=2)
    assert VGGTConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


def test_kept_layers_are_taps_plus_last():
    cfg = VGGTConfig()
    assert cfg.kept_layers == (4, 11, 17, 23)
    assert VGGTConfig(intermediate_layer_idx=(1, 2, 3, 4)).kept_layers == (1, 2, 3, 4, 23)
    assert VGGTConfig(keep_all_layers=True).kept_layers == tuple(range(24))


def test_config_dict_roundtrip():
    cfg = VGGTConfig.tiny(enable_track=False)
    assert VGGTConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    with pytest.raises(ValueError, match="unknown VGGTConfig fields"):
        VGGTConfig.from_dict({"embed_dimm": 3})


def test_shipped_config_files_match_the_dataclasses():
    import dataclasses
    from litevggt import MergeConfig
    root = Path(__file__).parents[1] / "configs"
    assert VGGTConfig.from_json(root / "vggt-1b.json") == VGGTConfig()
    assert VGGTConfig.from_json(root / "tiny.json") == VGGTConfig.tiny()
    for name in ("default", "paper", "official", "every_layer", "once", "naive", "none"):
        data = json.loads((root / f"merge-{name}.json").read_text())
        data = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
        assert MergeConfig(**data) == MergeConfig.preset(name), name
        assert set(data) == {f.name for f in dataclasses.fields(MergeConfig)}


@pytest.mark.parametrize("kwargs, what", [
    ({"img_size": 13}, r"VGGTConfig.img_size \(13\) must be a multiple of patch_size \(14\); nearest: 14"),
    ({"img_size": 520}, r"img_size \(520\) must be a multiple of patch_size \(14\); nearest: 518"),
    ({"img_size": 56, "patch_size": 8}, r"img_size \(56\).*|DinoConfig.img_size \(518\) must be a multiple of patch_size \(8\)"),
])
def test_image_size_must_be_a_multiple_of_the_patch_size(kwargs, what):
    with pytest.raises(ValueError, match=what):
        VGGTConfig(**kwargs)


def test_anchor_stride_sequences_are_stored_as_tuples_and_the_rest_refused():
    """A two-int list (YAML, JSON) is the same configuration as the tuple; other shapes and types are refused."""
    from litevggt import MergeConfig

    assert MergeConfig(anchor_stride=[2, 3]) == MergeConfig(anchor_stride=(2, 3))
    assert hash(MergeConfig(anchor_stride=[2, 3])) == hash(MergeConfig(anchor_stride=(2, 3)))
    for bad in (2, [2], [2, 2, 2], [2.0, 2], [True, 2], "22", (0, 2)):
        with pytest.raises(ValueError, match="anchor_stride must be two ints >= 1"):
            MergeConfig(anchor_stride=bad)

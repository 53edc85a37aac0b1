"""The official LiteVGGT checkpoint's Transformer-Engine layout (../shared/vggt/te_key_map.md) loads strictly.

A synthetic TE checkpoint is made from the tiny model's state dict by the key map's rules in reverse:
``norm2`` / ``mlp.fc1`` / ``mlp.fc2`` become ``normMlp.*`` and ``_extra_state`` entries are added for
``norm1``, ``attn.qkv``, ``attn.q_norm`` / ``attn.k_norm`` (aggregator blocks only),
``attn.attention_layer`` and ``normMlp`` of every aggregator frame/global block, DINO block and
camera-trunk block.
"""

from __future__ import annotations

import pickle
import re
from pathlib import Path

import pytest
import torch

from litevggt import CheckpointError, VGGT, VGGTConfig
from litevggt.checkpoint import filter_checkpoint

KEYS = ("depth", "depth_conf", "world_points", "world_points_conf", "pose_enc")
MANIFEST = Path(__file__).parent / "data" / "vggt1b_params.tsv"
_TO_TE = {"norm2.weight": "normMlp.layer_norm_weight", "norm2.bias": "normMlp.layer_norm_bias",
          "mlp.fc1.weight": "normMlp.fc1_weight", "mlp.fc1.bias": "normMlp.fc1_bias",
          "mlp.fc2.weight": "normMlp.fc2_weight", "mlp.fc2.bias": "normMlp.fc2_bias"}
_BLOCK = re.compile(r"^(aggregator\.(?:frame_blocks|global_blocks|patch_embed\.blocks)\.\d+|camera_head\.trunk\.\d+)\.")


def fork_block_prefixes(sd) -> list[str]:
    """The prefixes {P} of te_key_map.md: every block the fork builds from its TE Block."""
    return sorted({m.group(1) for k in sd if (m := _BLOCK.match(k))})


def extra_state(i: int) -> torch.Tensor:
    """A TE ``_extra_state`` value: empty when FP8 never ran, else FP8 metadata pickled into uint8."""
    if i % 2 == 0:
        return torch.empty(0, dtype=torch.uint8)
    meta = {"scale_fwd": [1.0, 2.0], "amax_history_fwd": [[0.5, 0.25]], "recipe": "DelayedScaling"}
    return torch.frombuffer(bytearray(pickle.dumps(meta)), dtype=torch.uint8).clone()


def to_te_layout(sd, te2: bool = True) -> tuple[dict, dict]:
    """(TE-layout state dict, its `_extra_state` entries); ``te2=False``: TE 1.x (no LayerNorm extra state)."""
    out = {}
    for k, v in sd.items():
        m = _BLOCK.match(k)
        rest = k[m.end():] if m else None
        out[f"{m.group(1)}.{_TO_TE[rest]}" if rest in _TO_TE else k] = v
    extras = {}
    for P in fork_block_prefixes(sd):
        subs = ["norm1"] if te2 else []
        subs.append("attn.qkv")
        if te2 and f"{P}.attn.q_norm.weight" in sd:
            subs += ["attn.q_norm", "attn.k_norm"]
        subs += ["attn.attention_layer", "normMlp"]
        for s in subs:
            extras[f"{P}.{s}._extra_state"] = extra_state(len(extras))
    out.update(extras)
    return out, extras


@pytest.fixture(scope="module")
def reference(tiny_state_dict):
    cfg = VGGTConfig.tiny()
    return VGGT.from_pretrained(tiny_state_dict, config=cfg).eval()


@pytest.fixture(scope="module")
def images():
    g = torch.Generator().manual_seed(0)
    return torch.rand(1, 2, 3, 56, 56, generator=g)


def test_key_count_arithmetic_tiny(reference):
    sd = reference.state_dict()
    cfg = reference.config
    te_sd, extras = to_te_layout(sd)
    # te_key_map.md: 6 extra entries per aggregator block, 4 per DINO block, 4 per camera-trunk block
    n_agg, n_dino, n_trunk = 2 * cfg.depth, cfg.dino.depth, cfg.camera.trunk_depth
    assert len(extras) == 6 * n_agg + 4 * n_dino + 4 * n_trunk == 64
    assert len(te_sd) == len(sd) + len(extras)
    assert sum(".normMlp." in k and not k.endswith("_extra_state") for k in te_sd) == 6 * (n_agg + n_dino + n_trunk)
    te1_sd, extras1 = to_te_layout(sd, te2=False)  # TE 1.x: no te.LayerNorm extra state
    assert len(te_sd) - len(te1_sd) == 3 * n_agg + n_dino + n_trunk == 28
    for layout in (te_sd, te1_sd):
        out, report = filter_checkpoint(layout)
        assert set(out) == set(sd) and report.layout == "transformer_engine"


def test_key_count_arithmetic_vggt_1b():
    # the numbers of te_key_map.md, from VGGT-1B's key set built on the meta device (no weights)
    with torch.device("meta"):
        sd = VGGT(VGGTConfig()).state_dict()
    manifest = [line.split("\t")[0] for line in MANIFEST.read_text().splitlines()[1:] if line.strip()]
    assert sorted(sd) == sorted(manifest) and len(sd) == 1797
    te_sd, extras = to_te_layout(sd)
    assert (len(te_sd), len(extras)) == (2197, 400)
    assert len(to_te_layout(sd, te2=False)[0]) == 2025
    out, report = filter_checkpoint(te_sd)
    assert sorted(out) == sorted(manifest) and len(report.te_extra_state) == 400
    assert all(out[k].shape == sd[k].shape for k in out)


@pytest.mark.parametrize("te2", [True, False], ids=["te2", "te1"])
def test_te_checkpoint_loads_strictly_with_identical_outputs(reference, images, tmp_path, te2):
    sd = reference.state_dict()
    te_sd, extras = to_te_layout(sd, te2=te2)
    path = tmp_path / "te_dict.pt"
    torch.save(te_sd, path)
    model = VGGT.from_pretrained(path, config=VGGTConfig.tiny()).eval()
    assert list(model.state_dict()) == list(sd)
    a, b = model(images), reference(images)
    for k in KEYS:
        assert torch.equal(a[k], b[k]), k
    report = model._checkpoint_report
    assert report.layout == "transformer_engine"
    assert set(report.te_extra_state) == set(extras)
    assert all(torch.equal(report.te_extra_state[k], v) and report.te_extra_state[k].dtype == torch.uint8
               for k, v in extras.items())
    n_blocks = len(fork_block_prefixes(sd))
    assert report.renamed == 6 * n_blocks
    assert any("_extra_state" in note for note in report.notes())


def test_te_checkpoint_in_bf16_with_ddp_prefix_and_wrapper(reference, images, tmp_path):
    # the fork runs in bf16 and may save {"model": {"module.<key>": ...}}; values are cast to float32
    sd = {k: v.to(torch.bfloat16) for k, v in reference.state_dict().items()}
    te_sd, _ = to_te_layout(sd)
    torch.save({"model": {f"module.{k}": v for k, v in te_sd.items()}}, tmp_path / "wrapped.pt")
    model = VGGT.from_pretrained(tmp_path / "wrapped.pt", config=VGGTConfig.tiny()).eval()
    same = VGGT.from_pretrained(sd, config=VGGTConfig.tiny()).eval()
    assert all(v.dtype == torch.float32 for v in model.state_dict().values() if v.is_floating_point())
    a, b = model(images), same(images)
    assert all(torch.equal(a[k], b[k]) for k in KEYS)
    r = model._checkpoint_report
    assert r.unwrapped == ["model"] and r.stripped_prefix == "module." and r.layout == "transformer_engine"


def test_unmapped_te_key_fails_naming_it(reference, tmp_path):
    te_sd, _ = to_te_layout(reference.state_dict())
    bad = dict(te_sd)
    bad["aggregator.frame_blocks.0.normMlp.unknown_weight"] = torch.zeros(3)
    torch.save(bad, tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match=r"unexpected keys \(1\): aggregator\.frame_blocks\.0\.normMlp\.unknown_weight"):
        VGGT.from_pretrained(tmp_path / "bad.pt", config=VGGTConfig.tiny())
    missing = dict(te_sd)
    missing.pop("aggregator.global_blocks.1.normMlp.fc2_bias")
    with pytest.raises(CheckpointError, match=r"missing keys \(1\): aggregator\.global_blocks\.1\.mlp\.fc2\.bias"):
        VGGT.from_pretrained(missing, config=VGGTConfig.tiny())

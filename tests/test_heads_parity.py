"""Parity of DPTHead and TrackHead with vectors computed by upstream VGGT (tiny configuration).

The heads are fed the stored aggregator outputs and images of each case; their outputs must match
the stored model outputs. Tolerance: ``rtol = atol = 5e-5`` (float32, CPU), as tests/test_parity.py: the
vectors' README recommends 1e-5 (15x the 1-vs-4-thread noise it saw), but with one thread here the track
head's vis is already 1.2x that (1.1x with the generic x86 kernels as well), every other output within 1e-5;
5e-5 leaves 4x (README, "Numerical portability"). Bit-exact on some machines; not asserted.
On CUDA / MPS (float32, TF32 off): ``rtol = atol = 1e-3``, the tolerance of tests/test_parity.py and
its reasoning (GPU kernels sum in other orders; float32's own error on these outputs, measured as a
float64 forward's distance from the vectors, is <= 1.3e-4).
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from conftest import to_device
from litevggt.heads.dpt import DPTHead
from litevggt.heads.track import TrackHead

DATA = Path(__file__).parent / "data"
MANIFEST = Path(__file__).resolve().parent / "data" / "vggt1b_params.tsv"  # copied from the shared vectors
CASES = ("sq", "rect", "b2", "single", "chunk")
TRACK_CASES = ("sq", "rect", "b2", "single")  # the chunk case has no queries
RTOL = ATOL = 5e-5  # float32 on the CPU, any kernels and thread count: see the module docstring
DEVICE_TOL = 1e-3  # float32 off the CPU (TF32 off): see the module docstring
PATCH_START_IDX = 5


def assert_close(actual: torch.Tensor, expected: torch.Tensor) -> None:
    if actual.device.type != "cpu":
        torch.testing.assert_close(actual.cpu(), expected, rtol=DEVICE_TOL, atol=DEVICE_TOL)
        return
    torch.testing.assert_close(actual, expected, rtol=RTOL, atol=ATOL)


@pytest.fixture(scope="module")
def modules_cfg() -> dict:
    return json.loads((DATA / "tiny_config.json").read_text())["modules"]


@pytest.fixture(scope="module")
def state_dict() -> dict[str, torch.Tensor]:
    return load_file(str(DATA / "tiny_state_dict.safetensors"))


def _sub(state_dict: dict[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    return {k[len(prefix):]: v for k, v in state_dict.items() if k.startswith(prefix)}


def _build_dpt(modules_cfg, state_dict, name: str, **overrides) -> DPTHead:
    head = DPTHead(**{**modules_cfg[name]["args"], **overrides})
    head.load_state_dict(_sub(state_dict, f"{name}."), strict=True)
    return head.eval()


def _build_track(modules_cfg, state_dict) -> TrackHead:
    fe = modules_cfg["track_head.feature_extractor"]["args"]
    head = TrackHead(**modules_cfg["track_head"]["args"], out_channels=fe["out_channels"],
                     intermediate_layer_idx=fe["intermediate_layer_idx"])
    head.load_state_dict(_sub(state_dict, "track_head."), strict=True)
    return head.eval()


@pytest.fixture(scope="module")
def heads(modules_cfg, state_dict) -> dict[str, torch.nn.Module]:
    return {
        "depth_head": _build_dpt(modules_cfg, state_dict, "depth_head"),
        "point_head": _build_dpt(modules_cfg, state_dict, "point_head"),
        "track_head": _build_track(modules_cfg, state_dict),
    }


_ON_DEVICE: dict = {}


def _heads_on(heads: dict, device: torch.device) -> dict:
    """The heads on ``device`` (copies per device; the CPU ones are the module's own)."""
    if device.type == "cpu":
        return heads
    if device.type not in _ON_DEVICE:
        _ON_DEVICE[device.type] = {k: copy.deepcopy(m).to(device) for k, m in heads.items()}
    return _ON_DEVICE[device.type]


def _load_case(name: str) -> tuple[dict, list[torch.Tensor], dict]:
    inputs = load_file(str(DATA / f"case_{name}_inputs.safetensors"))
    agg = load_file(str(DATA / f"case_{name}_aggregator.safetensors"))
    outputs = load_file(str(DATA / f"case_{name}_outputs.safetensors"))
    tokens = [agg[f"aggregated_tokens.{i}"] for i in range(4)]
    return inputs, tokens, outputs


# --------------------------------------------------------------------------------------------
# Construction
# --------------------------------------------------------------------------------------------

def test_tiny_key_layout(modules_cfg, state_dict):
    for name in ("depth_head", "point_head"):
        assert set(DPTHead(**modules_cfg[name]["args"]).state_dict()) == set(_sub(state_dict, f"{name}."))
    fe = modules_cfg["track_head.feature_extractor"]["args"]
    track = TrackHead(**modules_cfg["track_head"]["args"], out_channels=fe["out_channels"],
                      intermediate_layer_idx=fe["intermediate_layer_idx"])
    assert set(track.state_dict()) == set(_sub(state_dict, "track_head."))


def test_vggt1b_key_layout():
    """Keys and shapes of the VGGT-1B heads equal the upstream manifest (built on the meta device)."""
    manifest: dict[str, tuple[int, ...]] = {}
    for line in MANIFEST.read_text().splitlines()[1:]:
        key, shape, _ = line.split("\t")
        manifest[key] = tuple(int(d) for d in shape.split("x"))
    with torch.device("meta"):
        built = {
            "depth_head": DPTHead(dim_in=2048, output_dim=2, activation="exp", conf_activation="expp1"),
            "point_head": DPTHead(dim_in=2048, output_dim=4, activation="inv_log", conf_activation="expp1"),
            "track_head": TrackHead(dim_in=2048, patch_size=14),
        }
    for name, module in built.items():
        got = {k: tuple(v.shape) for k, v in module.state_dict().items()}
        want = {k[len(name) + 1:]: v for k, v in manifest.items() if k.startswith(f"{name}.")}
        assert got == want, name


# --------------------------------------------------------------------------------------------
# Parity
# --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("case", CASES)
def test_dpt_heads_parity(heads, case, device):
    heads = _heads_on(heads, device)
    inputs, tokens, expected = _load_case(case)
    inputs, tokens = to_device(inputs, device), to_device(tokens, device)
    with torch.no_grad():
        depth, depth_conf = heads["depth_head"](tokens, inputs["images"], PATCH_START_IDX)
        points, points_conf = heads["point_head"](tokens, inputs["images"], PATCH_START_IDX)
    assert_close(depth, expected["depth"])
    assert_close(depth_conf, expected["depth_conf"])
    assert_close(points, expected["world_points"])
    assert_close(points_conf, expected["world_points_conf"])


@pytest.mark.parametrize("case", TRACK_CASES)
def test_track_head_parity(heads, case, device):
    heads = _heads_on(heads, device)
    inputs, tokens, expected = _load_case(case)
    inputs, tokens = to_device(inputs, device), to_device(tokens, device)
    with torch.no_grad():
        tracks, vis, conf = heads["track_head"](tokens, inputs["images"], PATCH_START_IDX, inputs["query_points"])
    assert len(tracks) == 4
    assert_close(tracks[-1], expected["track"])
    assert_close(vis, expected["vis"])
    assert_close(conf, expected["conf"])
    # Frame 0 is re-forced to the queries after every iteration.
    torch.testing.assert_close(tracks[-1][:, 0], inputs["query_points"], rtol=0, atol=0)


def test_dpt_chunk_size_independent(heads):
    inputs, tokens, expected = _load_case("chunk")
    with torch.no_grad():
        for chunk in (3, None):
            depth, depth_conf = heads["depth_head"](tokens, inputs["images"], PATCH_START_IDX, frames_chunk_size=chunk)
            points, points_conf = heads["point_head"](tokens, inputs["images"], PATCH_START_IDX,
                                                      frames_chunk_size=chunk)
            assert_close(depth, expected["depth"])
            assert_close(depth_conf, expected["depth_conf"])
            assert_close(points, expected["world_points"])
            assert_close(points_conf, expected["world_points_conf"])
        feats_all = heads["track_head"].feature_extractor(tokens, inputs["images"], PATCH_START_IDX,
                                                          frames_chunk_size=None)
        feats_3 = heads["track_head"].feature_extractor(tokens, inputs["images"], PATCH_START_IDX,
                                                        frames_chunk_size=3)
    assert feats_all.shape == (1, 10, 16, 14, 21)
    assert_close(feats_3, feats_all)


def test_sparse_tap_list(modules_cfg, state_dict):
    """Only the taps are read: a list (or dict) with None at every other layer gives the same result."""
    inputs, tokens, expected = _load_case("sq")
    taps = (1, 3, 5, 7)
    depth_head = _build_dpt(modules_cfg, state_dict, "depth_head", intermediate_layer_idx=taps)
    fe = modules_cfg["track_head.feature_extractor"]["args"]
    track_head = TrackHead(**modules_cfg["track_head"]["args"], out_channels=fe["out_channels"],
                           intermediate_layer_idx=taps)
    track_head.load_state_dict(_sub(state_dict, "track_head."), strict=True)
    track_head.eval()
    sparse: list[torch.Tensor | None] = [None] * 8
    for layer, t in zip(taps, tokens):
        sparse[layer] = t
    as_dict = {layer: t for layer, t in zip(taps, tokens)}
    with torch.no_grad():
        for tap_list in (sparse, as_dict):
            depth, depth_conf = depth_head(tap_list, inputs["images"], PATCH_START_IDX)
            assert_close(depth, expected["depth"])
            assert_close(depth_conf, expected["depth_conf"])
            tracks, vis, conf = track_head(tap_list, inputs["images"], PATCH_START_IDX, inputs["query_points"])
            assert_close(tracks[-1], expected["track"])
            assert_close(vis, expected["vis"])
            assert_close(conf, expected["conf"])


# --------------------------------------------------------------------------------------------
# Behaviour
# --------------------------------------------------------------------------------------------

def test_inputs_not_modified(heads):
    inputs, tokens, _ = _load_case("rect")
    before = [t.clone() for t in tokens]
    queries = inputs["query_points"].clone()
    with torch.no_grad():
        heads["depth_head"](tokens, inputs["images"], PATCH_START_IDX)
        heads["track_head"](tokens, inputs["images"], PATCH_START_IDX, queries, iters=2)
    for t, b in zip(tokens, before):
        assert torch.equal(t, b)
    assert torch.equal(queries, inputs["query_points"])


def test_iters_override(heads):
    inputs, tokens, _ = _load_case("single")
    with torch.no_grad():
        tracks, vis, conf = heads["track_head"](tokens, inputs["images"], PATCH_START_IDX,
                                                inputs["query_points"], iters=2)
    assert len(tracks) == 2 and tracks[0].shape == (1, 1, 4, 2)
    assert vis.shape == conf.shape == (1, 1, 4)


def test_every_parameter_gets_gradient(modules_cfg, state_dict):
    inputs, tokens, _ = _load_case("single")
    depth_head = _build_dpt(modules_cfg, state_dict, "depth_head").train()
    track_head = _build_track(modules_cfg, state_dict).train()
    depth, conf = depth_head(tokens, inputs["images"], PATCH_START_IDX)
    tracks, vis, tconf = track_head(tokens, inputs["images"], PATCH_START_IDX, inputs["query_points"], iters=2)
    (depth.mean() + conf.mean() + sum(t.mean() for t in tracks) + vis.mean() + tconf.mean()).backward()
    for module in (depth_head, track_head):
        missing = [n for n, p in module.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
        assert not missing, f"no or non-finite gradient for {missing}"


def test_low_precision_runs(modules_cfg, state_dict):
    """CPU bf16 autocast and a bf16 copy of the heads give finite outputs close to float32."""
    inputs, tokens, expected = _load_case("sq")
    depth_head = _build_dpt(modules_cfg, state_dict, "depth_head")
    track_head = _build_track(modules_cfg, state_dict)
    with torch.no_grad():
        with torch.autocast("cpu", dtype=torch.bfloat16):
            depth, _ = depth_head(tokens, inputs["images"], PATCH_START_IDX)
            tracks, vis, _ = track_head(tokens, inputs["images"], PATCH_START_IDX, inputs["query_points"])
        assert depth.dtype == torch.bfloat16
        torch.testing.assert_close(depth.float(), expected["depth"], rtol=0.05, atol=0.05)
        torch.testing.assert_close(tracks[-1], expected["track"], rtol=0, atol=0.25)
        depth_head.bfloat16()
        track_head.bfloat16()
        for _ in range(2):  # repeated calls: the half-precision CPU grid_sample once gave NaNs here
            depth, _ = depth_head(tokens, inputs["images"], PATCH_START_IDX)
            tracks, vis, conf = track_head(tokens, inputs["images"], PATCH_START_IDX, inputs["query_points"])
            assert depth.dtype == vis.dtype == conf.dtype == torch.bfloat16
            torch.testing.assert_close(depth.float(), expected["depth"], rtol=0.05, atol=0.05)
            torch.testing.assert_close(tracks[-1], expected["track"], rtol=0, atol=0.25)


def test_input_validation(heads):
    inputs, tokens, _ = _load_case("sq")
    images, queries = inputs["images"], inputs["query_points"]
    depth_head, track_head = heads["depth_head"], heads["track_head"]
    with pytest.raises(ValueError, match=r"aggregated_tokens_list\[2\]"):
        depth_head([tokens[0], tokens[1], None, tokens[3]], images, PATCH_START_IDX)
    with pytest.raises(ValueError, match=r"aggregated_tokens_list\[3\]"):
        depth_head(tokens[:3], images, PATCH_START_IDX)
    with pytest.raises(ValueError, match="images must be"):
        depth_head(tokens, images[0], PATCH_START_IDX)
    with pytest.raises(ValueError, match=r"aggregated_tokens_list\[0\] must be"):
        depth_head(tokens, images[..., :42], PATCH_START_IDX)
    with pytest.raises(ValueError, match="frames_chunk_size"):
        depth_head(tokens, images, PATCH_START_IDX, frames_chunk_size=0)
    with pytest.raises(ValueError, match="query_points must be"):
        track_head(tokens, images, PATCH_START_IDX, queries[0])
    with pytest.raises(ValueError, match="query_points must be"):
        track_head(tokens, images, PATCH_START_IDX, queries[..., :1])
    with pytest.raises(ValueError, match="at least one point"):
        track_head(tokens, images, PATCH_START_IDX, queries[:, :0])
    with pytest.raises(ValueError, match="activation"):
        DPTHead(dim_in=128, activation="tanh")

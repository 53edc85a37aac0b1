"""LiteVGGT wiring: patch/unpatch, exactness where merging is off, plan caching, batching."""

import pytest
import torch
from torch import nn

import litevggt
from litevggt import LiteAggregator, LiteVGGT, MergeConfig, VGGT, VGGTConfig, merging_disabled, patch, unpatch
from litevggt.layers import Block, RotaryEmbedding2D, patch_positions
from litevggt.merge import merged_attention
from litevggt.merge import plan as plan_mod
from litevggt.checkpoint import save_checkpoint
from conftest import load_case

KEYS = ("depth", "depth_conf", "world_points", "world_points_conf", "pose_enc")


def outputs(model, images):
    out = model(images)
    return {k: out[k] for k in KEYS}


def assert_equal(a, b):
    for k in KEYS:
        assert torch.equal(a[k], b[k]), k


@pytest.fixture(scope="module")
def images():
    return load_case("b2")[0]["images"]  # [2, 2, 3, 70, 42]: odd 5x3 grid, non-square


@pytest.fixture(scope="module")
def seq_images():
    g = torch.Generator().manual_seed(0)
    base = load_case("sq")[0]["images"]  # [1, 3, 3, 56, 56]
    extra = (base.roll(7, dims=-1) * 0.8 + 0.1 * torch.rand(1, 3, 3, 56, 56, generator=g)).clamp(0, 1)
    return torch.cat([base, extra], dim=1)  # [1, 6, 3, 56, 56]


def test_method_none_equals_vanilla(tiny_model, images):
    lite = LiteVGGT.from_vggt(tiny_model, merge=MergeConfig.none())
    assert_equal(outputs(lite, images), outputs(tiny_model, images))


def test_merging_changes_outputs_and_reports(tiny_model, seq_images):
    lite = LiteVGGT.from_vggt(tiny_model)
    assert isinstance(lite.aggregator, LiteAggregator)
    out = lite(seq_images)
    ref = tiny_model(seq_images)
    assert not torch.equal(out["depth"], ref["depth"])
    stats = lite.last_merge_stats
    S, P = 6, 5 + 16
    assert stats.total_tokens == S * P
    expected = plan_mod.count_kept(S, 5, (4, 4), lite.merge_config)
    # every one of the 4 global layers merges, each with the count of the closed form
    assert stats.tokens_per_layer == {layer: expected for layer in range(4)} and expected < S * P
    assert stats.plan_layers == [0]  # tiny has 4 global layers; (0, 6, 12, 18) -> only 0


def test_patch_unpatch_bit_identical_and_idempotent(tiny_config, tiny_state_dict, images):
    model = VGGT.from_pretrained(tiny_state_dict, config=tiny_config).eval()
    ref = outputs(model, images)
    keys = list(model.state_dict())
    n_params = sum(p.numel() for p in model.parameters())
    patch(model)
    once = outputs(model, images)
    patch(model)
    assert_equal(outputs(model, images), once)
    assert list(model.state_dict()) == keys
    assert sum(p.numel() for p in model.parameters()) == n_params
    assert litevggt.is_patched(model)
    with merging_disabled(model):
        assert_equal(outputs(model, images), ref)
    assert_equal(outputs(model, images), once)
    unpatch(model)
    assert not litevggt.is_patched(model)
    assert type(model.aggregator) is litevggt.Aggregator and type(model.aggregator.global_blocks[0]) is Block
    assert_equal(outputs(model, images), ref)
    assert not any(k.startswith("_litevggt") for m in model.modules() for k in m.__dict__)


def test_from_vggt_sources_agree(tmp_path, tiny_model, tiny_config, tiny_state_dict, seq_images):
    from_model = LiteVGGT.from_vggt(tiny_model)
    path = save_checkpoint(tiny_state_dict, tmp_path / "tiny.safetensors")
    from_path = LiteVGGT.from_vggt(path, config=tiny_config).eval()
    from_sd = LiteVGGT.from_vggt(tiny_state_dict, config=tiny_config).eval()
    a = outputs(from_model, seq_images)
    assert_equal(a, outputs(from_path, seq_images))
    assert_equal(a, outputs(from_sd, seq_images))
    # weights shared, not copied; the source model is left unpatched
    assert from_model.aggregator.camera_token.data_ptr() == tiny_model.aggregator.camera_token.data_ptr()
    assert not litevggt.is_patched(tiny_model)
    with pytest.raises(litevggt.CheckpointError, match="missing keys"):
        LiteVGGT.from_vggt({k: v for k, v in tiny_state_dict.items() if "depth_head" not in k}, config=tiny_config)


def test_load_random_weights_is_the_builder_of_cli_eval_and_bench(tiny_config, tiny_state_dict):
    """``load(None, config=, seed=)``: seeded random weights, the caller's RNG untouched; the merged model built
    that way has the vanilla model's weights; a seed with a checkpoint, or no config, is refused by name."""
    before = torch.get_rng_state()
    a = litevggt.load(None, config=tiny_config, seed=3)
    assert torch.equal(torch.get_rng_state(), before)
    b = litevggt.load(None, config=tiny_config, seed=3)
    c = litevggt.load(None, config="tiny", seed=4)
    lite = litevggt.load(None, merge=MergeConfig(), config=tiny_config, seed=3)
    assert isinstance(a, VGGT) and not isinstance(a, LiteVGGT) and isinstance(lite, LiteVGGT)
    sa, sb, sc, sl = (m.state_dict() for m in (a, b, c, lite))
    assert sa.keys() == tiny_state_dict.keys() == sl.keys()
    assert all(torch.equal(sa[k], sb[k]) and torch.equal(sa[k], sl[k]) for k in sa)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)
    with pytest.raises(ValueError, match="seed applies to random weights only"):
        litevggt.load(tiny_state_dict, config=tiny_config, seed=0)
    with pytest.raises(ValueError, match="needs config="):
        litevggt.load(None)


def test_plan_built_exactly_at_configured_layers(monkeypatch):
    cfg = VGGTConfig.tiny(depth=8, intermediate_layer_idx=(1, 3, 5, 7), enable_track=False)
    calls = []
    real = plan_mod.match

    def counting(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(plan_mod, "match", counting)
    images = torch.rand(1, 4, 3, 42, 56, generator=torch.Generator().manual_seed(1))
    for merge, layers in [(MergeConfig(recompute_layers=(0, 3, 6)), [0, 3, 6]),
                          (MergeConfig.every_layer(), list(range(8))),
                          (MergeConfig.once(start_layer=2), [2]),
                          (MergeConfig.naive(), list(range(8)))]:
        calls.clear()
        model = LiteVGGT(cfg, merge).eval()
        model(images)
        assert model.last_merge_stats.plan_layers == layers
        assert len(calls) == len(layers)
        if merge.start_layer:
            assert 0 not in model.last_merge_stats.tokens_per_layer


def test_batch_equals_items(tiny_model, images):
    lite = LiteVGGT.from_vggt(tiny_model)
    full = outputs(lite, images)
    for b in range(images.shape[0]):
        item = outputs(lite, images[b:b + 1])
        for k in KEYS:
            torch.testing.assert_close(full[k][b:b + 1], item[k], rtol=1e-5, atol=1e-5)


def test_same_seed_same_result_naive(tiny_model, seq_images):
    a = outputs(LiteVGGT.from_vggt(tiny_model, MergeConfig.naive(seed=3)), seq_images)
    b = outputs(LiteVGGT.from_vggt(tiny_model, MergeConfig.naive(seed=3)), seq_images)
    c = outputs(LiteVGGT.from_vggt(tiny_model, MergeConfig.naive(seed=4)), seq_images)
    assert_equal(a, b)
    assert not torch.equal(a["depth"], c["depth"])


def test_size_weighted_attention_exact_for_identical_tokens():
    torch.manual_seed(0)
    S, T, h, w, C = 4, 5, 4, 6, 32
    blk = Block(C, 2, qk_norm=True, rope=RotaryEmbedding2D(100.0)).eval()
    frame = torch.randn(1, 1, T + h * w, C)
    x = frame.expand(1, S, -1, -1).reshape(1, S * (T + h * w), C)  # every frame a copy of frame 0
    pos = patch_positions(S, (h, w), T, x.device).reshape(1, -1, 2)
    cfg = MergeConfig(protect_ratio=0.0)
    scores = torch.rand(1, S, h, w)
    plan = plan_mod.match(plan_mod.build_partition(scores, T, cfg), x, cfg)
    assert plan.num_slots < x.shape[1]
    with torch.no_grad():
        ref = blk.attn(x, pos)
        exact = merged_attention(blk.attn, x, pos, plan, size_weighted=True)
        plain = merged_attention(blk.attn, x, pos, plan, size_weighted=False)
    torch.testing.assert_close(exact, ref, rtol=1e-5, atol=1e-5)
    assert (plain - ref).abs().max() > 1e-3


def test_patch_finds_foreign_aggregator_by_structure():
    class ForeignAggregator(nn.Module):  # not our class: only the structure matches
        def __init__(self):
            super().__init__()
            self.patch_size, self.patch_start_idx = 14, 1
            self.global_blocks = nn.ModuleList(Block(16, 2, qk_norm=True) for _ in range(2))

        def forward(self, images):
            B, S = images.shape[:2]
            x = torch.ones(B, S * (1 + (images.shape[-2] // 14) * (images.shape[-1] // 14)), 16)
            for blk in self.global_blocks:
                x = blk(x, None)
            return x

    class Host(nn.Module):
        def __init__(self):
            super().__init__()
            self.agg = ForeignAggregator()

    host = Host()
    ref = host.agg(torch.rand(1, 3, 3, 28, 28))
    patch(host, MergeConfig.naive())
    assert type(host.agg).__name__ == "MergingForeignAggregator"
    host.agg(torch.rand(1, 3, 3, 28, 28))
    assert host.agg.last_merge_stats.plan_computations == 2
    unpatch(host)
    assert type(host.agg) is ForeignAggregator
    assert torch.equal(host.agg(torch.rand(1, 3, 3, 28, 28)), ref)
    with pytest.raises(ValueError, match="aggregator's structure"):
        patch(nn.Linear(2, 2))


def test_merged_model_runs_on_vggt1b_grid_shape():
    """A VGGT-1B-shaped patch grid (518x392 -> 28x37, odd width) through a narrow model."""
    cfg = VGGTConfig.tiny(enable_track=False, enable_point=False, img_size=518,
                          dino=VGGTConfig.tiny().dino.__class__(img_size=518, embed_dim=64, depth=1, num_heads=2))
    model = LiteVGGT(cfg).eval()
    out = model(torch.rand(1, 3, 3, 392, 518, generator=torch.Generator().manual_seed(0)))
    assert out["depth"].shape == (1, 3, 392, 518, 1)
    assert torch.isfinite(out["depth"]).all()
    expected = plan_mod.count_kept(3, 5, (28, 37), model.merge_config)
    stats = model.last_merge_stats
    kept = stats.tokens_per_layer[0]
    # counted independently of the plan: specials + frame 0 + per other frame the protected tokens
    # plus one anchor per 2x2 cell of the 28x37 grid (14 x 19 cells, the last column partial)
    HW, k = 28 * 37, int(0.1 * 28 * 37)
    assert expected == 3 * 5 + HW + 2 * (k + 14 * 19)
    plan = stats.plans[0]
    n_protected = int(plan.partition.protected[:, 1:].sum())
    assert n_protected == 2 * k
    # fully protected cells lose their anchor: the exact count is the closed form minus those cells
    prot = plan.partition.protected[0, 1:].view(2, 28, 37)
    full_cells = sum(bool(prot[s, r:r + 2, c:c + 2].all()) for s in range(2) for r in range(0, 28, 2)
                     for c in range(0, 37, 2))
    assert kept == expected - full_cells


def test_random_destination_control_keeps_partition(tiny_model, seq_images):
    cos = LiteVGGT.from_vggt(tiny_model)
    rnd = LiteVGGT.from_vggt(tiny_model, MergeConfig(matching="random", seed=1))
    a, b = outputs(cos, seq_images), outputs(rnd, seq_images)
    assert cos.last_merge_stats.tokens_per_layer == rnd.last_merge_stats.tokens_per_layer
    assert not torch.equal(a["depth"], b["depth"])
    with pytest.raises(ValueError, match="matching"):
        MergeConfig(matching="nearest")


def test_size_weighted_channel_mode_equals_mask_mode(tiny_model, images):
    mask = outputs(LiteVGGT.from_vggt(tiny_model, MergeConfig(size_weighted=True, size_weighted_mode="mask")), images)
    chan = outputs(LiteVGGT.from_vggt(tiny_model, MergeConfig(size_weighted=True, size_weighted_mode="channel")), images)
    for k in KEYS:
        torch.testing.assert_close(chan[k], mask[k], rtol=1e-4, atol=1e-4)
    plain = outputs(LiteVGGT.from_vggt(tiny_model, MergeConfig()), images)
    assert not torch.allclose(plain["depth"], mask["depth"], rtol=1e-4, atol=1e-4)


def test_kept_fraction_refuses_a_layer_the_model_does_not_have():
    from conftest import random_tiny

    model = random_tiny(litevggt.MergeConfig())
    with torch.no_grad():
        model(torch.rand(3, 3, 28, 42))
    stats = model.last_merge_stats
    n = model.config.depth
    assert stats.num_layers == n and 0 < stats.kept_fraction(n - 1) < 1 and stats.kept_fraction(0) < 1
    for bad in (n, 99, -1, 1.5, True):
        with pytest.raises(ValueError, match=rf"global layer of the model, an int in \[0, {n}\); got"):
            stats.kept_fraction(bad)


def test_a_patched_model_has_last_merge_stats_like_litevggt():
    from conftest import random_tiny

    model = random_tiny()
    keys = list(model.state_dict())
    x = torch.rand(3, 3, 28, 42)
    patch(model)
    assert model.last_merge_stats is None and list(model.state_dict()) == keys
    with torch.no_grad():
        model(x)
    assert model.last_merge_stats is model.aggregator.last_merge_stats and model.last_merge_stats.kept_fraction(0) < 1
    unpatch(model)
    assert type(model) is VGGT and not hasattr(model, "last_merge_stats")

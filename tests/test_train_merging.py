"""Training through merged global attention: gradients flow through merge and unmerge, also when the
aggregator's blocks are recomputed in backward (activation checkpointing, as upstream does in train mode)."""

from __future__ import annotations

import pytest
import torch

import litevggt
from litevggt import LiteVGGT, MergeConfig, VGGT, VGGTConfig


def _model(seed=0, **cfg):
    from litevggt.testing import randomize_weights
    torch.manual_seed(seed)
    m = VGGT(VGGTConfig.tiny(enable_track=False, enable_point=False, **cfg))
    return randomize_weights(m, seed)


def _images(S=4, H=56, W=70, B=1, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(B, S, 3, H, W, generator=g)


def _grads(model, x):
    model.zero_grad(set_to_none=True)
    out = model.aggregator(x)[0][-1]
    out.square().mean().backward()
    return {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}


@pytest.mark.parametrize("B", [1, 2])
def test_patched_checkpointed_model_trains_with_the_merged_plan(B):
    """Upstream's aggregator wraps each block in torch.utils.checkpoint in train mode; patching such a
    model must recompute the blocks with the forward's merge plan, not with plain attention."""
    x = _images(B=B)
    merge = MergeConfig()
    plain = litevggt.patch(_model().train(), merge)
    ref = _grads(plain, x)                         # merged, no recomputation
    ck = _model().train()
    ck.aggregator.gradient_checkpointing = True
    litevggt.patch(ck, merge)
    got = _grads(ck, x)                            # merged, every block recomputed in backward
    assert set(got) == set(ref)
    for n in ref:
        torch.testing.assert_close(got[n], ref[n], rtol=1e-5, atol=1e-6, msg=n)
    vanilla = _model().train()
    vanilla.aggregator.gradient_checkpointing = True
    van = _grads(vanilla, x)
    g = "aggregator.global_blocks.0.attn.qkv.weight"
    assert (van[g] - ref[g]).abs().max() > 1e-3 * ref[g].abs().max()  # the merged path really differs


def test_every_trainable_parameter_gets_a_gradient_through_merged_attention():
    model = LiteVGGT.from_vggt(_model(), merge=MergeConfig()).train()
    x = _images(S=3, H=56, W=42)  # another aspect ratio
    out = model(x)
    (out["depth"].mean() + out["pose_enc"].square().mean()).backward()
    missing = [n for n, p in model.named_parameters() if p.requires_grad and (p.grad is None or not p.grad.abs().sum() > 0)]
    # mask_token of DINO is only used with masks (upstream too); the first-frame special tokens get gradients
    assert [n for n in missing if "mask_token" not in n] == []
    assert model.last_merge_stats.plan_computations >= 1

"""Helpers for tests, benchmarks and notebooks that need random-weight models with real signal."""

from __future__ import annotations

import torch
from torch import nn

from .layers import LayerScale


@torch.no_grad()
def randomize_weights(model: nn.Module, seed: int = 0) -> nn.Module:
    """Redraw every parameter as the upstream parity vectors did, so that every path carries signal.

    >=2-D weights N(0, 1)/sqrt(fan_in); LayerScale 0.3 + 0.1 N; 1-D norm weights 1 + 0.1 N; biases
    0.05 N; tokens and embeddings 0.5 N. (Upstream's init, LayerScale 0.01, leaves a random model
    close to the identity, where token merging would look harmless.) Uses an explicit generator.
    """
    g = torch.Generator().manual_seed(seed)
    scales = {id(m.gamma) for m in model.modules() if isinstance(m, LayerScale)}
    norms = {id(m.weight) for m in model.modules() if isinstance(m, (nn.LayerNorm, nn.GroupNorm)) and m.weight is not None}
    for name, p in model.named_parameters():
        r = torch.randn(p.shape, generator=g)
        if id(p) in scales:
            v = 0.3 + 0.1 * r
        elif id(p) in norms:
            v = 1 + 0.1 * r
        elif name.endswith("bias"):
            v = 0.05 * r
        elif p.dim() >= 2 and not any(t in name for t in ("token", "pos_embed", "virual")):
            v = r / p[0].numel() ** 0.5
        else:
            v = 0.5 * r
        p.copy_(v.to(p.dtype))
    return model


@torch.no_grad()
def set_constant_fov(model: nn.Module, fov_rad: float = 1.0) -> nn.Module:
    """Make a random-weight model's camera head predict a fixed, finite field of view.

    With random weights the head's field-of-view output (a ReLU) is often exactly 0, which makes
    the focal length infinite and every export fail. Zeroing the last layer's field-of-view rows
    and setting their bias to ``fov_rad / num_iterations`` gives exactly ``fov_rad`` for both
    field-of-view outputs after the head's summed refinements. Used for the command line's
    random-weight demo model only; a trained checkpoint is never touched.
    """
    head = getattr(model, "camera_head", None)
    if head is None:
        return model
    if head.cfg.fl_act not in ("relu", "linear"):
        raise ValueError(f"set_constant_fov supports the relu/linear field-of-view activation; got {head.cfg.fl_act!r}")
    fc2 = head.pose_branch.fc2
    fc2.weight[7:9].zero_()
    fc2.bias[7:9].fill_(fov_rad / head.cfg.num_iterations)
    return model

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

"""Which module builds a method's plans: the one place that maps a `MergeConfig` to its planner.

The built-in methods (``"ga"``, ``"naive"``, ``"none"``) are planned by
`ForwardPlans` itself; a plug-in method brings a planner object
(``build(plans, metric)``, ``count_kept(S, T, grid, cfg)``, ``reads_patch_tokens``) from its own
module, and is registered in `PLANNERS` by the name of its `MethodSpec` flag. Everything
else (the adapter, the cost models, the tests) asks this module: `make_plans`,
`count_kept`, `build_plan`.
"""

from __future__ import annotations

from typing import Any

import torch

from . import official
from .avggt import AVGGTConfig
from .config import MergeConfig
from .httm import HTTMConfig
from .plan import ForwardPlans, MergePlan
from .plan import count_kept as builtin_count_kept
from .sparse import BlockSparseConfig

__all__ = ["ATTENTION_METHODS", "PLANNERS", "planner_for", "make_plans", "count_kept", "build_plan"]

#: the training-free global-attention methods (plug-ins of merge/attention_method.py) by name: their configs,
#: whose defaults are their papers' (``reconstruct --attention``, the bench's variants)
ATTENTION_METHODS: dict[str, type] = {"block-sparse": BlockSparseConfig, "avggt": AVGGTConfig, "httm": HTTMConfig}

#: method name -> its planner (the methods planned by ForwardPlans itself are not listed)
PLANNERS: dict[str, Any] = {"official": official.PLANNER}


def planner_for(cfg: MergeConfig) -> Any:
    """The planner of ``cfg.method``, or None for a method that ForwardPlans plans itself."""
    return PLANNERS.get(cfg.method)


def make_plans(
    cfg: MergeConfig,
    images: torch.Tensor,
    patch_size: int,
    num_special: int,
    proj: torch.Tensor | torch.Generator | None = None,
    generator: torch.Generator | None = None,
    comm: Any = None,
) -> ForwardPlans:
    """The `ForwardPlans` of one forward with the configuration's planner (see ForwardPlans;
    ``comm``: the communicator of a call that holds only some frames)."""
    return ForwardPlans(cfg, images, patch_size, num_special, proj=proj, generator=generator, planner=planner_for(cfg), comm=comm)


def count_kept(num_frames: int, num_special: int, grid: tuple[int, int], cfg: MergeConfig) -> int:
    """Tokens entering global attention per scene at a merged layer, for every method (see
    `litevggt.merge.plan.count_kept` for the built-in ones)."""
    planner = planner_for(cfg) if cfg.enabled else None
    if planner is not None:
        return planner.count_kept(num_frames, num_special, grid, cfg)
    return builtin_count_kept(num_frames, num_special, grid, cfg)


def build_plan(
    x: torch.Tensor,
    images: torch.Tensor,
    num_special: int,
    patch_size: int,
    cfg: MergeConfig,
    *,
    metric: torch.Tensor | None = None,
    proj: torch.Tensor | torch.Generator | None = None,
    generator: torch.Generator | None = None,
) -> MergePlan:
    """One plan from one layer's global-attention input: `ForwardPlans` at its first plan layer.

    Args:
        x: [B, N, C] tokens, ``N = S * (T + Hp*Wp)``; their patch tokens feed the variance map.
        images: [B, S, 3, H, W] in [0, 1]; the patch grid is ``(H // patch_size, W // patch_size)``.
        num_special: T.
        patch_size: pixels per patch side.
        cfg: merge configuration (not ``"none"``).
        metric: [B, N, C'] features for the cosine matching; None = ``x``.
        proj: variance projection (see `ga_map`).
        generator: naive's anchor generator (see `build_partition`).
    """
    if x.dim() != 3:
        raise ValueError(f"x must be [B, N, C]; got {tuple(x.shape)}")
    if not cfg.enabled:
        raise ValueError("MergeConfig.method 'none' builds no plan; got method='none'")
    plans = make_plans(cfg, images, patch_size, num_special, proj=proj, generator=generator)
    plans.check_metric(x)
    if metric is not None and (metric.dim() != 3 or metric.shape[:2] != x.shape[:2]):
        raise ValueError(f"metric must be [B, N, C'] like x {tuple(x.shape[:2])}; got {tuple(metric.shape)}")
    with torch.no_grad():
        B, N, C = x.shape
        patch = x.view(B, plans.S, -1, C)[:, :, num_special:]  # [B, S, Hp*Wp, C]
        plans.offer_patch_tokens(patch)  # kept if the planner reads them
        if cfg.uses_scores:  # the GA map reads x's patch tokens, the matching the metric
            plans.scores = plans.planner.scores(plans, patch)
        return plans.build(x if metric is None else metric)

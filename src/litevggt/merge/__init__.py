"""Geometry-aware cached token merging (LiteVGGT): the method, apart from any model.

- `config`: `MergeConfig` (the paper's defaults) and the method table;
- `ga`: the GA map (Sobel gradient + pooled token variance);
- `plan`: partition, matching, merge/unmerge over a `MergePlan`, and
  `ForwardPlans`, the one pipeline that builds and caches the plans of a forward;
- `official`: official-compatible GA map and plans (``MergeConfig.official()``),
  the official code reproduced token for token, for the official checkpoint;
- `attention`: global attention over merged tokens;
- the peers' training-free methods (issue 25), each a plug-in of `attention_method`:
  `sparse` (block-sparse global attention), `avggt` (AVGGT),
  `httm` (HTTM); and `come` (Co-Me, merging inside every block);
- the adapter that wires the method into a model is `litevggt.engine.patch` (``patch`` / ``unpatch``).
"""

from .config import METHODS, MergeConfig, MethodSpec
from .ga import gradient_map, ga_map, make_projection, normalize_per_frame, variance_map
from .plan import (
    MATCH_SCORE_BUDGET,
    ForwardPlans,
    ForwardStats,
    MergePlan,
    Partition,
    PlanStats,
    TokenRole,
    accumulation_dtype,
    attention_bias,
    build_partition,
    match,
    match_chunk_size,
    merge,
    unmerge,
)
from .attention import attend_slots, merged_attention
from .methods import PLANNERS, build_plan, count_kept, make_plans, planner_for

__all__ = [
    "MATCH_SCORE_BUDGET", "METHODS", "MergeConfig", "MethodSpec", "MergePlan", "PlanStats", "Partition", "TokenRole",
    "ForwardPlans", "ForwardStats", "accumulation_dtype", "attend_slots", "attention_bias", "build_partition", "build_plan", "count_kept", "ga_map",
    "PLANNERS", "make_plans", "planner_for",
    "gradient_map", "make_projection", "match", "match_chunk_size", "merge", "merged_attention",
    "normalize_per_frame", "unmerge", "variance_map",
]

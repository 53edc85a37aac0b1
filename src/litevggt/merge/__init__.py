"""Geometry-aware cached token merging (LiteVGGT): configuration, GA map and merge plans.

Pure functions over plan objects; the wiring into the aggregator lives elsewhere.
"""

from .config import MergeConfig
from .ga import gradient_map, ga_map, make_projection, normalize_per_frame, variance_map
from .plan import (
    MATCH_SCORE_BUDGET,
    MergePlan,
    MergeStats,
    Partition,
    TokenRole,
    attention_bias,
    build_partition,
    build_plan,
    count_kept,
    match,
    match_chunk_size,
    merge,
    unmerge,
)

__all__ = [
    "MATCH_SCORE_BUDGET", "MergeConfig", "MergePlan", "MergeStats", "Partition", "TokenRole",
    "attention_bias", "build_partition", "build_plan", "count_kept", "ga_map", "gradient_map",
    "make_projection", "match", "match_chunk_size", "merge", "normalize_per_frame", "unmerge",
    "variance_map",
]

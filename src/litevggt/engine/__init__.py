"""The engine: how the aggregator's one block loop runs beyond the plain forward.

- `runner`: `Runner`, the strategy handed to the loop (merged global
  attention, low-memory chunks, frames over several processes, in any combination);
- `patch`: the adapter (``patch`` / ``unpatch``) that wires merging into our
  aggregator and into any VGGT-structured one (upstream's included).
"""

from .patch import is_patched, merging_disabled, patch, set_global_attention, set_merge_config, unpatch
from .runner import Runner, merged_block

__all__ = [
    "Runner",
    "is_patched",
    "merged_block",
    "merging_disabled",
    "patch",
    "set_global_attention",
    "set_merge_config",
    "unpatch",
]

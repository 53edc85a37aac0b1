"""Evaluation: the paper's metrics (`.metrics`), benchmark readers (`.datasets`) and the resumable
``litevggt eval`` runner (`.runner`) that writes paper-style tables."""

from . import datasets, metrics
from .datasets import DATASETS, LAYOUTS, EvalDataset, EvalScene, open_dataset
from .runner import METHODS, EvalOptions, compare_methods, evaluate_scene, main, run_eval, summarize

__all__ = [
    "metrics", "datasets", "DATASETS", "LAYOUTS", "EvalDataset", "EvalScene", "open_dataset",
    "METHODS", "EvalOptions", "compare_methods", "evaluate_scene", "main", "run_eval", "summarize",
]

"""Configuration of geometry-aware cached token merging (LiteVGGT, sections 3.3-3.4).

`MergeConfig()` is the paper's method: GA map = 0.7 * norm(grad) + 0.3 * norm(var), the top 10% of
patch tokens per frame protected, one destination per 2x2 cell in frames >= 1, all first-frame
tokens destinations, the plan recomputed every 6 global layers (0, 6, 12, 18) and reused in between;
with one change of order that makes every plan constant-size (``protection="anchors_first"``: the
cell destinations are picked before the protected tokens, so a cell is never left without one).
``MergeConfig.paper()`` is the paper's order exactly (``protection="protect_first"``).
``MergeConfig.official()`` (method ``"official"``) reproduces the official code's plans token for
token, bugs included (`litevggt.merge.official`): use it with the official checkpoint only.

Layer indices here are *global-attention* layer indices (0 .. depth-1 of the aggregator's global
blocks), not block indices of the whole aggregator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

from ..validation import is_finite_real, is_plain_int, require


@dataclass(frozen=True)
class MethodSpec:
    """What a merge method does: the one table that tells the methods apart (read by the plan code,
    the adapter and the cost model through ``MergeConfig.spec``)."""

    merges: bool  # any layer attends over merged tokens
    uses_scores: bool  # the partition needs the GA map
    protects: bool  # protect_ratio applies (the top-k GA tokens are kept as themselves)
    anchor_key: str | None  # how a cell's destination is chosen: "score" (lowest GA) | "random"
    redraw_partition: bool  # a new partition at every plan (random anchors), not once per forward
    draws: bool  # needs a random generator
    official_compatible: bool = False  # the official code's GA map, partition, matching and unmerge,
    # bugs included (merge/official.py), for the official checkpoint


METHODS: dict[str, MethodSpec] = {
    "ga": MethodSpec(merges=True, uses_scores=True, protects=True, anchor_key="score", redraw_partition=False, draws=False),
    "official": MethodSpec(
        merges=True,
        uses_scores=True,
        protects=True,
        anchor_key="score",
        redraw_partition=False,
        draws=False,
        official_compatible=True,
    ),
    "naive": MethodSpec(merges=True, uses_scores=False, protects=False, anchor_key="random", redraw_partition=True, draws=True),
    "none": MethodSpec(merges=False, uses_scores=False, protects=False, anchor_key=None, redraw_partition=False, draws=False),
}


@dataclass(frozen=True)
class MergeConfig:
    """How (and whether) global attention merges tokens.

    Attributes:
        method: ``"ga"`` (the paper: GA-guided protection and anchors), ``"official"`` (the
            official code's plans, bugs included, for the official checkpoint; see
            `litevggt.merge.official`: ``protection`` does not apply, ``specials_absorb``,
            ``matching`` and ``frame_window`` must keep their defaults), ``"naive"`` (a uniformly
            random destination per cell, no protection; the baseline of section 3.2) or ``"none"``
            (no merging; the model equals vanilla VGGT).
        grad_weight: weight alpha of the normalised Sobel-gradient map in the GA map (official: 0.7).
        var_weight: weight beta of the normalised token-variance map in the GA map (official: 0.3).
        var_window: side of the (odd) local window on the patch grid over which token variance is
            taken.
        var_proj_dim: tokens are projected to this many channels by a fixed, seeded random matrix
            before the variance (for speed); 0 = use all channels.
        protect_ratio: fraction of patch tokens per frame (the top GA scores, ``floor(ratio*Hp*Wp)``
            tokens) that are never merged. Used by ``"ga"`` only; ``"naive"`` protects nothing.
        anchor_stride: cell size ``(rows, cols)`` on the patch grid; frames >= 1 get one destination
            per cell. At grid sizes that are not multiples, the last row/column of cells is partial.
            Any two-int sequence is taken and stored as a tuple (YAML and JSON configs give lists);
            anything else (one int, three ints, floats, bools) is refused.
        recompute_layers: global layers at which the plan (partition + matching) is rebuilt; the
            layers in between reuse the latest plan. Strictly increasing, first entry ==
            ``start_layer``. ``None`` = no caching: a fresh plan at every merged layer.
        start_layer: global layers before it attend over all tokens (no merging).
        size_weighted: add log(cluster size) to each merged key's logit (ToMe's proportional
            attention; beyond the paper, off by default).
        size_weighted_mode: how the log(size) term (and the mask of padding slots) reaches
            attention: ``"mask"`` (an additive ``attn_mask``), ``"channel"`` (one extra head channel:
            1 on the query side, log(size)*sqrt(d) on the key side, 0 on the value side, padded to a
            multiple of 8, so mask-free flash kernels stay usable) or ``"auto"`` (channel on CUDA,
            mask elsewhere). Both give the same result up to rounding.
        specials_absorb: special tokens (camera + registers) are destinations that sources may
            merge into (the official code's behaviour, default). False keeps them as themselves,
            outside the matching.
        seed: seeds the variance projection and naive's random anchors (explicit generators only).
        match_chunk_size: sources scored per chunk in the similarity search; ``None`` = adaptive
            (a fixed budget of score elements per chunk).
        matching: ``"cosine"`` (the method: each source goes to its most cosine-similar absorber)
            or ``"random"`` (a control for fidelity studies: a uniformly random absorber of the
            same scene, drawn with the context's seeded generator).
        protection: the order of the partition's two rules. ``"protect_first"`` (the paper):
            protect the top ``protect_ratio`` GA tokens of each frame, then pick each cell's
            destination among its unprotected tokens (a fully protected cell has none, so items
            of a batch can keep different counts: padding and a host synchronisation).
            ``"anchors_first"``: pick every cell's destination first, then protect the top
            ``protect_ratio`` GA tokens among the others; every frame keeps exactly
            ``k + cells`` tokens, known on the host (no padding, no sync; CUDA-graph and
            compile friendly). The default: its fidelity equals the paper's order within noise
            (docs/performance.md, "Constant-size plans"); ``MergeConfig.paper()`` gives the paper's order.
        frame_window: experiment beyond the paper: a source may only merge into destinations of
            frames within +-window of its own frame, frame 0 always allowed. ``None`` = all frames.
    """

    method: str = "ga"
    grad_weight: float = 0.7
    var_weight: float = 0.3
    var_window: int = 3
    var_proj_dim: int = 32
    protect_ratio: float = 0.1
    anchor_stride: tuple[int, int] = (2, 2)
    recompute_layers: tuple[int, ...] | None = (0, 6, 12, 18)
    start_layer: int = 0
    size_weighted: bool = False
    size_weighted_mode: str = "auto"
    specials_absorb: bool = True
    seed: int = 0
    match_chunk_size: int | None = None
    frame_window: int | None = None
    matching: str = "cosine"
    protection: str = "anchors_first"

    def __post_init__(self) -> None:
        require(self.method in METHODS, f"MergeConfig.method must be one of {tuple(METHODS)}; got {self.method!r}")
        for name in ("grad_weight", "var_weight"):
            v = getattr(self, name)
            require(is_finite_real(v) and v >= 0, f"MergeConfig.{name} must be a finite number >= 0; got {v!r}")
        require(
            self.grad_weight + self.var_weight > 0,
            "MergeConfig.grad_weight and var_weight must not both be 0; "
            f"got grad_weight={self.grad_weight!r}, var_weight={self.var_weight!r}",
        )
        require(
            is_plain_int(self.var_window) and self.var_window >= 1 and self.var_window % 2 == 1,
            f"MergeConfig.var_window must be an odd int >= 1; got {self.var_window!r}",
        )
        require(
            is_plain_int(self.var_proj_dim) and self.var_proj_dim >= 0,
            f"MergeConfig.var_proj_dim must be an int >= 0 (0 = no projection); got {self.var_proj_dim!r}",
        )
        require(
            is_finite_real(self.protect_ratio) and 0 <= self.protect_ratio < 1,
            f"MergeConfig.protect_ratio must be a number in [0, 1); got {self.protect_ratio!r}",
        )
        stride = self.anchor_stride
        require(
            isinstance(stride, (tuple, list)) and len(stride) == 2 and all(is_plain_int(s) and s >= 1 for s in stride),
            f"MergeConfig.anchor_stride must be two ints >= 1 (rows, cols); got {stride!r}",
        )
        object.__setattr__(self, "anchor_stride", (int(stride[0]), int(stride[1])))
        require(
            is_plain_int(self.start_layer) and self.start_layer >= 0,
            f"MergeConfig.start_layer must be an int >= 0; got {self.start_layer!r}",
        )
        self._check_recompute_layers()
        for name in ("size_weighted", "specials_absorb"):
            require(isinstance(getattr(self, name), bool), f"MergeConfig.{name} must be a bool; got {getattr(self, name)!r}")
        require(is_plain_int(self.seed) and self.seed >= 0, f"MergeConfig.seed must be an int >= 0; got {self.seed!r}")
        require(
            self.match_chunk_size is None or (is_plain_int(self.match_chunk_size) and self.match_chunk_size >= 1),
            f"MergeConfig.match_chunk_size must be None (adaptive) or an int >= 1; got {self.match_chunk_size!r}",
        )
        require(
            self.size_weighted_mode in ("auto", "mask", "channel"),
            f"MergeConfig.size_weighted_mode must be 'auto', 'mask' or 'channel'; got {self.size_weighted_mode!r}",
        )
        require(
            self.matching in ("cosine", "random"), f"MergeConfig.matching must be 'cosine' or 'random'; got {self.matching!r}"
        )
        require(
            self.protection in ("protect_first", "anchors_first"),
            f"MergeConfig.protection must be 'protect_first' or 'anchors_first'; got {self.protection!r}",
        )
        require(
            self.frame_window is None or (is_plain_int(self.frame_window) and self.frame_window >= 0),
            f"MergeConfig.frame_window must be None (all frames) or an int >= 0; got {self.frame_window!r}",
        )
        if self.spec.official_compatible:
            unsupported = {
                "specials_absorb": (self.specials_absorb, True),
                "matching": (self.matching, "cosine"),
                "frame_window": (self.frame_window, None),
            }
            for name, (value, official) in unsupported.items():
                require(
                    value == official,
                    f"MergeConfig.{name} must be {official!r} with method 'official' (the "
                    f"official code has no such option); got {value!r}",
                )

    def _check_recompute_layers(self) -> None:
        """None (every layer), or strictly increasing ints from start_layer (stored as a tuple)."""
        layers = self.recompute_layers
        if layers is None:
            return
        require(
            isinstance(layers, (tuple, list)) and len(layers) > 0 and all(is_plain_int(i) for i in layers),
            f"MergeConfig.recompute_layers must be None (every layer) or a non-empty tuple of ints; got {layers!r}",
        )
        layers = tuple(int(i) for i in layers)
        require(
            all(a < b for a, b in zip(layers, layers[1:])),
            f"MergeConfig.recompute_layers must be strictly increasing; got {layers!r}",
        )
        require(
            layers[0] == self.start_layer,
            "MergeConfig.recompute_layers must start at start_layer (the first merged layer builds "
            f"the plan; earlier layers do not merge); got {layers!r} with start_layer={self.start_layer}",
        )
        object.__setattr__(self, "recompute_layers", layers)

    # ------------------------------------------------------------------ derived
    @property
    def spec(self) -> MethodSpec:
        """What the method does (see `METHODS`)."""
        return METHODS[self.method]

    @property
    def enabled(self) -> bool:
        """Whether any layer merges."""
        return self.spec.merges

    @property
    def uses_scores(self) -> bool:
        """Whether the partition needs a GA map (method ``"ga"``)."""
        return self.spec.uses_scores

    @property
    def needs_generator(self) -> bool:
        """Whether building a plan draws random numbers (naive anchors, random matching)."""
        return self.spec.draws or self.matching == "random"

    @property
    def effective_protect_ratio(self) -> float:
        """The protection actually applied: ``protect_ratio`` for ``"ga"``, 0 otherwise."""
        return float(self.protect_ratio) if self.spec.protects else 0.0

    def num_protected(self, num_patches: int) -> int:
        """Protected patch tokens per frame: ``floor(protect_ratio * num_patches)``.

        A relative epsilon keeps the floor exact where the product is an integer in exact
        arithmetic (0.29 * 100 is 28.999999999999996 in floats). Method ``"official"``: the
        official ``max(1, int(num_patches * protect_ratio))``, no epsilon.
        """
        if self.spec.official_compatible:
            return max(1, int(num_patches * self.protect_ratio))
        return int(math.floor(self.effective_protect_ratio * num_patches * (1 + 1e-12)))

    def merges_at(self, layer: int) -> bool:
        """Whether global layer ``layer`` attends over merged tokens."""
        require(is_plain_int(layer) and layer >= 0, f"layer must be an int >= 0; got {layer!r}")
        return self.enabled and layer >= self.start_layer

    def recompute_at(self, layer: int) -> bool:
        """Whether global layer ``layer`` builds a fresh plan (otherwise it reuses the cached one)."""
        if not self.merges_at(layer):
            return False
        return self.recompute_layers is None or layer in self.recompute_layers

    def plan_layer(self, layer: int) -> int | None:
        """The global layer whose plan ``layer`` uses (``None`` where it does not merge)."""
        if not self.merges_at(layer):
            return None
        if self.recompute_layers is None:
            return layer
        return max(i for i in self.recompute_layers if i <= layer)

    def replace(self, **changes: Any) -> "MergeConfig":
        return replace(self, **changes)

    # ------------------------------------------------------------------ presets
    @classmethod
    def paper(cls, **overrides: Any) -> "MergeConfig":
        """The paper's method exactly: protection first, then anchors among the unprotected tokens
        (plans at global layers 0, 6, 12, 18)."""
        return cls(**{"protection": "protect_first", **overrides})

    @classmethod
    def official(cls, **overrides: Any) -> "MergeConfig":
        """The official code's plans, token for token (method ``"official"``, bugs included; see
        `litevggt.merge.official`), recomputed at global layers 0, 6, 15, 20: for the official
        (Transformer-Engine) LiteVGGT checkpoint, which was fine-tuned with them."""
        return cls(**{"method": "official", "recompute_layers": (0, 6, 15, 20), "protection": "protect_first", **overrides})

    @classmethod
    def every_layer(cls, **overrides: Any) -> "MergeConfig":
        """GA merging with no plan cache: a fresh plan at every merged layer."""
        kwargs: dict[str, Any] = {"recompute_layers": None, **overrides}
        return cls(**kwargs)

    @classmethod
    def once(cls, **overrides: Any) -> "MergeConfig":
        """One plan, built at the first merged layer and reused by every later layer."""
        start = overrides.get("start_layer", 0)
        return cls(**{"recompute_layers": (start,), **overrides})

    @classmethod
    def naive(cls, **overrides: Any) -> "MergeConfig":
        """The naive baseline: a random destination per cell, no protection, a plan at every layer."""
        return cls(**{"method": "naive", "protect_ratio": 0.0, "recompute_layers": None, **overrides})

    @classmethod
    def none(cls, **overrides: Any) -> "MergeConfig":
        """No merging: global attention over all tokens (vanilla VGGT)."""
        return cls(**{"method": "none", **overrides})

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> "MergeConfig":
        presets: dict[str, Any] = {
            "default": cls,
            "paper": cls.paper,
            "official": cls.official,
            "every_layer": cls.every_layer,
            "once": cls.once,
            "naive": cls.naive,
            "none": cls.none,
        }
        if name not in presets:
            raise ValueError(f"unknown merge preset {name!r}; expected one of {sorted(presets)}")
        return presets[name](**overrides)

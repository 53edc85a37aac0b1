"""Architecture configuration of VGGT as frozen dataclasses.

`VGGTConfig()` is VGGT-1B (the official checkpoint's architecture); `VGGTConfig.tiny()` is a
random-weight model for tests and demos; `VGGTConfig.from_upstream(...)` mirrors any model built
from upstream-style constructor arguments (the ``modules`` section of a ``tiny_config.json``).
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any, Mapping

from .validation import require


def _positive_int(name: str, value: Any) -> None:
    require(isinstance(value, int) and not isinstance(value, bool) and value > 0, f"{name} must be a positive int; got {value!r}")


@dataclass(frozen=True)
class DinoConfig:
    """The DINOv2 ViT patch embedder inside the aggregator (ViT-L/14 with 4 registers for VGGT-1B)."""

    img_size: int = 518  # size the stored pos_embed grid was trained for (grid = img_size // patch)
    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int = 4
    init_values: float = 1.0  # LayerScale init (the checkpoint stores trained values)
    interpolate_antialias: bool = True
    interpolate_offset: float = 0.0
    norm_eps: float = 1e-6  # every LayerNorm inside the ViT

    def __post_init__(self) -> None:
        for name in ("img_size", "embed_dim", "depth", "num_heads"):
            _positive_int(f"DinoConfig.{name}", getattr(self, name))
        require(
            self.embed_dim % self.num_heads == 0,
            f"DinoConfig.embed_dim ({self.embed_dim}) must be divisible by num_heads ({self.num_heads})",
        )
        require(self.num_register_tokens >= 0, "DinoConfig.num_register_tokens must be >= 0")


@dataclass(frozen=True)
class CameraHeadConfig:
    trunk_depth: int = 4
    num_heads: int = 16
    mlp_ratio: float = 4.0
    init_values: float = 0.01
    num_iterations: int = 4  # refinement iterations in forward
    trans_act: str = "linear"
    quat_act: str = "linear"
    fl_act: str = "relu"

    def __post_init__(self) -> None:
        _positive_int("CameraHeadConfig.trunk_depth", self.trunk_depth)
        _positive_int("CameraHeadConfig.num_heads", self.num_heads)
        _positive_int("CameraHeadConfig.num_iterations", self.num_iterations)
        for name in ("trans_act", "quat_act", "fl_act"):
            require(
                getattr(self, name) in ("linear", "relu", "exp", "inv_log"),
                f"CameraHeadConfig.{name} must be one of linear, relu, exp, inv_log; got {getattr(self, name)!r}",
            )


@dataclass(frozen=True)
class DPTConfig:
    """Shared by the depth head, the point head and the track head's feature extractor."""

    features: int = 256
    out_channels: tuple[int, int, int, int] = (256, 512, 1024, 1024)
    pos_embed: bool = True  # sin/cos position embedding inside the depth/point heads

    def __post_init__(self) -> None:
        _positive_int("DPTConfig.features", self.features)
        require(len(self.out_channels) == 4, f"DPTConfig.out_channels needs 4 entries; got {self.out_channels!r}")
        object.__setattr__(self, "out_channels", tuple(int(c) for c in self.out_channels))


@dataclass(frozen=True)
class TrackHeadConfig:
    features: int = 128
    out_channels: tuple[int, int, int, int] = (256, 512, 1024, 1024)  # of its DPT feature extractor
    iters: int = 4
    predict_conf: bool = True
    stride: int = 2
    corr_levels: int = 7
    corr_radius: int = 4
    hidden_size: int = 384

    def __post_init__(self) -> None:
        for name in ("features", "iters", "stride", "corr_levels", "corr_radius", "hidden_size"):
            _positive_int(f"TrackHeadConfig.{name}", getattr(self, name))
        require(len(self.out_channels) == 4, f"TrackHeadConfig.out_channels needs 4 entries; got {self.out_channels!r}")
        object.__setattr__(self, "out_channels", tuple(int(c) for c in self.out_channels))


PATCH_EMBEDS = ("dinov2", "conv")  # VGGTConfig.patch_embed
# Upstream's aggregator `patch_embed` names of the DINOv2 register ViTs (any name containing "conv"
# selects upstream's plain Conv2d patch embed instead).
UPSTREAM_DINO_PATCH_EMBEDS = ("dinov2_vitl14_reg", "dinov2_vitb14_reg", "dinov2_vits14_reg", "dinov2_vitg2_reg")


@dataclass(frozen=True)
class VGGTConfig:
    """Architecture of a VGGT model. The defaults are VGGT-1B.

    ``intermediate_layer_idx`` is defined once here: the DPT heads read these aggregator layers
    and the lean aggregator keeps only them (plus the last layer, read by the camera head).
    """

    img_size: int = 518
    patch_size: int = 14
    embed_dim: int = 1024
    depth: int = 24  # alternating (frame, global) block pairs
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int = 4
    qk_norm: bool = True
    rope_freq: float = 100.0  # 2D RoPE base; <= 0 disables RoPE
    init_values: float = 0.01
    aa_order: tuple[str, ...] = ("frame", "global")
    aa_block_size: int = 1
    intermediate_layer_idx: tuple[int, ...] = (4, 11, 17, 23)
    keep_all_layers: bool = False  # True reproduces upstream's 24 kept outputs (memory-hungry)
    frames_chunk_size: int = 8  # frames per chunk in the DPT heads
    # aggregator.patch_embed: "dinov2" (the DINOv2 register ViT described by `dino`; VGGT-1B) or
    # "conv" (upstream's patch_embed="conv": one strided Conv2d, keys patch_embed.proj.*; `dino` is
    # then unused). The ImageNet input normalisation applies to both.
    patch_embed: str = "dinov2"
    dino: DinoConfig = field(default_factory=DinoConfig)
    camera: CameraHeadConfig = field(default_factory=CameraHeadConfig)
    dpt: DPTConfig = field(default_factory=DPTConfig)
    track: TrackHeadConfig = field(default_factory=TrackHeadConfig)
    enable_camera: bool = True
    enable_depth: bool = True
    enable_point: bool = True
    enable_track: bool = True

    def __post_init__(self) -> None:
        for name in ("img_size", "patch_size", "embed_dim", "depth", "num_heads", "aa_block_size", "frames_chunk_size"):
            _positive_int(f"VGGTConfig.{name}", getattr(self, name))
        require(
            self.embed_dim % self.num_heads == 0,
            f"VGGTConfig.embed_dim ({self.embed_dim}) must be divisible by num_heads ({self.num_heads})",
        )
        require(
            self.img_size % self.patch_size == 0,
            f"VGGTConfig.img_size ({self.img_size}) must be a multiple of patch_size ({self.patch_size}); "
            f"nearest: {max(self.patch_size, round(self.img_size / self.patch_size) * self.patch_size)}",
        )
        head_dim = self.embed_dim // self.num_heads
        require(self.rope_freq <= 0 or head_dim % 4 == 0, f"2D RoPE needs a head dim divisible by 4; got {head_dim}")
        require(
            self.depth % self.aa_block_size == 0,
            f"VGGTConfig.depth ({self.depth}) must be a multiple of aa_block_size ({self.aa_block_size})",
        )
        object.__setattr__(self, "aa_order", tuple(self.aa_order))
        require(
            sorted(self.aa_order) == ["frame", "global"],
            f"VGGTConfig.aa_order must be ('frame', 'global') or ('global', 'frame'); got {self.aa_order!r}",
        )
        idx = tuple(int(i) for i in self.intermediate_layer_idx)
        object.__setattr__(self, "intermediate_layer_idx", idx)
        require(len(idx) == 4, f"VGGTConfig.intermediate_layer_idx needs 4 layers (DPT taps); got {idx!r}")
        n_out = self.depth
        require(all(0 <= i < n_out for i in idx), f"VGGTConfig.intermediate_layer_idx {idx} must lie in [0, {n_out})")
        require(
            self.patch_embed in PATCH_EMBEDS,
            f"VGGTConfig.patch_embed must be one of {', '.join(map(repr, PATCH_EMBEDS))}; got {self.patch_embed!r}",
        )
        require(
            self.patch_embed != "dinov2" or self.dino.img_size % self.patch_size == 0,
            f"DinoConfig.img_size ({self.dino.img_size}) must be a multiple of patch_size ({self.patch_size})",
        )
        require(
            self.patch_embed != "dinov2" or self.dino.embed_dim == self.embed_dim,
            f"DinoConfig.embed_dim ({self.dino.embed_dim}) must equal VGGTConfig.embed_dim ({self.embed_dim})",
        )
        require(
            self.camera.num_heads > 0 and (2 * self.embed_dim) % self.camera.num_heads == 0,
            f"camera head dim 2*embed_dim={2 * self.embed_dim} must be divisible by its num_heads",
        )

    # ------------------------------------------------------------------ derived quantities
    @property
    def patch_start_idx(self) -> int:
        """Number of special tokens per frame (1 camera + R registers)."""
        return 1 + self.num_register_tokens

    def tokens_per_frame(self, height: int, width: int) -> tuple[int, int, int]:
        """(Hp, Wp, P) of a ``height`` x ``width`` frame: the patch grid and the tokens per frame."""
        h, w = height // self.patch_size, width // self.patch_size
        return h, w, self.patch_start_idx + h * w

    @property
    def num_aggregator_outputs(self) -> int:
        """One output per (frame, global) block pair."""
        return self.depth

    @property
    def kept_layers(self) -> tuple[int, ...]:
        """Aggregator outputs the heads read: the DPT taps and the last layer (camera head)."""
        if self.keep_all_layers:
            return tuple(range(self.num_aggregator_outputs))
        return tuple(sorted(set(self.intermediate_layer_idx) | {self.num_aggregator_outputs - 1}))

    # ------------------------------------------------------------------ presets and io
    @classmethod
    def vggt_1b(cls, **overrides: Any) -> "VGGTConfig":
        """VGGT-1B, the architecture of ``facebook/VGGT-1B``."""
        return cls(**overrides)

    @classmethod
    def tiny(cls, **overrides: Any) -> "VGGTConfig":
        """A ~1.3M-parameter random-weight model (the parity vectors' architecture) for CPU tests."""
        track = TrackHeadConfig(features=16, out_channels=(8, 16, 32, 32), corr_levels=3, corr_radius=2, hidden_size=16)
        return cls(**{**_small(56, 64, 4, 2, (0, 1, 2, 3), dino_depth=2, features=16), "track": track, **overrides})

    @classmethod
    def micro(cls, **overrides: Any) -> "VGGTConfig":
        """The ~4M-parameter model of the shipped ``micro`` checkpoint (112 px; ``configs/train-micro.json``)."""
        return cls(**{**_small(112, 112, 6, 4, (1, 3, 4, 5), dino_depth=3, features=32), "enable_track": False, **overrides})

    @classmethod
    def preset(cls, name: str) -> "VGGTConfig":
        presets = {"vggt-1b": cls.vggt_1b, "tiny": cls.tiny, "micro": cls.micro}
        if name not in presets:
            raise ValueError(f"unknown VGGT preset {name!r}; expected one of {sorted(presets)}")
        return presets[name]()

    def replace(self, **changes: Any) -> "VGGTConfig":
        return replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "VGGTConfig":
        sub = {"dino": DinoConfig, "camera": CameraHeadConfig, "dpt": DPTConfig, "track": TrackHeadConfig}
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown VGGTConfig fields {sorted(unknown)}")
        kw = dict(d)
        for key, klass in sub.items():
            if key in kw and isinstance(kw[key], Mapping):
                kw[key] = klass(**kw[key])
        return cls(**kw)

    @classmethod
    def from_json(cls, path: str | os.PathLike) -> "VGGTConfig":
        with open(path) as f:
            return cls.from_dict(json.load(f))

    @classmethod
    def from_upstream(cls, source: str | os.PathLike | Mapping[str, Any]) -> "VGGTConfig":
        """Build a config from upstream constructor arguments.

        Args:
            source: a path to a JSON file or a dict in the format of the parity vectors'
                ``tiny_config.json``: ``{"modules": {"aggregator": {"args": {...}},
                "patch_embed_dinov2": {"args": ...}, "camera_head": ..., "depth_head": ...,
                "point_head": ..., "track_head": ..., "track_head.feature_extractor": ...}}``.
                A dict holding the ``modules`` mapping directly is accepted too. A missing head
                module means that head is disabled. The aggregator's ``patch_embed`` picks the
                patch embed as upstream does: a name containing ``"conv"`` gives
                ``patch_embed="conv"`` (and then no ``patch_embed_dinov2`` module may be given);
                a DINOv2 register-ViT name gives ``"dinov2"`` (a variant other than ViT-L/14 only
                with a ``patch_embed_dinov2`` module holding its arguments).

        Raises:
            ValueError: an unknown ``patch_embed`` kind, or any option litevggt does not build.
        """
        if not isinstance(source, Mapping):
            with open(source) as f:
                source = json.load(f)
        modules = source.get("modules", source)
        if "aggregator" not in modules:
            raise ValueError(
                f"upstream config must have a 'modules' section with an 'aggregator' entry; got keys {sorted(modules)}"
            )

        def args(name: str) -> dict[str, Any] | None:
            m = modules.get(name)
            if m is None:
                return None
            return dict(m.get("args", m))

        agg = args("aggregator")
        assert agg is not None
        upstream_pe = agg.get("patch_embed", "dinov2_vitl14_reg")
        dino_a = args("patch_embed_dinov2")
        if not isinstance(upstream_pe, str):
            raise ValueError(f"aggregator patch_embed must be a string; got {upstream_pe!r}")
        if "conv" in upstream_pe:  # upstream's own test: any name containing "conv"
            patch_embed = "conv"
            if dino_a is not None:
                raise ValueError(
                    f"aggregator patch_embed={upstream_pe!r} builds no DINOv2 encoder, but the config "
                    "has a 'patch_embed_dinov2' module; remove one of them"
                )
        elif upstream_pe in UPSTREAM_DINO_PATCH_EMBEDS:
            patch_embed = "dinov2"
            if upstream_pe != "dinov2_vitl14_reg" and dino_a is None:
                raise ValueError(
                    f"aggregator patch_embed={upstream_pe!r} needs a 'patch_embed_dinov2' module with "
                    "its constructor arguments (only the ViT-L/14 defaults are built in)"
                )
        else:
            raise ValueError(
                f"unknown aggregator patch_embed {upstream_pe!r}; expected 'conv' or one of "
                f"{', '.join(map(repr, UPSTREAM_DINO_PATCH_EMBEDS))}"
            )
        for flag in ("qkv_bias", "proj_bias", "ffn_bias"):
            if not agg.get(flag, True):
                raise ValueError(f"aggregator {flag}=False is not supported (VGGT always uses biases)")
        embed_dim = int(agg.get("embed_dim", 1024))
        if patch_embed == "conv":  # unused; the default keeps the config printable and comparable
            dino = DinoConfig()
        elif dino_a is None:  # upstream ViT-L/14 reg defaults
            dino = DinoConfig(img_size=int(agg.get("img_size", 518)), embed_dim=embed_dim)
        else:
            if int(dino_a.get("patch_size", agg.get("patch_size", 14))) != int(agg.get("patch_size", 14)):
                raise ValueError("patch_embed_dinov2.patch_size must equal aggregator.patch_size")
            if dino_a.get("ffn_layer", "mlp") != "mlp" or dino_a.get("block_chunks", 0) != 0 or dino_a.get("qk_norm", False):
                raise ValueError("only the plain-Mlp, block_chunks=0, no-qk-norm DINOv2 is supported")
            names: tuple[str, ...] = ("img_size", "embed_dim", "depth", "num_heads", "mlp_ratio", "num_register_tokens")
            names += ("init_values", "interpolate_antialias", "interpolate_offset")
            dino = DinoConfig(**{"embed_dim": embed_dim, **_take(dino_a, DinoConfig, names)})
        cam_a, depth_a, point_a = args("camera_head"), args("depth_head"), args("point_head")
        track_a, track_fe = args("track_head"), args("track_head.feature_extractor")
        taps: set[tuple[int, ...]] = set()
        dpt_cfgs: set[tuple] = set()
        for name, a in (("depth_head", depth_a), ("point_head", point_a)):
            if a is None:
                continue
            taps.add(tuple(a.get("intermediate_layer_idx", (4, 11, 17, 23))))
            dpt_cfgs.add(
                (
                    int(a.get("features", 256)),
                    tuple(a.get("out_channels", (256, 512, 1024, 1024))),
                    bool(a.get("pos_embed", True)),
                )
            )
            expected = {"depth_head": (2, "exp"), "point_head": (4, "inv_log")}[name]
            got = (int(a.get("output_dim", 4)), a.get("activation", "inv_log"))
            if got != expected or a.get("conf_activation", "expp1") != "expp1":
                raise ValueError(f"{name}: output_dim/activation {got} not supported; expected {expected} with expp1")
        if track_a is not None:
            fe = track_fe or {}
            taps.add(tuple(fe.get("intermediate_layer_idx", (4, 11, 17, 23))))
        if len(taps) > 1:
            raise ValueError(
                f"the heads read different aggregator layers {sorted(taps)}; litevggt "
                "defines intermediate_layer_idx once for all heads"
            )
        if len(dpt_cfgs) > 1:
            raise ValueError(f"depth_head and point_head differ in features/out_channels/pos_embed: {dpt_cfgs}")
        dpt = DPTConfig(*next(iter(dpt_cfgs))) if dpt_cfgs else DPTConfig()
        camera = CameraHeadConfig()
        if cam_a is not None:
            if cam_a.get("pose_encoding_type", "absT_quaR_FoV") != "absT_quaR_FoV":
                raise ValueError("only the absT_quaR_FoV pose encoding is supported")
            if int(cam_a.get("dim_in", 2 * embed_dim)) != 2 * embed_dim:
                raise ValueError("camera_head.dim_in must be 2 * aggregator.embed_dim")
            names = ("trunk_depth", "num_heads", "mlp_ratio", "init_values", "trans_act", "quat_act", "fl_act")
            camera = CameraHeadConfig(**_take(cam_a, CameraHeadConfig, names))
        track = TrackHeadConfig()
        if track_a is not None:
            names = ("features", "iters", "predict_conf", "stride", "corr_levels", "corr_radius", "hidden_size")
            track = TrackHeadConfig(
                **_take(track_a, TrackHeadConfig, names), **_take(track_fe or {}, TrackHeadConfig, ("out_channels",))
            )
        names = ("img_size", "patch_size", "depth", "num_heads", "mlp_ratio", "num_register_tokens", "qk_norm", "rope_freq")
        names += ("init_values", "aa_order", "aa_block_size")
        return cls(
            **_take(agg, cls, names),
            embed_dim=embed_dim,
            intermediate_layer_idx=next(iter(taps)) if taps else (4, 11, 17, 23),
            patch_embed=patch_embed,
            dino=dino,
            camera=camera,
            dpt=dpt,
            track=track,
            enable_camera=cam_a is not None,
            enable_depth=depth_a is not None,
            enable_point=point_a is not None,
            enable_track=track_a is not None,
        )


def _small(
    img_size: int, dim: int, depth: int, heads: int, taps: tuple[int, ...], dino_depth: int, features: int
) -> dict[str, Any]:
    """The fields of a small preset (tiny, micro): DPT channels ``features * (1/2, 1, 2, 2)``."""
    return {
        "img_size": img_size,
        "embed_dim": dim,
        "depth": depth,
        "num_heads": heads,
        "intermediate_layer_idx": taps,
        "dino": DinoConfig(img_size=img_size, embed_dim=dim, depth=dino_depth, num_heads=heads),
        "camera": CameraHeadConfig(trunk_depth=2, num_heads=heads),
        "dpt": DPTConfig(features=features, out_channels=(features // 2, features, 2 * features, 2 * features)),
    }


def _take(args: Mapping[str, Any], cls: type, names: tuple[str, ...]) -> dict[str, Any]:
    """The upstream constructor arguments `names` that `args` gives, cast to the type of `cls`'s default for
    each (absent ones keep our defaults, which are upstream's)."""
    defaults: dict[str, Any] = {f.name: f.default for f in fields(cls)}
    out: dict[str, Any] = {}
    for name in names:
        if name in args:
            kind = type(defaults[name])
            out[name] = tuple(args[name]) if kind is tuple else kind(args[name])
    return out

"""VGGT's training loss (upstream ``training/loss.py``, ``MultitaskLoss``), reproduced value for value.

Three terms, each switched on by its configuration:

- **camera**: the 9-number pose encoding of every camera-head iteration against the ground truth's,
  split into translation (3), rotation quaternion (4) and field of view (2); L1 per component or the L2
  norm per part; iteration ``i`` of ``n`` weighted ``gamma ** (n - 1 - i)``, the sum divided by ``n``;
  ``loss_camera = w_T * loss_T + w_R * loss_R + w_FL * loss_FL``. Only batch items whose *first* frame has
  more than 100 valid pixels take part.
- **depth** and **point**: the confidence-weighted regression ``gamma * |pred - gt| * conf - alpha * log(conf)``
  over the valid pixels (``loss_conf_*``), the plain distance ``|pred - gt|`` (``loss_reg_*``), both
  optionally cut at a quantile (``valid_range``), and a multi-scale gradient loss (``loss_grad_*``): finite
  differences of the masked error (``grad``) or the angle between surface normals (``normal``), either of
  them optionally confidence-weighted (``+conf``). A batch with fewer than 100 valid pixels gives zeros.

``objective = camera.weight * loss_camera + depth.weight * (conf + reg + grad)_depth
+ point.weight * (conf + reg + grad)_point``.

The loss expects the ground truth **already normalised** by
`litevggt.train.normalize_camera_extrinsics_and_points_batch`, as upstream's trainer does before it
calls the loss; the loss itself never normalises.

Every NaN/inf in a ground truth or a per-pixel loss is replaced by 0 and the values are clamped to
``[-100, 100]`` where upstream does so (ground-truth depths and points included).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any, Callable, Dict, Mapping, Optional, Sequence, Tuple, Union

import torch
import torch.nn.functional as F
from torch import Tensor

from ..utils.geometry import extri_intri_to_pose_encoding
from .normalization import zero_non_finite

__all__ = [
    "CameraLossConfig",
    "DenseLossConfig",
    "MultitaskLoss",
    "camera_loss",
    "regression_loss",
    "gradient_loss",
    "normal_loss",
    "point_map_to_normal",
    "filter_by_quantile",
]

MIN_VALID_PIXELS = 100  # a frame 0 (camera) or a batch (depth, point) with fewer valid pixels is skipped
HARD_MAX = 100.0  # per-element clamp of ground truths and per-pixel losses
QUANTILE_MIN_ELEMENTS = 1000  # quantile filtering needs more elements than this (before and after)
NORMAL_MIN_VALID = 10  # the normal loss needs at least this many valid normals
COS_EPS = 1e-8
GRAD_SCALES = 4  # the "grad" loss at strides 1, 2, 4, 8
NORMAL_SCALES = 3  # the "normal" loss at strides 1, 2, 4
# The gradient losses' own confidence weights: upstream never passes the term's gamma/alpha to them.
GRAD_CONF_GAMMA = 1.0
GRAD_CONF_ALPHA = 0.2

GRADIENT_LOSS_FNS = (None, "grad", "grad+conf", "normal", "normal+conf")
CAMERA_LOSS_TYPES = ("l1", "l2")
POSE_ENCODING_TYPES = ("absT_quaR_FoV",)


# ------------------------------------------------------------------------------------------------
# configuration
# ------------------------------------------------------------------------------------------------
def _number(owner: str, name: str, value: Any, minimum: float | None = None) -> None:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or (minimum is not None and value < minimum):
        bound = f" >= {minimum}" if minimum is not None else ""
        raise ValueError(f"{owner}.{name} must be a finite number{bound}; got {value!r}")


@dataclass(frozen=True)
class CameraLossConfig:
    """The camera term (upstream ``compute_camera_loss`` arguments, plus the term's weight).

    Args:
        weight: multiplies ``loss_camera`` in the objective (required, as upstream; 5.0 in ``default.yaml``).
        loss_type: ``"l1"`` (absolute error per component) or ``"l2"`` (Euclidean norm per part).
        gamma: iteration ``i`` of ``n`` is weighted ``gamma ** (n - 1 - i)`` (the last one by 1).
        weight_trans, weight_rot, weight_focal: weights of ``loss_T``, ``loss_R``, ``loss_FL`` in ``loss_camera``.
        pose_encoding_type: only ``"absT_quaR_FoV"``.
    """

    weight: float
    loss_type: str = "l1"
    gamma: float = 0.6
    weight_trans: float = 1.0
    weight_rot: float = 1.0
    weight_focal: float = 0.5
    pose_encoding_type: str = "absT_quaR_FoV"

    def __post_init__(self) -> None:
        for name in ("weight", "gamma", "weight_trans", "weight_rot", "weight_focal"):
            _number("CameraLossConfig", name, getattr(self, name), minimum=0.0)
        if self.loss_type not in CAMERA_LOSS_TYPES:
            raise ValueError(f"CameraLossConfig.loss_type must be one of {CAMERA_LOSS_TYPES}; got {self.loss_type!r}")
        if self.pose_encoding_type not in POSE_ENCODING_TYPES:
            raise ValueError(
                f"CameraLossConfig.pose_encoding_type must be one of {POSE_ENCODING_TYPES}; "
                f"got {self.pose_encoding_type!r}"
            )


@dataclass(frozen=True)
class DenseLossConfig:
    """The depth or the point term (upstream ``compute_depth_loss`` / ``compute_point_loss`` arguments).

    Args:
        weight: multiplies ``conf + reg + grad`` in the objective (required, as upstream).
        gradient_loss_fn: None, ``"grad"``, ``"grad+conf"``, ``"normal"`` or ``"normal+conf"`` (the normal
            losses need 3 channels: point term only).
        valid_range: quantile in ``(0, 1]`` above which per-pixel losses are dropped; ``<= 0`` (upstream's
            default -1) keeps all.
        gamma: weight of ``|pred - gt| * conf`` in ``loss_conf``.
        alpha: weight of ``-log(conf)`` in ``loss_conf``.
    """

    weight: float
    gradient_loss_fn: Optional[str] = None
    valid_range: float = -1.0
    gamma: float = 1.0
    alpha: float = 0.2

    def __post_init__(self) -> None:
        for name in ("weight", "gamma", "alpha"):
            _number("DenseLossConfig", name, getattr(self, name), minimum=0.0)
        _number("DenseLossConfig", "valid_range", self.valid_range)
        if self.valid_range > 1:
            raise ValueError(
                f"DenseLossConfig.valid_range must be in (0, 1] or <= 0 (off); got {self.valid_range!r}"
            )
        if self.gradient_loss_fn not in GRADIENT_LOSS_FNS:
            raise ValueError(
                f"DenseLossConfig.gradient_loss_fn must be one of {GRADIENT_LOSS_FNS}; got {self.gradient_loss_fn!r}"
            )


ConfigLike = Union[None, Mapping[str, Any], CameraLossConfig, DenseLossConfig]


def _make_config(term: str, cls: type, cfg: ConfigLike):
    if cfg is None or isinstance(cfg, cls):
        return cfg
    if not isinstance(cfg, Mapping):
        raise TypeError(f"{term} must be None, a mapping or a {cls.__name__}; got {type(cfg).__name__}")
    accepted = [f.name for f in fields(cls)]
    for key in cfg:
        if key not in accepted:
            raise ValueError(f"{term} config has an unknown key {key!r}; accepted keys: {', '.join(accepted)}")
    if "weight" not in cfg:
        raise ValueError(f"{term} config must set 'weight' (upstream has no default); got keys {sorted(cfg)}")
    return cls(**dict(cfg))


# ------------------------------------------------------------------------------------------------
# pure loss functions
# ------------------------------------------------------------------------------------------------
def _zero_like_graph(x: Tensor) -> Tensor:
    """A scalar 0 attached to ``x``'s graph (upstream's ``(0.0 * x).mean()``)."""
    return (0.0 * x).mean()


def _camera_parts(pred: Tensor, gt: Tensor, loss_type: str) -> Tuple[Tensor, Tensor, Tensor]:
    """Mean translation, rotation and field-of-view errors of ``pred``, ``gt`` ``[N, S, 9]``."""
    diff = pred - gt  # [N, S, 9]
    parts = (diff[..., :3], diff[..., 3:7], diff[..., 7:])
    if loss_type == "l1":
        errs = [p.abs() for p in parts]
    else:
        errs = [torch.linalg.vector_norm(p, dim=-1) for p in parts]  # [N, S] each
    loss_T, loss_R, loss_FL = (zero_non_finite(e, f"camera {n} error") for e, n in zip(errs, ("T", "R", "FL")))
    return loss_T.clamp(max=HARD_MAX).mean(), loss_R.mean(), loss_FL.mean()


def camera_loss(
    pose_enc_list: Sequence[Tensor],
    gt_pose_enc: Tensor,
    valid_items: Tensor,
    config: CameraLossConfig,
) -> Dict[str, Tensor]:
    """The camera term over the camera head's iterations.

    Args:
        pose_enc_list: the iterations, oldest first, each ``[B, S, 9]``.
        gt_pose_enc: ``[B, S, 9]`` ground-truth encoding.
        valid_items: bool ``[B]``: the batch items that take part (all False gives zeros on the graph).
        config: the camera term's configuration.

    Returns:
        ``{"loss_camera", "loss_T", "loss_R", "loss_FL"}`` scalars (``loss_camera`` not yet multiplied by
        ``config.weight``).
    """
    n = len(pose_enc_list)
    any_valid = bool(valid_items.any())
    gt = gt_pose_enc[valid_items]  # [N, S, 9]
    totals = [0.0, 0.0, 0.0]
    for i, pred in enumerate(pose_enc_list):
        w = config.gamma ** (n - 1 - i)
        if any_valid:
            parts = _camera_parts(pred[valid_items], gt, config.loss_type)
        else:
            parts = (_zero_like_graph(pred),) * 3
        totals = [t + p * w for t, p in zip(totals, parts)]
    loss_T, loss_R, loss_FL = (t / n for t in totals)
    loss = loss_T * config.weight_trans + loss_R * config.weight_rot + loss_FL * config.weight_focal
    return {"loss_camera": loss, "loss_T": loss_T, "loss_R": loss_R, "loss_FL": loss_FL}


def filter_by_quantile(
    values: Tensor, valid_range: float, min_elements: int = QUANTILE_MIN_ELEMENTS, hard_max: float = HARD_MAX
) -> Tensor:
    """Drop the per-pixel losses at or above their ``valid_range`` quantile.

    With at most ``min_elements`` values, they are returned untouched. Otherwise they are clamped to
    ``hard_max``, the threshold is the ``k``-th smallest value with ``k = round(valid_range * (n - 1)) + 1``
    (nearest rank, Python's round), and the values strictly below it are kept if there are more than
    ``min_elements`` of them; else all (clamped) values are returned. Upstream subsamples 1M values
    when there are more than 1e8; this function always uses them all.

    Args:
        values: 1-D per-pixel losses.
        valid_range: quantile in ``[0, 1]``.

    Returns:
        1-D tensor of the kept values (on the graph of ``values``).
    """
    n = values.numel()
    if n <= min_elements:
        return values
    values = values.clamp(max=hard_max)
    k = round(float(valid_range) * (n - 1)) + 1
    threshold = torch.kthvalue(values.detach().reshape(-1), k).values.clamp(max=hard_max)
    keep = values < threshold
    if int(keep.sum()) > min_elements:
        return values[keep]
    return values


def _finite_mean(values: Tensor, valid_range: float, name: str, like: Tensor) -> Tensor:
    if values.numel() == 0:
        return _zero_like_graph(like)
    if valid_range > 0:
        values = filter_by_quantile(values, valid_range)
    return zero_non_finite(values, name).mean()


def gradient_loss(
    pred: Tensor, target: Tensor, mask: Tensor, conf: Optional[Tensor] = None,
    gamma: float = GRAD_CONF_GAMMA, alpha: float = GRAD_CONF_ALPHA,
) -> Tensor:
    """Absolute finite differences of the masked error along x and y, per valid pixel-channel.

    A difference counts where both of its pixels are valid and is clamped to 100. With ``conf`` each
    difference becomes ``gamma * d * conf - alpha * log(conf)`` with the confidence of its second pixel,
    and that for *every* pixel pair, valid or not (upstream's rule). The sum is divided by the number of
    valid pixel-channels.

    Args:
        pred, target: ``[N, H, W, C]``.
        mask: bool ``[N, H, W]``.
        conf: ``[N, H, W]`` or None.

    Returns:
        Scalar; 0 (off the graph) when no pixel is valid.
    """
    C = pred.shape[-1]
    m = mask[..., None].expand(-1, -1, -1, C)  # [N, H, W, C]
    err = (pred - target) * m
    dx = (err[:, :, 1:] - err[:, :, :-1]).abs() * (m[:, :, 1:] & m[:, :, :-1])  # [N, H, W-1, C]
    dy = (err[:, 1:] - err[:, :-1]).abs() * (m[:, 1:] & m[:, :-1])  # [N, H-1, W, C]
    dx = dx.clamp(max=HARD_MAX)
    dy = dy.clamp(max=HARD_MAX)
    if conf is not None:
        c = conf[..., None].expand(-1, -1, -1, C)  # [N, H, W, C]
        cx, cy = c[:, :, 1:], c[:, 1:]
        dx = gamma * dx * cx - alpha * torch.log(cx)
        dy = gamma * dy * cy - alpha * torch.log(cy)
    count = m.sum()
    if int(count) == 0:
        return pred.new_zeros(())
    per_image = dx.sum(dim=(1, 2, 3)) + dy.sum(dim=(1, 2, 3))  # [N]
    return per_image.sum() / count


def point_map_to_normal(points: Tensor, mask: Tensor, eps: float = COS_EPS) -> Tuple[Tensor, Tensor]:
    """Four unit surface normals per pixel from the cross products of neighbour offsets.

    With ``u, l, d, r`` the offsets to the pixel above, left, below and right (zero outside the image),
    the normals are ``u x l``, ``l x d``, ``d x r``, ``r x u``, each valid where the pixel and both
    neighbours are valid. Computed with autocast off.

    Args:
        points: ``[N, H, W, 3]``.
        mask: bool ``[N, H, W]``.
        eps: floor of the norm in the normalisation.

    Returns:
        ``(normals [4, N, H, W, 3], valid bool [4, N, H, W])``.
    """
    with torch.autocast(device_type=points.device.type, enabled=False):
        p = F.pad(points, (0, 0, 1, 1, 1, 1))  # [N, H+2, W+2, 3]
        v = F.pad(mask, (1, 1, 1, 1))  # [N, H+2, W+2]
        centre = p[:, 1:-1, 1:-1]
        around = {  # offset and validity of each neighbour
            "up": (p[:, :-2, 1:-1] - centre, v[:, :-2, 1:-1]),
            "left": (p[:, 1:-1, :-2] - centre, v[:, 1:-1, :-2]),
            "down": (p[:, 2:, 1:-1] - centre, v[:, 2:, 1:-1]),
            "right": (p[:, 1:-1, 2:] - centre, v[:, 1:-1, 2:]),
        }
        v_centre = v[:, 1:-1, 1:-1]
        normals, valid = [], []
        for a, b in (("up", "left"), ("left", "down"), ("down", "right"), ("right", "up")):
            normals.append(torch.cross(around[a][0], around[b][0], dim=-1))
            valid.append(around[a][1] & v_centre & around[b][1])
        normals = F.normalize(torch.stack(normals), p=2, dim=-1, eps=eps)  # [4, N, H, W, 3]
    return normals, torch.stack(valid)  # [4, N, H, W]


def normal_loss(
    pred: Tensor, target: Tensor, mask: Tensor, conf: Optional[Tensor] = None, cos_eps: float = COS_EPS,
    gamma: float = GRAD_CONF_GAMMA, alpha: float = GRAD_CONF_ALPHA,
) -> Tensor:
    """Mean ``1 - cos`` between predicted and ground-truth surface normals over the valid normals.

    The cosine is clamped to ``[-1 + cos_eps, 1 - cos_eps]`` (in the input's dtype). With ``conf``, each
    term becomes ``gamma * (1 - cos) * conf - alpha * log(conf)``.

    Args:
        pred, target: ``[N, H, W, 3]`` point maps.
        mask: bool ``[N, H, W]``.
        conf: ``[N, H, W]`` or None.

    Returns:
        Scalar; 0 (off the graph) with fewer than 10 valid normals.
    """
    pred_n, valid = point_map_to_normal(pred, mask, eps=cos_eps)
    gt_n, _ = point_map_to_normal(target, mask, eps=cos_eps)  # same mask, same validity
    if int(valid.sum()) < NORMAL_MIN_VALID:
        return pred.new_zeros(())
    cos = (pred_n[valid] * gt_n[valid]).sum(dim=-1).clamp(-1 + cos_eps, 1 - cos_eps)
    loss = zero_non_finite(1 - cos, "normal loss")
    if conf is not None:
        c = conf[None].expand(4, -1, -1, -1)[valid]
        loss = gamma * loss * c - alpha * torch.log(c)
    return loss.mean()


def _multi_scale(
    fn: Callable[..., Tensor], pred: Tensor, target: Tensor, mask: Tensor, conf: Optional[Tensor], scales: int
) -> Tensor:
    """Mean of ``fn`` over the strides ``1, 2, ..., 2 ** (scales - 1)`` (every ``step``-th row and column)."""
    total = pred.new_zeros(())
    for s in range(scales):
        step = 2 ** s
        c = None if conf is None else conf[:, ::step, ::step]
        total = total + fn(pred[:, ::step, ::step], target[:, ::step, ::step], mask[:, ::step, ::step], conf=c)
    return total / scales


def regression_loss(
    pred: Tensor, gt: Tensor, mask: Tensor, conf: Tensor, config: DenseLossConfig, name: str = "depth"
) -> Tuple[Tensor, Tensor, Tensor]:
    """The three parts of a dense term: confidence-weighted, gradient and plain regression.

    Args:
        pred, gt: ``[B, S, H, W, C]`` (``C`` = 1 for depth, 3 for points).
        mask: bool ``[B, S, H, W]``.
        conf: ``[B, S, H, W]`` predicted confidence (> 0).
        config: the term's configuration.
        name: used in the NaN/inf warnings.

    Returns:
        ``(loss_conf, loss_grad, loss_reg)`` scalars (``loss_grad`` is 0, off the graph, without a
        gradient loss).
    """
    B, S, H, W, C = pred.shape
    dist = zero_non_finite(torch.linalg.vector_norm(gt[mask] - pred[mask], dim=-1), f"{name} error")  # [M]
    conf_valid = conf[mask]  # [M]
    weighted = zero_non_finite(config.gamma * dist * conf_valid - config.alpha * torch.log(conf_valid),
                               f"{name} confidence loss")

    loss_grad = pred.new_zeros(())
    fn_name = config.gradient_loss_fn
    if fn_name is not None:
        kind, _, extra = fn_name.partition("+")
        flat_conf = conf.reshape(B * S, H, W) if extra == "conf" else None
        fn, scales = (normal_loss, NORMAL_SCALES) if kind == "normal" else (gradient_loss, GRAD_SCALES)
        loss_grad = _multi_scale(
            fn, pred.reshape(B * S, H, W, C), gt.reshape(B * S, H, W, C), mask.reshape(B * S, H, W),
            flat_conf, scales,
        )

    loss_conf = _finite_mean(weighted, config.valid_range, f"{name} confidence loss", pred)
    loss_reg = _finite_mean(dist, config.valid_range, f"{name} error", pred)
    return loss_conf, loss_grad, loss_reg


# ------------------------------------------------------------------------------------------------
# input checks
# ------------------------------------------------------------------------------------------------
def _get(mapping: Mapping[str, Any], key: str, where: str, shape_text: str) -> Any:
    if key not in mapping:
        raise ValueError(f"{where}[{key!r}] is missing; expected {shape_text}")
    return mapping[key]


def _tensor(
    mapping: Mapping[str, Any], key: str, where: str, expected: Sequence[Optional[int]], text: str
) -> Tensor:
    """``mapping[key]`` checked against ``expected`` (None = any size)."""
    t = _get(mapping, key, where, text)
    if not isinstance(t, Tensor):
        raise TypeError(f"{where}[{key!r}] must be a torch.Tensor {text}; got {type(t).__name__}")
    if t.ndim != len(expected) or any(e is not None and s != e for s, e in zip(t.shape, expected)):
        raise ValueError(f"{where}[{key!r}] must be {text}; got {tuple(t.shape)}")
    return t


# ------------------------------------------------------------------------------------------------
# the module
# ------------------------------------------------------------------------------------------------
class MultitaskLoss(torch.nn.Module):
    """Upstream VGGT's multi-task training loss (camera + depth + point), no parameters.

    Args:
        camera: the camera term's configuration, or None to switch it off. Keys (see
            `CameraLossConfig`): ``weight`` (required), ``loss_type`` ("l1"), ``gamma`` (0.6),
            ``weight_trans`` (1.0), ``weight_rot`` (1.0), ``weight_focal`` (0.5), ``pose_encoding_type``.
        depth: the depth term's configuration, or None. Keys (see `DenseLossConfig`): ``weight``
            (required), ``gradient_loss_fn`` (None; "grad" or "grad+conf" for depth), ``valid_range`` (-1),
            ``gamma`` (1.0), ``alpha`` (0.2).
        point: the point term's configuration, or None; keys as ``depth`` ("normal", "normal+conf" allowed).
        track: must be None (upstream has no cleaned-up track loss either); accepted so that upstream's
            ``loss`` section (``track: null``) can be passed as is.

    Upstream's ``default.yaml``: ``camera={"weight": 5.0, "loss_type": "l1"}``,
    ``depth={"weight": 1.0, "gradient_loss_fn": "grad", "valid_range": 0.98}``, ``point=None``.

    Differences from upstream, none of which changes a value: an unknown configuration key raises
    ``ValueError`` naming it (upstream ignores it); a term is computed when it is configured and then
    requires its predictions (upstream computes a term when its prediction is present and crashes if it
    is not configured); predictions of a switched-off term are ignored; ``loss_grad_*`` is always a tensor.

    Raises:
        ValueError: an unknown or invalid key, a missing ``weight``, no term at all, or ``track`` set.
    """

    def __init__(self, camera: ConfigLike = None, depth: ConfigLike = None, point: ConfigLike = None,
                 track: None = None) -> None:
        super().__init__()
        if track is not None:
            raise ValueError("track must be None: the track loss is not implemented (upstream's is not cleaned up)")
        self.camera = _make_config("camera", CameraLossConfig, camera)
        self.depth = _make_config("depth", DenseLossConfig, depth)
        self.point = _make_config("point", DenseLossConfig, point)
        if self.camera is None and self.depth is None and self.point is None:
            raise ValueError("MultitaskLoss needs at least one of camera, depth, point; all are None")
        if self.depth is not None and (self.depth.gradient_loss_fn or "").startswith("normal"):
            raise ValueError(
                f"depth gradient_loss_fn must be None, 'grad' or 'grad+conf' (normals need 3D points); "
                f"got {self.depth.gradient_loss_fn!r}"
            )

    def extra_repr(self) -> str:
        return f"camera={self.camera}, depth={self.depth}, point={self.point}"

    def forward(self, predictions: Mapping[str, Any], batch: Mapping[str, Any]) -> Dict[str, Tensor]:
        """Compute the configured terms and the objective.

        Args:
            predictions: the model's outputs; per configured term: camera ``pose_enc_list`` (a non-empty
                list of ``[B, S, 9]``, oldest iteration first); depth ``depth [B, S, H, W, 1]`` and
                ``depth_conf [B, S, H, W]``; point ``world_points [B, S, H, W, 3]`` and
                ``world_points_conf [B, S, H, W]``.
            batch: the normalised ground truth: ``point_masks`` bool ``[B, S, H, W]`` always; camera
                ``images [B, S, 3, H_img, W_img]`` (only its size is used), ``extrinsics [B, S, 3, 4]``,
                ``intrinsics [B, S, 3, 3]``; depth ``depths [B, S, H, W]``; point ``world_points
                [B, S, H, W, 3]``. Other keys are ignored.

        Returns:
            ``objective`` plus, per configured term, ``loss_camera``, ``loss_T``, ``loss_R``, ``loss_FL``;
            ``loss_conf_depth``, ``loss_reg_depth``, ``loss_grad_depth``; ``loss_conf_point``,
            ``loss_reg_point``, ``loss_grad_point`` (0-d tensors; the term losses are unweighted).

        Raises:
            ValueError: a required key missing or a tensor of the wrong shape (the message names both).
            TypeError: not mappings, a non-tensor, or non-bool ``point_masks``.
        """
        for name, m in (("predictions", predictions), ("batch", batch)):
            if not isinstance(m, Mapping):
                raise TypeError(f"{name} must be a mapping (dict); got {type(m).__name__}")
        masks = _get(batch, "point_masks", "batch", "bool [B, S, H, W]")
        if not isinstance(masks, Tensor) or masks.ndim != 4:
            got = tuple(masks.shape) if isinstance(masks, Tensor) else type(masks).__name__
            raise ValueError(f"batch['point_masks'] must be bool [B, S, H, W]; got {got}")
        if masks.dtype != torch.bool:
            raise TypeError(f"batch['point_masks'] must be a bool tensor [B, S, H, W]; got {masks.dtype}")
        B, S, H, W = masks.shape
        dims = f"with B, S, H, W = {(B, S, H, W)} (from batch['point_masks'])"

        out: Dict[str, Tensor] = {}
        objective: Tensor | float = 0.0
        enough_pixels: Optional[bool] = None  # the dense terms' "at least 100 valid pixels", read once

        if self.camera is not None:
            enc_list = _get(predictions, "pose_enc_list", "predictions", f"a non-empty list of [B, S, 9] {dims}")
            if not isinstance(enc_list, (list, tuple)) or len(enc_list) == 0:
                raise ValueError(
                    f"predictions['pose_enc_list'] must be a non-empty list of [B, S, 9] tensors; got {enc_list!r:.80}"
                )
            for i, enc in enumerate(enc_list):
                if not isinstance(enc, Tensor) or tuple(enc.shape) != (B, S, 9):
                    got = tuple(enc.shape) if isinstance(enc, Tensor) else type(enc).__name__
                    raise ValueError(f"predictions['pose_enc_list'][{i}] must be [B, S, 9] {dims}; got {got}")
            images = _tensor(batch, "images", "batch", (B, S, 3, None, None), f"[B, S, 3, H_img, W_img] {dims}")
            extrinsics = _tensor(batch, "extrinsics", "batch", (B, S, 3, 4), f"[B, S, 3, 4] {dims}")
            intrinsics = _tensor(batch, "intrinsics", "batch", (B, S, 3, 3), f"[B, S, 3, 3] {dims}")
            gt_enc = extri_intri_to_pose_encoding(
                extrinsics, intrinsics, images.shape[-2:], pose_encoding_type=self.camera.pose_encoding_type
            )  # [B, S, 9]
            valid_items = masks[:, 0].sum(dim=(-1, -2)) > MIN_VALID_PIXELS  # [B]
            terms = camera_loss(list(enc_list), gt_enc, valid_items, self.camera)
            out.update(terms)
            objective = objective + terms["loss_camera"] * self.camera.weight

        for term, cfg, pred_key, gt_key, channels in (
            ("depth", self.depth, "depth", "depths", 1),
            ("point", self.point, "world_points", "world_points", 3),
        ):
            if cfg is None:
                continue
            pred = _tensor(predictions, pred_key, "predictions", (B, S, H, W, channels),
                           f"[B, S, H, W, {channels}] {dims}")
            conf = _tensor(predictions, f"{pred_key}_conf", "predictions", (B, S, H, W), f"[B, S, H, W] {dims}")
            gt_shape = (B, S, H, W) if channels == 1 else (B, S, H, W, channels)
            gt_text = "[B, S, H, W]" if channels == 1 else f"[B, S, H, W, {channels}]"
            gt = _tensor(batch, gt_key, "batch", gt_shape, f"{gt_text} {dims}")
            gt = zero_non_finite(gt, f"ground-truth {gt_key}")
            if channels == 1:
                gt = gt[..., None]  # [B, S, H, W, 1]
            if enough_pixels is None:
                enough_pixels = int(masks.sum()) >= MIN_VALID_PIXELS
            if not enough_pixels:
                zero = _zero_like_graph(pred)
                loss_conf = loss_grad = loss_reg = zero
            else:
                loss_conf, loss_grad, loss_reg = regression_loss(pred, gt, masks, conf, cfg, name=term)
            out[f"loss_conf_{term}"] = loss_conf
            out[f"loss_reg_{term}"] = loss_reg
            out[f"loss_grad_{term}"] = loss_grad
            objective = objective + (loss_conf + loss_reg + loss_grad) * cfg.weight

        out["objective"] = objective
        return out

"""``litevggt eval``: run VGGT / LiteVGGT on a benchmark and write the paper-style tables.

Usage::

    litevggt eval --dataset scannet --root DIR --method vggt,lite --frames 296 --ckpt facebook/VGGT-1B --out RUN

For each method and each scene: preprocess the frames (width ``--resolution``, 518; heights multiples of 14),
one forward pass (timed, CUDA synchronised; peak memory = ``torch.cuda.max_memory_allocated``, or the
process's peak RSS on CPU), then the dataset's protocol:

``scannet`` (ScanNet-50, Table 1)
    Points: predicted depth unprojected with the predicted cameras, pixels with ``depth_conf >= 3``
    (``--conf-threshold``; FastVGGT's absolute threshold). Alignment (``--align``): ``cameras`` (default)
    maps the prediction into the GT world with the Umeyama Sim(3) of the predicted onto the GT camera
    centres; ``fastvggt`` reproduces FastVGGT (first GT camera pose, then the ratio of bounding-box
    diagonals). Metrics: Chamfer distance (`scannet_chamfer`: 100k points,
    seed 33, 5 cm voxels, clipped at 0.5 m, the sum of Acc and Comp, which are reported too), ATE / ARE /
    RPE after the camera Sim(3), and the all-pairs pose AUC.
``pointmap`` (7-Scenes, NRGBD, DTU: Tables 2 and 4)
    GT points: GT depth (nearest-neighbour resampled onto the model's pixel grid) unprojected with the GT
    cameras; predicted points at the same pixels; both kept on GT-valid pixels of the central 224 x 224
    crop of every view (``--crop``; the CUT3R / Spann3R protocol) and jointly subsampled to at most
    999 999 pixels (seed 0). Alignment: Umeyama Sim(3) on the pixel correspondences, then point-to-point
    ICP (0.1 m; 100 for DTU's millimetres). Metrics: Acc, Comp (means and medians), NC (k = 30 PCA
    normals), Overall, pose AUC. No confidence filtering by default (``--conf-threshold 0``).
``pose`` (CO3Dv2, Table 4 right)
    AUC@3/5/15/20/30 of the all-pairs relative pose error, pooled over the sequences of a category, then
    averaged over categories (VGGT's protocol).
``tnt`` (Tanks and Temples, Tables 3 and 5)
    Points as for ScanNet, cameras aligned onto the trajectory log by Sim(3), then ``<Scene>_trans.txt``;
    F1 at 5x and 10x the per-scene threshold (`TNT_THRESHOLDS`; both clouds
    voxel-downsampled at the base threshold, no crop volume), AUC@30.

Outputs in ``--out``: ``scenes/<method>/<scene>.json`` (one per finished scene, written atomically the
moment it finishes: an interrupted run loses nothing, and a rerun skips finished scenes; a scene file made
with different settings stops the run unless ``--restart``), ``results.json`` (everything, per method: the
means over scenes) and ``results.md`` (the summary table, methods side by side, and a per-scene table).
Exit codes (`litevggt.runtime.exit_code`, as ``litevggt``): 0 success, 2 bad usage or input (one line),
1 a scene failed or another error, 130 Ctrl-C (the finished scenes are kept).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import resource
import shutil
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np
import torch
from tqdm.auto import tqdm

from ..io import atomic_write, atomic_write_json
from ..runtime import OneLineParser, exit_code, load_config, pick_device
from . import metrics as M
from .datasets import (EvalDataset, EvalScene, depth_to_model_grid, intrinsics_to_model_grid, load_scene_images,
                       open_dataset)

logger = logging.getLogger(__name__)

__all__ = ["METHODS", "EvalOptions", "run_eval", "compare_methods", "evaluate_scene", "summarize",
           "markdown_table", "build_model", "main"]

METHODS = ("vggt", "lite", "naive")
_DEFAULT_CONF = {"scannet": 3.0, "pointmap": 0.0, "pose": 0.0, "tnt": 3.0}
_POSE_MAX_DEG = 30  # pose errors are kept as 1-degree histograms up to this
_AUCS = (3, 5, 15, 20, 30)

# summary table columns per protocol: (metric key, header); Time and Mem are appended
COLUMNS: Dict[str, List[Tuple[str, str]]] = {
    "scannet": [("cd", "CD ↓"), ("acc", "Acc ↓"), ("comp", "Comp ↓"), ("ate", "ATE ↓"), ("are", "ARE ↓"),
                ("rpe_trans", "RPE-t ↓"), ("rpe_rot", "RPE-r ↓"), ("auc@30", "AUC@30 ↑")],
    "pointmap": [("acc", "Acc ↓"), ("comp", "Comp ↓"), ("nc", "NC ↑"), ("overall", "Overall ↓"),
                 ("auc@30", "AUC@30 ↑"), ("auc@15", "AUC@15 ↑"), ("auc@5", "AUC@5 ↑")],
    "pose": [("auc@30", "AUC@30 ↑"), ("auc@20", "AUC@20 ↑"), ("auc@15", "AUC@15 ↑"), ("auc@5", "AUC@5 ↑"),
             ("auc@3", "AUC@3 ↑")],
    "tnt": [("f1_x5", "F1 ×5 ↑"), ("f1_x10", "F1 ×10 ↑"), ("auc@30", "AUC@30 ↑")],
}
HEADLINE = {"scannet": "cd", "pointmap": "acc", "pose": "auc@30", "tnt": "f1_x5"}


@dataclass
class EvalOptions:
    """Everything one evaluation run depends on (see ``litevggt eval --help`` for each)."""

    dataset: str
    root: str
    out: str
    methods: Tuple[str, ...] = ("vggt", "lite")
    frames: Optional[int] = None
    resolution: int = 518
    ckpt: Optional[str] = None
    config: Optional[str] = None
    fp8: str = "off"
    device: str = "auto"
    conf_threshold: Optional[float] = None
    points: str = "depth"
    align: str = "cameras"
    crop: int = 224
    kf_every: Optional[int] = None
    num_scenes: Optional[int] = None
    scenes: Optional[Tuple[str, ...]] = None
    gt_root: Optional[str] = None
    anno_dir: Optional[str] = None
    seed: int = 0
    restart: bool = False
    progress: bool = True
    workers: int = 1
    low_memory: str = "auto"  # litevggt.costs.choose per scene: auto | on | off

    def __post_init__(self) -> None:
        if isinstance(self.methods, str):
            self.methods = tuple(m.strip() for m in self.methods.split(",") if m.strip())
        bad = [m for m in self.methods if m not in METHODS]
        if not self.methods or bad:
            raise ValueError(f"methods must be a non-empty list of {METHODS}; got {list(self.methods)!r}")
        if len(set(self.methods)) != len(self.methods):
            raise ValueError(f"methods are listed twice: {list(self.methods)!r}")
        if not isinstance(self.resolution, int) or self.resolution <= 0 or self.resolution % 14:
            raise ValueError(f"resolution must be a positive multiple of 14; got {self.resolution!r}")
        if self.frames is not None and self.frames < 1:
            raise ValueError(f"frames must be >= 1; got {self.frames}")
        if self.points not in ("depth", "head"):
            raise ValueError(f"points must be 'depth' or 'head'; got {self.points!r}")
        if self.align not in ("cameras", "fastvggt"):
            raise ValueError(f"align must be 'cameras' or 'fastvggt'; got {self.align!r}")
        if self.fp8 not in ("off", "auto", "te", "torch", "emulate"):
            raise ValueError(f"fp8 must be off, auto, te, torch or emulate; got {self.fp8!r}")
        if self.crop < 0:
            raise ValueError(f"crop must be >= 0 (0 = no crop); got {self.crop}")
        if self.low_memory not in ("auto", "on", "off"):
            raise ValueError(f"low_memory must be auto, on or off; got {self.low_memory!r}")


# ------------------------------------------------------------------------------------------------
# models
# ------------------------------------------------------------------------------------------------
def build_model(method: str, opts: EvalOptions, device: torch.device) -> Tuple[torch.nn.Module, str]:
    """``(model in eval mode on device, fp8 backend used)``: ``vggt`` = `VGGT`, ``lite`` = LiteVGGT with
    the paper's merging, ``naive`` = LiteVGGT with naive merging; random weights (seed 0) without a checkpoint."""
    from ..lite import load
    from ..merge import MergeConfig
    from ..quant import fp8_backend

    cfg = load_config(opts.config, opts.ckpt is not None).replace(enable_track=False)
    merge = {"vggt": None, "lite": MergeConfig(), "naive": MergeConfig.naive()}[method]
    seed = 0 if opts.ckpt is None else None  # random weights: the same for every method (the merged model adds none)
    model = load(opts.ckpt, merge=merge, config=cfg, seed=seed, device=device, fp8=opts.fp8).eval()
    return model, fp8_backend(model)


def _peak_memory_gib(device: torch.device) -> Tuple[float, str]:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2 ** 30, "cuda_max_allocated"
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 2 ** 30, "process_peak_rss"


def _memory_plan(model, images: torch.Tensor, device: torch.device, mode: str) -> Dict[str, Any]:
    """Switch the model to the low-memory forward where this scene needs it (`litevggt.costs.choose`;
    the weights are on the device already); returns the plan for the scene's record."""
    from ..costs import choose
    from ..runtime import available_memory

    if not hasattr(model, "enable_low_memory"):  # not a litevggt model (e.g. a test oracle): nothing to plan
        return {"low_memory": None, "predicted_peak_gib": None}
    S, _, H, W = images.shape
    merge = getattr(model, "merge_config", None)
    plan = choose(model.config, S, H, W, merge, available_memory(device), mode,
                  precision="autocast" if device.type == "cuda" else "fp32", include_weights=False,
                  on_cpu=device.type == "cpu", where=str(device))
    if plan.low_memory is not None:
        model.enable_low_memory(plan.low_memory)
    else:
        model.disable_low_memory()
    return {"low_memory": None if plan.low_memory is None else plan.low_memory.to_dict(),
            "predicted_peak_gib": plan.peak_gib}


@torch.no_grad()
def _predict(model, images: torch.Tensor, device: torch.device, points: str) -> Dict[str, Any]:
    from ..models.vggt import autocast_for
    from ..utils.geometry import pose_encoding_to_extri_intri, unproject_depth_map_to_point_map

    S, _, H, W = images.shape
    x = images.to(device)
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
    t0 = time.perf_counter()
    with autocast_for(device):
        pred = model(x)
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    dt = time.perf_counter() - t0
    mem, mem_kind = _peak_memory_gib(device)
    E, K = pose_encoding_to_extri_intri(pred["pose_enc"].float(), (H, W))
    E = E[0].double().cpu().numpy()  # [S, 3, 4]
    K = K[0].double().cpu().numpy()  # [S, 3, 3]
    depth = pred["depth"][0, ..., 0].float().cpu().numpy()  # [S, H, W]
    conf = pred["depth_conf"][0].float().cpu().numpy()  # [S, H, W]
    if points == "head":
        if "world_points" not in pred:
            raise ValueError("points='head' needs the point head (enable_point); use points='depth'")
        wp = pred["world_points"][0].double().cpu().numpy()  # [S, H, W, 3]
        conf = pred["world_points_conf"][0].float().cpu().numpy()
    else:
        wp = unproject_depth_map_to_point_map(depth, E, K)  # [S, H, W, 3] float64
    stats = getattr(model, "last_merge_stats", None)
    return {"extrinsics": E, "intrinsics": K, "depth": depth, "conf": conf, "points": np.asarray(wp, np.float64),
            "time_s": dt, "peak_memory_gib": mem, "memory_kind": mem_kind,
            "tokens": stats.to_dict() if stats is not None else None}


# ------------------------------------------------------------------------------------------------
# per-scene protocols
# ------------------------------------------------------------------------------------------------
def _camera_metrics(pred_E: np.ndarray, gt_E: np.ndarray, full: bool) -> Tuple[Dict[str, float], Dict[str, Any]]:
    out: Dict[str, float] = {}
    if full:
        out["ate"] = M.ate(pred_E, gt_E)
        out["are"] = M.are(pred_E, gt_E)
        out["rpe_trans"], out["rpe_rot"] = M.rpe(pred_E, gt_E)
    r, t = M.relative_pose_errors(pred_E, gt_E)
    hist = M.auc_histogram(r, t, _POSE_MAX_DEG)
    for T in _AUCS:
        out[f"auc@{T}"] = M.auc_from_histogram(hist, len(r), T)
    return out, {"hist": hist.tolist(), "pairs": int(len(r))}


def _confident_points(pred: Dict[str, Any], threshold: float, notes: List[str]) -> np.ndarray:
    mask, fell = M.confidence_mask(pred["conf"], threshold, min_fraction=0.01)
    if fell:
        notes.append(f"fewer than 1% of the pixels have confidence >= {threshold:g}; the 50% most confident "
                     "pixels were used instead")
    pts = pred["points"][mask]
    return pts[np.isfinite(pts).all(axis=1)]


def _protocol_scannet(scene: EvalScene, pred, opts: EvalOptions, conf_thr: float, notes: List[str]):
    pts = _confident_points(pred, conf_thr, notes)
    gt = scene.load_gt_cloud()
    if opts.align == "cameras":
        sim = M.align_cameras(pred["extrinsics"], scene.extrinsics)
        aligned = sim.apply(pts)
        align_info = {"kind": "sim3_camera_centres", **sim.to_dict()}
    else:  # FastVGGT: prediction in the first camera's frame -> GT world by the first GT pose, then bbox scale
        P0 = np.asarray(scene.meta["first_gt_pose"], dtype=np.float64)
        E0 = M.to_4x4(pred["extrinsics"][:1])[0]
        in_cam0 = pts @ E0[:3, :3].T + E0[:3, 3]
        world = in_cam0 @ P0[:3, :3].T + P0[:3, 3]
        lo, hi, glo, ghi = world.min(0), world.max(0), gt.min(0), gt.max(0)
        diag = np.linalg.norm(hi - lo)
        s = np.linalg.norm(ghi - glo) / diag if diag > 1e-8 else 1.0
        aligned = (world - (lo + hi) / 2) * s + (glo + ghi) / 2
        align_info = {"kind": "fastvggt_first_pose_bbox", "scale": float(s)}
    p = M.voxel_downsample(M.random_subsample(aligned, 100_000, 33), 0.05)
    g = M.voxel_downsample(M.random_subsample(gt, 100_000, 33), 0.05)
    acc = M.accuracy(p, g, max_dist=0.5, workers=opts.workers)
    comp = M.completeness(p, g, max_dist=0.5, workers=opts.workers)
    out = {"cd": acc + comp, "acc": acc, "comp": comp, "pred_points": int(len(pts))}
    cam, pose = _camera_metrics(pred["extrinsics"], scene.extrinsics, full=True)
    out.update(cam)
    return out, pose, {"alignment": align_info}


def _center_crop(a: np.ndarray, size: int) -> np.ndarray:
    """``[S, H, W, ...]`` -> the central ``min(size, H) x min(size, W)`` window (all when size is 0)."""
    if size <= 0:
        return a
    H, W = a.shape[1:3]
    h, w = min(size, H), min(size, W)
    top, left = H // 2 - h // 2, W // 2 - w // 2
    return a[:, top:top + h, left:left + w]


def _protocol_pointmap(scene: EvalScene, pred, opts: EvalOptions, conf_thr: float, infos, notes: List[str]):
    S, H, W = pred["depth"].shape
    D = np.stack([depth_to_model_grid(scene.load_depth(i), infos[i]) for i in range(S)])  # [S, H, W]
    K = np.stack([intrinsics_to_model_grid(scene.intrinsics[i], infos[i]) for i in range(S)])  # [S, 3, 3]
    from ..utils.geometry import unproject_depth_map_to_point_map

    gt_pts = np.asarray(unproject_depth_map_to_point_map(D, scene.extrinsics, K), np.float64)  # [S, H, W, 3]
    valid = D > 0
    if conf_thr > 0:
        cm, fell = M.confidence_mask(pred["conf"], conf_thr, min_fraction=0.01)
        if fell:
            notes.append(f"confidence >= {conf_thr:g} kept < 1% of the pixels; the 50% most confident were used")
        valid &= cm
    valid = _center_crop(valid, opts.crop)
    P = _center_crop(pred["points"], opts.crop)[valid]
    G = _center_crop(gt_pts, opts.crop)[valid]
    ok = np.isfinite(P).all(1) & np.isfinite(G).all(1)
    P, G = P[ok], G[ok]
    if len(P) < 10:
        raise ValueError(f"only {len(P)} valid GT pixels in the evaluated crop; cannot align")
    if len(P) > 999_999:
        idx = np.random.RandomState(opts.seed).choice(len(P), 999_999, replace=False)
        P, G = P[idx], G[idx]
    sim = M.umeyama(P, G, with_scale=True)
    P1 = sim.apply(P)
    icp_thr = 100.0 if scene.units == "mm" else 0.1
    T, info = M.icp(P1, G, max_correspondence_distance=icp_thr, workers=opts.workers)
    P2 = T.apply(P1)
    n_p = M.estimate_normals(P2, 30, opts.workers)
    n_g = M.estimate_normals(G, 30, opts.workers)
    d_pg, i_pg = M.nearest(P2, G, opts.workers)
    d_gp, i_gp = M.nearest(G, P2, opts.workers)
    nc1 = float(np.abs(np.sum(n_p * n_g[i_pg], axis=1)).mean())
    nc2 = float(np.abs(np.sum(n_g * n_p[i_gp], axis=1)).mean())
    acc, comp = float(d_pg.mean()), float(d_gp.mean())
    out = {"acc": acc, "comp": comp, "acc_med": float(np.median(d_pg)), "comp_med": float(np.median(d_gp)),
           "nc": 0.5 * (nc1 + nc2), "nc1": nc1, "nc2": nc2, "overall": M.overall(acc, comp),
           "points": int(len(P))}
    cam, pose = _camera_metrics(pred["extrinsics"], scene.extrinsics, full=True)
    out.update(cam)
    return out, pose, {"alignment": {"kind": "sim3_pixels_then_icp", "umeyama": sim.to_dict(),
                                     "icp": {**T.to_dict(), **info, "threshold": icp_thr}}}


def _protocol_pose(scene: EvalScene, pred, opts: EvalOptions, conf_thr: float, notes: List[str]):
    cam, pose = _camera_metrics(pred["extrinsics"], scene.extrinsics, full=False)
    return cam, pose, {}


def _protocol_tnt(scene: EvalScene, pred, opts: EvalOptions, conf_thr: float, notes: List[str]):
    pts = _confident_points(pred, conf_thr, notes)
    sim = M.align_cameras(pred["extrinsics"], scene.extrinsics)
    aligned = sim.apply(pts)
    if scene.gt_transform is not None:
        T = scene.gt_transform
        aligned = aligned @ T[:3, :3].T + T[:3, 3]
    out: Dict[str, float] = {}
    base = M.TNT_THRESHOLDS.get(scene.name)
    if base is None:
        notes.append(f"no F1 threshold known for {scene.name!r} (known: {sorted(M.TNT_THRESHOLDS)}); F1 skipped")
    else:
        gt = M.voxel_downsample(scene.load_gt_cloud(), base)
        p = M.voxel_downsample(aligned, base)
        out.update(M.scaled_f1(p, gt, base, (5, 10), opts.workers))
    cam, pose = _camera_metrics(pred["extrinsics"], scene.extrinsics, full=False)
    out.update(cam)
    return out, pose, {"alignment": {"kind": "sim3_camera_centres", **sim.to_dict()}}


def evaluate_scene(model, scene: EvalScene, opts: EvalOptions, device: torch.device) -> Dict[str, Any]:
    """Predict one scene and score it with its dataset's protocol; returns the JSON-ready record."""
    images, infos = load_scene_images(scene, opts.resolution)
    memory = _memory_plan(model, images, device, opts.low_memory)
    pred = _predict(model, images, device, opts.points)
    pred["memory_plan"] = memory
    conf_thr = _resolved_conf(opts, scene.protocol)
    notes: List[str] = []
    if scene.protocol == "scannet":
        metrics, pose, extra = _protocol_scannet(scene, pred, opts, conf_thr, notes)
    elif scene.protocol == "pointmap":
        metrics, pose, extra = _protocol_pointmap(scene, pred, opts, conf_thr, infos, notes)
    elif scene.protocol == "pose":
        metrics, pose, extra = _protocol_pose(scene, pred, opts, conf_thr, notes)
    elif scene.protocol == "tnt":
        metrics, pose, extra = _protocol_tnt(scene, pred, opts, conf_thr, notes)
    else:  # pragma: no cover
        raise ValueError(f"unknown protocol {scene.protocol!r}")
    H, W = images.shape[-2:]
    return {"scene": scene.name, "group": scene.group, "dataset": scene.dataset, "protocol": scene.protocol,
            "frames": scene.num_frames, "frame_ids": scene.frame_ids, "image_hw": [int(H), int(W)],
            "units": scene.units, "time_s": pred["time_s"], "peak_memory_gib": pred["peak_memory_gib"],
            "memory_kind": pred["memory_kind"], "memory_plan": pred["memory_plan"], "metrics": metrics, "pose_errors": pose, "notes": notes,
            "tokens": pred["tokens"], **extra}


def _resolved_conf(opts: EvalOptions, protocol: str) -> float:
    return float(opts.conf_threshold) if opts.conf_threshold is not None else _DEFAULT_CONF[protocol]


# ------------------------------------------------------------------------------------------------
# results: files, aggregation, tables
# ------------------------------------------------------------------------------------------------
def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return None if not math.isfinite(float(x)) else float(x)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, Path):
        return str(x)
    return x


def _write_json(path: Path, data: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(path, _jsonable(data), allow_nan=False)


def _settings(opts: EvalOptions, dataset: EvalDataset, method: str) -> Dict[str, Any]:
    return _jsonable({
        "dataset": dataset.name, "method": method, "resolution": opts.resolution, "ckpt": opts.ckpt,
        "config": opts.config or ("vggt-1b" if opts.ckpt else "tiny"), "fp8": opts.fp8,
        "conf_threshold": _resolved_conf(opts, dataset.protocol), "points": opts.points,
        "align": opts.align if dataset.protocol == "scannet" else None,
        "crop": opts.crop if dataset.protocol == "pointmap" else None, "sampling": dataset.settings(),
    })


def _mean(values: Iterable[Optional[float]]) -> Optional[float]:
    v = [float(x) for x in values if x is not None and math.isfinite(float(x))]
    return float(np.mean(v)) if v else None


def summarize(records: Sequence[Dict[str, Any]]) -> Dict[str, Any]:
    """Means over scenes of every scalar metric (scenes where it is missing are left out), the pose AUCs
    pooled per group (CO3D: category) and then averaged over groups, the mean time and the peak memory."""
    out: Dict[str, Any] = {"scenes": len(records)}
    if not records:
        return out
    keys = sorted({k for r in records for k in r["metrics"] if not k.startswith("auc@")})
    means = {k: _mean(r["metrics"].get(k) for r in records) for k in keys}
    groups: Dict[str, Tuple[np.ndarray, int]] = {}
    for r in records:
        h = np.asarray(r["pose_errors"]["hist"], dtype=np.float64)
        g = groups.get(r["group"])
        groups[r["group"]] = (h, r["pose_errors"]["pairs"]) if g is None else (g[0] + h, g[1] + r["pose_errors"]["pairs"])
    for T in _AUCS:
        means[f"auc@{T}"] = _mean(M.auc_from_histogram(h, n, T) for h, n in groups.values())
    out["metrics"] = means
    out["groups"] = len(groups)
    out["time_s"] = _mean(r["time_s"] for r in records)
    out["total_time_s"] = float(sum(r["time_s"] for r in records))
    out["peak_memory_gib"] = max(r["peak_memory_gib"] for r in records)
    out["memory_kind"] = records[0]["memory_kind"]
    out["frames"] = _mean(r["frames"] for r in records)
    return out


def _fmt(x: Optional[float], key: str = "") -> str:
    if x is None:
        return "–"
    if key.startswith("auc") or key.startswith("f1") or key in ("are", "rpe_rot"):
        return f"{x:.1f}" if key.startswith(("auc", "f1")) else f"{x:.2f}"
    return f"{x:.3f}"


def markdown_table(result: Dict[str, Any]) -> str:
    """The Markdown report: a summary table (methods side by side) and a per-scene table."""
    proto = result["protocol"]
    cols = COLUMNS[proto]
    methods = list(result["methods"])
    lines = [f"# litevggt eval: {result['dataset']}", ""]
    s = result["settings"]
    lines.append(f"{result['num_scenes']} scenes; resolution {s['resolution']}; config {s['config']}; "
                 f"checkpoint {s['ckpt'] or 'none (RANDOM weights: the numbers are meaningless)'}; fp8 {s['fp8']}; "
                 f"sampling {json.dumps(s['sampling'])}.")
    units = result.get("units")
    if units:
        lines.append(f"Distances in {units}; angles in degrees; AUC and F1 in percent; time = mean forward pass "
                     f"per scene; memory = peak ({result['memory_kind']}).")
    lines += ["", "| Method | " + " | ".join(h for _, h in cols) + " | Time (s) ↓ | Mem (GiB) ↓ | scenes |",
              "|---" * (len(cols) + 4) + "|"]
    for m in methods:
        summ = result["methods"][m]
        met = summ.get("metrics", {})
        cells = [_fmt(met.get(k), k) for k, _ in cols]
        t = summ.get("time_s")
        mem = summ.get("peak_memory_gib")
        lines.append(f"| {m} | " + " | ".join(cells) + f" | {'–' if t is None else f'{t:.2f}'} | "
                     f"{'–' if mem is None else f'{mem:.2f}'} | {summ.get('scenes', 0)} |")
    key = HEADLINE[proto]
    head = dict(cols)[key]
    lines += ["", f"Per scene: {head} and time (s)", "",
              "| Scene | " + " | ".join(f"{m} {head} | {m} time" for m in methods) + " |",
              "|---" * (1 + 2 * len(methods)) + "|"]
    per = result["per_scene"]
    for name in result["scene_names"]:
        cells = []
        for m in methods:
            r = per.get(m, {}).get(name)
            cells += ["–", "–"] if r is None else [_fmt(r["metrics"].get(key), key), f"{r['time_s']:.2f}"]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    if result.get("failed"):
        lines += ["", "Failed scenes (rerun to retry):", ""]
        lines += [f"- {m} / {n}: {msg}" for m, items in result["failed"].items() for n, msg in items.items()]
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------------------------
# the run
# ------------------------------------------------------------------------------------------------
def _step(bar: tqdm, desc: str, i: int, text: str) -> None:
    """Scene ``i`` of the bar's total is done: the bar's postfix, or (progress off) a log line."""
    if bar.disable:
        logger.info("[%s %d/%d] %s", desc, i, bar.total, text)
    else:
        bar.set_postfix_str(text, refresh=False)
        bar.update(1)


def _dataset_options(opts: EvalOptions) -> Dict[str, Any]:
    return {"frames": opts.frames, "kf_every": opts.kf_every, "num_scenes": opts.num_scenes,
            "scenes": list(opts.scenes) if opts.scenes else None, "gt_root": opts.gt_root, "anno_dir": opts.anno_dir,
            "seed": opts.seed if opts.dataset.lower().startswith("co3d") else None}


def _load_record(path: Path) -> Optional[Dict[str, Any]]:
    try:
        rec = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        logger.warning("%s is unreadable (%s); the scene is recomputed", path, e)
        return None
    return rec if isinstance(rec, dict) and "metrics" in rec and "settings" in rec else None


def run_eval(opts: EvalOptions) -> Dict[str, Any]:
    """Run (or resume) an evaluation; writes ``scenes/``, ``results.json``, ``results.md`` and returns the
    results dict (``methods[m]`` = `summarize` of method ``m``, ``per_scene``, ``failed``)."""
    ds = open_dataset(opts.dataset, opts.root, **_dataset_options(opts))
    out = Path(opts.out).expanduser()
    if out.exists() and not out.is_dir():
        raise ValueError(f"out {str(out)!r} exists and is not a folder")
    names = ds.scene_names()
    device = pick_device(opts.device)
    if opts.ckpt is None:
        logger.warning("no checkpoint: RANDOM weights (%s config); the numbers only exercise the pipeline",
                       opts.config or "tiny")
    per_scene: Dict[str, Dict[str, Dict[str, Any]]] = {}
    failed: Dict[str, Dict[str, str]] = {}
    fp8_used: Dict[str, str] = {}
    computed = 0
    for method in opts.methods:
        mdir = out / "scenes" / method
        if opts.restart and mdir.is_dir():
            shutil.rmtree(mdir)
        settings = _settings(opts, ds, method)
        done: Dict[str, Dict[str, Any]] = {}
        for name in names:
            path = mdir / f"{name}.json"
            rec = _load_record(path) if path.is_file() else None
            if rec is None:
                continue
            if rec["settings"] != settings:
                diff = sorted(k for k in set(rec["settings"]) | set(settings)
                              if rec["settings"].get(k) != settings.get(k))
                raise ValueError(f"{path} was made with different settings ({', '.join(diff)}: "
                                 f"{[rec['settings'].get(k) for k in diff]} vs {[settings.get(k) for k in diff]}); "
                                 "use another --out, or --restart to recompute")
            done[name] = rec
        todo = [n for n in names if n not in done]
        if done:
            logger.info("%s: %d of %d scenes already finished in %s; skipping them", method, len(done), len(names), mdir)
        model = None
        desc = f"{ds.name}/{method}"
        bar = tqdm(total=len(todo), desc=desc, unit="scene", file=sys.stderr, disable=not (opts.progress and todo))
        try:
            for i, name in enumerate(todo, 1):
                if model is None:
                    model, fp8_used[method] = build_model(method, opts, device)
                try:
                    scene = ds.load(name)
                    rec = evaluate_scene(model, scene, opts, device)
                except (KeyboardInterrupt, MemoryError):
                    raise
                except Exception as e:  # noqa: BLE001 - one bad scene must not lose the others
                    if isinstance(e, torch.cuda.OutOfMemoryError):
                        msg = "out of memory"
                    else:
                        msg = f"{type(e).__name__}: {e}"
                    logger.error("%s / %s failed: %s", method, name, msg)
                    logger.debug("traceback", exc_info=True)
                    failed.setdefault(method, {})[name] = msg
                    if device.type == "cuda":
                        torch.cuda.empty_cache()
                    _step(bar, desc, i, f"{name}: FAILED")
                    continue
                rec.update(method=method, settings=settings, fp8_backend=fp8_used.get(method, "off"))
                _write_json(mdir / f"{name}.json", rec)
                computed += 1
                done[name] = rec
                key = HEADLINE[ds.protocol]
                val = rec["metrics"].get(key)
                _step(bar, desc, i, f"{name}: {key} {_fmt(val, key)}, {rec['time_s']:.2f} s")
        finally:
            bar.close()
            del model
            if device.type == "cuda":
                torch.cuda.empty_cache()
        per_scene[method] = done
    result = {
        "dataset": ds.name, "protocol": ds.protocol, "root": str(ds.root), "scene_names": names,
        "num_scenes": len(names), "settings": _settings(opts, ds, opts.methods[0]),
        "units": _units(per_scene), "memory_kind": _memory_kind(per_scene, device),
        "methods": {m: summarize([per_scene[m][n] for n in names if n in per_scene[m]]) for m in opts.methods},
        "per_scene": per_scene, "failed": failed, "computed_scenes": computed,
        "options": {k: v for k, v in asdict(opts).items()},
    }
    result["settings"].pop("method", None)
    out.mkdir(parents=True, exist_ok=True)
    _write_json(out / "results.json", result)
    with atomic_write(out / "results.md", "w") as f:
        f.write(markdown_table(_jsonable(result)))
    return result


def _units(per_scene) -> Optional[str]:
    for recs in per_scene.values():
        for r in recs.values():
            return r.get("units")
    return None


def _memory_kind(per_scene, device) -> str:
    for recs in per_scene.values():
        for r in recs.values():
            return r.get("memory_kind", "")
    return "cuda_max_allocated" if device.type == "cuda" else "process_peak_rss"


def compare_methods(dataset: str, root: str, out: str, methods: Sequence[str] = ("vggt", "lite"),
                    **options: Any) -> Dict[str, Any]:
    """Evaluate several methods on one dataset (same frames, same settings); the tables list them side by
    side. ``options`` are `EvalOptions` fields. Returns `run_eval`'s result."""
    return run_eval(EvalOptions(dataset=dataset, root=str(root), out=str(out), methods=tuple(methods), **options))


# ------------------------------------------------------------------------------------------------
# command line
# ------------------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    ap = OneLineParser(
        prog="litevggt eval",
        description="Evaluate VGGT / LiteVGGT on a benchmark with the paper's protocols; resumable.",
        epilog="Datasets and the folder layouts they expect: see litevggt.eval.datasets.LAYOUTS.")
    ap.add_argument("--dataset", required=True, help="scannet | 7scenes | nrgbd | dtu | co3d | tnt")
    ap.add_argument("--root", required=True, help="the dataset folder")
    ap.add_argument("--method", default="vggt,lite",
                    help="vggt | lite | naive, or a comma-separated list to compare (default vggt,lite)")
    ap.add_argument("--out", required=True, help="output folder (rerunning the same command resumes)")
    ap.add_argument("--frames", type=int, help="frames per scene (ScanNet: 1000/496/296/96; DTU 48; CO3D 8)")
    ap.add_argument("--resolution", type=int, default=518, help="image width fed to the model (multiple of 14)")
    ap.add_argument("--ckpt", help="checkpoint path or Hugging Face repo id; without it: random weights")
    ap.add_argument("--config", help="vggt-1b | tiny | a config JSON (default: vggt-1b with --ckpt, else tiny)")
    ap.add_argument("--fp8", default="off", choices=["off", "auto", "te", "torch", "emulate"])
    ap.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda", "mps"])
    ap.add_argument("--conf-threshold", type=float,
                    help="absolute depth-confidence threshold (default: 3 for scannet/tnt, 0 otherwise)")
    ap.add_argument("--points", default="depth", choices=["depth", "head"],
                    help="points from depth + cameras (default) or from the point head")
    ap.add_argument("--align", default="cameras", choices=["cameras", "fastvggt"],
                    help="ScanNet: Sim(3) on camera centres (default) or FastVGGT's first-pose + bbox scale")
    ap.add_argument("--crop", type=int, default=224, help="7-Scenes/NRGBD/DTU: central crop per view (0 = none)")
    ap.add_argument("--kf-every", type=int, help="7-Scenes/NRGBD keyframe interval (default 3)")
    ap.add_argument("--num-scenes", type=int, help="ScanNet: scenes to sample (default 50)")
    ap.add_argument("--scenes", help="comma-separated scene names to evaluate")
    ap.add_argument("--gt-root", help="ScanNet: folder with <scene>/<scene>_vh_clean_2.ply")
    ap.add_argument("--anno-dir", help="CO3D: folder with <category>_test.jgz")
    ap.add_argument("--seed", type=int, default=0, help="CO3D frame sampling seed")
    ap.add_argument("--workers", type=int, default=1, help="KD-tree query threads")
    ap.add_argument("--restart", action="store_true", help="recompute every scene")
    ap.add_argument("--low-memory", default="auto", choices=["auto", "on", "off"],
                    help="chunked inference where a scene needs it (auto, default), always (on) or never (off)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar (a log line per scene)")
    ap.add_argument("-v", "--verbose", action="store_true")
    ap.add_argument("--quiet", action="store_true")
    ap.add_argument("--debug", action="store_true", help="show tracebacks")
    return ap


def main(argv: Optional[Sequence[str]] = None) -> int:
    """``litevggt eval``; returns the exit code (0 ok, 2 bad usage or input, 1 failure)."""
    ap = build_parser()
    try:
        a = ap.parse_args(list(sys.argv[1:] if argv is None else argv))
    except SystemExit as e:
        return 0 if e.code in (0, None) else 2
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.DEBUG if a.verbose else (logging.WARNING if a.quiet else logging.INFO),
                            format="%(message)s")
    try:
        opts = EvalOptions(
            dataset=a.dataset, root=a.root, out=a.out, methods=a.method, frames=a.frames, resolution=a.resolution,
            ckpt=a.ckpt, config=a.config, fp8=a.fp8, device=a.device, conf_threshold=a.conf_threshold,
            points=a.points, align=a.align, crop=a.crop, kf_every=a.kf_every, num_scenes=a.num_scenes,
            scenes=tuple(s for s in a.scenes.split(",") if s) if a.scenes else None, gt_root=a.gt_root,
            anno_dir=a.anno_dir, seed=a.seed, restart=a.restart, progress=not (a.no_progress or a.quiet),
            workers=a.workers, low_memory=a.low_memory)
        res = run_eval(opts)
    except (KeyboardInterrupt, Exception) as e:
        return exit_code(e, "litevggt eval", debug=a.debug,
                         interrupted=f"finished scenes are kept in {a.out}/scenes; rerun the same command to resume")
    if not a.quiet:
        sys.stdout.write(markdown_table(_jsonable(res)))
        print(f"wrote {a.out}/results.json, results.md ({res['computed_scenes']} scenes computed now)")
    return 1 if res["failed"] else 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

"""The paper's evaluation metrics: point clouds, alignment, cameras.

Everything is vectorised numpy (float64) with scipy's KD-tree (`scipy.spatial.cKDTree`); no 3D
library is needed. Units: point-cloud distances are in the units of the ground truth (metres for ScanNet,
7-Scenes, NRGBD and Tanks and Temples; millimetres for DTU); angles are in degrees; AUCs, precisions,
recalls and F-scores are percentages in [0, 100].

Point clouds (``pred`` is the reconstruction, ``gt`` the reference; ``d(x, Y) = min_y ||x - y||_2``):

- `accuracy` ``Acc = mean_{p in pred} d(p, gt)``; `completeness` ``Comp = mean_{g in gt} d(g, pred)``
  (lower is better; ``median=True`` gives the medians that the 7-Scenes logs also print).
- `overall` ``Overall = (Acc + Comp) / 2`` (DTU).
- `chamfer_distance` (the ScanNet protocol of FastVGGT, Table 1): ``CD = mean_p min(d(p, gt), tau)
  + mean_g min(d(g, pred), tau)``, the **sum** of the two directed means with each distance clipped at
  ``tau`` (``max_dist``, 0.5 m in that protocol), computed after `voxel_downsample` with 5 cm voxels of
  both clouds and a fixed-seed random subsample to at most 100 000 points each (`random_subsample`,
  seed 33): see `scannet_chamfer`.
- `normal_consistency` (7-Scenes / NRGBD): normals from PCA of the ``k = 30`` nearest neighbours
  (`estimate_normals`, Open3D's default ``estimate_normals()`` search); ``NC = (NC_acc + NC_comp) / 2``
  with ``NC_acc = mean_p |n_p . n_{nn_gt(p)}|`` and ``NC_comp = mean_g |n_g . n_{nn_pred(g)}|``
  (absolute value: PCA normals have no sign). Higher is better, 1 at most.
- `precision_recall_f1` (Tanks and Temples): ``P = 100 * frac_p [d(p, gt) < tau]``,
  ``R = 100 * frac_g [d(g, pred) < tau]``, ``F1 = 2PR / (P + R)``; the paper reports F1 at ``5 tau`` and
  ``10 tau`` of the per-scene thresholds (`TNT_THRESHOLDS`, `scaled_f1`).

Alignment (predictions live in an arbitrary similarity frame):

- `umeyama` the closed-form least-squares Sim(3) (``with_scale=True``) or SE(3) transform
  ``dst ~ s R src + t`` (Umeyama 1991, reflection corrected); `Similarity` applies it.
- `icp` point-to-point ICP with a correspondence distance (0.1 m in the 7-Scenes protocol), Open3D's
  stopping rule (30 iterations, relative change of fitness and inlier RMSE below 1e-6).
- `align_cameras` the Sim(3) that maps predicted camera centres onto the ground truth (Umeyama on the
  centres; when the centres are (nearly) collinear the rotation comes from the camera orientations instead).

Cameras (extrinsics ``[S, 3, 4]`` or ``[S, 4, 4]``, camera-from-world, OpenCV axes):

- `ate` Absolute Trajectory Error: RMSE of ``||c_gt - (s R c_pred + t)||`` over frames after
  `align_cameras` (units of the GT).
- `are` Absolute Rotation Error: RMSE of the geodesic angle between the aligned predicted and GT
  camera rotations (degrees).
- `rpe` Relative Pose Error over consecutive frames ``(i, i + delta)``: RMSE of the translation
  norm and of the rotation angle of ``Q_gt^-1 Q_pred`` with ``Q = P_i^-1 P_j`` (``P`` world-from-camera),
  after the same alignment (evo's ``rpe`` with ``delta = 1`` frame, as FastVGGT reports it).
- `relative_pose_errors` over **all** pairs ``i < j``: the relative pose ``T_ij = E_j E_i^-1``
  (camera i to camera j, invariant to the world's similarity gauge, so no alignment is needed); rotation
  error = geodesic angle between the GT and predicted ``R_ij``; translation error = angle between the
  directions of ``t_ij`` folded to ``min(a, 180 - a)`` (VGGT's sign ambiguity; an undefined direction counts
  as 90 degrees). `pose_auc` then gives AUC@T = ``100 * mean_{k=1..T} frac[max(e_R, e_t) < k]``,
  VGGT's definition with 1-degree histogram bins (``calculate_auc_np``); the paper reports 3/5/15/20/30.

Preprocessing: `voxel_downsample` (the centroid of the points in each voxel, voxels anchored at the
cloud's minimum corner minus half a voxel like Open3D's ``voxel_down_sample``), `random_subsample`
(``numpy.random.RandomState(seed).choice`` without replacement, the legacy generator the protocols use, so
the same seed picks the same points), `confidence_mask` (an absolute confidence threshold: VGGT's
``depth_conf`` is ``1 + exp(x) >= 1``; FastVGGT keeps ``depth_conf >= 3``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Dict, Iterable, Optional, Sequence, Tuple

import numpy as np

logger = logging.getLogger(__name__)

__all__ = [
    "TNT_THRESHOLDS", "AUC_THRESHOLDS",
    "as_points", "nearest", "accuracy", "completeness", "overall", "chamfer_distance", "scannet_chamfer",
    "estimate_normals", "normal_consistency", "precision_recall_f1", "scaled_f1",
    "voxel_downsample", "random_subsample", "confidence_mask",
    "Similarity", "umeyama", "icp", "align_cameras",
    "to_4x4", "camera_centers", "rotation_angle_deg", "ate", "are", "rpe",
    "relative_pose_errors", "pose_auc", "auc_histogram", "auc_from_histogram",
    "pose_accuracy", "aligned_chamfer",
]

#: Tanks and Temples training scenes: the base F1 thresholds (metres) as the paper's Table 3 prints them
#: (its "x5" row divided by 5); the paper reports F1 at 5x and 10x these. Not checked against the official
#: evaluation script (not available here); pass your own base threshold to `scaled_f1` if they differ.
TNT_THRESHOLDS: Dict[str, float] = {
    "Barn": 0.01, "Caterpillar": 0.005, "Courthouse": 0.003, "Ignatius": 0.005, "Meetingroom": 0.01, "Truck": 0.05,
}
#: The AUC thresholds (degrees) reported across the paper's pose tables.
AUC_THRESHOLDS: Tuple[int, ...] = (3, 5, 15, 20, 30)


# ------------------------------------------------------------------------------------------------
# inputs
# ------------------------------------------------------------------------------------------------
def as_points(x, name: str = "points", allow_empty: bool = False) -> np.ndarray:
    """Any ``[N, 3]`` array-like (numpy, torch, list) -> float64 numpy ``[N, 3]``; checks shape and finiteness."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must be [N, 3]; got shape {a.shape}")
    if not allow_empty and a.shape[0] == 0:
        raise ValueError(f"{name} is empty; a metric needs at least one point")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} contains NaN or Inf ({int((~np.isfinite(a)).any(1).sum())} of {len(a)} points)")
    return a


def _kdtree():
    try:
        from scipy.spatial import cKDTree
    except ImportError as e:  # pragma: no cover - scipy is in the test environment
        raise ImportError("litevggt.eval needs scipy for nearest-neighbour queries: pip install scipy") from e
    return cKDTree


def nearest(query, ref, workers: int = 1) -> Tuple[np.ndarray, np.ndarray]:
    """For every query point, the distance to and the index of its nearest ``ref`` point: ``([Q], [Q])``."""
    q, r = as_points(query, "query"), as_points(ref, "ref")
    d, i = _kdtree()(r).query(q, k=1, workers=workers)
    return d, i


# ------------------------------------------------------------------------------------------------
# point-cloud metrics
# ------------------------------------------------------------------------------------------------
def accuracy(pred, gt, *, max_dist: Optional[float] = None, median: bool = False, workers: int = 1) -> float:
    """``mean_{p in pred} d(p, gt)`` (or the median), distances clipped at ``max_dist`` when given."""
    d, _ = nearest(pred, gt, workers)
    if max_dist is not None:
        d = np.minimum(d, max_dist)
    return float(np.median(d) if median else d.mean())


def completeness(pred, gt, *, max_dist: Optional[float] = None, median: bool = False, workers: int = 1) -> float:
    """``mean_{g in gt} d(g, pred)`` (or the median), distances clipped at ``max_dist`` when given."""
    return accuracy(gt, pred, max_dist=max_dist, median=median, workers=workers)


def overall(acc: float, comp: float) -> float:
    """``(Acc + Comp) / 2`` (DTU's Overall)."""
    return 0.5 * (float(acc) + float(comp))


def chamfer_distance(pred, gt, max_dist: Optional[float] = 0.5, workers: int = 1) -> float:
    """``mean_p min(d(p, gt), tau) + mean_g min(d(g, pred), tau)`` with ``tau = max_dist`` (None: no clipping).

    The sum (not the average) of the two directed means, as the ScanNet protocol computes it.
    """
    return (accuracy(pred, gt, max_dist=max_dist, workers=workers)
            + completeness(pred, gt, max_dist=max_dist, workers=workers))


def scannet_chamfer(pred, gt, *, max_dist: float = 0.5, voxel_size: float = 0.05, max_points: int = 100_000,
                    seed: int = 33, workers: int = 1) -> float:
    """The FastVGGT ScanNet-50 Chamfer distance: subsample each cloud to ``max_points`` (fixed seed),
    downsample with ``voxel_size`` voxels, then `chamfer_distance` clipped at ``max_dist`` (metres)."""
    p = voxel_downsample(random_subsample(as_points(pred, "pred"), max_points, seed), voxel_size)
    g = voxel_downsample(random_subsample(as_points(gt, "gt"), max_points, seed), voxel_size)
    return chamfer_distance(p, g, max_dist=max_dist, workers=workers)


def estimate_normals(points, k: int = 30, workers: int = 1, chunk: int = 65536) -> np.ndarray:
    """Unit normals ``[N, 3]`` by PCA: the eigenvector of the smallest eigenvalue of the covariance of each
    point's ``k`` nearest neighbours (the point included; fewer when the cloud is smaller). The sign is
    arbitrary (metrics use ``|n . m|``)."""
    p = as_points(points)
    kk = int(min(max(k, 3), len(p)))
    if kk < 3:
        raise ValueError(f"estimate_normals needs at least 3 points; got {len(p)}")
    tree = _kdtree()(p)
    out = np.empty_like(p)
    for s in range(0, len(p), chunk):  # bounded memory: [chunk, k, 3] at a time
        _, idx = tree.query(p[s:s + chunk], k=kk, workers=workers)  # [n, k]
        nb = p[idx]  # [n, k, 3]
        nb = nb - nb.mean(axis=1, keepdims=True)
        cov = np.einsum("nki,nkj->nij", nb, nb) / kk  # [n, 3, 3]
        _, vecs = np.linalg.eigh(cov)  # ascending eigenvalues
        out[s:s + chunk] = vecs[:, :, 0]
    return out / np.linalg.norm(out, axis=1, keepdims=True).clip(1e-12)


def normal_consistency(pred, gt, pred_normals=None, gt_normals=None, *, k: int = 30, workers: int = 1) -> float:
    """``(mean_p |n_p . n_nn_gt(p)| + mean_g |n_g . n_nn_pred(g)|) / 2`` in [0, 1]; normals by
    `estimate_normals` with ``k`` neighbours unless given."""
    p, g = as_points(pred, "pred"), as_points(gt, "gt")
    npred = estimate_normals(p, k, workers) if pred_normals is None else as_points(pred_normals, "pred_normals")
    ngt = estimate_normals(g, k, workers) if gt_normals is None else as_points(gt_normals, "gt_normals")
    if len(npred) != len(p) or len(ngt) != len(g):
        raise ValueError("normals must have one row per point")
    _, i_pg = nearest(p, g, workers)
    _, i_gp = nearest(g, p, workers)
    nc_acc = np.abs(np.sum(npred * ngt[i_pg], axis=1)).mean()
    nc_comp = np.abs(np.sum(ngt * npred[i_gp], axis=1)).mean()
    return float(0.5 * (nc_acc + nc_comp))


def precision_recall_f1(pred, gt, threshold: float, workers: int = 1) -> Tuple[float, float, float]:
    """Tanks and Temples ``(precision, recall, F1)`` in percent at distance ``threshold`` (GT units)."""
    if not threshold > 0:
        raise ValueError(f"threshold must be > 0; got {threshold!r}")
    d_pg, _ = nearest(pred, gt, workers)
    d_gp, _ = nearest(gt, pred, workers)
    prec = 100.0 * float((d_pg < threshold).mean())
    rec = 100.0 * float((d_gp < threshold).mean())
    f1 = 0.0 if prec + rec == 0 else 2 * prec * rec / (prec + rec)
    return prec, rec, f1


def scaled_f1(pred, gt, base_threshold: float, factors: Sequence[float] = (5, 10), workers: int = 1) -> Dict[str, float]:
    """``{"f1_x5": ..., "f1_x10": ...}``: F1 at each multiple of ``base_threshold`` (the paper's Table 3)."""
    return {f"f1_x{f:g}": precision_recall_f1(pred, gt, base_threshold * f, workers)[2] for f in factors}


# ------------------------------------------------------------------------------------------------
# preprocessing
# ------------------------------------------------------------------------------------------------
def voxel_downsample(points, voxel_size: float = 0.05, colors=None):
    """One point per occupied voxel: the centroid of its points (and the mean colour, when ``colors``
    ``[N, C]`` is given; then ``(points, colors)`` is returned). Voxel ``i`` covers
    ``[o + i * v, o + (i + 1) * v)`` with ``o = min(points) - v / 2`` (Open3D's anchoring). Output order:
    voxels sorted by index."""
    p = as_points(points)
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be > 0; got {voxel_size!r}")
    origin = p.min(axis=0) - 0.5 * voxel_size
    keys = np.floor((p - origin) / voxel_size).astype(np.int64)  # [N, 3]
    _, inv, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    out = np.zeros((len(counts), 3))
    np.add.at(out, inv, p)
    out /= counts[:, None]
    if colors is None:
        return out
    c = np.asarray(colors, dtype=np.float64)
    if c.ndim != 2 or len(c) != len(p):
        raise ValueError(f"colors must be [N, C] with N = {len(p)}; got {c.shape}")
    oc = np.zeros((len(counts), c.shape[1]))
    np.add.at(oc, inv, c)
    return out, oc / counts[:, None]


def random_subsample(points, max_points: int, seed: int = 0) -> np.ndarray:
    """At most ``max_points`` rows, drawn without replacement by ``RandomState(seed).choice`` (all rows, in
    order, when there are not more)."""
    p = np.asarray(points)
    if max_points < 1:
        raise ValueError(f"max_points must be >= 1; got {max_points}")
    if len(p) <= max_points:
        return p
    idx = np.random.RandomState(seed).choice(len(p), max_points, replace=False)
    return p[idx]


def confidence_mask(conf, threshold: float, min_fraction: float = 0.0) -> Tuple[np.ndarray, bool]:
    """``conf >= threshold`` (absolute). If that keeps less than ``min_fraction`` of the pixels, the most
    confident ``max(min_fraction, 0.5)`` share is kept instead; returns ``(mask, fell_back)``."""
    c = np.asarray(conf)
    m = c >= threshold
    if min_fraction > 0 and m.mean() < min_fraction:
        q = np.quantile(c, 1.0 - max(min_fraction, 0.5))
        return c >= q, True
    return m, False


# ------------------------------------------------------------------------------------------------
# alignment
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Similarity:
    """``x -> scale * rotation @ x + translation`` (``rotation [3, 3]`` proper, ``translation [3]``)."""

    scale: float
    rotation: np.ndarray
    translation: np.ndarray

    @classmethod
    def identity(cls) -> "Similarity":
        return cls(1.0, np.eye(3), np.zeros(3))

    def apply(self, points) -> np.ndarray:
        """``[..., 3]`` -> ``[..., 3]``."""
        p = np.asarray(points, dtype=np.float64)
        return self.scale * p @ self.rotation.T + self.translation

    def matrix(self) -> np.ndarray:
        """The ``[4, 4]`` matrix ``[[s R, t], [0, 1]]``."""
        m = np.eye(4)
        m[:3, :3] = self.scale * self.rotation
        m[:3, 3] = self.translation
        return m

    def compose(self, first: "Similarity") -> "Similarity":
        """``self o first``: apply ``first``, then ``self``."""
        return Similarity(self.scale * first.scale, self.rotation @ first.rotation,
                          self.scale * self.rotation @ first.translation + self.translation)

    def inverse(self) -> "Similarity":
        Rt = self.rotation.T
        return Similarity(1.0 / self.scale, Rt, -(Rt @ self.translation) / self.scale)

    def transform_extrinsics(self, extrinsics) -> np.ndarray:
        """Camera-from-world ``[S, 3|4, 4]`` of a world mapped by this similarity -> ``[S, 3, 4]`` in the new
        world, camera frames rescaled to its units: ``[R_c R^T | s t_c - R_c R^T t]``."""
        E = to_4x4(extrinsics)
        Rc, tc = E[:, :3, :3], E[:, :3, 3]
        Rn = Rc @ self.rotation.T  # [S, 3, 3]
        tn = self.scale * tc - Rn @ self.translation
        return np.concatenate([Rn, tn[:, :, None]], axis=2)

    def to_dict(self) -> dict:
        return {"scale": float(self.scale), "rotation": self.rotation.tolist(), "translation": self.translation.tolist()}


def umeyama(src, dst, with_scale: bool = True, weights=None) -> Similarity:
    """Least-squares ``dst ~ s R src + t`` over corresponding rows (Umeyama 1991).

    ``Sigma = (dst - mu_d)^T W (src - mu_s)``, ``U D V^T = svd(Sigma)``, ``R = U diag(1, 1, sign(det U V^T)) V^T``,
    ``s = tr(D S) / var(src)`` (1 for SE(3)), ``t = mu_d - s R mu_s``. ``weights`` ``[N]`` are optional
    non-negative row weights. A source with (near) zero spread gets ``s = 1``.
    """
    a, b = as_points(src, "src"), as_points(dst, "dst")
    if a.shape != b.shape:
        raise ValueError(f"src and dst must have the same shape; got {a.shape} and {b.shape}")
    w = np.full(len(a), 1.0 / len(a)) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != (len(a),) or (w < 0).any() or w.sum() <= 0:
        raise ValueError("weights must be [N], non-negative, with a positive sum")
    w = w / w.sum()
    mu_a, mu_b = w @ a, w @ b
    ac, bc = a - mu_a, b - mu_b
    sigma = (bc * w[:, None]).T @ ac  # [3, 3]
    U, D, Vt = np.linalg.svd(sigma)
    S = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2] = -1.0
    R = (U * S) @ Vt
    var_a = float(w @ np.sum(ac * ac, axis=1))
    s = float((D * S).sum() / var_a) if (with_scale and var_a > 1e-20) else 1.0
    return Similarity(s, R, mu_b - s * R @ mu_a)


def icp(src, dst, max_correspondence_distance: float = 0.1, init: Optional[Similarity] = None,
        max_iterations: int = 30, relative_fitness: float = 1e-6, relative_rmse: float = 1e-6,
        with_scale: bool = False, workers: int = 1) -> Tuple[Similarity, Dict[str, float]]:
    """Point-to-point ICP refining ``init`` (identity) so that ``T(src)`` fits ``dst``.

    Each iteration pairs every transformed source point with its nearest ``dst`` point, keeps pairs closer
    than ``max_correspondence_distance`` and re-solves `umeyama` (rigid unless ``with_scale``) on the
    original source points; it stops after ``max_iterations`` or when both the fitness (inlier fraction) and
    the inlier RMSE change by less than the relative tolerances (Open3D's criteria).

    Returns:
        ``(transform, {"fitness", "inlier_rmse", "iterations"})``.
    """
    a, b = as_points(src, "src"), as_points(dst, "dst")
    tree = _kdtree()(b)
    T = Similarity.identity() if init is None else init
    fitness, rmse, it = 0.0, 0.0, 0
    for it in range(1, max_iterations + 1):
        # the bound prunes the search (and keeps it fast when the cloud sits far from every point)
        d, idx = tree.query(T.apply(a), k=1, workers=workers, distance_upper_bound=max_correspondence_distance)
        ok = d < max_correspondence_distance
        new_fit = float(ok.mean())
        new_rmse = float(np.sqrt((d[ok] ** 2).mean())) if ok.any() else 0.0
        if ok.sum() < 3:
            fitness, rmse = new_fit, new_rmse
            break
        if it > 1 and abs(new_fit - fitness) < relative_fitness * max(fitness, 1e-12) \
                and abs(new_rmse - rmse) < relative_rmse * max(rmse, 1e-12):
            fitness, rmse = new_fit, new_rmse
            break
        fitness, rmse = new_fit, new_rmse
        T = umeyama(a[ok], b[idx[ok]], with_scale=with_scale)
    d, _ = tree.query(T.apply(a), k=1, workers=workers, distance_upper_bound=max_correspondence_distance)
    ok = d < max_correspondence_distance
    info = {"fitness": float(ok.mean()), "inlier_rmse": float(np.sqrt((d[ok] ** 2).mean())) if ok.any() else 0.0,
            "iterations": it}
    return T, info


# ------------------------------------------------------------------------------------------------
# cameras
# ------------------------------------------------------------------------------------------------
def to_4x4(extrinsics) -> np.ndarray:
    """``[S, 3, 4]`` or ``[S, 4, 4]`` (or one ``[3|4, 4]``) -> float64 ``[S, 4, 4]``."""
    if hasattr(extrinsics, "detach"):
        extrinsics = extrinsics.detach().cpu().numpy()
    E = np.asarray(extrinsics, dtype=np.float64)
    if E.ndim == 2:
        E = E[None]
    if E.ndim != 3 or E.shape[1:] not in ((3, 4), (4, 4)):
        raise ValueError(f"extrinsics must be [S, 3, 4] or [S, 4, 4]; got {E.shape}")
    if not np.isfinite(E).all():
        raise ValueError("extrinsics contain NaN or Inf")
    out = np.tile(np.eye(4), (E.shape[0], 1, 1))
    out[:, :3, :] = E[:, :3, :]
    return out


def camera_centers(extrinsics) -> np.ndarray:
    """Camera centres ``c = -R^T t`` ``[S, 3]`` of camera-from-world extrinsics."""
    E = to_4x4(extrinsics)
    return -np.einsum("sji,sj->si", E[:, :3, :3], E[:, :3, 3])


def rotation_angle_deg(R) -> np.ndarray:
    """Geodesic angle ``arccos((tr R - 1) / 2)`` in degrees of rotation matrices ``[..., 3, 3]``."""
    R = np.asarray(R, dtype=np.float64)
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def _project_so3(M: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(M)
    S = np.ones(3)
    if np.linalg.det(U @ Vt) < 0:
        S[2] = -1.0
    return (U * S) @ Vt


def align_cameras(pred_extrinsics, gt_extrinsics, with_scale: bool = True) -> Similarity:
    """The Sim(3) (SE(3) without scale) mapping the predicted world onto the GT world, from camera centres.

    Umeyama on the centres ``c_pred -> c_gt``. Centres that are (nearly) collinear do not fix the rotation
    about their line (fewer than 3 frames, or a straight path): then the rotation is the chordal mean
    ``proj_SO(3)(sum_i R_gt,i^T R_pred,i)`` of the per-frame orientations, the scale is the ratio of the
    centres' RMS spreads (1 when a spread is ~0) and the translation matches the centroids.
    """
    Ep, Eg = to_4x4(pred_extrinsics), to_4x4(gt_extrinsics)
    if Ep.shape != Eg.shape:
        raise ValueError(f"pred and gt extrinsics differ in shape: {Ep.shape} vs {Eg.shape}")
    cp, cg = camera_centers(Ep), camera_centers(Eg)
    spread_p = np.linalg.svd(cp - cp.mean(0), compute_uv=False) if len(cp) > 1 else np.zeros(3)
    spread_g = np.linalg.svd(cg - cg.mean(0), compute_uv=False) if len(cg) > 1 else np.zeros(3)
    planar = len(cp) >= 3 and spread_p[1] > 1e-6 * max(spread_p[0], 1e-12) and spread_p[1] > 1e-9 \
        and spread_g[1] > 1e-6 * max(spread_g[0], 1e-12)
    if planar:
        return umeyama(cp, cg, with_scale=with_scale)
    # X_gt = s R X_pred + t and R_cam,pred = R_cam,gt R  =>  R = R_gt^T R_pred
    R = _project_so3(np.einsum("sji,sjk->ik", Eg[:, :3, :3], Ep[:, :3, :3]))
    rms_p = float(np.sqrt(((cp - cp.mean(0)) ** 2).sum(1).mean()))
    rms_g = float(np.sqrt(((cg - cg.mean(0)) ** 2).sum(1).mean()))
    s = rms_g / rms_p if (with_scale and rms_p > 1e-9 and rms_g > 1e-9) else 1.0
    return Similarity(s, R, cg.mean(0) - s * R @ cp.mean(0))


def _aligned(pred_extrinsics, gt_extrinsics, align: bool, with_scale: bool) -> Tuple[np.ndarray, np.ndarray]:
    Ep, Eg = to_4x4(pred_extrinsics), to_4x4(gt_extrinsics)
    if Ep.shape != Eg.shape:
        raise ValueError(f"pred and gt extrinsics differ in shape: {Ep.shape} vs {Eg.shape}")
    if align:
        Ep = to_4x4(align_cameras(Ep, Eg, with_scale).transform_extrinsics(Ep))
    return Ep, Eg


def ate(pred_extrinsics, gt_extrinsics, align: bool = True, with_scale: bool = True) -> float:
    """Absolute Trajectory Error: RMSE of the camera-centre distances after `align_cameras` (GT units)."""
    Ep, Eg = _aligned(pred_extrinsics, gt_extrinsics, align, with_scale)
    d = np.linalg.norm(camera_centers(Ep) - camera_centers(Eg), axis=1)
    return float(np.sqrt((d ** 2).mean()))


def are(pred_extrinsics, gt_extrinsics, align: bool = True, with_scale: bool = True) -> float:
    """Absolute Rotation Error: RMSE over frames of ``angle(R_gt R_pred^T)`` after alignment (degrees)."""
    Ep, Eg = _aligned(pred_extrinsics, gt_extrinsics, align, with_scale)
    ang = rotation_angle_deg(Eg[:, :3, :3] @ np.swapaxes(Ep[:, :3, :3], 1, 2))
    return float(np.sqrt((ang ** 2).mean()))


def rpe(pred_extrinsics, gt_extrinsics, delta: int = 1, align: bool = True,
        with_scale: bool = True) -> Tuple[float, float]:
    """Relative Pose Error over the pairs ``(i, i + delta)``: ``(translation RMSE in GT units, rotation RMSE
    in degrees)`` of ``E = Q_gt^-1 Q_pred`` with ``Q = P_i^-1 P_j`` (``P`` world-from-camera), after alignment."""
    Ep, Eg = _aligned(pred_extrinsics, gt_extrinsics, align, with_scale)
    S = Ep.shape[0]
    if delta < 1:
        raise ValueError(f"delta must be >= 1; got {delta}")
    if S <= delta:
        return 0.0, 0.0
    i, j = np.arange(S - delta), np.arange(delta, S)
    # P_i^-1 P_j = E_i E_j^-1 for camera-from-world E
    Qp = Ep[i] @ np.linalg.inv(Ep[j])
    Qg = Eg[i] @ np.linalg.inv(Eg[j])
    err = np.linalg.inv(Qg) @ Qp
    t = np.linalg.norm(err[:, :3, 3], axis=1)
    r = rotation_angle_deg(err[:, :3, :3])
    return float(np.sqrt((t ** 2).mean())), float(np.sqrt((r ** 2).mean()))


def relative_pose_errors(pred_extrinsics, gt_extrinsics, ambiguity: bool = True) -> Tuple[np.ndarray, np.ndarray]:
    """Per pair ``i < j`` (``itertools.combinations`` order): ``(rotation error, translation-direction
    error)`` in degrees, both ``[S (S - 1) / 2]``; see the module docstring."""
    Ep, Eg = to_4x4(pred_extrinsics), to_4x4(gt_extrinsics)
    if Ep.shape != Eg.shape:
        raise ValueError(f"pred and gt extrinsics differ in shape: {Ep.shape} vs {Eg.shape}")
    i, j = np.triu_indices(Ep.shape[0], k=1)
    Tp = Ep[j] @ np.linalg.inv(Ep[i])  # [P, 4, 4] camera i -> camera j
    Tg = Eg[j] @ np.linalg.inv(Eg[i])
    r_err = rotation_angle_deg(np.swapaxes(Tg[:, :3, :3], 1, 2) @ Tp[:, :3, :3])
    tp, tg = Tp[:, :3, 3], Tg[:, :3, 3]
    npn, ngn = np.linalg.norm(tp, axis=1), np.linalg.norm(tg, axis=1)
    ok = (npn > 1e-12) & (ngn > 1e-12)
    cosang = np.where(ok, np.sum(tp * tg, axis=1) / np.where(ok, npn * ngn, 1.0), 0.0)
    t_err = np.degrees(np.arccos(np.clip(cosang, -1.0, 1.0)))
    if ambiguity:
        t_err = np.minimum(t_err, 180.0 - t_err)
    return r_err, t_err


def auc_histogram(rot_err, trans_err, max_threshold: int = 30) -> np.ndarray:
    """Counts ``[max_threshold]`` of ``max(e_R, e_t)`` in 1-degree bins ``[k, k + 1)`` (the last one closed),
    errors beyond ``max_threshold`` not counted: additive over scenes, so pooled AUCs stay exact."""
    e = np.maximum(np.asarray(rot_err, dtype=np.float64), np.asarray(trans_err, dtype=np.float64))
    h, _ = np.histogram(e, bins=np.arange(int(max_threshold) + 1))
    return h


def auc_from_histogram(hist, num_pairs: int, threshold: int) -> float:
    """AUC@threshold in percent from `auc_histogram` counts over ``num_pairs`` pairs."""
    h = np.asarray(hist, dtype=np.float64)
    if not 1 <= threshold <= len(h):
        raise ValueError(f"threshold must be in [1, {len(h)}] for this histogram; got {threshold}")
    if num_pairs <= 0:
        return float("nan")
    return 100.0 * float(np.mean(np.cumsum(h[:threshold]) / num_pairs))


def pose_auc(rot_err, trans_err, thresholds: Iterable[int] = AUC_THRESHOLDS) -> Dict[str, float]:
    """``{"auc@T": AUC@T}`` in percent: ``100 * mean_{k=1..T} frac[max(e_R, e_t) < k]`` (VGGT's 1-degree
    histogram ``calculate_auc_np``), all thresholds read from one `auc_histogram` at the largest one
    (an error of exactly the largest threshold counts, ``numpy.histogram`` closing its last bin)."""
    ths = sorted({int(t) for t in thresholds})
    if not ths or ths[0] < 1:
        raise ValueError(f"thresholds must be positive integers (degrees); got {list(thresholds)!r}")
    n = int(np.asarray(rot_err).size)
    h = auc_histogram(rot_err, trans_err, ths[-1])
    return {f"auc@{T}": auc_from_histogram(h, n, T) for T in ths}


# ------------------------------------------------------------------------------------------------
# summaries for the camera / correspondence study (issue 24)
# ------------------------------------------------------------------------------------------------
def pose_accuracy(pred_extrinsics, gt_extrinsics, thresholds: Iterable[int] = (5, 15, 30),
                  auc_thresholds: Iterable[int] = (5, 10, 30)) -> Dict[str, float]:
    """Relative-pose summary over all pairs ``i < j`` (`relative_pose_errors`):

    ``rra@T`` / ``rta@T`` (percent of pairs with rotation / translation-direction error below ``T``
    degrees), ``auc@T`` (`pose_auc`), ``rot_err`` / ``tdir_err`` (mean pair errors, degrees) and
    ``rot_err_first`` / ``tdir_err_first`` (the mean over the pairs ``(0, j)``: each frame against the
    first, the reference frame VGGT predicts in). Needs at least 2 frames.
    """
    r, t = relative_pose_errors(pred_extrinsics, gt_extrinsics)
    if r.size == 0:
        raise ValueError("pose_accuracy needs at least 2 frames")
    out: Dict[str, float] = {}
    for T in sorted({int(x) for x in thresholds}):
        out[f"rra@{T}"] = 100.0 * float(np.mean(r < T))
        out[f"rta@{T}"] = 100.0 * float(np.mean(t < T))
    out.update(pose_auc(r, t, auc_thresholds))
    S = to_4x4(gt_extrinsics).shape[0]
    first = np.arange(S - 1)  # combinations order: the pairs (0, j) come first
    out["rot_err"], out["tdir_err"] = float(np.mean(r)), float(np.mean(t))
    out["rot_err_first"], out["tdir_err_first"] = float(np.mean(r[first])), float(np.mean(t[first]))
    return out


def aligned_chamfer(pred_points, gt_points, valid=None, *, max_points: int = 20_000, seed: int = 0,
                    with_scale: bool = True, workers: int = 1) -> Dict[str, float]:
    """World-point Chamfer after alignment: Umeyama Sim(3) (SE(3) without scale) fitted on corresponding
    pixels ``pred_points[k] <-> gt_points[k]``, then ``acc`` (pred -> gt), ``comp`` (gt -> pred) and
    ``chamfer = acc + comp`` (mean nearest-neighbour distances, unclipped, GT units) and ``pixel_err`` (mean
    distance of corresponding points after the fit).

    Args:
        pred_points, gt_points: ``[..., 3]`` of the same shape (point maps); valid: bool ``[...]`` or None.
        max_points: a fixed-seed random subset of at most this many valid pixels is used.
    """
    p = np.asarray(pred_points, dtype=np.float64).reshape(-1, 3)
    g = np.asarray(gt_points, dtype=np.float64).reshape(-1, 3)
    if p.shape != g.shape:
        raise ValueError(f"pred_points and gt_points differ in shape: {p.shape} vs {g.shape}")
    keep = np.isfinite(p).all(1) & np.isfinite(g).all(1)
    if valid is not None:
        keep &= np.asarray(valid, dtype=bool).reshape(-1)
    idx = np.flatnonzero(keep)
    if idx.size < 3:
        raise ValueError(f"aligned_chamfer needs at least 3 valid points; got {idx.size}")
    if idx.size > max_points:
        idx = np.sort(np.random.default_rng(seed).choice(idx, max_points, replace=False))
    p, g = p[idx], g[idx]
    pa = umeyama(p, g, with_scale=with_scale).apply(p)
    acc = accuracy(pa, g, workers=workers)
    comp = completeness(pa, g, workers=workers)
    return {"acc": float(acc), "comp": float(comp), "chamfer": float(acc + comp),
            "pixel_err": float(np.linalg.norm(pa - g, axis=1).mean())}

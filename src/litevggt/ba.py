"""Bundle adjustment of predicted cameras with tracks and pycolmap (``reconstruct --ba``).

The pipeline of upstream VGGT's ``demo_colmap.py --use_ba``, on litevggt's arrays:

1. **Keypoints** in a few query frames (`query_frames`: evenly spaced, frame 0 first) with an
   OpenCV detector (`detect_keypoints`: SIFT, ORB or Shi-Tomasi corners; no weights).
2. **Tracks** of every keypoint through all frames (`Tracks`): with the model's track head
   (`HeadTracker`: the head's feature maps from the forward that also predicted the cameras;
   other query frames are tracked by putting that frame first, which the tracker assumes) or with
   OpenCV's pyramidal Lucas-Kanade flow (`track_opencv`, chained frame to frame with a
   forward-backward check), for models whose track head is not trained.
3. **Filtering and triangulation** with the predicted cameras (`triangulate`): observations
   below the visibility / confidence thresholds, outside the image, or whose image patch does not
   match the query frame's (`patch_ncc`) are dropped; each track is
   triangulated (linear multi-view DLT), observations whose reprojection error exceeds
   ``max_reproj_error`` are dropped and the track triangulated again; tracks with fewer than
   ``min_track_length`` observations, a point behind a camera or a triangulation angle below
   ``min_tri_angle_deg`` are dropped.
4. **Bundle adjustment** with pycolmap (`bundle_adjust`): poses, points and focal lengths
   refined with a robust (Cauchy) loss (focal lengths on request); the gauge fixed by two cameras (COLMAP's
   ``TWO_CAMS_FROM_WORLD``: the first camera's pose and the second camera's distance from it), so the
   refined cameras stay in the predicted frame and scale and the depth maps still fit them.
5. **A guard**: the result replaces the predictions only when it lowers the mean reprojection error of
   the kept observations (measured with the same code before and after); otherwise the predictions
   stay and `BAResult.reason` says why. Too few tracks leave the predictions too.

Conventions are litevggt's (`litevggt.io.export`): camera-from-world ``[S, 3, 4]`` extrinsics,
pinhole intrinsics with pixel centres at integer coordinates (the half-pixel shift to COLMAP's
convention happens only inside `bundle_adjust`), pixel ``(x, y)`` at the model's resolution.

pycolmap is optional: ``pip install 'litevggt[ba]'``.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Callable, Optional

import numpy as np

logger = logging.getLogger(__name__)

__all__ = ["BAOptions", "Tracks", "BAResult", "require_pycolmap", "query_frames", "detect_keypoints", "track_opencv",
           "HeadTracker", "load_track_head", "patch_ncc", "triangulate", "reprojection_errors", "filter_tracks", "bundle_adjust",
           "refine_cameras"]

DETECTORS = ("sift", "orb", "gftt")
TRACKERS = ("auto", "head", "opencv")
LOSSES = ("trivial", "soft_l1", "cauchy", "huber")
INSTALL_HINT = "pip install 'litevggt[ba]' (pycolmap)"


def require_pycolmap():
    """Import pycolmap, or raise ImportError with the install hint."""
    try:
        import pycolmap
    except ImportError as e:
        raise ImportError(f"bundle adjustment needs pycolmap: {INSTALL_HINT}") from e
    return pycolmap


@dataclass(frozen=True)
class BAOptions:
    """What ``--ba`` does (defaults follow upstream's ``demo_colmap.py`` where it has one).

    Args:
        query_frames: frames whose keypoints are tracked (evenly spaced, frame 0 first).
        keypoints_per_frame: at most this many keypoints per query frame.
        detector: ``"gftt"`` (Shi-Tomasi corners, default: the most tracks on small images), ``"sift"``
            or ``"orb"``.
        tracker: ``"head"`` (the model's track head), ``"opencv"`` (pyramidal Lucas-Kanade) or
            ``"auto"`` (the head when its weights are trained, else OpenCV); resolved by the caller.
        vis_threshold: observations with a track-head visibility below this are dropped (upstream 0.2).
        conf_threshold: ... and with a confidence below this (upstream 0.2).
        max_reproj_error: observations farther than this (pixels at the model's resolution) from the
            reprojection of their triangulated point are dropped (upstream 8).
        min_track_length: tracks with fewer observations are dropped (at least 2).
        min_tri_angle_deg: tracks whose widest pair of rays is narrower than this are dropped
            (their depth is unconstrained).
        min_tracks: fewer surviving tracks than this leave the predicted cameras unchanged.
        shared_camera: one set of intrinsics for all frames (inputs from one camera).
        refine_focal_length: also refine the focal lengths (off by default: per-frame focal lengths
            trade off against depth and are poorly constrained by a few frames' tracks; on a rendered
            8-frame orbit with 5% too long focals, refining them took the rotation error from 2.1 to
            3.7 deg while holding them gave 0.34 deg). The camera model is PINHOLE (no distortion).
        refine_principal_point: also refine the principal point.
        loss: Ceres loss: ``"cauchy"`` (default, robust to the tracks the filters missed),
            ``"huber"``, ``"soft_l1"`` or ``"trivial"`` (least squares).
        loss_scale: the loss's scale in pixels.
        max_iterations: Ceres iterations.
        lk_window: Lucas-Kanade window (pixels) for the OpenCV tracker.
        lk_fb_threshold: forward-backward error (pixels) above which an OpenCV track is lost.
        min_ncc: observations whose ``(2 r + 1)^2`` patch correlates with the query frame's patch less
            than this (normalised cross-correlation) are dropped: a photometric check that catches
            tracks that did not follow the image content (an untrained track head's), whichever
            tracker made them. -1 turns the check off.
        ncc_radius: ``r``, the patch radius in pixels.
    """

    query_frames: int = 4
    keypoints_per_frame: int = 512
    detector: str = "gftt"
    tracker: str = "auto"
    vis_threshold: float = 0.2
    conf_threshold: float = 0.2
    max_reproj_error: float = 8.0
    min_track_length: int = 3
    min_tri_angle_deg: float = 1.0
    min_tracks: int = 16
    shared_camera: bool = False
    refine_focal_length: bool = False
    refine_principal_point: bool = False
    loss: str = "cauchy"
    loss_scale: float = 1.0
    max_iterations: int = 100
    lk_window: int = 21
    lk_fb_threshold: float = 1.0
    min_ncc: float = 0.7
    ncc_radius: int = 4

    def __post_init__(self) -> None:
        from .validation import check_int, is_finite_real, require

        for name, low in (("query_frames", 1), ("keypoints_per_frame", 1), ("max_iterations", 1), ("min_tracks", 1),
                          ("lk_window", 1), ("ncc_radius", 1), ("min_track_length", 2)):
            check_int(getattr(self, name), name, low=low)
        for name, choices in (("detector", DETECTORS), ("tracker", TRACKERS), ("loss", LOSSES)):
            require(getattr(self, name) in choices, f"{name} must be one of {choices}; got {getattr(self, name)!r}")
        ranges = (("vis_threshold", lambda v: 0 <= v <= 1, "lie in [0, 1]"),
                  ("conf_threshold", lambda v: 0 <= v <= 1, "lie in [0, 1]"),
                  ("min_ncc", lambda v: -1 <= v <= 1, "lie in [-1, 1]"),
                  ("min_tri_angle_deg", lambda v: 0 <= v < 90, "lie in [0, 90)"),
                  ("max_reproj_error", lambda v: v > 0, "be > 0"), ("loss_scale", lambda v: v > 0, "be > 0"),
                  ("lk_fb_threshold", lambda v: v > 0, "be > 0"))
        for name, ok, text in ranges:
            v = getattr(self, name)
            require(is_finite_real(v) and ok(v), f"{name} must {text}; got {v!r}")


@dataclass
class Tracks:
    """T tracks through S frames.

    Attributes:
        xy: ``[T, S, 2]`` pixel (x, y) per frame.
        vis: ``[T, S]`` visibility in [0, 1] (1 where the tracker has no such notion).
        conf: ``[T, S]`` confidence in [0, 1] (1 where the tracker has none).
        query_frame: ``[T]`` the frame each track was started in.
    """

    xy: np.ndarray
    vis: np.ndarray
    conf: np.ndarray
    query_frame: np.ndarray

    def __post_init__(self) -> None:
        T, S = self.xy.shape[:2]
        if self.xy.shape != (T, S, 2) or self.vis.shape != (T, S) or self.conf.shape != (T, S) \
                or self.query_frame.shape != (T,):
            raise ValueError(f"tracks: xy must be [T, S, 2], vis and conf [T, S], query_frame [T]; got "
                             f"{self.xy.shape}, {self.vis.shape}, {self.conf.shape}, {self.query_frame.shape}")

    def __len__(self) -> int:
        return int(self.xy.shape[0])

    @staticmethod
    def concat(parts: list["Tracks"], S: int) -> "Tracks":
        if not parts:
            return Tracks(np.zeros((0, S, 2)), np.zeros((0, S)), np.zeros((0, S)), np.zeros(0, dtype=np.int64))
        return Tracks(*(np.concatenate([getattr(p, k) for p in parts]) for k in ("xy", "vis", "conf", "query_frame")))


@dataclass
class BAResult:
    """What `refine_cameras` gives back.

    Attributes:
        extrinsics: ``[S, 3, 4]`` refined (or, when not applied, the predicted) camera-from-world.
        intrinsics: ``[S, 3, 3]`` refined (or predicted) intrinsics.
        points: ``[M, 3]`` triangulated (and refined) points of the kept tracks.
        colors: ``[M, 3]`` uint8 colours sampled in each track's query frame.
        point_index, frame_index: ``[K]`` the observations (which point, which frame).
        xy: ``[K, 2]`` observed pixel positions.
        errors: ``[M]`` mean reprojection error per point (pixels) with the returned cameras.
        applied: whether the refined cameras replaced the predicted ones.
        reason: why not, when not.
        stats: counts, errors before/after and times (what ``summary.json`` reports).
    """

    extrinsics: np.ndarray
    intrinsics: np.ndarray
    points: np.ndarray
    colors: np.ndarray
    point_index: np.ndarray
    frame_index: np.ndarray
    xy: np.ndarray
    errors: np.ndarray
    applied: bool
    reason: str = ""
    stats: dict = field(default_factory=dict)


# ---------------------------------------------------------------------------------------------- keypoints
def query_frames(S: int, n: int) -> list[int]:
    """``min(n, S)`` evenly spaced frame indices, frame 0 first."""
    n = max(1, min(n, S))
    return sorted({int(round(i * (S - 1) / max(n - 1, 1))) for i in range(n)}) if n > 1 else [0]


def _gray(image: np.ndarray) -> np.ndarray:
    import cv2

    img = image if image.dtype == np.uint8 else (np.clip(image, 0, 1) * 255).round().astype(np.uint8)
    return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img


def detect_keypoints(image: np.ndarray, max_points: int, detector: str = "sift") -> np.ndarray:
    """Keypoints of one image with OpenCV, strongest first.

    Args:
        image: ``[H, W, 3]`` RGB (uint8, or float in [0, 1]) or ``[H, W]`` grey.
        max_points: at most this many.
        detector: ``"sift"``, ``"orb"`` or ``"gftt"``.

    Returns:
        ``[N, 2]`` float64 pixel (x, y), integer pixel centres (OpenCV's convention and ours).
    """
    import cv2

    if detector not in DETECTORS:
        raise ValueError(f"detector must be one of {DETECTORS}; got {detector!r}")
    g = _gray(image)
    if detector == "gftt":
        pts = cv2.goodFeaturesToTrack(g, maxCorners=max_points, qualityLevel=0.01, minDistance=3)
        return np.zeros((0, 2)) if pts is None else pts.reshape(-1, 2).astype(np.float64)
    det = cv2.SIFT_create(nfeatures=max_points) if detector == "sift" else \
        cv2.ORB_create(nfeatures=max_points, edgeThreshold=8, patchSize=15)
    kps = sorted(det.detect(g, None), key=lambda k: -k.response)
    xy = np.array([k.pt for k in kps], dtype=np.float64).reshape(-1, 2)
    if len(xy):  # SIFT reports a point once per orientation: keep one
        _, first = np.unique(np.round(xy, 2), axis=0, return_index=True)
        xy = xy[np.sort(first)]
    return xy[:max_points]


# ---------------------------------------------------------------------------------------------- trackers
def track_opencv(images: np.ndarray, query: int, points: np.ndarray, window: int = 21,
                 fb_threshold: float = 1.0) -> Tracks:
    """Track ``points`` of frame ``query`` through all frames with pyramidal Lucas-Kanade flow.

    Chained frame to frame away from the query frame (both directions); an observation survives when
    tracking it back to the previous frame lands within ``fb_threshold`` pixels; a lost track stays lost.

    Args:
        images: ``[S, H, W, 3]`` RGB (uint8 or float in [0, 1]).
        query: the frame the points are in.
        points: ``[N, 2]`` pixel (x, y).

    Returns:
        `Tracks` with vis 1 where tracked, 0 where lost; conf = vis.
    """
    import cv2

    S, H, W = images.shape[:3]
    N = points.shape[0]
    gray = [_gray(images[s]) for s in range(S)]
    xy = np.zeros((N, S, 2))
    ok = np.zeros((N, S), dtype=bool)
    xy[:, query], ok[:, query] = points, True
    lk = dict(winSize=(window, window), maxLevel=3,
              criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
    for step in (1, -1):
        prev, alive = query, np.ones(N, dtype=bool)
        for s in range(query + step, S if step > 0 else -1, step):  # per frame, away from the query
            if not alive.any():
                break
            p0 = xy[alive, prev].astype(np.float32).reshape(-1, 1, 2)
            p1, st, _ = cv2.calcOpticalFlowPyrLK(gray[prev], gray[s], p0, None, **lk)
            pb, stb, _ = cv2.calcOpticalFlowPyrLK(gray[s], gray[prev], p1, None, **lk)
            good = (st[:, 0] == 1) & (stb[:, 0] == 1) & (np.linalg.norm((pb - p0)[:, 0], axis=1) < fb_threshold)
            p1 = p1[:, 0].astype(np.float64)
            good &= (p1[:, 0] >= 0) & (p1[:, 0] <= W - 1) & (p1[:, 1] >= 0) & (p1[:, 1] <= H - 1)
            idx = np.flatnonzero(alive)
            xy[idx, s] = p1
            ok[idx, s] = good
            alive[idx[~good]] = False
            prev = s
    v = ok.astype(np.float64)
    return Tracks(xy, v, v.copy(), np.full(N, query, dtype=np.int64))


class HeadTracker:
    """The model's track head, reusing the feature maps of the forward that predicted the cameras.

    Use as a context manager around that forward, passing `query_points` (frame 0's keypoints)
    to the model: a forward hook on ``model.track_head.feature_extractor`` keeps its feature maps
    (``[1, S, C, H/2, W/2]``), so tracking from the other query frames costs only the tracker
    (the frame is put first, as the tracker expects its queries in frame 0, and the order restored).

    Args:
        model: a VGGT with a track head (``model.track_head`` not None).
        query_points: ``[N, 2]`` keypoints in frame 0 (pixel x, y).
    """

    def __init__(self, model, query_points: np.ndarray) -> None:
        if getattr(model, "track_head", None) is None:
            raise ValueError("HeadTracker needs a model with a track head (model.track_head is None)")
        self.model = model
        self.points0 = np.asarray(query_points, dtype=np.float64).reshape(-1, 2)
        self.fmaps = None
        self._hook = None

    @property
    def query_points(self):
        """Frame 0's keypoints as the ``[1, N, 2]`` float32 tensor to pass to the model."""
        import torch

        p = next(self.model.parameters())
        return torch.as_tensor(self.points0, dtype=torch.float32, device=p.device)[None]

    def __enter__(self) -> "HeadTracker":
        def keep(module, args, output):
            self.fmaps = output.detach()
        self._hook = self.model.track_head.feature_extractor.register_forward_hook(keep)
        return self

    def __exit__(self, *exc) -> None:
        if self._hook is not None:
            self._hook.remove()
            self._hook = None

    def __call__(self, query: int, points: np.ndarray, pred: Optional[dict] = None) -> Tracks:
        """Tracks of ``points`` (``[N, 2]`` in frame ``query``) through all frames; frame 0's come from
        the forward's own outputs ``pred`` when given."""
        import torch

        N = points.shape[0]
        if query == 0 and pred is not None and "track" in pred and N == self.points0.shape[0]:
            xy, vis = pred["track"][0], pred["vis"][0]  # [S, N, 2], [S, N]
            conf = pred.get("conf", vis)[0]
        else:
            if self.fmaps is None:
                raise RuntimeError("HeadTracker: no feature maps; run the model's forward with query_points inside "
                                   "the `with` block first")
            fm = self.fmaps  # [1, S, C, h, w]
            S = fm.shape[1]
            order = [query] + [s for s in range(S) if s != query]
            inv = np.argsort(order)
            head = self.model.track_head
            q = torch.as_tensor(points, dtype=torch.float32, device=fm.device)[None]  # [1, N, 2]
            with torch.inference_mode():
                tracks, vis, conf = head.tracker(q, fm[:, order], head.iters)
            xy, vis = tracks[-1][0][inv], vis[0][inv]  # back in frame order: [S, N, 2], [S, N]
            conf = vis if conf is None else conf[0][inv]
        to_np = lambda t: t.detach().float().cpu().numpy().astype(np.float64)  # noqa: E731
        return Tracks(to_np(xy).transpose(1, 0, 2), to_np(vis).T, to_np(conf).T, np.full(N, query, dtype=np.int64))


def load_track_head(cfg, ckpt: Any, device, image_hw: tuple[int, int] | None = None) -> tuple[Any, bool]:
    """A track head for ``cfg`` with the checkpoint's ``track_head.*`` weights (strict), or seeded random
    weights (seed 0) when the checkpoint has none (the shipped micro models, ``--config`` without
    ``--ckpt``). Returns ``(head, trained)``.

    The tracker's correlation pyramid halves the half-resolution feature maps ``corr_levels - 1``
    times; for images too small for the configured levels an untrained head gets fewer levels, and a
    trained one (whose weights fix the count) raises ValueError naming the smallest size.
    """
    import dataclasses
    import math

    import torch

    from .checkpoint import check_finite, filter_checkpoint, read_checkpoint
    from .heads import build_heads
    from .weights import is_shipped, shipped_info

    sd = {}
    if ckpt is not None and not (is_shipped(ckpt) and not shipped_info(ckpt)["config"].get("enable_track")):
        raw, _ = filter_checkpoint(read_checkpoint(ckpt))
        sd = {k[len("track_head."):]: v for k, v in raw.items() if k.startswith("track_head.")}
    if image_hw is not None:
        fits = int(math.floor(math.log2(max(1, min(image_hw) // 2)))) + 1  # pyramid levels of an H/2 x W/2 map
        if fits < cfg.track.corr_levels:
            if sd:
                need = 2 * 2 ** (cfg.track.corr_levels - 1)
                raise ValueError(f"images of {image_hw[0]}x{image_hw[1]} are too small for the track head's "
                                 f"{cfg.track.corr_levels} correlation levels (at least {need} px per side)")
            cfg = cfg.replace(track=dataclasses.replace(cfg.track, corr_levels=max(1, fits)))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        head = build_heads(cfg, only="track_head")["track_head"]
    if sd:
        check_finite(sd)
        head.load_state_dict(sd, strict=True)
    return head.to(device).eval(), bool(sd)


# ---------------------------------------------------------------------------------------------- geometry
def _project(X: np.ndarray, E: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels ``[T, S, 2]`` and camera depths ``[T, S]`` of points ``[T, 3]`` in every camera."""
    cam = np.einsum("sij,tj->tsi", E[:, :, :3], X) + E[None, :, :, 3]  # [T, S, 3]
    z = cam[..., 2]
    safe = np.where(np.abs(z) > 1e-12, z, 1e-12)
    uv = np.einsum("sij,tsj->tsi", K[:, :2, :2], cam[..., :2] / safe[..., None]) + K[None, :, :2, 2]
    return uv, z


def reprojection_errors(X: np.ndarray, xy: np.ndarray, E: np.ndarray, K: np.ndarray) -> np.ndarray:
    """``[T, S]`` pixel distance between each track's observations ``xy [T, S, 2]`` and the projection of
    its point ``X [T, 3]``; inf where the point is behind the camera."""
    uv, z = _project(X, E, K)
    err = np.linalg.norm(uv - xy, axis=-1)
    return np.where(z > 1e-9, err, np.inf)


def triangulate(xy: np.ndarray, mask: np.ndarray, E: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Linear multi-view triangulation (DLT on normalised coordinates) of each track's observations.

    Args:
        xy: ``[T, S, 2]`` pixels; mask: ``[T, S]`` which observations to use (>= 2 per track for a
            meaningful point); E: ``[S, 3, 4]``; K: ``[S, 3, 3]``.

    Returns:
        ``[T, 3]`` world points (NaN for tracks with fewer than 2 observations).
    """
    Kinv = np.linalg.inv(K)  # [S, 3, 3]
    hom = np.concatenate([xy, np.ones(xy.shape[:2] + (1,))], -1)  # [T, S, 3]
    n = np.einsum("sij,tsj->tsi", Kinv, hom)  # [T, S, 3] normalised
    r1 = n[..., :1] * E[None, :, 2] - E[None, :, 0]  # [T, S, 4]
    r2 = n[..., 1:2] * E[None, :, 2] - E[None, :, 1]
    w = mask[..., None].astype(np.float64)
    A = np.concatenate([r1 * w, r2 * w], axis=1)  # [T, 2S, 4]
    _, vecs = np.linalg.eigh(np.einsum("tki,tkj->tij", A, A))  # [T, 4, 4], ascending eigenvalues
    Xh = vecs[:, :, 0]  # [T, 4]
    with np.errstate(divide="ignore", invalid="ignore"):
        X = Xh[:, :3] / Xh[:, 3:]
    X[mask.sum(1) < 2] = np.nan
    return X


def _tri_angle_deg(X: np.ndarray, mask: np.ndarray, E: np.ndarray, chunk: int = 256) -> np.ndarray:
    """``[T]`` widest angle between two observing rays of each track's point (degrees)."""
    C = -np.einsum("sji,sj->si", E[:, :, :3], E[:, :, 3])  # [S, 3] camera centres
    out = np.zeros(len(X))
    for a in range(0, len(X), chunk):  # tracks in chunks: [t, S, S] cosines
        rays = X[a:a + chunk, None] - C[None]  # [t, S, 3]
        rays /= np.linalg.norm(rays, axis=-1, keepdims=True) + 1e-12
        cos = np.einsum("tsi,tri->tsr", rays, rays)
        m = mask[a:a + chunk]
        cos = np.where(m[:, :, None] & m[:, None, :], cos, 1.0)
        out[a:a + chunk] = np.degrees(np.arccos(np.clip(cos.min(axis=(1, 2)), -1, 1)))
    return out


def patch_ncc(images: np.ndarray, tracks: Tracks, radius: int = 4) -> np.ndarray:
    """``[T, S]`` normalised cross-correlation between each observation's patch and its track's patch
    in the query frame (bilinear samples, ``(2 radius + 1)^2`` pixels; -1 where a patch is flat).

    Args:
        images: ``[S, H, W, 3]`` RGB uint8 (or ``[S, H, W]`` grey).
    """
    import cv2

    S = images.shape[0]
    T = len(tracks)
    gray = np.stack([_gray(images[s]).astype(np.float32) for s in range(S)])  # [S, H, W]
    d = np.arange(-radius, radius + 1, dtype=np.float32)
    off = np.stack(np.meshgrid(d, d, indexing="xy"), -1).reshape(-1, 2)  # [P, 2] (dx, dy)
    patches = np.empty((T, S, off.shape[0]), np.float32)
    for s in range(S):  # per frame: every track's patch at once
        pts = tracks.xy[:, s, None, :].astype(np.float32) + off[None]  # [T, P, 2]
        patches[:, s] = cv2.remap(gray[s], pts[..., 0], pts[..., 1], cv2.INTER_LINEAR,
                                  borderMode=cv2.BORDER_REPLICATE)
    patches -= patches.mean(-1, keepdims=True)
    norm = np.linalg.norm(patches, axis=-1)  # [T, S]
    ref = patches[np.arange(T), tracks.query_frame]  # [T, P]
    ref_norm = norm[np.arange(T), tracks.query_frame]
    with np.errstate(divide="ignore", invalid="ignore"):
        ncc = np.einsum("tsp,tp->ts", patches, ref) / (norm * ref_norm[:, None])
    return np.where(np.isfinite(ncc) & (norm > 1e-3) & (ref_norm[:, None] > 1e-3), ncc, -1.0)


def filter_tracks(tracks: Tracks, E: np.ndarray, K: np.ndarray, hw: tuple[int, int],
                  options: BAOptions, images: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Step 3 of the module docstring (with ``images``, also the photometric check of ``min_ncc``).

    Returns:
        ``(keep [T] bool, mask [T, S] bool, X [T, 3])``: the kept tracks, their kept observations and
        their points triangulated with the given cameras.
    """
    H, W = hw
    xy = tracks.xy
    inside = (xy[..., 0] >= 0) & (xy[..., 0] <= W - 1) & (xy[..., 1] >= 0) & (xy[..., 1] <= H - 1)
    mask = (tracks.vis >= options.vis_threshold) & (tracks.conf >= options.conf_threshold) & inside \
        & np.isfinite(xy).all(-1)
    if images is not None and options.min_ncc > -1:
        mask &= patch_ncc(images, tracks, options.ncc_radius) >= options.min_ncc
    mask[np.arange(len(tracks)), tracks.query_frame] = True  # the keypoint itself
    X = np.full((len(tracks), 3), np.nan)
    for _ in range(2):  # triangulate, drop outlying observations, triangulate again
        X = triangulate(xy, mask, E, K)
        err = reprojection_errors(np.nan_to_num(X), xy, E, K)
        mask &= err <= options.max_reproj_error
    X = triangulate(xy, mask, E, K)
    err = reprojection_errors(np.nan_to_num(X), xy, E, K)
    mask &= err <= options.max_reproj_error
    keep = (mask.sum(1) >= options.min_track_length) & np.isfinite(X).all(1)
    if keep.any():
        keep[keep] &= _tri_angle_deg(X[keep], mask[keep], E) >= options.min_tri_angle_deg
    mask &= keep[:, None]
    return keep, mask, X


# ---------------------------------------------------------------------------------------------- pycolmap
def bundle_adjust(E: np.ndarray, K: np.ndarray, hw: tuple[int, int], X: np.ndarray, xy: np.ndarray,
                  mask: np.ndarray, options: BAOptions,
                  points_only: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """Refine cameras, intrinsics and points with pycolmap's bundle adjuster (``points_only``: the
    points alone, cameras held fixed: the best points the predicted cameras allow).

    Args:
        E: ``[S, 3, 4]``; K: ``[S, 3, 3]`` (with ``shared_camera`` the first frame's is the start);
        hw: ``(H, W)``; X: ``[M, 3]`` points; xy: ``[M, S, 2]`` observations; mask: ``[M, S]`` which exist.

    Returns:
        ``(E', K', X', info)``; ``info`` holds Ceres' termination and cost.
    """
    pycolmap = require_pycolmap()
    S = E.shape[0]
    H, W = hw
    rec = pycolmap.Reconstruction()
    for s in range(1 if options.shared_camera else S):  # per camera
        k = K[s]
        rec.add_camera_with_trivial_rig(pycolmap.Camera(
            model="PINHOLE", width=int(W), height=int(H), camera_id=s + 1,
            params=[k[0, 0], k[1, 1], k[0, 2] + 0.5, k[1, 2] + 0.5]))  # COLMAP: pixel centres at +0.5
    rank = np.cumsum(mask, axis=0) - 1  # [M, S] index of each observation among its image's points
    for s in range(S):  # per image
        obs = xy[mask[:, s], s] + 0.5
        im = pycolmap.Image(name=f"frame_{s:06d}", points2D=pycolmap.Point2DList([pycolmap.Point2D(p) for p in obs]),
                            camera_id=1 if options.shared_camera else s + 1, image_id=s + 1)
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(E[s].astype(np.float64)))
    ids = []
    for j in range(X.shape[0]):  # per point
        track = pycolmap.Track()
        for s in np.flatnonzero(mask[j]):
            track.add_element(int(s) + 1, int(rank[j, s]))
        ids.append(rec.add_point3D(X[j].astype(np.float64), track))

    opt = pycolmap.BundleAdjustmentOptions()
    opt.refine_focal_length = options.refine_focal_length and not points_only
    opt.refine_principal_point = options.refine_principal_point and not points_only
    opt.refine_rig_from_world = not points_only
    opt.refine_extra_params = False
    opt.print_summary = False
    opt.ceres.loss_function_type = getattr(pycolmap.LossFunctionType, options.loss.upper())
    opt.ceres.loss_function_scale = options.loss_scale
    opt.ceres.solver_options.max_num_iterations = options.max_iterations
    config = pycolmap.BundleAdjustmentConfig()
    for s in range(S):
        config.add_image(s + 1)
    if S >= 2 and not points_only:
        config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    summary = pycolmap.create_default_bundle_adjuster(opt, config, rec).solve()

    E2 = np.stack([rec.image(s + 1).cam_from_world().matrix() for s in range(S)])  # [S, 3, 4]
    K2 = np.empty_like(K)
    for s in range(S):
        Kc = np.array(rec.camera(1 if options.shared_camera else s + 1).calibration_matrix(), dtype=np.float64)
        Kc[:2, 2] -= 0.5
        K2[s] = Kc
    X2 = np.stack([rec.points3D[i].xyz for i in ids]) if ids else np.zeros((0, 3))
    info = {}
    for key in ("termination_type", "num_residuals", "initial_cost", "final_cost"):
        v = getattr(summary, key, None)
        v = v() if callable(v) else v
        if v is not None:
            info[key] = v if isinstance(v, (int, float)) else str(v)
    return E2, K2, X2, info


def _mean_err(X, xy, mask, E, K) -> tuple[float, float]:
    err = reprojection_errors(X, xy, E, K)[mask]
    return (float(np.mean(err)), float(np.median(err))) if err.size else (float("nan"), float("nan"))


# ---------------------------------------------------------------------------------------------- pipeline
def refine_cameras(images: np.ndarray, extrinsics: np.ndarray, intrinsics: np.ndarray, options: BAOptions,
                   track: Callable[[int, np.ndarray], Tracks] | None = None,
                   keypoints: dict[int, np.ndarray] | None = None) -> BAResult:
    """Steps 1-5 of the module docstring.

    Args:
        images: ``[S, H, W, 3]`` RGB at the model's resolution (uint8, or float in [0, 1]).
        extrinsics: ``[S, 3, 4]`` predicted camera-from-world; intrinsics: ``[S, 3, 3]``.
        options: `BAOptions`.
        track: ``track(query_frame, points [N, 2]) -> Tracks``; default `track_opencv`.
        keypoints: keypoints already detected per query frame (e.g. frame 0's, given to the model).

    Returns:
        `BAResult`; its ``stats`` is what ``summary.json`` reports under ``"ba"``.
    """
    require_pycolmap()
    t0 = time.perf_counter()
    S, H, W = images.shape[:3]
    E = np.asarray(extrinsics, dtype=np.float64)[:, :3]
    K = np.asarray(intrinsics, dtype=np.float64)
    if E.shape != (S, 3, 4) or K.shape != (S, 3, 3):
        raise ValueError(f"extrinsics must be [S={S}, 3, 4] and intrinsics [S, 3, 3]; got {E.shape}, {K.shape}")
    if options.shared_camera:
        K = np.broadcast_to(K.mean(0), K.shape).copy()  # one start for the shared intrinsics
    rgb = images if images.dtype == np.uint8 else (np.clip(images, 0, 1) * 255).round().astype(np.uint8)
    if track is None:
        track = lambda q, p: track_opencv(rgb, q, p, options.lk_window, options.lk_fb_threshold)  # noqa: E731
    stats: dict[str, Any] = {"options": asdict(options), "query_frames": query_frames(S, options.query_frames)}

    parts, n_kp = [], 0
    for q in stats["query_frames"]:  # per query frame
        kp = (keypoints or {}).get(q)
        kp = detect_keypoints(rgb[q], options.keypoints_per_frame, options.detector) if kp is None else kp
        n_kp += len(kp)
        if len(kp):
            parts.append(track(q, kp))
    tracks = Tracks.concat(parts, S)
    t_track = time.perf_counter()
    keep, mask, X = filter_tracks(tracks, E, K, (H, W), options, rgb) if len(tracks) else \
        (np.zeros(0, bool), np.zeros((0, S), bool), np.zeros((0, 3)))
    xy, mask, X = tracks.xy[keep], mask[keep], X[keep]
    stats.update(keypoints=n_kp, tracks=len(tracks), tracks_used=int(keep.sum()), observations=int(mask.sum()),
                 track_time_s=t_track - t0)
    if keep.sum():  # the fair "before": the best points for the predicted cameras, not the linear ones
        X = bundle_adjust(E, K, (H, W), X, xy, mask, options, points_only=True)[2]
    before = _mean_err(X, xy, mask, E, K)
    stats["reproj_error_before_px"] = {"mean": before[0], "median": before[1]}

    applied, reason, E2, K2, X2 = False, "", E, K, X
    if keep.sum() < options.min_tracks:
        reason = (f"only {int(keep.sum())} of {len(tracks)} tracks passed the filters (at least {options.min_tracks} "
                  "needed); the predicted cameras are kept")
    else:
        Eb, Kb, Xb, info = bundle_adjust(E, K, (H, W), X, xy, mask, options)
        stats["solver"] = info
        # points the adjustment moved behind a camera or far from an observation are dropped with their
        # observations; the errors before and after are compared on the observations that remain
        err_b = reprojection_errors(Xb, xy, Eb, Kb)
        good = ~((mask & ~(err_b <= options.max_reproj_error)).any(1))
        stats["points_dropped_after_ba"] = int((~good).sum())
        m2 = mask & good[:, None]
        before2, after = _mean_err(X, xy, m2, E, K), _mean_err(Xb, xy, m2, Eb, Kb)
        stats["reproj_error_before_px"] = {"mean": before2[0], "median": before2[1]}
        stats["reproj_error_after_px"] = {"mean": after[0], "median": after[1]}
        if good.sum() >= options.min_tracks and np.isfinite(after[0]) and after[0] <= before2[0] \
                and np.isfinite(Eb).all() and np.isfinite(Kb).all():
            applied, E2, K2, X2 = True, Eb, Kb, Xb
            keep[np.flatnonzero(keep)[~good]] = False
            xy, mask, X2 = xy[good], mask[good], X2[good]
            stats["tracks_used"] = int(keep.sum())
            stats["observations"] = int(mask.sum())
        else:
            reason = (f"bundle adjustment did not lower the reprojection error ({before[0]:.3f} -> {after[0]:.3f} px); "
                      "the predicted cameras are kept")
    if not applied:
        stats["reproj_error_after_px"] = stats["reproj_error_before_px"]
    stats.update(applied=applied, reason=reason, time_s=time.perf_counter() - t0)
    if reason:
        logger.warning("--ba: %s", reason)

    err = reprojection_errors(X2, xy, E2, K2) if len(X2) else np.zeros((0, S))
    per_point = np.where(mask, err, 0).sum(1) / np.maximum(mask.sum(1), 1)
    qf = tracks.query_frame[keep]
    if not applied:
        X2 = X
    q_xy = np.clip(np.round(xy[np.arange(len(xy)), qf]).astype(np.int64), 0, [W - 1, H - 1])
    colors = rgb[qf, q_xy[:, 1], q_xy[:, 0]] if len(xy) else np.zeros((0, 3), np.uint8)
    p_idx, f_idx = np.nonzero(mask)  # observations, point-major
    return BAResult(E2, K2, X2, colors, p_idx, f_idx, xy[p_idx, f_idx], per_point, applied, reason, stats)


# ---------------------------------------------------------------------------------------------- command line
class BARun:
    """``reconstruct --ba`` from start to end, so that the command line only calls in:

    ``run = BARun(model, cfg, ckpt, options)``, ``run.prepare((H, W))`` (once the images are loaded:
    resolves the tracker, gives the model its track head when the head tracks), ``with run.tracking(images) as qp:
    pred = model(images, query_points=qp)`` (frame 0's keypoints for the head; None for OpenCV), then
    ``run.refine(images, extrinsics, intrinsics, pred)``.
    """

    def __init__(self, model, cfg, ckpt, options: BAOptions) -> None:
        require_pycolmap()
        self.model, self.cfg, self.ckpt, self.options = model, cfg, ckpt, options
        self.tracker = options.tracker
        self.head_trained = None
        self._head: HeadTracker | None = None
        self._kp0: np.ndarray | None = None

    def prepare(self, image_hw: tuple[int, int]) -> None:
        """Pick the tracker (reads the checkpoint's track-head weights) and give the model its head.

        Raises:
            ValueError: the images are too small for a trained track head."""
        if self.tracker in ("auto", "head"):
            model = self.model
            device = next(model.parameters()).device
            head, trained = load_track_head(self.cfg, self.ckpt, device, image_hw)
            self.head_trained = trained
            if self.tracker == "auto":
                self.tracker = "head" if trained else "opencv"
                if not trained:
                    logger.info("--ba: the checkpoint has no trained track head; tracking with OpenCV's "
                                "Lucas-Kanade flow (--ba-tracker head uses the untrained head anyway)")
            elif not trained:
                logger.warning("--ba-tracker head: the checkpoint has no track-head weights; the head has random "
                               "weights (seed 0), so few tracks will pass the filters")
            if self.tracker == "head":
                model.track_head = head

    def tracking(self, images):
        """Context for the model's forward; yields the query points to pass (or None)."""
        import contextlib

        @contextlib.contextmanager
        def ctx():
            if self.tracker != "head":
                yield None
                return
            first = images[0].permute(1, 2, 0).float().cpu().numpy()  # [H, W, 3]
            self._kp0 = detect_keypoints(first, self.options.keypoints_per_frame, self.options.detector)
            if len(self._kp0) == 0:
                self._kp0 = np.array([[first.shape[1] / 2, first.shape[0] / 2]])  # the head needs one query
            self._head = HeadTracker(self.model, self._kp0)
            with self._head:
                yield self._head.query_points
        return ctx()

    def refine(self, images: np.ndarray, extrinsics, intrinsics, pred: dict | None = None) -> BAResult:
        """`refine_cameras` with the tracker chosen; ``images`` ``[S, H, W, 3]`` in [0, 1]."""
        track = None
        keypoints = None
        if self.tracker == "head":
            head = self._head
            track = lambda q, p: head(q, p, pred)  # noqa: E731
            keypoints = {0: self._kp0}
        res = refine_cameras(images, extrinsics, intrinsics, self.options, track=track, keypoints=keypoints)
        res.stats.update(tracker=self.tracker, track_head_trained=self.head_trained)
        if self._head is not None:
            self._head.fmaps = None  # free the feature maps
        return res

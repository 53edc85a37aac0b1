"""Training data: upstream-style multi-view samples, seeded augmentations, dynamic batches.

A **sample** is one scene seen by ``S`` frames, as upstream VGGT's ``ComposedDataset`` returns it::

    images       [S, 3, H, W]  float32 RGB in [0, 1]
    depths       [S, H, W]     float32 z-depth (0 = invalid)
    extrinsics   [S, 3, 4]     float32 camera-from-world [R | t], OpenCV axes
    intrinsics   [S, 3, 3]     float32 pinhole (integer pixel centres: u = fx x / z + cx)
    cam_points   [S, H, W, 3]  float32 points in each camera's frame
    world_points [S, H, W, 3]  float32 points in the world frame
    point_masks  [S, H, W]     bool: depth > 0 and finite
    seq_name     str;  ids [S] int64 (frame ids in the source sequence)

and a batch stacks ``B`` samples of the same ``S`` and ``H x W`` (``[B, S, ...]``).

**Sources** (``SourceConfig.kind``):

- ``"synthetic"``: `litevggt.data.synthetic` scenes rendered on the fly, with exact depth and cameras.
  Sample ``i`` of split ``train`` shows scene ``i`` (or ``i % num_scenes``); validation scenes use seeds
  disjoint from every training scene's.
- ``"scannet"``, ``"7scenes"``: the layouts read by `litevggt.eval.datasets` (``ScanNet``: ``color/``,
  ``depth/`` uint16 mm, ``pose/`` world-from-camera, ``intrinsic/intrinsic_color.txt``, and the reference
  mesh the reader checks for; ``SevenScenes``: ``seq-XX/frame-*.color.png / .depth.png / .pose.txt`` with the
  protocol intrinsics), all frames of each sequence (no evaluation keyframe sampling). Depth maps of
  another size than their images are brought to the image size by nearest neighbours first. Tested on
  scenes written by `litevggt.data.layouts`; on the real data sets only the readers' own assumptions
  hold (e.g. ScanNet's depth is taken as registered to the colour image).

**Determinism.** Everything a sample contains is a pure function of ``(seed, split, index, S, aspect)``:
its source, scene, frames and augmentations are drawn from ``numpy.random.default_rng([seed, split,
index])`` in a fixed order, never from a global generator. The batch of step ``t`` is a pure function of
``(seed, t, micro-batch, position)``, where the position is the number of samples used before it
(`DynamicBatchSampler`); that position is all an exact resume needs.

**Augmentations** (training only, as upstream's ``BaseDataset.process_one_image`` and
``ComposedDataset``): per frame a random crop of ``scales`` of each side (capped at 1) around the principal
point, a resize that covers the batch's ``H x W``, a crop to it around the principal point (images area /
bilinear, depth nearest, intrinsics updated exactly); then colour jitter (brightness, contrast,
saturation, hue in a random order, with probability ``p``; grayscale with ``gray_p``), shared by all frames
of a sample with probability ``shared_p``. Validation samples are only resized and cropped.
"""

from __future__ import annotations

import concurrent.futures
import logging
import math
import threading
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import cv2
import numpy as np
import torch

from .config import ColorJitterConfig, DataConfig, SourceConfig

logger = logging.getLogger(__name__)

__all__ = [
    "RawSample", "Source", "SyntheticSource", "ReaderSource", "TrainDataset", "BatchPlan",
    "DynamicBatchSampler", "BatchLoader", "collate", "target_hw", "process_frames", "color_jitter",
    "SAMPLE_KEYS",
]

SPLITS = {"train": 1, "val": 2}
SAMPLE_KEYS = ("images", "depths", "extrinsics", "intrinsics", "cam_points", "world_points", "point_masks")
_DEPTH_EPS = 1e-8
_BATCH_STREAM = 0xB47C  # seed streams, so that batch plans and samples never share draws
_SAMPLE_STREAM = 0x5A3E


# ---------------------------------------------------------------------------------------- raw frames
@dataclass
class RawSample:
    """Frames of one scene at their native resolution, before cropping and augmentation.

    Attributes:
        images: ``[S, h, w, 3]`` float32 RGB in [0, 1].
        depths: ``[S, h, w]`` float32 (0 = invalid).
        extrinsics: ``[S, 3, 4]`` float64 camera-from-world; intrinsics: ``[S, 3, 3]`` float64.
        name: the sequence; ids: frame ids in it.
    """

    images: np.ndarray
    depths: np.ndarray
    extrinsics: np.ndarray
    intrinsics: np.ndarray
    name: str
    ids: List[int]


class Source:
    """A data source: ``load(rng, index, num_frames, split)`` returns a `RawSample`."""

    kind: str = ""

    def has_split(self, split: str) -> bool:  # pragma: no cover - interface
        raise NotImplementedError

    def load(self, rng: np.random.Generator, index: int, num_frames: int, split: str) -> RawSample:  # pragma: no cover
        raise NotImplementedError


class SyntheticSource(Source):
    """Rendered rooms (`litevggt.data.synthetic`): exact depth, cameras and points.

    Scene ``k`` of split ``train`` has the layout seed ``2 * (seed * 2**32 + k)``, of ``val`` that plus 1,
    so validation scenes never occur in training. The trajectory kind and the field of view come from the
    scene's own seed; the frame count is the batch's.

    Args:
        cfg: the source's configuration; image_size: the training width (the default render size);
        seed: the run's data seed.
    """

    kind = "synthetic"

    def __init__(self, cfg: SourceConfig, image_size: int, seed: int) -> None:
        self.cfg = cfg
        self.seed = int(seed)
        self.render_hw = tuple(cfg.render_size) if cfg.render_size is not None else (image_size, image_size)
        self._textures = None
        self._lock = threading.Lock()
        self._cache: "OrderedDict[tuple, RawSample]" = OrderedDict()

    def has_split(self, split: str) -> bool:
        return True

    def scene_seed(self, k: int, split: str) -> int:
        return 2 * (self.seed * 2 ** 32 + int(k)) + (1 if split == "val" else 0)

    def load(self, rng: np.random.Generator, index: int, num_frames: int, split: str) -> RawSample:
        k = index % self.cfg.num_scenes if self.cfg.num_scenes else index
        pool = self.cfg.pool_frames
        if pool is not None:
            if num_frames > pool:
                raise ValueError(f"a sample of {num_frames} frames needs pool_frames >= {num_frames}; got {pool}")
            raw = self._cached((split, k, pool))
            ids = np.sort(rng.choice(pool, size=num_frames, replace=False))  # path order, varied baselines
            return RawSample(images=raw.images[ids], depths=raw.depths[ids], extrinsics=raw.extrinsics[ids],
                             intrinsics=raw.intrinsics[ids], name=raw.name, ids=[int(i) for i in ids])
        return self._cached((split, k, num_frames))

    def _cached(self, key: tuple) -> RawSample:
        split, k, num_frames = key
        with self._lock:
            if key in self._cache:
                self._cache.move_to_end(key)
                return self._cache[key]
        raw = self._render(self.scene_seed(k, split), num_frames)
        if self.cfg.cache:
            with self._lock:
                self._cache[key] = raw
                while len(self._cache) > self.cfg.cache:
                    self._cache.popitem(last=False)
        return raw

    def _render(self, scene_seed: int, S: int) -> RawSample:
        from ..data.synthetic import camera_trajectory, load_textures, pinhole_intrinsics
        from ..data.wide import make_scene, wide_trajectory

        with self._lock:
            if self._textures is None:
                self._textures = load_textures(device="cpu", dtype=torch.float32)
        own = np.random.default_rng([scene_seed, 7])  # the scene's own choices (not the sample's)
        kind = self.cfg.trajectories[int(own.integers(len(self.cfg.trajectories)))]
        fov = float(own.uniform(*self.cfg.fov_x))
        H, W = self.render_hw
        scene = make_scene(scene_seed, self.cfg.rooms)
        if kind == "wide":
            E = wide_trajectory(scene, S, scene_seed, dtype=torch.float64).float()  # [S, 3, 4]
        else:
            E = camera_trajectory(scene, kind, S, scene_seed, dtype=torch.float64).float()  # [S, 3, 4]
        K = pinhole_intrinsics(S, H, W, fov)  # [S, 3, 3]
        images, depth = scene.render(E, K, H, W, textures=self._textures)  # [S, 3, H, W], [S, H, W]
        return RawSample(images=images.permute(0, 2, 3, 1).contiguous().numpy(), depths=depth.numpy(),
                         extrinsics=E.double().numpy(), intrinsics=K.double().numpy(),
                         name=f"synthetic_{scene_seed}_{kind}" + ("" if self.cfg.rooms == "default" else f"_{self.cfg.rooms}"),
                         ids=list(range(S)))


class ReaderSource(Source):
    """Sequences of a benchmark layout read by `litevggt.eval.datasets` (``scannet``, ``7scenes``).

    Every frame of a sequence is available (the evaluation protocols' keyframe sampling is off). A sample
    draws a sequence uniformly (upstream's ``inside_random``), a start frame, and the other frames within
    ``nearby * S`` of it (duplicates only when the window is too small, as upstream allows).

    Args:
        cfg: the source's configuration (``root``, ``scenes``, ``val_scenes``, ``nearby``).
    """

    def __init__(self, cfg: SourceConfig) -> None:
        from ..eval.datasets import ScanNet, SevenScenes

        self.cfg = cfg
        self.kind = cfg.kind
        if cfg.kind == "scannet":
            self.reader = ScanNet(cfg.root, frames=None, num_scenes=None)
        elif cfg.kind == "7scenes":
            self.reader = SevenScenes(cfg.root, kf_every=1, frames=None, split="all")
        else:  # pragma: no cover - SourceConfig checks the kind
            raise ValueError(f"no reader for {cfg.kind!r}")
        found = self.reader.scene_names()
        for field_name in ("scenes", "val_scenes"):
            listed = getattr(cfg, field_name) or ()
            unknown = [s for s in listed if s not in found]
            if unknown:
                raise ValueError(f"{cfg.kind} source: {field_name} {unknown} not found under {cfg.root!r} "
                                 f"(found {found[:6]}{' ...' if len(found) > 6 else ''})")
        val = list(cfg.val_scenes or ())
        train = list(cfg.scenes) if cfg.scenes is not None else [s for s in found if s not in val]
        both = sorted(set(train) & set(val))
        if both:
            raise ValueError(f"{cfg.kind} source: scenes {both} are listed for training and for validation")
        if not train:
            raise ValueError(f"{cfg.kind} source under {cfg.root!r}: no training scene left "
                             f"(found {found}, held out {val})")
        self.names = {"train": train, "val": val}
        self._scenes: Dict[str, Any] = {}
        self._lock = threading.Lock()

    def has_split(self, split: str) -> bool:
        return bool(self.names[split])

    def _scene(self, name: str):
        with self._lock:
            if name not in self._scenes:
                sc = self.reader.load(name)
                if sc.intrinsics is None:
                    raise ValueError(f"{self.kind} scene {name!r} has no intrinsics (intrinsic/intrinsic_color.txt); "
                                     "training needs them")
                if sc.depth_paths is None:
                    raise ValueError(f"{self.kind} scene {name!r} has no depth maps; training needs them")
                self._scenes[name] = sc
            return self._scenes[name]

    def load(self, rng: np.random.Generator, index: int, num_frames: int, split: str) -> RawSample:
        names = self.names[split]
        name = names[int(rng.integers(len(names)))]
        sc = self._scene(name)
        ids = _nearby_ids(rng, sc.num_frames, num_frames, self.cfg.nearby)
        images, depths = [], []
        for i in ids:
            bgr = cv2.imread(str(sc.image_paths[i]), cv2.IMREAD_COLOR)
            if bgr is None:
                raise ValueError(f"cannot read image {sc.image_paths[i]}")
            img = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0
            d = sc.load_depth(i)
            if d.shape != img.shape[:2]:
                d = cv2.resize(d, (img.shape[1], img.shape[0]), interpolation=cv2.INTER_NEAREST_EXACT)
            images.append(img)
            depths.append(d.astype(np.float32))
        if len({im.shape for im in images}) > 1:
            raise ValueError(f"{self.kind} scene {name!r}: frames {ids} have different image sizes")
        return RawSample(images=np.stack(images), depths=np.stack(depths),
                         extrinsics=np.asarray(sc.extrinsics, np.float64)[ids],
                         intrinsics=np.asarray(sc.intrinsics, np.float64)[ids], name=name,
                         ids=[int(sc.frame_ids[i]) if str(sc.frame_ids[i]).isdigit() else i for i in ids])


def _nearby_ids(rng: np.random.Generator, n: int, S: int, nearby: float) -> List[int]:
    """``S`` frame indices of a sequence of ``n``: a random start first, the rest near it."""
    start = int(rng.integers(n))
    if nearby > 0:
        r = max(1, int(S * nearby))
        pool = [i for i in range(max(0, start - r), min(n, start + r + 1)) if i != start]
    else:
        pool = [i for i in range(n) if i != start]
    if S == 1:
        return [start]
    if not pool:
        return [start] * S
    replace = len(pool) < S - 1
    others = rng.choice(np.asarray(pool), size=S - 1, replace=replace)
    return [start] + [int(i) for i in others]


def build_sources(cfg: DataConfig, seed: int) -> List[Source]:
    out: List[Source] = []
    for s in cfg.sources:
        out.append(SyntheticSource(s, cfg.image_size, seed) if s.kind == "synthetic" else ReaderSource(s))
    return out


# ---------------------------------------------------------------------------------------- geometry of crops
def target_hw(image_size: int, aspect: float, patch_size: int = 14) -> Tuple[int, int]:
    """``(H, W)`` of a batch (upstream ``get_target_shape``): ``W = image_size``, ``H = int(W * aspect)``
    floored to a multiple of the patch size (at least one patch)."""
    h = int(image_size * aspect)
    h = max(patch_size, (h // patch_size) * patch_size)
    return h, image_size


def _crop(img: np.ndarray, depth: np.ndarray, K: np.ndarray, hw: Tuple[int, int]):
    """Crop ``hw`` around the principal point (clamped inside the image); ``K`` shifted."""
    h, w = img.shape[:2]
    ch, cw = min(hw[0], h), min(hw[1], w)
    top = int(min(max(round(K[1, 2] - ch / 2), 0), h - ch))
    left = int(min(max(round(K[0, 2] - cw / 2), 0), w - cw))
    K = K.copy()
    K[0, 2] -= left
    K[1, 2] -= top
    return img[top:top + ch, left:left + cw], depth[top:top + ch, left:left + cw], K


def _resize(img: np.ndarray, depth: np.ndarray, K: np.ndarray, hw: Tuple[int, int]):
    """Resize to ``hw`` (images area when shrinking, else bilinear; depth nearest), ``K`` scaled with
    pixel edges aligned: ``c' = (c + 0.5) s - 0.5``, ``f' = f s``."""
    h, w = img.shape[:2]
    nh, nw = hw
    if (nh, nw) == (h, w):
        return img, depth, K
    sy, sx = nh / h, nw / w
    interp = cv2.INTER_AREA if sx * sy < 1 else cv2.INTER_LINEAR
    img = cv2.resize(img, (nw, nh), interpolation=interp)
    depth = cv2.resize(depth, (nw, nh), interpolation=cv2.INTER_NEAREST_EXACT)
    K = K.copy()
    K[0, 0] *= sx
    K[0, 1] *= sx
    K[1, 1] *= sy
    K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return img, depth, K


def process_frames(raw: RawSample, hw: Tuple[int, int], rng: Optional[np.random.Generator],
                   scales: Optional[Tuple[float, float]]):
    """Crop (random scale, when ``rng`` and ``scales``), resize to cover ``hw`` and crop to ``hw``.

    Returns:
        ``(images [S, H, W, 3], depths [S, H, W], intrinsics [S, 3, 3])`` (numpy; extrinsics unchanged).
    """
    th, tw = hw
    imgs, depths, Ks = [], [], []
    for img, d, K in zip(raw.images, raw.depths, raw.intrinsics):
        if rng is not None and scales is not None:
            s = np.minimum(rng.uniform(scales[0], scales[1], 2), 1.0)  # (h, w) scales, never padding
            h, w = img.shape[:2]
            img, d, K = _crop(img, d, K, (max(1, int(h * s[0])), max(1, int(w * s[1]))))
        h, w = img.shape[:2]
        f = max(th / h, tw / w)  # cover the target
        nh, nw = max(th, int(math.ceil(h * f - 1e-9))), max(tw, int(math.ceil(w * f - 1e-9)))
        img, d, K = _resize(img, d, K, (nh, nw))
        img, d, K = _crop(img, d, K, hw)
        imgs.append(img)
        depths.append(d)
        Ks.append(K)
    return np.stack(imgs), np.stack(depths), np.stack(Ks)


def depth_to_points(depths: np.ndarray, extrinsics: np.ndarray, intrinsics: np.ndarray):
    """Camera and world points of every pixel (float64 math, integer pixel centres).

    Args:
        depths: ``[S, H, W]``; extrinsics: ``[S, 3, 4]`` camera-from-world; intrinsics: ``[S, 3, 3]``.

    Returns:
        ``(cam_points [S, H, W, 3], world_points [S, H, W, 3], point_masks bool [S, H, W])``.
    """
    S, H, W = depths.shape
    d = depths.astype(np.float64)
    valid = np.isfinite(d) & (d > _DEPTH_EPS)
    d = np.where(valid, d, 0.0)
    u = np.arange(W, dtype=np.float64)[None, None, :]
    v = np.arange(H, dtype=np.float64)[None, :, None]
    K = intrinsics.astype(np.float64)
    x = (u - K[:, 0, 2, None, None]) * d / K[:, 0, 0, None, None]  # [S, H, W]
    y = (v - K[:, 1, 2, None, None]) * d / K[:, 1, 1, None, None]
    cam = np.stack([x, y, d], axis=-1)  # [S, H, W, 3]
    R, t = extrinsics[:, :, :3].astype(np.float64), extrinsics[:, :, 3].astype(np.float64)
    world = np.einsum("shwj,sjk->shwk", cam - t[:, None, None, :], R)  # R^T (X_cam - t)
    return cam, world, valid


# ---------------------------------------------------------------------------------------- colour
def _gray(img: torch.Tensor) -> torch.Tensor:
    r, g, b = img.unbind(-3)
    return (0.299 * r + 0.587 * g + 0.114 * b).unsqueeze(-3)  # [..., 1, H, W]


def _rgb_to_hsv(img: torch.Tensor) -> torch.Tensor:
    r, g, b = img.unbind(-3)
    maxc, _ = img.max(dim=-3)
    minc, _ = img.min(dim=-3)
    delta = maxc - minc
    s = torch.where(maxc > 0, delta / maxc.clamp_min(1e-12), torch.zeros_like(maxc))
    dc = delta.clamp_min(1e-12)
    rc, gc, bc = (maxc - r) / dc, (maxc - g) / dc, (maxc - b) / dc
    h = torch.where(maxc == r, bc - gc, torch.where(maxc == g, 2.0 + rc - bc, 4.0 + gc - rc))
    h = torch.where(delta > 0, (h / 6.0) % 1.0, torch.zeros_like(h))
    return torch.stack([h, s, maxc], dim=-3)


def _hsv_to_rgb(hsv: torch.Tensor) -> torch.Tensor:
    h, s, v = hsv.unbind(-3)
    i = torch.floor(h * 6.0)
    f = h * 6.0 - i
    i = i.long() % 6
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    choices = [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)]
    out = []
    for c in range(3):
        ch = torch.zeros_like(v)
        for k, trip in enumerate(choices):
            ch = torch.where(i == k, trip[c], ch)
        out.append(ch)
    return torch.stack(out, dim=-3)


def _jitter_params(rng: np.random.Generator, cfg: ColorJitterConfig) -> dict:
    def factor(x: float) -> float:
        return float(rng.uniform(max(0.0, 1.0 - x), 1.0 + x))

    return {"apply": bool(rng.random() < cfg.p), "order": [int(i) for i in rng.permutation(4)],
            "brightness": factor(cfg.brightness), "contrast": factor(cfg.contrast),
            "saturation": factor(cfg.saturation), "hue": float(rng.uniform(-cfg.hue, cfg.hue)),
            "gray": bool(rng.random() < cfg.gray_p)}


def _apply_jitter(img: torch.Tensor, p: dict) -> torch.Tensor:
    """``img [..., 3, H, W]`` in [0, 1] with one draw of parameters (torchvision's operations)."""
    if p["apply"]:
        for op in p["order"]:
            if op == 0:
                img = (img * p["brightness"]).clamp(0, 1)
            elif op == 1:
                mean = _gray(img).mean(dim=(-3, -2, -1), keepdim=True)
                img = ((img - mean) * p["contrast"] + mean).clamp(0, 1)
            elif op == 2:
                g = _gray(img)
                img = ((img - g) * p["saturation"] + g).clamp(0, 1)
            elif p["hue"] != 0.0:
                hsv = _rgb_to_hsv(img)
                hsv = torch.cat([(hsv[..., :1, :, :] + p["hue"]) % 1.0, hsv[..., 1:, :, :]], dim=-3)
                img = _hsv_to_rgb(hsv).clamp(0, 1)
    if p["gray"]:
        img = _gray(img).expand_as(img).contiguous()
    return img


def color_jitter(images: torch.Tensor, rng: np.random.Generator, cfg: ColorJitterConfig) -> torch.Tensor:
    """Upstream's colour augmentation on ``images [S, 3, H, W]``: one draw for all frames with probability
    ``cfg.shared_p``, else one per frame (contrast uses each frame's own mean)."""
    if rng.random() < cfg.shared_p:
        p = _jitter_params(rng, cfg)
        return torch.stack([_apply_jitter(im, p) for im in images])
    return torch.stack([_apply_jitter(im, _jitter_params(rng, cfg)) for im in images])


# ---------------------------------------------------------------------------------------- the dataset
class TrainDataset:
    """Samples of one split: ``dataset[(index, num_frames, aspect)]`` -> a sample dict (module docstring).

    Args:
        cfg: the data configuration; seed: the run's data seed.
        split: ``"train"`` (augmented when ``cfg.augment``) or ``"val"`` (held-out scenes or seeds, never
            augmented).
        patch_size: image heights are multiples of it.
        sources: prebuilt sources (shared between the splits), or None to build them from ``cfg``.
    """

    def __init__(self, cfg: DataConfig, seed: int, split: str = "train", patch_size: int = 14,
                 sources: Optional[Sequence[Source]] = None) -> None:
        if split not in SPLITS:
            raise ValueError(f"split must be one of {tuple(SPLITS)}; got {split!r}")
        self.cfg, self.seed, self.split, self.patch_size = cfg, int(seed), split, patch_size
        all_sources = list(sources) if sources is not None else build_sources(cfg, seed)
        pairs = [(s, c.weight) for s, c in zip(all_sources, cfg.sources) if s.has_split(split)]
        self.sources = [s for s, _ in pairs]
        w = np.array([x for _, x in pairs], dtype=np.float64)
        self.weights = w / w.sum() if len(w) else w
        self.all_sources = all_sources

    def __len__(self) -> int:
        """Samples are indexed by any int >= 0 (scenes repeat or are drawn at random)."""
        return 2 ** 62

    @property
    def available(self) -> bool:
        return bool(self.sources)

    def hw(self, aspect: float) -> Tuple[int, int]:
        return target_hw(self.cfg.image_size, aspect, self.patch_size)

    def __getitem__(self, key: Tuple[int, int, float]) -> Dict[str, Any]:
        index, num_frames, aspect = key
        if not self.sources:
            raise ValueError(f"no data source has {self.split} scenes")
        rng = np.random.default_rng([self.seed, _SAMPLE_STREAM, SPLITS[self.split], int(index)])
        src = self.sources[int(rng.choice(len(self.sources), p=self.weights))] if len(self.sources) > 1 \
            else self.sources[0]
        raw = src.load(rng, int(index), int(num_frames), self.split)
        augment = self.split == "train" and self.cfg.augment
        images, depths, Ks = process_frames(raw, self.hw(aspect), rng if augment else None, self.cfg.scales)
        cam, world, valid = depth_to_points(depths, raw.extrinsics, Ks)
        img = torch.from_numpy(np.ascontiguousarray(images.transpose(0, 3, 1, 2))).float()  # [S, 3, H, W]
        if augment and self.cfg.color_jitter is not None:
            img = color_jitter(img, rng, self.cfg.color_jitter)
        return {
            "seq_name": raw.name,
            "ids": torch.tensor(raw.ids, dtype=torch.int64),
            "images": img.contiguous(),
            "depths": torch.from_numpy(np.where(valid, depths, 0.0).astype(np.float32)),
            "extrinsics": torch.from_numpy(raw.extrinsics.astype(np.float32)),
            "intrinsics": torch.from_numpy(Ks.astype(np.float32)),
            "cam_points": torch.from_numpy(cam.astype(np.float32)),
            "world_points": torch.from_numpy(world.astype(np.float32)),
            "point_masks": torch.from_numpy(valid),
        }


def collate(samples: Sequence[Mapping[str, Any]]) -> Dict[str, Any]:
    """Stack samples of one ``S`` and ``H x W`` into ``[B, S, ...]`` tensors (``seq_name`` a list)."""
    out: Dict[str, Any] = {"seq_name": [s["seq_name"] for s in samples]}
    for k in ("ids",) + SAMPLE_KEYS:
        out[k] = torch.stack([s[k] for s in samples])
    return out


# ---------------------------------------------------------------------------------------- batches
@dataclass(frozen=True)
class BatchPlan:
    """One micro-batch of one process.

    Attributes:
        step, micro: the optimiser step and micro-batch it belongs to.
        num_frames, aspect, hw: shared by the batch.
        start: the global position of the first sample of the micro-batch (all processes).
        global_size: samples in the micro-batch over all processes; indices: this process's samples.
    """

    step: int
    micro: int
    num_frames: int
    aspect: float
    hw: Tuple[int, int]
    start: int
    global_size: int
    indices: Tuple[int, ...]

    @property
    def end(self) -> int:
        """The position after this micro-batch (the next one's ``start``)."""
        return self.start + self.global_size


class DynamicBatchSampler:
    """Upstream's dynamic batching with an image budget, deterministically.

    Micro-batch ``(step, micro)`` draws ``S`` uniformly from ``frames`` and ``aspect`` uniformly from
    ``aspects`` (rounded to 0.01, as upstream) from ``default_rng([seed, step, micro])``; every process
    gets ``images_per_batch // S`` samples and process ``r`` of ``W`` takes the ``r``-th slice of the
    ``W * (images_per_batch // S)`` samples starting at the position ``start``. One process with twice the
    budget therefore sees exactly the samples of two.

    Args:
        cfg: the data configuration; seed: the data seed.
        world_size, rank: the process group; patch_size: for the batch's height.
    """

    def __init__(self, cfg: DataConfig, seed: int, world_size: int = 1, rank: int = 0, patch_size: int = 14) -> None:
        if not (0 <= rank < world_size):
            raise ValueError(f"rank must be in [0, world_size); got rank={rank}, world_size={world_size}")
        self.cfg, self.seed, self.world_size, self.rank, self.patch_size = cfg, int(seed), world_size, rank, patch_size

    def plan(self, step: int, micro: int, start: int) -> BatchPlan:
        rng = np.random.default_rng([self.seed, _BATCH_STREAM, int(step), int(micro)])
        lo, hi = self.cfg.frames
        S = int(rng.integers(lo, hi + 1))
        aspect = round(float(rng.uniform(*self.cfg.aspects)), 2)
        b = max(1, self.cfg.images_per_batch // S)
        first = start + self.rank * b
        return BatchPlan(step=step, micro=micro, num_frames=S, aspect=aspect,
                         hw=target_hw(self.cfg.image_size, aspect, self.patch_size), start=start,
                         global_size=b * self.world_size, indices=tuple(range(first, first + b)))


class BatchLoader:
    """Loads the batch of a `BatchPlan`, optionally prefetching the next one in threads.

    The content of a batch depends only on its plan, so prefetching never changes what is trained on.

    Args:
        dataset: the training dataset; workers: loader threads (0: load in the caller's thread).
    """

    def __init__(self, dataset: TrainDataset, workers: int = 0) -> None:
        self.dataset = dataset
        self.pool = concurrent.futures.ThreadPoolExecutor(max_workers=workers, thread_name_prefix="litevggt-data") \
            if workers > 0 else None
        self._pending: Dict[BatchPlan, List[concurrent.futures.Future]] = {}

    def _key(self, plan: BatchPlan, i: int) -> Tuple[int, int, float]:
        return (i, plan.num_frames, plan.aspect)

    def prefetch(self, plan: BatchPlan) -> None:
        if self.pool is None or plan in self._pending:
            return
        self._pending[plan] = [self.pool.submit(self.dataset.__getitem__, self._key(plan, i)) for i in plan.indices]

    def load(self, plan: BatchPlan) -> Dict[str, Any]:
        futures = self._pending.pop(plan, None)
        for stale in list(self._pending):  # plans that will not be asked for any more
            if stale.step < plan.step or (stale.step == plan.step and stale.micro <= plan.micro):
                for f in self._pending.pop(stale):
                    f.cancel()
        if futures is not None:
            samples = [f.result() for f in futures]
        else:
            samples = [self.dataset[self._key(plan, i)] for i in plan.indices]
        return collate(samples)

    def close(self) -> None:
        for fs in self._pending.values():
            for f in fs:
                f.cancel()
        self._pending.clear()
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)
            self.pool = None

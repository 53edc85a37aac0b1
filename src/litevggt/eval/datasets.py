"""Readers for the benchmark layouts of the paper's protocols, with their frame sampling.

Each reader validates its folder when it is opened (a missing or malformed folder raises ``ValueError``
naming the expected layout, `LAYOUTS`), lists its scenes, and loads one scene as an
`EvalScene`: image paths, ground-truth cameras (camera-from-world ``[S, 3, 4]``, OpenCV axes, GT
units), and whatever the protocol compares against (depth maps, a reference cloud). Images are read and
preprocessed by `load_scene_images` (VGGT's ``"crop"``: width ``resolution`` (518), height the
nearest multiple of 14, centre-cropped to 518 when taller); `depth_to_model_grid` and
`intrinsics_to_model_grid` carry GT depth and intrinsics onto the same pixel grid.

=============  ==========  ==================================================================  ===========
dataset        protocol    sampling                                                            tested on
=============  ==========  ==================================================================  ===========
``scannet``    scannet     ScanNet-50: 50 scenes (every ``len // 50``-th sorted folder);        synthetic,
                           ``frames`` (1000 / 496 / 296 / 96) = the first valid frame + every   end to end
                           ``len(rest) // (frames - 1)``-th of the rest (FastVGGT)
``7scenes``    pointmap    the sequences of each scene's ``TestSplit.txt``; every 3rd frame      synthetic,
                           (keyframes)                                                          end to end
``nrgbd``      pointmap    every scene; every 3rd frame (at most half the frames apart)          hand-made
``dtu``        pointmap    48 views uniformly spaced over the scan's sorted images               hand-made
``co3d``       pose        8 frames per sequence, drawn with a seed (sequences of >= 50 frames)  hand-made
``tnt``        tnt         every image (or ``frames`` uniformly spaced)                          hand-made
=============  ==========  ==================================================================  ===========

"synthetic, end to end": `litevggt.data.layouts` writes rendered scenes in the layout and
``litevggt eval`` runs on them in the tests. "hand-made": no copy of these data sets exists here; the
readers were checked on a few files written by the tests in the documented layout (parsing, axis
conventions, sampling), never on the real data, whose quirks they may not know. The protocols themselves are
in `litevggt.eval.runner`.
"""

from __future__ import annotations

import gzip
import json
import logging
import os
import re
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple, Type, Union

import cv2
import numpy as np

from ..utils.images import image_hw, is_image_file, natural_key

logger = logging.getLogger(__name__)

PathLike = Union[str, os.PathLike]

__all__ = [
    "LAYOUTS", "DATASETS", "EvalScene", "EvalDataset", "ScanNet", "SevenScenes", "NRGBD", "DTU", "CO3D",
    "TanksAndTemples", "open_dataset", "load_scene_images", "depth_to_model_grid", "intrinsics_to_model_grid",
    "scannet_frame_selection", "uniform_indices", "read_pose_txt", "read_mvsnet_cam", "read_pfm",
    "SCANNET_FRAME_COUNTS", "SEVEN_SCENES_INTRINSICS", "NRGBD_INTRINSICS", "pt3d_to_opencv",
]

#: The sequence lengths of the paper's ScanNet-50 table.
SCANNET_FRAME_COUNTS = (1000, 496, 296, 96)
#: 7-Scenes pinhole intrinsics ``(fx, fy, cx, cy)`` at 640 x 480 used by SimpleRecon, Spann3R, CUT3R, FastVGGT.
SEVEN_SCENES_INTRINSICS = (525.0, 525.0, 320.0, 240.0)
#: NRGBD intrinsics ``(fx, fy, cx, cy)`` at 640 x 480.
NRGBD_INTRINSICS = (554.2562584220408, 554.2562584220408, 320.0, 240.0)

LAYOUTS: Dict[str, str] = {
    "scannet": (
        "ROOT/<scene>/color/<id>.jpg           (processed ScanNet: integer frame ids)\n"
        "ROOT/<scene>/pose/<id>.txt            (4x4 world-from-camera; frames with inf/nan poses are skipped)\n"
        "ROOT/<scene>/intrinsic/intrinsic_color.txt   (4x4, optional)\n"
        "ROOT/<scene>/<scene>_vh_clean_2.ply   (reference mesh; or GT_ROOT/<scene>/<scene>_vh_clean_2.ply)"),
    "7scenes": (
        "ROOT/<scene>/seq-XX/frame-XXXXXX.color.png\n"
        "ROOT/<scene>/seq-XX/frame-XXXXXX.depth.png   (uint16 millimetres, 65535 = invalid; "
        ".depth.proj.png preferred when present)\n"
        "ROOT/<scene>/seq-XX/frame-XXXXXX.pose.txt    (4x4 world-from-camera)\n"
        "ROOT/<scene>/TestSplit.txt                   (optional: lines 'sequenceN'; default: every seq-XX)"),
    "nrgbd": (
        "ROOT/<scene>/images/img<i>.png\n"
        "ROOT/<scene>/depth/depth<i>.png   (uint16 millimetres)\n"
        "ROOT/<scene>/poses.txt            (4 lines per frame: 4x4 world-from-camera, OpenGL axes; nan = invalid)"),
    "dtu": (
        "ROOT/scan<N>/images/<stem>.png|jpg\n"
        "ROOT/scan<N>/cams/<stem>_cam.txt      (MVSNet: 'extrinsic' 4x4 world-to-camera, 'intrinsic' 3x3)\n"
        "ROOT/scan<N>/depths/<stem>.npy|pfm    (GT depth, millimetres)\n"
        "ROOT/scan<N>/binary_masks/<stem>.png  (optional object masks)"),
    "co3d": (
        "ANNO_DIR/<category>_test.jgz   (VGGT / PoseDiffusion preprocessed: {sequence: [{filepath, R, T, ...}]},"
        " images at ROOT/<filepath>)\n"
        "or ROOT/<category>/frame_annotations.jgz   (raw CO3Dv2; images at ROOT/<image.path>)"),
    "tnt": (
        "ROOT/<Scene>/images/*.jpg          (or the images directly in ROOT/<Scene>/)\n"
        "ROOT/<Scene>/<Scene>_COLMAP_SfM.log (trajectory log: 'id id n' + 4x4 world-from-camera per image)\n"
        "ROOT/<Scene>/<Scene>.ply            (GT cloud)\n"
        "ROOT/<Scene>/<Scene>_trans.txt      (optional 4x4: log frame -> GT cloud frame)"),
}


# ------------------------------------------------------------------------------------------------
# scene container
# ------------------------------------------------------------------------------------------------
@dataclass
class EvalScene:
    """One evaluation unit (a ScanNet scene, a 7-Scenes sequence, a CO3D sequence, ...).

    Attributes:
        dataset: the reader's name; protocol: ``"scannet"``, ``"pointmap"``, ``"pose"`` or ``"tnt"``.
        name: unique, file-name safe id (the resumable result is ``scenes/<method>/<name>.json``).
        group: the pooling group of pose AUCs (the CO3D category; the scene itself elsewhere).
        image_paths: ``S`` images in order; frame_ids: their ids.
        extrinsics: GT camera-from-world ``[S, 3, 4]`` float64 (OpenCV axes, GT units).
        intrinsics: GT ``[S, 3, 3]`` at the original image size, or None.
        depth_paths: GT depth per frame or None; depth_scale: stored value per GT unit (1000 for mm PNGs
            read as metres); depth_range: valid ``(min, max)`` in GT units (others become 0 = invalid).
        mask_paths: optional object masks (non-zero = valid).
        gt_cloud_path: reference point cloud (PLY), or None; gt_transform: optional 4x4 applied to the
            aligned prediction before comparing with the cloud (Tanks and Temples ``_trans.txt``).
        units: name of the GT length unit; meta: anything else worth recording.
    """

    dataset: str
    protocol: str
    name: str
    group: str
    image_paths: List[Path]
    frame_ids: List[str]
    extrinsics: np.ndarray
    intrinsics: Optional[np.ndarray] = None
    depth_paths: Optional[List[Path]] = None
    depth_scale: float = 1000.0
    depth_range: Tuple[float, float] = (1e-3, 10.0)
    mask_paths: Optional[List[Path]] = None
    gt_cloud_path: Optional[Path] = None
    gt_transform: Optional[np.ndarray] = None
    units: str = "m"
    meta: Dict[str, object] = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return len(self.image_paths)

    def load_depth(self, i: int) -> np.ndarray:
        """GT depth of frame ``i``: float32 ``[h, w]`` in GT units, 0 where invalid or out of range."""
        if self.depth_paths is None:
            raise ValueError(f"{self.dataset} scene {self.name} has no GT depth")
        p = self.depth_paths[i]
        if p.suffix == ".npy":
            d = np.load(p).astype(np.float32)
        elif p.suffix == ".pfm":
            d = read_pfm(p).astype(np.float32)
        else:
            raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
            if raw is None:
                raise ValueError(f"cannot read depth map {p}")
            d = raw.astype(np.float32)
            if raw.dtype == np.uint16:
                d[raw == 65535] = 0.0
        d = np.squeeze(d)
        if d.ndim != 2:
            raise ValueError(f"depth map {p} must be [h, w]; got {d.shape}")
        d = np.nan_to_num(d, nan=0.0, posinf=0.0, neginf=0.0) / self.depth_scale
        lo, hi = self.depth_range
        d[(d < lo) | (d > hi)] = 0.0
        if self.mask_paths is not None:
            m = cv2.imread(str(self.mask_paths[i]), cv2.IMREAD_GRAYSCALE)
            if m is None:
                raise ValueError(f"cannot read mask {self.mask_paths[i]}")
            if m.shape != d.shape:
                m = cv2.resize(m, (d.shape[1], d.shape[0]), interpolation=cv2.INTER_NEAREST_EXACT)
            d[m == 0] = 0.0
        return d

    def load_gt_cloud(self) -> np.ndarray:
        """The reference cloud ``[M, 3]`` float64 (ScanNet mesh vertices, Tanks and Temples GT)."""
        from ..io import read_ply

        if self.gt_cloud_path is None:
            raise ValueError(f"{self.dataset} scene {self.name} has no reference point cloud")
        pts, _ = read_ply(self.gt_cloud_path)
        return np.asarray(pts, dtype=np.float64)


class EvalDataset:
    """Base reader: ``root`` checked on construction, `scene_names`, `load`."""

    name: str = ""
    protocol: str = ""

    def __init__(self, root: PathLike) -> None:
        self.root = Path(root).expanduser()
        if not self.root.is_dir():
            self._fail(f"root {str(self.root)!r} is not a folder")

    # -- errors ----------------------------------------------------------------------------------
    def _fail(self, what: str) -> None:
        raise ValueError(f"{self.name}: {what}; expected layout:\n{LAYOUTS[self.name]}")

    def _select(self, found: Sequence[str], scenes: Optional[Sequence[str]], layout: str) -> List[str]:
        """`scenes` (all of `found` if None); an empty `found` or a scene not in it is an error naming it."""
        if not found:
            self._fail(f"no {layout} under {str(self.root)!r}")
        unknown = [s for s in scenes or () if s not in found]
        if unknown:
            self._fail(f"scenes {unknown} not found under {str(self.root)!r} (found {sorted(found)[:5]}...)")
        return list(found if scenes is None else scenes)

    def scene_names(self) -> List[str]:
        """The scenes found under ``root`` (the readers list them into ``_scenes`` on construction)."""
        return list(getattr(self, "_scenes", ()))

    def load(self, name: str) -> EvalScene:  # pragma: no cover - abstract
        raise NotImplementedError

    def __len__(self) -> int:
        return len(self.scene_names())

    def __iter__(self):
        for n in self.scene_names():
            yield self.load(n)

    def settings(self) -> Dict[str, object]:
        """The sampling choices that change results (stored with every result for resumption checks): the
        frames per scene, for the readers that sample a fixed number."""
        return {"frames": self.frames} if hasattr(self, "frames") else {}


# ------------------------------------------------------------------------------------------------
# small file readers
# ------------------------------------------------------------------------------------------------
def read_pose_txt(path: PathLike) -> np.ndarray:
    """A 4x4 matrix from a whitespace-separated text file (16 numbers); may hold inf/nan."""
    try:
        vals = np.array(Path(path).read_text().split(), dtype=np.float64)
    except (OSError, ValueError) as e:
        raise ValueError(f"cannot read a 4x4 matrix from {path}: {e}") from None
    if vals.size != 16:
        raise ValueError(f"{path} must hold 16 numbers (a 4x4 matrix); got {vals.size}")
    return vals.reshape(4, 4)


def read_mvsnet_cam(path: PathLike) -> Tuple[np.ndarray, np.ndarray]:
    """An MVSNet ``*_cam.txt``: ``(extrinsic 4x4 world-to-camera, intrinsic 3x3)``."""
    words = Path(path).read_text().split()
    try:
        e = words.index("extrinsic")
        k = words.index("intrinsic")
        E = np.array(words[e + 1:e + 17], dtype=np.float64).reshape(4, 4)
        K = np.array(words[k + 1:k + 10], dtype=np.float64).reshape(3, 3)
    except (ValueError, IndexError):
        raise ValueError(f"{path} is not an MVSNet camera file ('extrinsic' 4x4 then 'intrinsic' 3x3)") from None
    return E, K


def read_pfm(path: PathLike) -> np.ndarray:
    """A PFM image (``Pf`` grey ``[h, w]`` or ``PF`` colour ``[h, w, 3]`` RGB) as float32, top row first.

    Decoded by OpenCV, which divides the values by the header's scale magnitude (1 in the files
    MVSNet-style tools write, so the values are as stored).
    """
    img = cv2.imread(os.fspath(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.dtype != np.float32:
        raise ValueError(f"{path} is not a readable PFM file (missing, not PFM, or truncated)")
    return np.ascontiguousarray(img[..., ::-1]) if img.ndim == 3 else img  # OpenCV's BGR -> RGB


def pt3d_to_opencv(R, T) -> np.ndarray:
    """A PyTorch3D camera (row-vector ``X_cam = X_world R + T``, +x left, +y up) -> OpenCV camera-from-world
    ``[3, 4]``: ``R_cv = (R diag(-1, -1, 1))^T``, ``t_cv = diag(-1, -1, 1) T`` (VGGT's conversion)."""
    R = np.array(R, dtype=np.float64).reshape(3, 3)
    T = np.array(T, dtype=np.float64).reshape(3)
    flip = np.array([-1.0, -1.0, 1.0])
    return np.concatenate([(R * flip[None, :]).T, (T * flip)[:, None]], axis=1)


def _inv_se3(P: np.ndarray) -> np.ndarray:
    R, t = P[..., :3, :3], P[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    out = np.zeros(P.shape[:-2] + (3, 4))
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    return out


def _images_in(folder: Path) -> List[Path]:
    """The image files of ``folder`` (`IMAGE_EXTENSIONS`) in natural order."""
    return sorted((p for p in folder.iterdir() if p.is_file() and is_image_file(p)), key=lambda p: natural_key(p.name))


def _scaled_intrinsics(base: Tuple[float, float, float, float], hw: Tuple[int, int], S: int) -> np.ndarray:
    """Protocol intrinsics given at 640 x 480, scaled to an image of ``hw`` (the same at 640 x 480)."""
    fx, fy, cx, cy = base
    sx, sy = hw[1] / 640.0, hw[0] / 480.0
    K = np.array([[fx * sx, 0.0, cx * sx], [0.0, fy * sy, cy * sy], [0.0, 0.0, 1.0]])
    return np.repeat(K[None], S, axis=0)


def _image_hw(path: Path) -> Tuple[int, int]:
    """(H, W) of an image as the model's loader decodes it (EXIF orientation applied), from its header."""
    return image_hw(path)


def uniform_indices(n: int, k: Optional[int]) -> List[int]:
    """``min(n, k)`` indices spread evenly over ``range(n)`` (first and last included; all when ``k`` is None)."""
    if k is None or k >= n:
        return list(range(n))
    if k < 1:
        raise ValueError(f"frames must be >= 1; got {k}")
    if k == 1:
        return [0]
    return sorted({int(round(x)) for x in np.linspace(0, n - 1, k)})


def scannet_frame_selection(frame_ids: Sequence[int], frames: Optional[int]) -> List[int]:
    """FastVGGT's ScanNet sampling: with more than ``frames`` valid ids, the first id plus every
    ``max(1, len(rest) // (frames - 1))``-th of the rest, cut to ``frames - 1``; else all (sorted)."""
    ids = sorted(frame_ids)
    if frames is None or len(ids) <= frames:
        return ids
    if frames < 1:
        raise ValueError(f"frames must be >= 1; got {frames}")
    if frames == 1:
        return ids[:1]
    rest = ids[1:]
    step = max(1, len(rest) // (frames - 1))
    return [ids[0]] + rest[::step][: frames - 1]


# ------------------------------------------------------------------------------------------------
# ScanNet
# ------------------------------------------------------------------------------------------------
class ScanNet(EvalDataset):
    """Processed ScanNet (``color/``, ``pose/``) with the ``_vh_clean_2.ply`` reference meshes.

    Args:
        root: folder of scene folders. gt_root: folder holding ``<scene>/<scene>_vh_clean_2.ply`` when the
            meshes are not inside the scene folders (FastVGGT's ``--gt_ply_dir``).
        frames: frames per scene (`SCANNET_FRAME_COUNTS`; default 1000).
        num_scenes: ScanNet-50: with more scene folders, every ``len // num_scenes``-th, cut to ``num_scenes``.
        scenes: explicit scene names (overrides ``num_scenes``).
    """

    name = "scannet"
    protocol = "scannet"

    def __init__(self, root: PathLike, gt_root: Optional[PathLike] = None, frames: Optional[int] = 1000,
                 num_scenes: Optional[int] = 50, scenes: Optional[Sequence[str]] = None) -> None:
        super().__init__(root)
        self.gt_root = Path(gt_root).expanduser() if gt_root is not None else None
        if self.gt_root is not None and not self.gt_root.is_dir():
            self._fail(f"gt_root {str(self.gt_root)!r} is not a folder")
        self.frames = frames
        folders = sorted(d.name for d in self.root.iterdir() if d.is_dir() and (d / "color").is_dir())
        self._scenes = self._select(folders, scenes, "scene folder with a color/ subfolder")
        if scenes is None and num_scenes is not None and len(folders) > num_scenes:
            self._scenes = folders[:: max(1, len(folders) // num_scenes)][:num_scenes]
        for s in self._scenes:
            d = self.root / s
            if not (d / "pose").is_dir():
                self._fail(f"scene {s!r} has no pose/ folder")
            if not self._ply(s).is_file():
                self._fail(f"scene {s!r} has no reference mesh {str(self._ply(s))!r}")

    def _ply(self, scene: str) -> Path:
        base = self.gt_root if self.gt_root is not None else self.root
        return base / scene / f"{scene}_vh_clean_2.ply"

    def load(self, name: str) -> EvalScene:
        d = self.root / name
        images = {int(p.stem): p for p in _images_in(d / "color") if p.stem.isdigit()}
        poses: Dict[int, np.ndarray] = {}
        for p in (d / "pose").glob("*.txt"):
            if p.stem.isdigit():
                P = read_pose_txt(p)
                if np.isfinite(P).all():
                    poses[int(p.stem)] = P
        valid = sorted(set(images) & set(poses))
        if not valid:
            self._fail(f"scene {name!r}: no frame has both color/<id>.jpg and a finite pose/<id>.txt")
        ids = scannet_frame_selection(valid, self.frames)
        P = np.stack([poses[i] for i in ids])  # [S, 4, 4] world-from-camera
        K = None
        kf = d / "intrinsic" / "intrinsic_color.txt"
        if kf.is_file():
            K = np.repeat(read_pose_txt(kf)[None, :3, :3], len(ids), axis=0)
        depth_dir = d / "depth"
        depth = [depth_dir / f"{i}.png" for i in ids] if depth_dir.is_dir() else None
        if depth is not None and not all(p.is_file() for p in depth):
            depth = None
        return EvalScene(
            dataset=self.name, protocol=self.protocol, name=name, group=name,
            image_paths=[images[i] for i in ids], frame_ids=[str(i) for i in ids],
            extrinsics=_inv_se3(P), intrinsics=K, depth_paths=depth, gt_cloud_path=self._ply(name),
            meta={"first_gt_pose": P[0].tolist(), "valid_frames": len(valid)},
        )


# ------------------------------------------------------------------------------------------------
# 7-Scenes and NRGBD
# ------------------------------------------------------------------------------------------------
class SevenScenes(EvalDataset):
    """Microsoft 7-Scenes RGB-D sequences (GT from depth + poses).

    Args:
        root: folder of scene folders (``chess``, ``fire``, ...).
        kf_every: keep every ``kf_every``-th frame (3, the paper's keyframes).
        frames: optionally at most this many of those keyframes (uniformly spaced).
        split: ``"test"`` (``TestSplit.txt``), ``"train"`` (``TrainSplit.txt``) or ``"all"``; without the split
            file every ``seq-XX`` folder is used.
        scenes: explicit ``<scene>_seq-XX`` names.
    """

    name = "7scenes"
    protocol = "pointmap"

    def __init__(self, root: PathLike, kf_every: int = 3, frames: Optional[int] = None, split: str = "test",
                 scenes: Optional[Sequence[str]] = None) -> None:
        super().__init__(root)
        if kf_every < 1:
            raise ValueError(f"kf_every must be >= 1; got {kf_every}")
        if split not in ("test", "train", "all"):
            raise ValueError(f"split must be 'test', 'train' or 'all'; got {split!r}")
        self.kf_every, self.frames, self.split = kf_every, frames, split
        seqs: Dict[str, Path] = {}
        for sd in sorted(p for p in self.root.iterdir() if p.is_dir()):
            available = sorted(p for p in sd.iterdir() if p.is_dir() and re.fullmatch(r"seq-\d+", p.name))
            if not available:
                continue
            split_file = sd / {"test": "TestSplit.txt", "train": "TrainSplit.txt"}.get(split, "")
            if split != "all" and split_file.is_file():
                wanted = []
                for line in split_file.read_text().split():
                    num = "".join(ch for ch in line if ch.isdigit())
                    if num:
                        wanted.append(f"seq-{int(num):02d}")
                chosen = [p for p in available if p.name in wanted]
                missing = sorted(set(wanted) - {p.name for p in chosen})
                if missing:
                    self._fail(f"{split_file} lists {missing}, which are not folders of {str(sd)!r}")
            else:
                chosen = available
            for p in chosen:
                seqs[f"{sd.name}_{p.name}"] = p
        seqs = {s: seqs[s] for s in self._select(list(seqs), scenes, "<scene>/seq-XX folder")}
        for n, p in seqs.items():
            if not any(p.glob("frame-*.color.png")):
                self._fail(f"sequence {n!r} ({str(p)!r}) has no frame-XXXXXX.color.png")
        self._seqs = seqs

    def scene_names(self) -> List[str]:
        return list(self._seqs)

    def settings(self) -> Dict[str, object]:
        return {"kf_every": self.kf_every, "frames": self.frames, "split": self.split}

    def load(self, name: str) -> EvalScene:
        d = self._seqs[name]
        colors = sorted(d.glob("frame-*.color.png"), key=lambda p: natural_key(p.name))
        stems = [p.name[: -len(".color.png")] for p in colors]
        keep = list(range(0, len(stems), self.kf_every))
        keep = [keep[i] for i in uniform_indices(len(keep), self.frames)]
        stems = [stems[i] for i in keep]
        poses, depths = [], []
        for s in stems:
            pp = d / f"{s}.pose.txt"
            if not pp.is_file():
                self._fail(f"sequence {name!r}: {pp.name} is missing")
            P = read_pose_txt(pp)
            if not np.isfinite(P).all():
                self._fail(f"sequence {name!r}: {pp.name} is not finite")
            poses.append(P)
            proj, raw = d / f"{s}.depth.proj.png", d / f"{s}.depth.png"
            if proj.is_file():
                depths.append(proj)
            elif raw.is_file():
                depths.append(raw)
            else:
                self._fail(f"sequence {name!r}: {raw.name} is missing")
        images = [d / f"{s}.color.png" for s in stems]
        hw = _image_hw(images[0])
        return EvalScene(
            dataset=self.name, protocol=self.protocol, name=name, group=name, image_paths=images,
            frame_ids=stems, extrinsics=_inv_se3(np.stack(poses)),
            intrinsics=_scaled_intrinsics(SEVEN_SCENES_INTRINSICS, hw, len(stems)),
            depth_paths=depths, depth_scale=1000.0, depth_range=(1e-3, 10.0),
        )


class NRGBD(EvalDataset):
    """Neural RGB-D synthetic scenes (``images/``, ``depth/``, ``poses.txt`` in OpenGL axes).

    Args:
        root: folder of scene folders. kf_every: every 3rd frame (at most ``n // 2`` apart, as CUT3R).
        frames: optionally at most this many keyframes. scenes: explicit scene names.
    """

    name = "nrgbd"
    protocol = "pointmap"

    def __init__(self, root: PathLike, kf_every: int = 3, frames: Optional[int] = None,
                 scenes: Optional[Sequence[str]] = None) -> None:
        super().__init__(root)
        self.kf_every, self.frames = kf_every, frames
        found = sorted(d.name for d in self.root.iterdir()
                       if d.is_dir() and (d / "images").is_dir() and (d / "poses.txt").is_file())
        found = self._select(found, scenes, "<scene>/images + <scene>/poses.txt")
        for s in found:
            if not (self.root / s / "depth").is_dir():
                self._fail(f"scene {s!r} has no depth/ folder")
        self._scenes = found

    def settings(self) -> Dict[str, object]:
        return {"kf_every": self.kf_every, "frames": self.frames}

    @staticmethod
    def read_poses(path: Path) -> Tuple[np.ndarray, np.ndarray]:
        """``(poses [N, 4, 4] world-from-camera in OpenCV axes, valid [N])`` from an NRGBD ``poses.txt``."""
        lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
        if len(lines) % 4:
            raise ValueError(f"{path}: {len(lines)} non-empty lines is not a multiple of 4 (4x4 per frame)")
        vals = np.array(" ".join(lines).split(), dtype=np.float64)
        if vals.size != 4 * len(lines):
            raise ValueError(f"{path}: every line must hold 4 numbers")
        P = vals.reshape(-1, 4, 4)
        valid = np.isfinite(P).all(axis=(1, 2))
        P = np.where(valid[:, None, None], P, np.eye(4))
        P[:, :3, 1:3] *= -1.0  # OpenGL (y up, z back) -> OpenCV camera axes
        return P, valid

    def load(self, name: str) -> EvalScene:
        d = self.root / name
        P, valid = self.read_poses(d / "poses.txt")
        n = len(list((d / "images").glob("img*.png")))
        if n == 0:
            self._fail(f"scene {name!r} has no images/img<i>.png")
        step = max(1, min(self.kf_every, n // 2))
        idx = [i for i in range(0, n, step) if i < len(P) and valid[i]]
        idx = [idx[i] for i in uniform_indices(len(idx), self.frames)]
        images = [d / "images" / f"img{i}.png" for i in idx]
        depths = [d / "depth" / f"depth{i}.png" for i in idx]
        missing = [str(p) for p in images + depths if not p.is_file()]
        if missing:
            self._fail(f"scene {name!r}: missing files {missing[:3]}")
        hw = _image_hw(images[0])
        return EvalScene(
            dataset=self.name, protocol=self.protocol, name=name, group=name, image_paths=images,
            frame_ids=[str(i) for i in idx], extrinsics=_inv_se3(P[idx]),
            intrinsics=_scaled_intrinsics(NRGBD_INTRINSICS, hw, len(idx)), depth_paths=depths,
        )


# ------------------------------------------------------------------------------------------------
# DTU
# ------------------------------------------------------------------------------------------------
class DTU(EvalDataset):
    """DTU MVS scans in the MVSNet layout; GT points from the GT depth maps (and masks).

    Args:
        root: folder of ``scan<N>`` folders. frames: views per scan (48, uniformly spaced).
        scenes: explicit scan names. depth_max: depths beyond this (millimetres) are invalid.
    """

    name = "dtu"
    protocol = "pointmap"

    def __init__(self, root: PathLike, frames: Optional[int] = 48, scenes: Optional[Sequence[str]] = None,
                 depth_max: float = 1e4) -> None:
        super().__init__(root)
        self.frames, self.depth_max = frames, depth_max
        found = sorted((d.name for d in self.root.iterdir() if d.is_dir() and re.fullmatch(r"scan\d+", d.name)),
                       key=natural_key)
        found = self._select(found, scenes, "scan<N> folder")
        for s in found:
            for sub in ("images", "cams", "depths"):
                if not (self.root / s / sub).is_dir():
                    self._fail(f"{s} has no {sub}/ folder")
        self._scenes = found

    def load(self, name: str) -> EvalScene:
        d = self.root / name
        imgs = _images_in(d / "images")
        if not imgs:
            self._fail(f"{name}/images has no image")
        imgs = [imgs[i] for i in uniform_indices(len(imgs), self.frames)]
        E, K, depths, masks = [], [], [], []
        for p in imgs:
            cam = d / "cams" / f"{p.stem}_cam.txt"
            if not cam.is_file():
                self._fail(f"{name}: {cam.name} is missing")
            e, k = read_mvsnet_cam(cam)
            E.append(e[:3])
            K.append(k)
            dp = next((d / "depths" / f"{p.stem}{ext}" for ext in (".npy", ".pfm")
                       if (d / "depths" / f"{p.stem}{ext}").is_file()), None)
            if dp is None:
                self._fail(f"{name}: depths/{p.stem}.npy (or .pfm) is missing")
            depths.append(dp)
            m = d / "binary_masks" / f"{p.stem}.png"
            masks.append(m if m.is_file() else None)
        return EvalScene(
            dataset=self.name, protocol=self.protocol, name=name, group=name, image_paths=imgs,
            frame_ids=[p.stem for p in imgs], extrinsics=np.stack(E), intrinsics=np.stack(K), depth_paths=depths,
            depth_scale=1.0, depth_range=(1e-3, self.depth_max),
            mask_paths=masks if all(m is not None for m in masks) else None, units="mm",
        )


# ------------------------------------------------------------------------------------------------
# CO3Dv2
# ------------------------------------------------------------------------------------------------
class CO3D(EvalDataset):
    """CO3Dv2 test sequences for camera pose AUC (VGGT's protocol with the paper's 8 frames).

    Args:
        root: the CO3D folder the annotation file paths are relative to.
        anno_dir: folder of ``<category>_test.jgz`` (VGGT / PoseDiffusion); without it the raw
            ``ROOT/<category>/frame_annotations.jgz`` are read (every sequence of the category).
        frames: frames per sequence (8). seed: frame draws use ``RandomState(seed + crc32(sequence))``.
        min_frames: shorter sequences are skipped (50, as VGGT). categories: restrict to these.
    """

    name = "co3d"
    protocol = "pose"

    def __init__(self, root: PathLike, anno_dir: Optional[PathLike] = None, frames: int = 8, seed: int = 0,
                 min_frames: int = 50, categories: Optional[Sequence[str]] = None,
                 scenes: Optional[Sequence[str]] = None) -> None:
        super().__init__(root)
        self.frames, self.seed, self.min_frames = frames, seed, min_frames
        self.anno_dir = Path(anno_dir).expanduser() if anno_dir is not None else None
        files: Dict[str, Path] = {}
        if self.anno_dir is not None:
            if not self.anno_dir.is_dir():
                self._fail(f"anno_dir {str(self.anno_dir)!r} is not a folder")
            for p in sorted(self.anno_dir.glob("*_test.jgz")):
                files[p.name[: -len("_test.jgz")]] = p
        else:
            for p in sorted(self.root.glob("*/frame_annotations.jgz")):
                files[p.parent.name] = p
        if categories is not None:
            files = {c: files[c] for c in categories if c in files}
        if not files:
            self._fail("no annotation file found")
        self._files = files
        self._seqs: Dict[str, Tuple[str, List[dict]]] = {}
        for cat, path in files.items():
            for seq, frames_ in self._read(path).items():
                if len(frames_) < min_frames:
                    continue
                if any(sum(f["T"]) > 1e5 for f in frames_):
                    continue  # VGGT: "make sure translations are not ridiculous"
                key = re.sub(r"[^A-Za-z0-9_.-]", "_", f"{cat}_{seq}")
                self._seqs[key] = (cat, frames_)
        if scenes is not None:
            self._seqs = {k: v for k, v in self._seqs.items() if k in set(scenes)}
        if not self._seqs:
            self._fail(f"no sequence with at least {min_frames} annotated frames")

    def _read(self, path: Path) -> Dict[str, List[dict]]:
        try:
            with gzip.open(path, "rt", encoding="utf-8") as f:
                data = json.load(f)
        except (OSError, ValueError) as e:
            self._fail(f"cannot read {str(path)!r} as gzipped JSON ({e})")
        out: Dict[str, List[dict]] = {}
        if isinstance(data, dict):  # preprocessed: {seq: [{filepath, R, T, ...}]}
            for seq, items in data.items():
                out[seq] = [{"filepath": it["filepath"], "R": it["R"], "T": it["T"]} for it in items]
        elif isinstance(data, list):  # raw frame_annotations
            for it in data:
                vp = it.get("viewpoint") or {}
                if "R" not in vp or "T" not in vp:
                    continue
                out.setdefault(it["sequence_name"], []).append(
                    {"filepath": it["image"]["path"], "R": vp["R"], "T": vp["T"], "n": it.get("frame_number", 0)})
            for seq in out:
                out[seq].sort(key=lambda f: f["n"])
        else:
            self._fail(f"{str(path)!r} holds neither a dict of sequences nor a list of frame annotations")
        return out

    def scene_names(self) -> List[str]:
        return list(self._seqs)

    def settings(self) -> Dict[str, object]:
        return {"frames": self.frames, "seed": self.seed, "min_frames": self.min_frames}

    def load(self, name: str) -> EvalScene:
        cat, frames_ = self._seqs[name]
        rng = np.random.RandomState((self.seed + zlib.crc32(name.encode())) % (2 ** 32))
        ids = sorted(rng.choice(len(frames_), min(self.frames, len(frames_)), replace=False).tolist())
        paths = [self.root / frames_[i]["filepath"] for i in ids]
        missing = [str(p) for p in paths if not p.is_file()]
        if missing:
            self._fail(f"sequence {name!r}: images {missing[:2]} are missing")
        E = np.stack([pt3d_to_opencv(frames_[i]["R"], frames_[i]["T"]) for i in ids])
        return EvalScene(dataset=self.name, protocol=self.protocol, name=name, group=cat, image_paths=paths,
                         frame_ids=[str(i) for i in ids], extrinsics=E, units="co3d")


# ------------------------------------------------------------------------------------------------
# Tanks and Temples
# ------------------------------------------------------------------------------------------------
class TanksAndTemples(EvalDataset):
    """Tanks and Temples training scenes: GT cameras from the trajectory log, GT cloud ``<Scene>.ply``.

    Args:
        root: folder of scene folders. frames: None (every image) or at most this many, uniformly spaced.
        scenes: explicit scene names (default: every folder with a ``<Scene>.ply``).
    """

    name = "tnt"
    protocol = "tnt"

    def __init__(self, root: PathLike, frames: Optional[int] = None, scenes: Optional[Sequence[str]] = None) -> None:
        super().__init__(root)
        self.frames = frames
        found = sorted(d.name for d in self.root.iterdir() if d.is_dir() and (d / f"{d.name}.ply").is_file())
        found = self._select(found, scenes, "<Scene>/<Scene>.ply")
        for s in found:
            if not (self.root / s / f"{s}_COLMAP_SfM.log").is_file():
                self._fail(f"{s} has no {s}_COLMAP_SfM.log")
        self._scenes = found

    @staticmethod
    def read_log(path: Path) -> np.ndarray:
        """A trajectory ``.log``: ``[N, 4, 4]`` world-from-camera, in file order."""
        rows = [ln.split() for ln in path.read_text().splitlines() if ln.strip()]
        if len(rows) % 5:
            raise ValueError(f"{path}: expected blocks of 5 lines (ids + 4x4); got {len(rows)} lines")
        mats = [np.array(rows[i + 1:i + 5], dtype=np.float64) for i in range(0, len(rows), 5)]
        return np.stack(mats)

    def load(self, name: str) -> EvalScene:
        d = self.root / name
        img_dir = d / "images" if (d / "images").is_dir() else d
        imgs = _images_in(img_dir)
        P = self.read_log(d / f"{name}_COLMAP_SfM.log")
        if len(imgs) != len(P):
            self._fail(f"{name}: {len(imgs)} images but {len(P)} cameras in the log")
        idx = uniform_indices(len(imgs), self.frames)
        trans = d / f"{name}_trans.txt"
        return EvalScene(
            dataset=self.name, protocol=self.protocol, name=name, group=name, image_paths=[imgs[i] for i in idx],
            frame_ids=[imgs[i].stem for i in idx], extrinsics=_inv_se3(P[idx]), gt_cloud_path=d / f"{name}.ply",
            gt_transform=read_pose_txt(trans) if trans.is_file() else None,
        )


DATASETS: Dict[str, Type[EvalDataset]] = {
    "scannet": ScanNet, "7scenes": SevenScenes, "nrgbd": NRGBD, "dtu": DTU, "co3d": CO3D, "tnt": TanksAndTemples,
}
_ALIASES = {"7-scenes": "7scenes", "sevenscenes": "7scenes", "seven_scenes": "7scenes", "co3dv2": "co3d",
            "tanks_and_temples": "tnt", "tanksandtemples": "tnt", "tanks-and-temples": "tnt", "neural_rgbd": "nrgbd"}


def open_dataset(name: str, root: PathLike, **options) -> EvalDataset:
    """The reader for ``name`` (``scannet``, ``7scenes``, ``nrgbd``, ``dtu``, ``co3d``, ``tnt``) on ``root``;
    ``options`` are its keyword arguments (options it does not take are ignored when None)."""
    key = _ALIASES.get(name.lower(), name.lower())
    if key not in DATASETS:
        raise ValueError(f"unknown dataset {name!r}; expected one of {sorted(DATASETS)}")
    cls = DATASETS[key]
    import inspect

    params = inspect.signature(cls.__init__).parameters
    bad = [k for k, v in options.items() if k not in params and v is not None]
    if bad:
        raise ValueError(f"dataset {key!r} does not take the options {bad}")
    return cls(root, **{k: v for k, v in options.items() if k in params and v is not None})


# ------------------------------------------------------------------------------------------------
# preprocessing onto the model's pixel grid
# ------------------------------------------------------------------------------------------------
def load_scene_images(scene: EvalScene, resolution: int = 518):
    """``(images [S, 3, H, W] float32 in [0, 1], infos)``: VGGT's ``"crop"`` preprocessing at width
    ``resolution`` (a multiple of 14; height rounded to a multiple of 14, centre-cropped to ``resolution``)."""
    from ..utils.images import load_and_preprocess_images

    return load_and_preprocess_images(scene.image_paths, mode="crop", target_size=resolution, return_info=True)


def depth_to_model_grid(depth: np.ndarray, info) -> np.ndarray:
    """GT depth ``[h, w]`` -> ``[H, W]`` on the preprocessed image's grid (``info`` a ``PreprocessInfo``).

    The depth is first brought to the original image size, then resized like the image, with exact nearest
    neighbours (``cv2.INTER_NEAREST_EXACT``: no depth mixing across edges), cropped and padded (0 = invalid).
    """
    d = np.asarray(depth, dtype=np.float32)
    oh, ow = info.original_hw
    if d.shape != (oh, ow):
        d = cv2.resize(d, (ow, oh), interpolation=cv2.INTER_NEAREST_EXACT)
    rh, rw = info.resized_hw
    d = cv2.resize(d, (rw, rh), interpolation=cv2.INTER_NEAREST_EXACT)
    ch, cw = info.content_hw
    d = d[info.crop_top: info.crop_top + ch, info.crop_left: info.crop_left + cw]
    out = np.zeros(info.output_hw, dtype=np.float32)
    out[info.pad_top: info.pad_top + ch, info.pad_left: info.pad_left + cw] = d
    return out


def intrinsics_to_model_grid(K: np.ndarray, info) -> np.ndarray:
    """``[3, 3]`` intrinsics of the original image -> those of the preprocessed one (pixel centres at integers,
    edges aligned: ``c' = (c + 0.5) s - 0.5 - crop + pad``, ``f' = f s``)."""
    sy, sx = info.scale_hw
    K2 = np.array(K, dtype=np.float64).copy()
    K2[0, 0] *= sx
    K2[1, 1] *= sy
    K2[0, 1] *= sx
    K2[0, 2] = (K2[0, 2] + 0.5) * sx - 0.5 - info.crop_left + info.pad_left
    K2[1, 2] = (K2[1, 2] + 0.5) * sy - 0.5 - info.crop_top + info.pad_top
    return K2

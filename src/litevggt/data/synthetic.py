"""Deterministic multi-view scenes with exact ground truth, ray-cast in torch.

A `Scene` is a closed, textured room (floor, ceiling and four walls, tiled with photographs of
real surfaces, with framed photographs hung on the walls) holding a few textured axis-aligned boxes
and spheres. `camera_trajectory` builds a camera path through it (``"orbit"``, ``"walk"`` or
``"handheld"``), `Scene.render` ray-casts images and z-depth for any cameras, and
`render_scene` does both and returns a `SyntheticScene` with images, depth, cameras and a
reference point cloud. `write_image_folder` stores one as an image folder the command line reads.

Conventions (the same as VGGT and `litevggt.utils.geometry`):

- World units are metres. The world frame has **y pointing down** (gravity along +y), so a level camera
  looks along the x-z plane; the room is centred at x = z = 0.
- Extrinsics are camera-from-world ``[R | t]`` (``X_cam = R @ X_world + t``), OpenCV camera axes
  (x right, y down, z forward), shape ``[S, 3, 4]``.
- Intrinsics are pinhole ``[[f, 0, W/2], [0, f, H/2], [0, 0, 1]]``; pixel ``(u, v)`` with integer
  centres ``u = 0..W-1`` sees the ray through ``((u - cx) / fx, (v - cy) / fy, 1)`` -- no half-pixel
  offset, so ``u = fx * x / z + cx`` holds exactly for the rendered depth.
- ``depth`` is z-depth along the camera axis (not the distance along the ray); the room is closed, so
  it is finite and positive at every pixel.

Shading is Lambertian (a point light under the ceiling, a directional light and an ambient term), without
shadows, so a surface point has the same colour in every view up to texture filtering: textures are
mip-mapped and blended between levels by the pixel footprint (no aliasing on distant walls).

Determinism: all randomness comes from ``numpy.random.default_rng([seed, stream])``; rendering is
elementwise per ray (the ray directions are formed with explicit multiply-adds, not BLAS), so the same
seed gives bit-identical images whatever the chunk size; different seeds give different layouts and paths.
The textures are the JPEG files in ``litevggt/data/assets`` (see ``LICENSES.md`` there), read with OpenCV.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional, Sequence, Tuple, Union

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from ..io import atomic_write, atomic_write_bytes, atomic_write_json
from ..validation import check_int

logger = logging.getLogger(__name__)

PathLike = Union[str, os.PathLike]
Vec3 = Tuple[float, float, float]

__all__ = [
    "ASSET_DIR",
    "TEXTURE_NAMES",
    "TRAJECTORIES",
    "Material",
    "Box",
    "Sphere",
    "Poster",
    "Scene",
    "SyntheticScene",
    "load_textures",
    "camera_trajectory",
    "pinhole_intrinsics",
    "render_scene",
    "write_image_folder",
]

ASSET_DIR = Path(__file__).resolve().parent / "assets"
#: Texture names (files ``assets/<name>.jpg``); the first three are surface textures, the rest photographs.
TEXTURE_NAMES = ("brick", "gravel", "grass", "camera", "coffee", "chelsea", "astronaut", "rocket")
#: Height / width of each photograph, used to hang posters with the right aspect.
_PHOTO_ASPECT = {"camera": 1.0, "coffee": 200 / 300, "chelsea": 200 / 300, "astronaut": 1.0, "rocket": 214 / 320}
TRAJECTORIES = ("orbit", "walk", "handheld")

_TEXTURE_SIZE = 256  # texels per side at mip level 0
_MIP_LEVELS = 5  # 256, 128, 64, 32, 16
_EPS_T = 1e-6  # smallest accepted ray parameter (metres along a z = 1 ray)


# ------------------------------------------------------------------------------------------------
# scene description
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Material:
    """Surface appearance: a texture, an RGB tint multiplied into it and its mapping.

    Args:
        texture: one of `TEXTURE_NAMES`.
        tint: RGB multiplier in [0, 1] (grayscale surface textures get their colour from it).
        tile: metres per texture repeat (mirrored repeat, seamless); ``None`` stretches the texture
            once over the whole face / poster / sphere.
    """

    texture: str
    tint: Vec3 = (1.0, 1.0, 1.0)
    tile: Optional[float] = None

    def __post_init__(self) -> None:
        if self.texture not in TEXTURE_NAMES:
            raise ValueError(f"texture must be one of {TEXTURE_NAMES}; got {self.texture!r}")
        if self.tile is not None and not self.tile > 0:
            raise ValueError(f"tile must be None or > 0 metres; got {self.tile!r}")


@dataclass(frozen=True)
class Box:
    """Axis-aligned box ``lo <= X <= hi`` (world metres), seen from outside."""

    lo: Vec3
    hi: Vec3
    material: Material

    def __post_init__(self) -> None:
        if not all(h > l for l, h in zip(self.lo, self.hi)):
            raise ValueError(f"Box needs hi > lo on every axis; got lo={self.lo}, hi={self.hi}")


@dataclass(frozen=True)
class Sphere:
    """Sphere with ``center`` and ``radius`` (world metres), the texture wrapped in longitude/latitude."""

    center: Vec3
    radius: float
    material: Material

    def __post_init__(self) -> None:
        if not self.radius > 0:
            raise ValueError(f"Sphere radius must be > 0; got {self.radius!r}")


#: Room walls by name: (normal axis, side) with side 0 = the ``lo`` plane, 1 = the ``hi`` plane.
_WALLS = {"x-": (0, 0), "x+": (0, 1), "z-": (2, 0), "z+": (2, 1)}


@dataclass(frozen=True)
class Poster:
    """A picture hung flat on a room wall (a decal: no thickness, it only changes the texture).

    Args:
        wall: ``"x-"``, ``"x+"``, ``"z-"`` or ``"z+"`` (the wall on the ``lo`` / ``hi`` side of that axis).
        center: ``(a, y)``: ``a`` is the coordinate along the wall's rightward direction as seen from inside
            the room (``+z`` on ``x-``, ``-z`` on ``x+``, ``-x`` on ``z-``, ``+x`` on ``z+``), ``y`` the
            height coordinate (y points down).
        size: ``(width, height)`` in metres.
    """

    wall: str
    center: Tuple[float, float]
    size: Tuple[float, float]
    material: Material

    def __post_init__(self) -> None:
        if self.wall not in _WALLS:
            raise ValueError(f"wall must be one of {tuple(_WALLS)}; got {self.wall!r}")
        if not (self.size[0] > 0 and self.size[1] > 0):
            raise ValueError(f"Poster size must be positive; got {self.size!r}")


@dataclass(frozen=True)
class Scene:
    """A closed room with objects and lights; geometry only, no tensors (see `random`).

    Args:
        room_lo, room_hi: opposite corners of the room box; ``room_lo[1]`` is the ceiling and
            ``room_hi[1]`` the floor (y points down).
        walls, floor, ceiling: room materials.
        boxes, spheres: objects inside the room; they must not intersect each other.
        posters: pictures on the walls.
        light: position of the point light.
        sun: direction *towards* the directional light (normalised when used).
        ambient, light_gain, sun_gain: Lambert terms: ``shade = ambient + light_gain * n.l / (1 + (d/3)^2)
            + sun_gain * n.s``.
    """

    room_lo: Vec3
    room_hi: Vec3
    walls: Material
    floor: Material
    ceiling: Material
    boxes: Tuple[Box, ...] = ()
    spheres: Tuple[Sphere, ...] = ()
    posters: Tuple[Poster, ...] = ()
    light: Vec3 = (0.0, -1.0, 0.0)
    sun: Vec3 = (-0.35, -1.0, -0.25)
    ambient: float = 0.32
    light_gain: float = 0.85
    sun_gain: float = 0.3

    def __post_init__(self) -> None:
        if not all(h > l for l, h in zip(self.room_lo, self.room_hi)):
            raise ValueError(f"room_hi must exceed room_lo on every axis; got {self.room_lo}, {self.room_hi}")
        for name in ("walls", "floor", "ceiling"):
            if getattr(self, name).tile is None:
                raise ValueError(f"{name} material needs a tile size in metres (room faces are tiled); got tile=None")

    # -- layout ------------------------------------------------------------------------------------
    @classmethod
    def random(cls, seed: int = 0) -> "Scene":
        """The seeded default layout: a ~6 x 2.8 x 6 m room, one box in the middle, four objects around it.

        Args:
            seed: non-negative integer; the layout uses the stream ``default_rng([seed, 0])``.
        """
        seed = check_int(seed, "seed", low=0)
        rng = np.random.default_rng([seed, 0])
        hx, hz = 3.0 + float(rng.uniform(-0.3, 0.3)), 3.0 + float(rng.uniform(-0.3, 0.3))
        floor_y, ceil_y = 1.4, -1.3 - float(rng.uniform(0.0, 0.3))
        wall_tints = [(0.86, 0.56, 0.46), (0.9, 0.86, 0.78), (0.7, 0.76, 0.84)]
        walls = Material("brick", wall_tints[int(rng.integers(len(wall_tints)))], tile=1.1 + 0.2 * float(rng.random()))
        floor = Material("gravel", (0.72, 0.64, 0.52), tile=0.9)
        ceiling = Material("grass", (0.93, 0.92, 0.88), tile=1.6)

        photos = [TEXTURE_NAMES[i] for i in rng.permutation(np.arange(3, len(TEXTURE_NAMES)))]
        posters = []
        wall_names = [list(_WALLS)[i] for i in rng.permutation(4)]
        for k, wall in enumerate(wall_names + wall_names[:1]):  # five posters, the first wall gets two
            name = photos[k % len(photos)]
            half_len = hz if _WALLS[wall][0] == 0 else hx
            width = 1.1 + 0.4 * float(rng.random())
            height = width * _PHOTO_ASPECT[name]
            if k == 0:
                a = -0.45 * half_len
            elif k == 4:
                a = 0.45 * half_len
            else:
                a = rng.uniform(-1.0, 1.0) * (half_len - width / 2 - 0.4)
            y = floor_y - 1.55 + rng.uniform(-0.1, 0.1)
            posters.append(Poster(wall, (float(a), float(y)), (float(width), float(height)), Material(name)))

        boxes, spheres = [], []
        c_half = 0.3 + 0.05 * float(rng.random())
        c_height = 0.9 + 0.4 * float(rng.random())
        boxes.append(Box((-c_half, floor_y - c_height, -c_half * 0.8), (c_half, floor_y, c_half * 0.8),
                         Material(photos[0])))
        kinds = ["box", "box", "sphere", "sphere"]
        kinds = [kinds[i] for i in rng.permutation(4)]
        phi0 = rng.uniform(0, 2 * math.pi)
        ring_materials = [Material(photos[1]), Material("grass", (0.55, 0.75, 0.4), tile=0.6),
                          Material(photos[2]), Material(photos[3])]
        for k, kind in enumerate(kinds):
            phi = float(phi0 + k * math.pi / 2 + rng.uniform(-0.25, 0.25))
            r = 1.0 + 0.1 * float(rng.random())
            cx, cz = r * math.cos(phi), r * math.sin(phi)
            mat = ring_materials[k]
            if kind == "box":
                half = 0.2 + 0.08 * float(rng.random())
                height = 0.3 + 0.5 * float(rng.random())
                boxes.append(Box((cx - half, floor_y - height, cz - half), (cx + half, floor_y, cz + half), mat))
            else:
                rad = 0.2 + 0.08 * float(rng.random())
                spheres.append(Sphere((cx, floor_y - rad, cz), rad, mat))
        return cls(
            room_lo=(-hx, ceil_y, -hz), room_hi=(hx, floor_y, hz), walls=walls, floor=floor, ceiling=ceiling,
            boxes=tuple(boxes), spheres=tuple(spheres), posters=tuple(posters), light=(0.0, ceil_y + 0.3, 0.0),
        )

    # -- derived quantities --------------------------------------------------------------------------
    @property
    def size(self) -> float:
        """Length of the room's diagonal in metres (the scale to judge errors against)."""
        return float(np.linalg.norm(np.subtract(self.room_hi, self.room_lo)))

    @property
    def center(self) -> Vec3:
        """Centre of the room box."""
        return tuple(float(v) for v in (np.add(self.room_lo, self.room_hi) / 2))

    # -- rendering ------------------------------------------------------------------------------------
    def render(
        self,
        extrinsics: torch.Tensor,
        intrinsics: torch.Tensor,
        height: int,
        width: int,
        *,
        textures: Optional[torch.Tensor] = None,
        chunk_rays: int = 1 << 20,
    ) -> Tuple[torch.Tensor, torch.Tensor]:
        """Ray-cast images and z-depth for a batch of pinhole cameras.

        Computed on the device of ``extrinsics`` in its dtype (float32 or float64; other dtypes are
        computed in float32 and cast back).

        Args:
            extrinsics: ``[S, 3, 4]`` camera-from-world ``[R | t]``, OpenCV axes.
            intrinsics: ``[S, 3, 3]`` pinhole, zero skew.
            height, width: image size ``H``, ``W`` in pixels.
            textures: ``[1, 3, T*256, 384]`` atlas from `load_textures` (loaded when omitted).
            chunk_rays: at most this many rays are cast at once (rows of one frame; memory only, the
                result does not depend on it).

        Returns:
            ``images [S, 3, H, W]`` in [0, 1] and ``depth [S, H, W]`` (> 0), both in the input's dtype.
        """
        height, width = check_int(height, "height"), check_int(width, "width")
        chunk_rays = check_int(chunk_rays, "chunk_rays")
        if not (isinstance(extrinsics, torch.Tensor) and extrinsics.ndim == 3 and extrinsics.shape[1:] == (3, 4)):
            raise ValueError(f"extrinsics must be a tensor [S, 3, 4]; got {_shape_of(extrinsics)}")
        S = extrinsics.shape[0]
        if not (isinstance(intrinsics, torch.Tensor) and intrinsics.shape == (S, 3, 3)):
            raise ValueError(f"intrinsics must be a tensor [S, 3, 3] with S = {S}; got {_shape_of(intrinsics)}")
        out_dtype, device = extrinsics.dtype, extrinsics.device
        dtype = out_dtype if out_dtype in (torch.float32, torch.float64) else torch.float32
        E = extrinsics.detach().to(dtype)
        K = intrinsics.detach().to(device=device, dtype=dtype)
        atlas = load_textures(device=device, dtype=dtype) if textures is None else textures.to(device, dtype)
        geo = _SceneTensors(self, device, dtype)

        H, W = height, width
        u = torch.arange(W, device=device, dtype=dtype)  # [W]
        v = torch.arange(H, device=device, dtype=dtype)  # [H]
        images = torch.empty(S, 3, H, W, device=device, dtype=out_dtype)
        depth = torch.empty(S, H, W, device=device, dtype=out_dtype)
        rows_per_chunk = max(1, chunk_rays // W)
        E_cpu, K_cpu = E.cpu(), K.cpu()
        E64 = E_cpu.double()
        centres = -(E64[:, :, :3].transpose(1, 2) @ E64[:, :, 3:])[..., 0]  # [S, 3] camera centres, float64
        for i in range(S):
            R = E_cpu[i, :, :3].tolist()  # rows of the camera-from-world rotation
            (fx, _, cx), (_, fy, cy), _ = K_cpu[i].tolist()
            xc = (u - cx) / fx  # [W]
            origin = tuple(centres[i].tolist())
            focal = math.sqrt(fx * fy)
            for r0 in range(0, H, rows_per_chunk):
                r1 = min(H, r0 + rows_per_chunk)
                yc = ((v[r0:r1] - cy) / fy)[:, None]  # [h, 1]
                # world direction R^T d_cam with d_cam = (xc, yc, 1), as explicit multiply-adds (bit-stable)
                d = tuple((xc[None, :] * R[0][k] + (yc * R[1][k] + R[2][k])).reshape(-1) for k in range(3))  # [h*W]
                rgb, tz = _cast(geo, atlas, origin, d, focal)  # [3, h*W], [h*W]
                images[i, :, r0:r1] = rgb.view(3, r1 - r0, W)  # [3, h, W]
                depth[i, r0:r1] = tz.view(r1 - r0, W)  # [h, W]
        return images, depth

    def sample_points(
        self,
        num_points: int,
        seed: int = 0,
        *,
        textures: Optional[torch.Tensor] = None,
        device: Union[str, torch.device] = "cpu",
        dtype: torch.dtype = torch.float32,
    ) -> Tuple[torch.Tensor, torch.Tensor]:
        """A reference point cloud: points uniform by area on every visible surface, with their colours.

        Surfaces: the six room faces (less the floor under boxes), the box faces other than those resting
        on the floor, the spheres. Colours are the rendered (Lambert-shaded) colours at full texture
        resolution, found by casting a short ray onto each point.

        Args:
            num_points: ``M`` >= 1.
            seed: the sampling uses the stream ``default_rng([seed, 2])``.

        Returns:
            ``points [M, 3]`` (world) and ``colors [M, 3]`` in [0, 1].
        """
        check_int(num_points, "num_points")
        seed = check_int(seed, "seed", low=0)
        rng = np.random.default_rng([seed, 2])
        rects = self._surface_rects()  # (origin, edge_a, edge_b, normal)
        areas = np.array([np.linalg.norm(np.cross(ea, eb)) for _, ea, eb, _ in rects]
                         + [4 * math.pi * s.radius ** 2 for s in self.spheres])
        pts: List[np.ndarray] = []
        nrm: List[np.ndarray] = []
        remaining = int(num_points)
        while remaining > 0:  # rejection of floor samples under boxes; a couple of rounds at most
            m = max(remaining, 256) + remaining // 4
            which = rng.choice(len(areas), size=m, p=areas / areas.sum())
            uv = rng.random((m, 2))
            gauss = rng.standard_normal((m, 3))
            p = np.zeros((m, 3))
            n = np.zeros((m, 3))
            for i, (orig, ea, eb, nn) in enumerate(rects):
                sel = which == i
                p[sel] = orig + uv[sel, :1] * ea + uv[sel, 1:] * eb
                n[sel] = nn
            for j, sph in enumerate(self.spheres):
                sel = which == len(rects) + j
                g = gauss[sel] / np.linalg.norm(gauss[sel], axis=1, keepdims=True).clip(1e-12)
                p[sel] = np.asarray(sph.center) + sph.radius * g
                n[sel] = g
            keep = ~self._under_box(p)
            pts.append(p[keep][:remaining])
            nrm.append(n[keep][:remaining])
            remaining -= len(pts[-1])
        p_np, n_np = np.concatenate(pts), np.concatenate(nrm)  # [M, 3]
        work = dtype if dtype in (torch.float32, torch.float64) else torch.float32
        atlas = load_textures(device=device, dtype=work) if textures is None else textures.to(device, work)
        geo = _SceneTensors(self, torch.device(device), work)
        delta = 1e-3  # cast from just off the surface straight onto it
        o = torch.as_tensor(p_np + delta * n_np, device=device, dtype=work)  # [M, 3]
        d = torch.as_tensor(-n_np, device=device, dtype=work)  # [M, 3]
        rgb, _ = _cast(geo, atlas, tuple(o.unbind(1)), tuple(d.unbind(1)), 1e9)  # [3, M]; full resolution
        colors = rgb.t().contiguous()  # [M, 3]
        points = torch.as_tensor(p_np, device=device, dtype=work)
        return points.to(dtype), colors.to(dtype)

    def _surface_rects(self) -> List[Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
        """Planar rectangles ``(origin, edge_a, edge_b, normal)`` of the room and box faces."""
        lo, hi = np.asarray(self.room_lo, float), np.asarray(self.room_hi, float)
        rects = _box_faces(lo, hi, inward=True)
        floor_y = hi[1]
        for b in self.boxes:
            for face in _box_faces(np.asarray(b.lo, float), np.asarray(b.hi, float), False):
                resting = face[3][1] > 0.5 and abs(b.hi[1] - floor_y) < 1e-9  # bottom face on the floor
                if not resting:
                    rects.append(face)
        return rects

    def _under_box(self, p: np.ndarray) -> np.ndarray:
        """``p [M, 3]`` -> ``[M]`` bool: floor points covered by a box standing on the floor."""
        out = np.zeros(len(p), dtype=bool)
        on_floor = np.abs(p[:, 1] - self.room_hi[1]) < 1e-9
        for b in self.boxes:
            if abs(b.hi[1] - self.room_hi[1]) < 1e-9:
                out |= on_floor & (p[:, 0] > b.lo[0]) & (p[:, 0] < b.hi[0]) & (p[:, 2] > b.lo[2]) & (p[:, 2] < b.hi[2])
        return out

    def camera_is_free(self, position: Sequence[float], margin: float = 0.15) -> bool:
        """Whether a camera centre lies inside the room and at least ``margin`` metres from every object."""
        p = np.asarray(position, float)
        lo, hi = np.asarray(self.room_lo), np.asarray(self.room_hi)
        if np.any(p < lo + margin) or np.any(p > hi - margin):
            return False
        for b in self.boxes:
            if np.all(p > np.asarray(b.lo) - margin) and np.all(p < np.asarray(b.hi) + margin):
                return False
        for s in self.spheres:
            if np.linalg.norm(p - np.asarray(s.center)) < s.radius + margin:
                return False
        return True


def _box_faces(lo: np.ndarray, hi: np.ndarray, inward: bool) -> List[Tuple[np.ndarray, ...]]:
    faces = []
    for k in range(3):
        i, j = [a for a in range(3) if a != k]
        for side, corner in ((0, lo), (1, hi)):
            orig = lo.copy()
            orig[k] = corner[k]
            ea, eb = np.zeros(3), np.zeros(3)
            ea[i], eb[j] = hi[i] - lo[i], hi[j] - lo[j]
            n = np.zeros(3)
            n[k] = (1.0 if side == 1 else -1.0) * (-1.0 if inward else 1.0)
            faces.append((orig, ea, eb, n))
    return faces


# ------------------------------------------------------------------------------------------------
# textures
# ------------------------------------------------------------------------------------------------
def _atlas_regions(num_textures: int) -> np.ndarray:
    """``[L * T, 3]`` rows ``(x0, y0, R)``: where mip level ``l`` of texture ``k`` sits (row ``l * T + k``).

    Level 0 fills a ``256``-wide column (texture ``k`` at rows ``k * 256``); levels 1.. are stacked in a
    ``128``-wide column to its right.
    """
    T, R0 = num_textures, _TEXTURE_SIZE
    rows = []
    y_level = 0
    for lvl in range(_MIP_LEVELS):
        R = R0 >> lvl
        x0 = 0 if lvl == 0 else R0
        for k in range(T):
            rows.append((x0, (0 if lvl == 0 else y_level) + k * R, R))
        if lvl > 0:
            y_level += T * R
    return np.asarray(rows, dtype=np.int64)


def load_textures(
    *,
    device: Union[str, torch.device] = "cpu",
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """Read the bundled textures (`TEXTURE_NAMES`, in that order) into one mip-mapped atlas.

    Each texture is resized to ``256 x 256`` (level 0) and halved 4 times with area averaging; the
    levels are packed as described by ``_atlas_regions``.

    Returns:
        ``[1, 3, T * 256, 384]`` RGB in [0, 1], ``T = len(TEXTURE_NAMES)``.
    """
    T, R0 = len(TEXTURE_NAMES), _TEXTURE_SIZE
    atlas = np.zeros((T * R0, R0 + R0 // 2, 3), dtype=np.float32)  # [T*R0, 1.5*R0, 3]
    regions = _atlas_regions(T)
    for k, name in enumerate(TEXTURE_NAMES):
        path = ASSET_DIR / f"{name}.jpg"
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise FileNotFoundError(f"texture asset {path} is missing or unreadable (is the package data installed?)")
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0  # [h, w, 3]
        interp = cv2.INTER_AREA if min(img.shape[:2]) >= R0 else cv2.INTER_LINEAR
        img = cv2.resize(img, (R0, R0), interpolation=interp)  # [R0, R0, 3]
        for lvl in range(_MIP_LEVELS):
            x0, y0, R = regions[lvl * T + k]
            atlas[y0:y0 + R, x0:x0 + R] = img
            if lvl + 1 < _MIP_LEVELS:
                img = cv2.resize(img, (R // 2, R // 2), interpolation=cv2.INTER_AREA)
    out = torch.from_numpy(np.ascontiguousarray(atlas.transpose(2, 0, 1)))[None]  # [1, 3, T*R0, 1.5*R0]
    return out.to(device=device, dtype=dtype)


# ------------------------------------------------------------------------------------------------
# ray casting
# ------------------------------------------------------------------------------------------------
# Every ray ends on a *surface*: a room face, a box face, a sphere or a poster. Surface ids:
#   0..5                      room faces, code = 2 * axis + (normal along +axis)
#   6 + 6 i + code            face `code` of box i
#   6 + 6 nb + j              sphere j
#   6 + 6 nb + ns + k         poster k
# Per-surface tables give the material and the texture mapping s = (a - a0) / a_len, t = (b - b0) / b_len
# (mirrored repeat when tiled, clamped when stretched), where (a, b) are in-plane coordinates in metres
# (arc lengths on spheres).
class _SceneTensors:
    """The scene as small per-surface lookup tables on one device/dtype (built per call, never cached)."""

    def __init__(self, scene: Scene, device: torch.device, dtype: torch.dtype) -> None:
        self.scene = scene
        self.device, self.dtype = device, dtype
        nb, ns = len(scene.boxes), len(scene.spheres)
        rows = []  # (material, a0, a_len, b0, b_len)

        def add(mat: Material, a0: float, a_len: float, b0: float, b_len: float) -> None:
            if mat.tile is not None:
                a0, a_len, b0, b_len = 0.0, mat.tile, 0.0, mat.tile
            rows.append((mat, a0, a_len, b0, b_len))

        for code in range(6):
            axis = code // 2
            mat = scene.walls if axis != 1 else (scene.floor if code == 2 else scene.ceiling)
            add(mat, 0.0, 1.0, 0.0, 1.0)  # room faces are always tiled (checked by Scene)
        for b in scene.boxes:
            lo, hi = np.asarray(b.lo, float), np.asarray(b.hi, float)
            for code in range(6):
                axis, sg = code // 2, (1.0 if code % 2 else -1.0)
                a_lo, b_lo = _plane_ab_np(lo, axis, sg)
                a_hi, b_hi = _plane_ab_np(hi, axis, sg)
                add(b.material, min(a_lo, a_hi), abs(a_hi - a_lo), min(b_lo, b_hi), abs(b_hi - b_lo))
        for s in scene.spheres:
            add(s.material, -math.pi * s.radius, 2 * math.pi * s.radius, 0.0, 2.0 * s.radius)
        self.poster_ids = []
        for k, p in enumerate(scene.posters):
            (ca, cb), (w, h) = p.center, p.size
            add(p.material, ca - w / 2, w, cb - h / 2, h)
            self.poster_ids.append(6 + 6 * nb + ns + k)

        def tt(x, dt=dtype):
            return torch.tensor(x, device=device, dtype=dt)

        # per-surface attributes, one row each: a0, a_len, b0, b_len, tiled, texels per metre, slot, tint rgb
        self.table = tt([[r[1] for r in rows], [r[2] for r in rows], [r[3] for r in rows], [r[4] for r in rows],
                         [float(r[0].tile is not None) for r in rows],
                         [_TEXTURE_SIZE / (r[0].tile if r[0].tile is not None else math.sqrt(r[2] * r[4]))
                          for r in rows],
                         [float(TEXTURE_NAMES.index(r[0].texture)) for r in rows]]
                        + [[r[0].tint[c] for r in rows] for c in range(3)])  # [10, NS]
        # object id -> first surface id (0 = room, 1..nb boxes, nb+1.. spheres)
        self.obj_base = tt([0] + [6 + 6 * i for i in range(nb)] + [6 + 6 * nb + j for j in range(ns)], torch.long)
        T = len(TEXTURE_NAMES)
        regions = _atlas_regions(T)  # [L*T, 3]
        # per mip level: x0, y0 of texture 0, R (texture k sits at y0 + k * R)
        self.levels = tt(regions[::T].T.astype(np.float64).tolist())  # [3, L]
        sun = np.asarray(scene.sun, float)
        self.sun = tuple(float(v) for v in sun / np.linalg.norm(sun))


def _plane_ab_np(p: np.ndarray, axis: int, sg: float) -> Tuple[float, float]:
    """Scalar version of the in-plane coordinates used by `_cast` (see there)."""
    x, y, z = p
    a = sg * z if axis == 0 else (-sg * x if axis == 2 else x)
    b = z if axis == 1 else y
    return float(a), float(b)


def _mirror(x: torch.Tensor) -> torch.Tensor:
    """Mirrored repeat into [0, 1] (period 2): seamless tiling of a non-periodic texture."""
    f = x * 0.5 - torch.floor(x * 0.5)
    return 1.0 - torch.abs(2.0 * f - 1.0)


Scalar = Union[float, torch.Tensor]


def _cast(
    geo: _SceneTensors,
    atlas: torch.Tensor,
    o: Tuple[Scalar, Scalar, Scalar],
    d: Tuple[torch.Tensor, torch.Tensor, torch.Tensor],
    focal: Scalar,
) -> Tuple[torch.Tensor, torch.Tensor]:
    """Nearest hit, colour and ray parameter of every ray (structure of arrays, elementwise per ray).

    Args:
        geo: scene tables; atlas: ``[1, 3, T*256, 384]`` from `load_textures`.
        o: ray origins ``(ox, oy, oz)``, each a Python float (one camera) or ``[P]``.
        d: ray directions ``(dx, dy, dz)``, each ``[P]``; camera rays have ``d_cam.z = 1``, so the
            returned parameter is the z-depth.
        focal: focal length in pixels, float or ``[P]`` (sets the texture footprint).

    Returns:
        ``rgb [3, P]`` in [0, 1] and ``t [P]`` (hit point = o + t d).
    """
    scene = geo.scene
    ox, oy, oz = o
    dx, dy, dz = (torch.where(c == 0, torch.full_like(c, 1e-20), c) for c in d)  # no ray exactly parallel
    ix, iy, iz = 1.0 / dx, 1.0 / dy, 1.0 / dz  # [P]
    (lx, ly, lz), (hx, hy, hz) = scene.room_lo, scene.room_hi

    # room, seen from inside: the nearest of the three exit planes
    t = torch.where(dx > 0, (hx - ox) * ix, (lx - ox) * ix)  # [P]
    axis = torch.zeros_like(t, dtype=torch.long)
    for k, (dk, ik, lo_k, hi_k, ok) in enumerate(((dy, iy, ly, hy, oy), (dz, iz, lz, hz, oz)), start=1):
        tk = torch.where(dk > 0, (hi_k - ok) * ik, (lo_k - ok) * ik)
        closer = tk < t
        t = torch.where(closer, tk, t)
        axis = torch.where(closer, k, axis)
    obj = torch.zeros_like(axis)

    # boxes, seen from outside (slab test); the entry face is the axis of the latest near-plane crossing
    for i, b in enumerate(scene.boxes):
        t_near = t_far = ax = None
        for k, (ik, lo_k, hi_k, ok) in enumerate(((ix, b.lo[0], b.hi[0], ox), (iy, b.lo[1], b.hi[1], oy),
                                                  (iz, b.lo[2], b.hi[2], oz))):
            t1, t2 = (lo_k - ok) * ik, (hi_k - ok) * ik
            n_k, f_k = torch.minimum(t1, t2), torch.maximum(t1, t2)
            if t_near is None:
                t_near, t_far, ax = n_k, f_k, torch.zeros_like(axis)
            else:
                later = n_k > t_near
                t_near = torch.where(later, n_k, t_near)
                ax = torch.where(later, k, ax)
                t_far = torch.minimum(t_far, f_k)
        better = (t_near <= t_far) & (t_near > _EPS_T) & (t_near < t)
        t = torch.where(better, t_near, t)
        obj = torch.where(better, 1 + i, obj)
        axis = torch.where(better, ax, axis)

    # spheres (the camera is outside them: the first root)
    dd = dx * dx + dy * dy + dz * dz  # [P]
    for j, s in enumerate(scene.spheres):
        cx, cy, cz = s.center
        ocx, ocy, ocz = ox - cx, oy - cy, oz - cz
        bh = ocx * dx + ocy * dy + ocz * dz
        cc = ocx * ocx + ocy * ocy + ocz * ocz - s.radius ** 2
        disc = bh * bh - dd * cc
        t_s = (-bh - torch.sqrt(disc.clamp_min(0))) / dd
        better = (disc >= 0) & (t_s > _EPS_T) & (t_s < t)
        t = torch.where(better, t_s, t)
        obj = torch.where(better, 1 + len(scene.boxes) + j, obj)
        axis = torch.where(better, 3, axis)

    px, py, pz = ox + t * dx, oy + t * dy, oz + t * dz  # [P] hit points

    # planar faces: the normal faces the viewer, -sign(d) along the face axis (room: inward; boxes: outward)
    d_ax = torch.where(axis == 0, dx, torch.where(axis == 1, dy, dz))
    sg = torch.where(d_ax > 0, -1.0, 1.0).to(t.dtype)  # [P]
    code = 2 * axis + (sg > 0).long()  # [P] face code
    # in-plane coordinates: a rightwards, b downwards for a viewer facing the face; (x, z) on horizontal faces
    a = torch.where(axis == 0, sg * pz, torch.where(axis == 2, -sg * px, px))
    bc = torch.where(axis == 1, pz, py)
    nx = torch.where(axis == 0, sg, 0.0)
    ny = torch.where(axis == 1, sg, 0.0)
    nz = torch.where(axis == 2, sg, 0.0)

    is_sph = (axis == 3).nonzero().squeeze(1)
    if is_sph.numel():
        code[is_sph] = 0
        j = obj[is_sph] - 1 - len(scene.boxes)  # [Q] sphere index
        centres = torch.tensor([s.center for s in scene.spheres], device=t.device, dtype=t.dtype)  # [ns, 3]
        radii = torch.tensor([s.radius for s in scene.spheres], device=t.device, dtype=t.dtype)  # [ns]
        r = radii[j]
        qx = (_take(px, is_sph) - centres[j, 0]) / r
        qy = (_take(py, is_sph) - centres[j, 1]) / r
        qz = (_take(pz, is_sph) - centres[j, 2]) / r
        nx[is_sph], ny[is_sph], nz[is_sph] = qx, qy, qz
        a[is_sph] = _diamond_angle(qx, -qz) * (0.5 * math.pi) * r  # ~longitude arc, 0 facing -z
        bc[is_sph] = (1.0 + qy) * r  # Lambert cylindrical equal-area latitude, 0 at the top (y is down)
    sid = geo.obj_base.index_select(0, obj) + code  # [P]
    for k, poster in enumerate(scene.posters):
        axis_k, side = _WALLS[poster.wall]
        (ca, cb), (w, h) = poster.center, poster.size
        on = (sid == 2 * axis_k + (1 - side)) & ((a - ca).abs() <= w / 2) & ((bc - cb).abs() <= h / 2)
        sid = torch.where(on, geo.poster_ids[k], sid)

    a0, a_len, b0, b_len, tiled, texels_per_m, slot, *tint = geo.table.index_select(1, sid)  # 10 x [P]
    s_tex = (a - a0) / a_len
    t_tex = (bc - b0) / b_len
    tiled = tiled > 0.5
    s_tex = torch.where(tiled, _mirror(s_tex), s_tex.clamp(0, 1))
    t_tex = torch.where(tiled, _mirror(t_tex), t_tex.clamp(0, 1))

    # mip level from the pixel footprint on the surface (metres per pixel)
    d_len = torch.sqrt(dd)
    cos = ((nx * dx + ny * dy + nz * dz) / d_len).abs().clamp_min(0.02)
    footprint = t * d_len / (focal * torch.sqrt(cos))
    lod = _fast_log2(footprint * texels_per_m).clamp(0, _MIP_LEVELS - 1)
    albedo = _sample_atlas(atlas, geo.levels, slot, s_tex, t_tex, lod)  # [3, P]
    albedo = albedo * torch.stack(tint)  # [3, P]

    # Lambert shading, view independent: point light with soft falloff + directional light + ambient
    lx_, ly_, lz_ = scene.light
    vx, vy, vz = lx_ - px, ly_ - py, lz_ - pz
    dist = torch.sqrt(vx * vx + vy * vy + vz * vz).clamp_min(1e-6)
    ndl = ((nx * vx + ny * vy + nz * vz) / dist).clamp_min(0)
    sx, sy, sz = geo.sun
    nds = (nx * sx + ny * sy + nz * sz).clamp_min(0)
    shade = scene.ambient + scene.light_gain * ndl / (1.0 + dist * dist * (1.0 / 9.0)) + scene.sun_gain * nds
    return (albedo * shade).clamp_(0.0, 1.0), t


def _fast_log2(x: torch.Tensor) -> torch.Tensor:
    """Piecewise-linear log2 (exact at powers of two, error < 0.09): exponent plus linear mantissa.

    Only IEEE-exact operations, unlike ``torch.log2`` whose SIMD and scalar paths may differ in the last
    bit, which would make the images depend on how the rays are chunked.
    """
    mantissa, exponent = torch.frexp(x)  # x = m * 2**e, m in [0.5, 1)
    return exponent.to(x.dtype) + (2.0 * mantissa - 2.0)


def _diamond_angle(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """A monotone stand-in for ``atan2(x, y) / (pi / 2)`` in (-2, 2] from divisions only (exact ops).

    ``x``: sideways component, ``y``: forward component, each ``[Q]``; 0 along +y, 1 along +x.
    """
    ax, ay = x.abs(), y.abs()
    r = ax / (ax + ay).clamp_min(1e-30)  # [0, 1]: 0 along +-y, 1 along +-x
    ang = torch.where(y >= 0, r, 2.0 - r)  # [0, 2] on the +x side
    return torch.where(x >= 0, ang, -ang)


def _take(x: Scalar, idx: torch.Tensor) -> Scalar:
    return x[idx] if isinstance(x, torch.Tensor) and x.ndim else x


def _sample_atlas(
    atlas: torch.Tensor, levels: torch.Tensor, slot: torch.Tensor, s: torch.Tensor, t: torch.Tensor, lod: torch.Tensor
) -> torch.Tensor:
    """Trilinear lookup: bilinear in the two mip levels around ``lod``, blended linearly.

    Args:
        atlas: ``[1, 3, Ha, Wa]``; levels: ``[3, L]`` rows ``x0``, ``y0``, ``R`` per level (texture ``k``
            at ``y0 + k R``); slot: ``[P]`` texture index (float); s, t: ``[P]`` in [0, 1] (s rightwards,
            t downwards); lod: ``[P]`` in [0, L-1].

    Returns:
        ``[3, P]`` RGB.
    """
    Ha, Wa = atlas.shape[-2:]
    l0 = lod.floor().clamp(max=_MIP_LEVELS - 2)
    frac = lod - l0  # [P]
    l0 = l0.long()
    out = None
    for lvl, weight in ((l0, 1.0 - frac), (l0 + 1, frac)):
        x0, y0, R = levels.index_select(1, lvl)  # 3 x [P]
        x = x0 + (s * R - 0.5).clamp_min(0).minimum(R - 1)  # texel centres at integers
        y = y0 + slot * R + (t * R - 0.5).clamp_min(0).minimum(R - 1)
        grid = torch.stack(((2 * x + 1) / Wa - 1, (2 * y + 1) / Ha - 1), dim=-1)  # [P, 2]
        val = F.grid_sample(atlas, grid[None, None], mode="bilinear", padding_mode="border",
                            align_corners=False)[0, :, 0]  # [3, P]
        out = val * weight if out is None else out + val * weight
    return out


# ------------------------------------------------------------------------------------------------
# cameras
# ------------------------------------------------------------------------------------------------
def pinhole_intrinsics(
    num_frames: int,
    height: int,
    width: int,
    fov_x_degrees: float = 65.0,
    *,
    device: Union[str, torch.device] = "cpu",
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """Square-pixel pinhole intrinsics with the principal point at ``(W/2, H/2)``.

    Args:
        num_frames: ``S``; height, width: image size; fov_x_degrees: horizontal field of view.

    Returns:
        ``[S, 3, 3]``.
    """
    check_int(num_frames, "num_frames")
    H, W = check_int(height, "height"), check_int(width, "width")
    if not 1.0 <= float(fov_x_degrees) <= 170.0:
        raise ValueError(f"fov_x_degrees must be in [1, 170]; got {fov_x_degrees!r}")
    f = W / (2.0 * math.tan(math.radians(float(fov_x_degrees)) / 2.0))
    K = torch.tensor([[f, 0.0, W / 2.0], [0.0, f, H / 2.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    return K.expand(num_frames, 3, 3).to(device=device, dtype=dtype).contiguous()


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """``eye, target [S, 3]`` -> camera-from-world rotations ``[S, 3, 3]`` (rows: right, down, forward)."""
    f = target - eye
    f /= np.linalg.norm(f, axis=-1, keepdims=True)
    down = np.array([0.0, 1.0, 0.0])
    r = np.cross(down, f)
    r /= np.linalg.norm(r, axis=-1, keepdims=True)
    dn = np.cross(f, r)
    return np.stack([r, dn, f], axis=-2)  # [S, 3, 3]


def _rodrigues(w: np.ndarray) -> np.ndarray:
    """Axis-angle vectors ``[S, 3]`` -> rotation matrices ``[S, 3, 3]``."""
    theta = np.linalg.norm(w, axis=-1, keepdims=True)  # [S, 1]
    k = w / np.maximum(theta, 1e-12)
    Kx = np.zeros(w.shape[:-1] + (3, 3))
    Kx[..., 0, 1], Kx[..., 0, 2], Kx[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
    Kx[..., 1, 0], Kx[..., 2, 0], Kx[..., 2, 1] = k[..., 2], -k[..., 1], k[..., 0]
    th = theta[..., None]  # [S, 1, 1]
    return np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * (Kx @ Kx)


def _smooth(x: np.ndarray) -> np.ndarray:
    """``[S, C]`` -> ``[S, C]``: two passes of a [1, 2, 1] / 4 filter along frames (edges replicated)."""
    for _ in range(2):
        padded = np.concatenate([x[:1], x, x[-1:]], axis=0)
        x = 0.25 * padded[:-2] + 0.5 * padded[1:-1] + 0.25 * padded[2:]
    return x


def camera_trajectory(
    scene: Scene,
    kind: str,
    num_frames: int,
    seed: int = 0,
    *,
    device: Union[str, torch.device] = "cpu",
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """Camera-from-world extrinsics along a path through ``scene``; consecutive frames overlap strongly.

    - ``"orbit"``: circles the room centre at ~3/4 of the half-width, eye height, looking at the centre
      objects; 5 degrees per frame (at most a full turn over all frames, no repeated pose).
    - ``"walk"``: walks along one wall (7 cm per frame, at most ~4.5 m), looking forward and somewhat
      towards the room centre, with a small head bob.
    - ``"handheld"``: a smooth arc around the centre (3 degrees per frame) with a wandering look-at point,
      plus smoothed seeded jitter (~1 cm, ~0.5 degrees).

    The start angle / wall and the jitter come from the stream ``default_rng([seed, 1])``, so camera 0 is
    not the identity. Computed in float64, returned in ``dtype``.

    Args:
        scene: the scene (for its size and centre); kind: one of `TRAJECTORIES`; num_frames: ``S``.

    Returns:
        ``[S, 3, 4]`` camera-from-world ``[R | t]``.
    """
    if kind not in TRAJECTORIES:
        raise ValueError(f"trajectory must be one of {TRAJECTORIES}; got {kind!r}")
    S = check_int(num_frames, "num_frames")
    seed = check_int(seed, "seed", low=0)
    rng = np.random.default_rng([seed, 1])
    lo, hi = np.asarray(scene.room_lo, float), np.asarray(scene.room_hi, float)
    ctr = (lo + hi) / 2
    half = float(min(hi[0] - lo[0], hi[2] - lo[2]) / 2)
    floor_y = hi[1]
    eye_y = floor_y - 1.5
    i = np.arange(S, dtype=np.float64)
    if kind == "orbit":
        step = min(math.radians(5.0), 2 * math.pi / S)
        ang = rng.uniform(0, 2 * math.pi) + step * i  # [S]
        radius = 0.75 * half
        eye = np.stack([ctr[0] + radius * np.cos(ang), eye_y + 0.1 * np.sin(2 * ang),
                        ctr[2] + radius * np.sin(ang)], -1)  # [S, 3]
        target = np.stack([np.full(S, ctr[0]), np.full(S, floor_y - 0.7), np.full(S, ctr[2])], -1)
        R = _look_at(eye, target)
    elif kind == "walk":
        length = 1.5 * half
        step = min(0.07, length / max(S - 1, 1))
        along = -0.75 * half + step * i  # [S] local z
        side = -0.68 * half + 0.1 * np.sin(math.pi * along / half)  # [S] local x
        yaw0 = rng.integers(4) * math.pi / 2  # which wall to walk along
        local = np.stack([side, along], -1)  # [S, 2]
        c, s_ = math.cos(yaw0), math.sin(yaw0)
        rot = np.array([[c, -s_], [s_, c]])
        xz = local @ rot.T + ctr[[0, 2]]
        turn = math.radians(25.0)  # look forward, turned towards the room centre
        heading = np.tile([math.sin(turn), math.cos(turn)], (S, 1)) @ rot.T  # [S, 2]
        bob = 0.02 * np.sin(2 * math.pi * along / 0.7)  # one stride every 0.7 m
        eye = np.stack([xz[:, 0], eye_y + bob, xz[:, 1]], -1)
        target = eye + np.stack([heading[:, 0] * 2.0, np.full(S, 0.35), heading[:, 1] * 2.0], -1)
        R = _look_at(eye, target)
    else:  # handheld
        step = min(math.radians(3.0), math.radians(300.0) / max(S - 1, 1))
        ang = rng.uniform(0, 2 * math.pi) + step * i
        radius = 0.7 * half + 0.08 * np.sin(3 * ang)
        eye = np.stack([ctr[0] + radius * np.cos(ang), eye_y + 0.12 * np.sin(1.7 * ang),
                        ctr[2] + radius * np.sin(ang)], -1)  # [S, 3]
        wander = 0.3 * np.stack([np.sin(2.3 * ang + 1.0), 0.5 * np.sin(1.3 * ang), np.cos(1.9 * ang)], -1)
        target = np.array([ctr[0], floor_y - 0.7, ctr[2]]) + wander
        eye = eye + _smooth(rng.normal(0.0, 0.012, (S, 3)))
        R = _rodrigues(_smooth(rng.normal(0.0, math.radians(0.6), (S, 3)))) @ _look_at(eye, target)
    t = -(R @ eye[..., None])[..., 0]  # [S, 3]
    for k in range(S):
        if not scene.camera_is_free(eye[k], margin=0.1):
            logger.warning("trajectory %r: camera %d at %s is closer than 0.1 m to a surface", kind, k, eye[k])
    E = np.concatenate([R, t[..., None]], axis=-1)  # [S, 3, 4]
    return torch.from_numpy(E).to(device=device, dtype=dtype)


# ------------------------------------------------------------------------------------------------
# the public one-call API
# ------------------------------------------------------------------------------------------------
@dataclass(repr=False)
class SyntheticScene:
    """Rendered frames with exact ground truth (all tensors on one device, one dtype).

    Attributes:
        images: ``[S, 3, H, W]`` RGB in [0, 1].
        depth: ``[S, H, W]`` z-depth in metres, > 0 and finite.
        intrinsics: ``[S, 3, 3]`` pinhole, principal point ``(W/2, H/2)``, integer pixel centres.
        extrinsics: ``[S, 3, 4]`` camera-from-world ``[R | t]``, OpenCV axes.
        points: ``[M, 3]`` reference cloud on the surfaces (world); colors: ``[M, 3]`` in [0, 1].
        names: ``S`` frame names (``frame_0000`` ...).
        scene: the geometry that was rendered; trajectory, seed: how.
    """

    images: torch.Tensor
    depth: torch.Tensor
    intrinsics: torch.Tensor
    extrinsics: torch.Tensor
    points: torch.Tensor
    colors: torch.Tensor
    names: List[str]
    scene: Scene
    trajectory: str = "orbit"
    seed: int = 0

    def __repr__(self) -> str:
        S, _, H, W = self.images.shape
        return (f"SyntheticScene(S={S}, H={H}, W={W}, points={self.points.shape[0]}, trajectory={self.trajectory!r}, "
                f"seed={self.seed}, dtype={self.images.dtype}, device={self.images.device})")

    @property
    def num_frames(self) -> int:
        return int(self.images.shape[0])

    @property
    def image_size(self) -> Tuple[int, int]:
        """``(H, W)``."""
        return int(self.images.shape[-2]), int(self.images.shape[-1])

    def world_points(self) -> torch.Tensor:
        """Ground-truth world point map (what VGGT's point head predicts), from depth and cameras.

        Returns:
            ``[S, H, W, 3]``.
        """
        S, H, W = self.depth.shape
        K, E = self.intrinsics, self.extrinsics
        u = torch.arange(W, device=self.depth.device, dtype=self.depth.dtype)  # [W]
        v = torch.arange(H, device=self.depth.device, dtype=self.depth.dtype)[:, None]  # [H, 1]
        z = self.depth
        x = (u - K[:, 0, 2, None, None]) * z / K[:, 0, 0, None, None]  # [S, H, W]
        y = (v - K[:, 1, 2, None, None]) * z / K[:, 1, 1, None, None]  # [S, H, W]
        cam = torch.stack((x, y, z), -1) - E[:, None, None, :, 3]  # [S, H, W, 3]: X_cam - t
        return torch.einsum("shwj,sjk->shwk", cam, E[:, :, :3])  # [S, H, W, 3]: R^T (X_cam - t)


def render_scene(
    num_frames: int = 8,
    height: int = 392,
    width: int = 518,
    trajectory: str = "orbit",
    seed: int = 0,
    *,
    num_points: int = 50_000,
    fov_x_degrees: float = 65.0,
    scene: Optional[Scene] = None,
    device: Union[str, torch.device] = "cpu",
    dtype: torch.dtype = torch.float32,
    chunk_rays: int = 1 << 20,
) -> SyntheticScene:
    """Build (or take) a scene, move a camera through it and render every frame.

    Args:
        num_frames: ``S`` >= 1.
        height, width: ``H``, ``W`` > 0 (518 x 392 is VGGT's usual landscape input; both are multiples of 14).
        trajectory: ``"orbit"``, ``"walk"`` or ``"handheld"`` (see `camera_trajectory`).
        seed: non-negative integer; the layout, the path and the point sampling each use their own stream.
        num_points: ``M``, size of the reference point cloud.
        fov_x_degrees: horizontal field of view.
        scene: geometry to render instead of ``Scene.random(seed)``.
        device, dtype: of every returned tensor (floating dtype; computed in float32 unless float64).
        chunk_rays: memory knob of `Scene.render`.

    Returns:
        A `SyntheticScene` (images ``[S, 3, H, W]``, depth ``[S, H, W]``, intrinsics ``[S, 3, 3]``,
        extrinsics ``[S, 3, 4]``, points / colors ``[M, 3]``).
    """
    S = check_int(num_frames, "num_frames")
    H, W = check_int(height, "height"), check_int(width, "width")
    if trajectory not in TRAJECTORIES:
        raise ValueError(f"trajectory must be one of {TRAJECTORIES}; got {trajectory!r}")
    seed = check_int(seed, "seed", low=0)
    if not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
        raise TypeError(f"dtype must be a floating torch.dtype; got {dtype!r}")
    if scene is None:
        scene = Scene.random(seed)
    elif not isinstance(scene, Scene):
        raise TypeError(f"scene must be a Scene or None; got {type(scene).__name__}")
    work = dtype if dtype in (torch.float32, torch.float64) else torch.float32
    textures = load_textures(device=device, dtype=work)
    E = camera_trajectory(scene, trajectory, S, seed, device=device, dtype=torch.float64).to(work)
    K = pinhole_intrinsics(S, H, W, fov_x_degrees, device=device, dtype=work)
    images, depth = scene.render(E, K, H, W, textures=textures, chunk_rays=chunk_rays)
    points, colors = scene.sample_points(num_points, seed, textures=textures, device=device, dtype=work)
    logger.debug("rendered %d %s frames of %dx%d (seed %d)", S, trajectory, W, H, seed)
    return SyntheticScene(
        images=images.to(dtype), depth=depth.to(dtype), intrinsics=K.to(dtype), extrinsics=E.to(dtype),
        points=points.to(dtype), colors=colors.to(dtype), names=[f"frame_{i:04d}" for i in range(S)],
        scene=scene, trajectory=trajectory, seed=seed,
    )


# ------------------------------------------------------------------------------------------------
# writing
# ------------------------------------------------------------------------------------------------
def _save_npy(path: Path, arr: np.ndarray) -> None:
    with atomic_write(path, "wb") as f:
        np.save(f, arr, allow_pickle=False)


def write_image_folder(
    scene: SyntheticScene,
    folder: PathLike,
    *,
    image_format: str = "png",
    jpeg_quality: int = 95,
    write_points: bool = True,
) -> Path:
    """Store a rendered scene as an image folder with ground truth.

    Layout: ``<name>.png`` (or ``.jpg``) per frame, ``depth/<name>.npy`` (float32 ``[H, W]``),
    ``cameras.json`` (``names``, ``images``, ``height``, ``width``, ``intrinsics [S][3][3]``,
    ``extrinsics [S][3][4]``, conventions) and, with ``write_points``, ``points.npy`` / ``colors.npy``
    (float32 ``[M, 3]``). Every file is written under a temporary name and renamed into place.

    Args:
        scene: a `SyntheticScene`; folder: created if missing.
        image_format: ``"png"`` (lossless) or ``"jpg"``.

    Returns:
        The folder as a `Path`.
    """
    if not isinstance(scene, SyntheticScene):
        raise TypeError(f"scene must be a SyntheticScene; got {type(scene).__name__}")
    fmt = str(image_format).lower().lstrip(".")
    fmt = "jpg" if fmt == "jpeg" else fmt
    if fmt not in ("png", "jpg"):
        raise ValueError(f"image_format must be 'png' or 'jpg'; got {image_format!r}")
    folder = Path(folder)
    (folder / "depth").mkdir(parents=True, exist_ok=True)
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if fmt == "jpg" else []
    imgs = (scene.images.detach().float().clamp(0, 1) * 255.0).round().to(torch.uint8)  # [S, 3, H, W]
    imgs = imgs.permute(0, 2, 3, 1).cpu().numpy()  # [S, H, W, 3] RGB
    depth = scene.depth.detach().cpu().float().numpy()  # [S, H, W]
    files = []
    for k, name in enumerate(scene.names):
        ok, enc = cv2.imencode(f".{fmt}", cv2.cvtColor(imgs[k], cv2.COLOR_RGB2BGR), params)
        if not ok:
            raise RuntimeError(f"OpenCV could not encode frame {name} as {fmt}")
        atomic_write_bytes(folder / f"{name}.{fmt}", enc.tobytes())
        _save_npy(folder / "depth" / f"{name}.npy", depth[k])
        files.append(f"{name}.{fmt}")
    H, W = scene.image_size
    meta = {
        "convention": (
            "extrinsics: camera-from-world [R|t] (X_cam = R X_world + t), OpenCV axes x right, y down, z forward; "
            "intrinsics: pinhole, u = fx x/z + cx with integer pixel centres; depth: z along the camera axis, metres"
        ),
        "names": list(scene.names),
        "images": files,
        "height": H,
        "width": W,
        "trajectory": scene.trajectory,
        "seed": scene.seed,
        "scene_size": scene.scene.size,
        "intrinsics": scene.intrinsics.detach().cpu().double().tolist(),
        "extrinsics": scene.extrinsics.detach().cpu().double().tolist(),
    }
    if write_points:
        _save_npy(folder / "points.npy", scene.points.detach().cpu().float().numpy())
        _save_npy(folder / "colors.npy", scene.colors.detach().cpu().float().numpy())
    atomic_write_json(folder / "cameras.json", meta)
    return folder


# ------------------------------------------------------------------------------------------------
# argument checks
# ------------------------------------------------------------------------------------------------
def _shape_of(x) -> str:
    return str(tuple(x.shape)) if isinstance(x, torch.Tensor) else type(x).__name__

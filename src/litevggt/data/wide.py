"""Wide-baseline camera paths, varied rooms and exact tracks for the synthetic renderer.

The paths of `litevggt.data.synthetic.camera_trajectory` rotate little (orbit 5 deg per frame,
walk ~0, handheld 3 deg per frame) and every `Scene.random` room has the same structure, so a
model trained on them sees few large rotations and can memorise the room. This module adds:

- `random_varied_scene`: rooms of varied size and height, wall / floor / ceiling textures and tints
  drawn from all bundled textures, 5-10 posters and 2-7 boxes and spheres at random places, lights moved.
- `wide_trajectory` (kind ``"wide"``): one long path per scene whose heading sweeps ``spread``
  degrees of yaw (drawn per scene, 20-180 deg, so the relative rotations of a sample's frames are spread
  from 0 to ``spread`` and the mean is a poor guess) with independent per-frame pitch (+-25 deg) and
  roll (+-15 deg), and a translation of 0.3-2 m along a random line (parallax). Frames drawn from a
  pool of such a path in path order have relative rotations up to 180 deg.
- `exact_tracks`: where the 3D point of a query pixel of one frame lands in every frame, and
  whether it is visible there (a depth test), from depth and cameras alone: the correspondences a
  track head would be trained on.

Conventions are those of `litevggt.data.synthetic` (camera-from-world ``[R | t]``, OpenCV axes,
y down, integer pixel centres). Everything is a pure function of its seed (``default_rng([seed, k])``
streams distinct from `Scene.random`'s).
"""

from __future__ import annotations

import logging
import math
from typing import List, Optional, Tuple

import numpy as np
import torch

from .synthetic import (_PHOTO_ASPECT, _WALLS, TEXTURE_NAMES, Box, Material, Poster, Scene, Sphere, _look_at)
from ..validation import check_int

logger = logging.getLogger(__name__)

__all__ = ["WIDE_TRAJECTORIES", "ROOM_KINDS", "random_varied_scene", "make_scene", "wide_trajectory",
           "exact_tracks", "relative_rotation_deg"]

#: Extra trajectory kinds (not in `litevggt.data.synthetic.TRAJECTORIES`, whose paths overlap
#: strongly between neighbours; these do not).
WIDE_TRAJECTORIES = ("wide",)
#: Room generators: ``"default"`` is `Scene.random`, ``"varied"`` `random_varied_scene`.
ROOM_KINDS = ("default", "varied")

_SURFACES = ("brick", "gravel", "grass")
_PHOTOS = TEXTURE_NAMES[3:]


def _tint(rng: np.random.Generator, lo: float = 0.55) -> Tuple[float, float, float]:
    return tuple(float(x) for x in rng.uniform(lo, 1.0, 3))


def _boxes_overlap(a_lo, a_hi, b_lo, b_hi, gap: float = 0.05) -> bool:
    return all(a_lo[k] < b_hi[k] + gap and b_lo[k] < a_hi[k] + gap for k in range(3))


def random_varied_scene(seed: int) -> Scene:
    """A room whose size, materials, posters, objects and lights all vary with ``seed``.

    Half-widths 2.2-4.0 m, ceiling 2.5-3.4 m above the floor (floor at y = 1.4, y down); walls, floor and
    ceiling each take any bundled texture (photographs tiled too) with a random tint and tile size;
    5-10 posters on random walls; 2-7 boxes and spheres, non-intersecting, at least 0.25 m from the walls,
    some of them tall; the point light and the sun direction move. Uses ``default_rng([seed, 20])``.
    """
    seed = check_int(seed, "seed", low=0)
    rng = np.random.default_rng([seed, 20])
    hx, hz = float(rng.uniform(2.2, 4.0)), float(rng.uniform(2.2, 4.0))
    floor_y = 1.4
    ceil_y = floor_y - float(rng.uniform(2.5, 3.4))

    def surface(tile_lo: float, tile_hi: float) -> Material:
        pool = _SURFACES if rng.random() < 0.6 else TEXTURE_NAMES
        return Material(str(pool[int(rng.integers(len(pool)))]), _tint(rng), tile=float(rng.uniform(tile_lo, tile_hi)))

    walls, floor, ceiling = surface(0.7, 1.8), surface(0.5, 1.4), surface(0.8, 2.0)
    posters: List[Poster] = []
    n_posters = int(rng.integers(5, 11))
    for _ in range(n_posters):
        wall = list(_WALLS)[int(rng.integers(4))]
        name = str(_PHOTOS[int(rng.integers(len(_PHOTOS)))])
        half_len = hz if _WALLS[wall][0] == 0 else hx
        width = float(rng.uniform(0.6, 1.6))
        height = width * _PHOTO_ASPECT[name]
        a = float(rng.uniform(-1.0, 1.0) * max(half_len - width / 2 - 0.2, 0.0))
        y = float(floor_y - rng.uniform(1.0, 2.0))
        posters.append(Poster(wall, (a, y), (width, height), Material(name)))

    boxes: List[Box] = []
    spheres: List[Sphere] = []
    taken: List[Tuple[np.ndarray, np.ndarray]] = []
    n_obj = int(rng.integers(2, 8))
    for _ in range(n_obj * 6):  # rejection sampling of free places
        if len(boxes) + len(spheres) >= n_obj:
            break
        cx, cz = float(rng.uniform(-hx + 0.6, hx - 0.6)), float(rng.uniform(-hz + 0.6, hz - 0.6))
        pool = _PHOTOS if rng.random() < 0.6 else TEXTURE_NAMES
        tex = str(pool[int(rng.integers(len(pool)))])
        mat = Material(tex, _tint(rng, 0.6), tile=None if tex in _PHOTOS else float(rng.uniform(0.4, 1.0)))
        if rng.random() < 0.6:
            half_x, half_z = float(rng.uniform(0.15, 0.5)), float(rng.uniform(0.15, 0.5))
            height = float(rng.uniform(0.3, 1.9))
            lo = np.array([cx - half_x, floor_y - height, cz - half_z])
            hi = np.array([cx + half_x, floor_y, cz + half_z])
            if any(_boxes_overlap(lo, hi, a, b) for a, b in taken):
                continue
            taken.append((lo, hi))
            boxes.append(Box(tuple(float(v) for v in lo), tuple(float(v) for v in hi), mat))
        else:
            rad = float(rng.uniform(0.15, 0.45))
            lift = float(rng.uniform(0.0, 0.6)) if rng.random() < 0.3 else 0.0  # some float (a lamp)
            c = np.array([cx, floor_y - rad - lift, cz])
            lo, hi = c - rad, c + rad
            if any(_boxes_overlap(lo, hi, a, b) for a, b in taken):
                continue
            taken.append((lo, hi))
            spheres.append(Sphere(tuple(float(v) for v in c), rad, mat))
    light = (float(rng.uniform(-0.5, 0.5) * hx), ceil_y + 0.3, float(rng.uniform(-0.5, 0.5) * hz))
    sun_az = float(rng.uniform(0, 2 * math.pi))
    sun = (math.cos(sun_az) * 0.5, -1.0, math.sin(sun_az) * 0.5)
    return Scene(room_lo=(-hx, ceil_y, -hz), room_hi=(hx, floor_y, hz), walls=walls, floor=floor, ceiling=ceiling,
                 boxes=tuple(boxes), spheres=tuple(spheres), posters=tuple(posters), light=light, sun=sun,
                 ambient=float(rng.uniform(0.35, 0.5)), light_gain=float(rng.uniform(0.8, 1.1)),
                 sun_gain=float(rng.uniform(0.15, 0.4)))


def make_scene(seed: int, rooms: str = "default") -> Scene:
    """``Scene.random(seed)`` (``rooms="default"``) or `random_varied_scene` (``"varied"``)."""
    if rooms == "default":
        return Scene.random(seed)
    if rooms == "varied":
        return random_varied_scene(seed)
    raise ValueError(f"rooms must be one of {ROOM_KINDS}; got {rooms!r}")


def _rotation(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """Camera-from-world rotations ``[S, 3, 3]`` of cameras with heading ``yaw`` (about the world's down
    axis, 0 looking along +z), ``pitch`` (positive: looking up) and ``roll`` (about the optical axis)."""
    f = np.stack([np.sin(yaw) * np.cos(pitch), -np.sin(pitch), np.cos(yaw) * np.cos(pitch)], -1)  # [S, 3]
    R = _look_at(np.zeros_like(f), f)  # rows right, down, forward
    c, s = np.cos(roll), np.sin(roll)
    Rz = np.zeros((len(roll), 3, 3))
    Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c, -s, s, c, 1.0
    return Rz @ R


def wide_trajectory(scene: Scene, num_frames: int, seed: int = 0, *, spread_deg: Optional[float] = None,
                    margin: float = 0.3, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """A wide-baseline path: camera-from-world extrinsics ``[S, 3, 4]`` (module docstring).

    The heading sweeps ``spread_deg`` (default: drawn from 20-180 deg) linearly over the frames; pitch
    (+-25 deg) and roll (+-15 deg) are drawn independently per frame; the centres move 0.3-2 m along a
    random line, +-0.25 m in height, every one at least ``margin`` from the walls and objects (the line
    is redrawn until it is, shortened when no place fits). Uses ``default_rng([seed, 21])``.
    """
    S = check_int(num_frames, "num_frames")
    seed = check_int(seed, "seed", low=0)
    rng = np.random.default_rng([seed, 21])
    spread = math.radians(float(rng.uniform(20.0, 180.0) if spread_deg is None else spread_deg))
    lo, hi = np.asarray(scene.room_lo, float), np.asarray(scene.room_hi, float)
    floor_y = hi[1]
    frac = np.linspace(0.0, 1.0, S) if S > 1 else np.zeros(1)
    eye = None
    length = float(rng.uniform(0.3, 2.0))
    for attempt in range(200):
        if attempt and attempt % 40 == 0:
            length *= 0.5
        start = np.array([rng.uniform(lo[0] + 0.5, hi[0] - 0.5), floor_y - rng.uniform(1.25, 1.75),
                          rng.uniform(lo[2] + 0.5, hi[2] - 0.5)])
        az = rng.uniform(0, 2 * math.pi)
        d = np.array([math.cos(az), rng.uniform(-0.15, 0.15), math.sin(az)])
        cand = start[None] + (frac - 0.5)[:, None] * length * d[None]
        cand[:, 1] += 0.08 * np.sin(2 * math.pi * frac * rng.uniform(0.5, 2.0))
        if all(scene.camera_is_free(c, margin=margin) for c in cand):
            eye = cand
            break
    if eye is None:  # a single free spot (always exists in these rooms; checked)
        for _ in range(1000):
            p = np.array([rng.uniform(lo[0] + 0.5, hi[0] - 0.5), floor_y - 1.5, rng.uniform(lo[2] + 0.5, hi[2] - 0.5)])
            if scene.camera_is_free(p, margin=margin):
                eye = np.repeat(p[None], S, 0) + np.linspace(-0.01, 0.01, S)[:, None]
                break
    if eye is None:
        raise ValueError(f"wide_trajectory: no free camera position in the scene (seed {seed})")
    yaw0 = rng.uniform(0, 2 * math.pi)
    yaw = yaw0 + frac * spread * (1.0 if rng.random() < 0.5 else -1.0)
    pitch = np.radians(rng.uniform(-25.0, 25.0, S))
    roll = np.radians(rng.uniform(-15.0, 15.0, S))
    R = _rotation(yaw, pitch, roll)
    t = -(R @ eye[..., None])[..., 0]
    E = np.concatenate([R, t[..., None]], axis=-1)
    return torch.from_numpy(E).to(dtype)


def relative_rotation_deg(extrinsics) -> np.ndarray:
    """Angle in degrees of each frame's rotation relative to frame 0 (``R_i R_0^T``), ``[S]``."""
    E = np.asarray(extrinsics.detach().cpu().double() if hasattr(extrinsics, "detach") else extrinsics, np.float64)
    R = E[:, :3, :3]
    rel = R @ R[0].T
    c = (np.trace(rel, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def exact_tracks(depths: torch.Tensor, extrinsics: torch.Tensor, intrinsics: torch.Tensor, query: torch.Tensor,
                 frame: int = 0, rel_tol: float = 0.02) -> Tuple[torch.Tensor, torch.Tensor]:
    """Exact tracks of query pixels of one frame through every frame of a rendered (or cropped) sample.

    The 3D point of each query pixel (integer pixel centres, nearest depth sample) is projected into
    every frame; it is visible where it lands inside the image, in front of the camera, and its depth
    agrees with that frame's depth map at the nearest pixel within ``rel_tol`` (relative): not occluded.

    Args:
        depths: ``[S, H, W]`` z-depth (0 = invalid); extrinsics ``[S, 3, 4]`` camera-from-world;
            intrinsics ``[S, 3, 3]``; query: ``[N, 2]`` pixel ``(x, y)`` in frame ``frame``.

    Returns:
        ``tracks [S, N, 2]`` pixel ``(x, y)`` in every frame (the query itself in ``frame``) and
        ``visible [S, N]`` bool (False everywhere for a query pixel without valid depth).
    """
    D = depths.double()
    E = extrinsics.double()
    K = intrinsics.double()
    S, H, W = D.shape
    q = query.double()
    qi = q.round().long()
    qx, qy = qi[:, 0].clamp(0, W - 1), qi[:, 1].clamp(0, H - 1)
    z = D[frame, qy, qx]  # [N]
    ok = z > 0
    Kf = K[frame]
    x = (q[:, 0] - Kf[0, 2]) / Kf[0, 0] * z
    y = (q[:, 1] - Kf[1, 2]) / Kf[1, 1] * z
    cam = torch.stack([x, y, z], -1)  # [N, 3]
    Rf, tf = E[frame, :, :3], E[frame, :, 3]
    world = (cam - tf) @ Rf  # R^T (X - t)
    Xc = torch.einsum("sij,nj->sni", E[:, :, :3], world) + E[:, None, :, 3]  # [S, N, 3]
    zc = Xc[..., 2]
    u = K[:, None, 0, 0] * Xc[..., 0] / zc.clamp_min(1e-9) + K[:, None, 0, 2]
    v = K[:, None, 1, 1] * Xc[..., 1] / zc.clamp_min(1e-9) + K[:, None, 1, 2]
    tracks = torch.stack([u, v], -1)  # [S, N, 2]
    inside = (zc > 1e-6) & (u > -0.5) & (u < W - 0.5) & (v > -0.5) & (v < H - 0.5)
    ui, vi = u.round().long().clamp(0, W - 1), v.round().long().clamp(0, H - 1)
    d_at = D[torch.arange(S)[:, None], vi, ui]  # [S, N]
    visible = inside & ok[None] & (d_at > 0) & ((d_at - zc).abs() <= rel_tol * zc)
    tracks[frame] = q
    visible[frame] = ok
    return tracks.to(query.dtype if query.is_floating_point() else torch.float32), visible

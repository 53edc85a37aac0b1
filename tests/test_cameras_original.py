"""Cameras written for the original photos agree with the pixels the model saw (Pillow's resize), in crop and pad mode.

A synthetic scene: 3D points seen by three cameras of a photo of ``(H0, W0)``, each point drawn into the photo as
a Gaussian blob where its ground-truth camera projects it. ``reconstruct`` runs with a stand-in for the network's
camera head (a forward hook on the tiny model that returns the ground-truth pose encoding of the processed image,
i.e. a perfect prediction), so everything between the pixels and the written files is the real code path:
preprocessing, the pose decoding, the conversion to the original resolution, cameras.json and the COLMAP model.

- **Pixels**: each blob's centroid in the model's input lies where the model-resolution camera projects its point
  (bound 0.05 px at model resolution, the centroid's own error on a blurred blob).
- **Cameras**: every point projected through the *written* intrinsics and extrinsics (cameras.json and the COLMAP
  model) lands on the original photo where its blob was drawn (bound 1e-3 px: the pose encoding is float32).

The processed image's camera is derived here from first principles (Pillow's resize maps output pixel centre ``u``
to input ``(u + 0.5) / s - 0.5``; then the crop or the white border), independently of ``PreprocessInfo``. VGGT's
pose encoding puts the principal point at ``(W/2, H/2)`` of the processed image, so the ground-truth photo camera
is chosen with its principal point where that lands in the photo.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

import litevggt.cli as cli
from colmap_reader import read_colmap_model
from conftest import run_cli
from litevggt.io import read_cameras_json
from litevggt.utils.geometry import extri_intri_to_pose_encoding

RES = 266  # model resolution (19 patches)
SIGMA = 4.0  # blob radius in the original photo, px


def _rot(axis_angle) -> np.ndarray:
    a = np.asarray(axis_angle, dtype=np.float64)
    t = np.linalg.norm(a)
    k = a / t
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(t) * K + (1 - np.cos(t)) * K @ K


def _processed_geometry(hw0, mode):
    """(processed H, W, sx, sy, ox, oy) with ``u = (x + 0.5) * sx - 0.5 + ox`` (upstream's sizes, Pillow's centres)."""
    h0, w0 = hw0
    if mode == "crop" or w0 >= h0:
        nw, nh = RES, round(h0 * (RES / w0) / 14) * 14
    else:
        nh, nw = RES, round(w0 * (RES / h0) / 14) * 14
    ox = oy = 0.0
    H, W = nh, nw
    if mode == "crop" and nh > RES:
        oy, H = -((nh - RES) // 2), RES
    if mode == "pad":
        ox, oy, H, W = (RES - nw) // 2, (RES - nh) // 2, RES, RES
    return H, W, nw / w0, nh / h0, ox, oy


def _scene(hw0, mode, rng):
    H, W, sx, sy, ox, oy = _processed_geometry(hw0, mode)
    f_proc = 0.9 * max(H, W)
    K_proc = np.array([[f_proc, 0, W / 2], [0, f_proc, H / 2], [0, 0, 1.0]])  # VGGT's principal point
    # the photo's camera: the same rays, in original pixels (x = (u - ox + 0.5) / s - 0.5)
    K0 = np.array([[f_proc / sx, 0, (W / 2 - ox + 0.5) / sx - 0.5], [0, f_proc / sy, (H / 2 - oy + 0.5) / sy - 0.5],
                   [0, 0, 1.0]])
    E = [np.hstack([np.eye(3), np.zeros((3, 1))])]
    for i in (1, 2):
        E.append(np.hstack([_rot(rng.normal(size=3) * 0.04 + 1e-9), rng.normal(size=(3, 1)) * 0.1]))
    E = np.stack(E)  # [3, 3, 4] camera-from-world; frame 0 is the world
    # points on a 5 x 5 grid of frame 0's processed image (blobs apart), at random depths
    u, v = np.meshgrid(np.linspace(0.12, 0.88, 5) * W, np.linspace(0.12, 0.88, 5) * H)
    z = rng.uniform(3.0, 5.0, u.size)
    pts = np.stack([(u.ravel() - W / 2) * z / f_proc, (v.ravel() - H / 2) * z / f_proc, z], 1)  # [25, 3]
    return K0, K_proc, E, pts, (H, W, sx, sy, ox, oy)


def _project(K, E, X):
    cam = X @ E[:, :3].T + E[:, 3]
    uv = cam @ K.T
    return uv[:, :2] / uv[:, 2:]


def _photo(hw0, xy):
    """A grey photo [h0, w0, 3] uint8 with a dark Gaussian blob at each (x, y)."""
    h0, w0 = hw0
    yy, xx = np.mgrid[0:h0, 0:w0].astype(np.float64)
    img = np.full((h0, w0), 230.0)
    for x, y in xy:
        img -= 200.0 * np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * SIGMA**2))
    return np.repeat(np.clip(np.round(img), 0, 255).astype(np.uint8)[:, :, None], 3, axis=2)


def _centroid(gray: np.ndarray, u: float, v: float, r: int) -> tuple[float, float]:
    """Centroid of darkness (background 230/255 minus the value) in a (2r+1)^2 window around (u, v)."""
    iu, iv = int(round(u)), int(round(v))
    win = np.clip(230 / 255 - gray[iv - r : iv + r + 1, iu - r : iu + r + 1], 0, None)
    yy, xx = np.mgrid[iv - r : iv + r + 1, iu - r : iu + r + 1]
    return float((win * xx).sum() / win.sum()), float((win * yy).sum() / win.sum())


@pytest.mark.parametrize("mode", ["crop", "pad"])
@pytest.mark.parametrize("hw0", [(480, 640), (700, 420), (333, 517)])  # landscape, portrait (cropped), odd sizes
def test_written_cameras_reproject_ground_truth_onto_the_photo(hw0, mode, tmp_path, capsys, monkeypatch):
    rng = np.random.default_rng(hash((hw0, mode)) % 2**32)
    K0, K_proc, E, X, (H, W, sx, sy, ox, oy) = _scene(hw0, mode, rng)
    folder = tmp_path / "photos"
    folder.mkdir()
    truth = []  # [S] of [25, 2]: where each point is in each photo
    for i in range(3):
        xy = _project(K0, E[i], X)
        truth.append(xy)
        Image.fromarray(_photo(hw0, xy)).save(folder / f"p{i}.png")

    pose_enc = extri_intri_to_pose_encoding(torch.from_numpy(E), torch.from_numpy(np.stack([K_proc] * 3)), (H, W))
    fed: list[torch.Tensor] = []
    build = cli.build_model

    def perfect_cameras(*a, **k):
        model = build(*a, **k)
        model.register_forward_pre_hook(lambda m, args: fed.append(args[0].detach().clone()))

        def hook(m, args, out):
            out = dict(out)
            out["pose_enc"] = pose_enc[None].to(out["pose_enc"])  # [1, S, 9] the ground truth, float32 as the net's
            return out

        model.register_forward_hook(hook)
        return model

    monkeypatch.setattr(cli, "build_model", perfect_cameras)
    out = tmp_path / "rec"
    code, _, err = run_cli(["--quiet", "reconstruct", str(folder), "--out", str(out), "--config", "tiny",
                            "--resolution", str(RES), "--preprocess", mode], capsys)
    assert code == 0, err
    images = fed[0].reshape(-1, 3, H, W)  # [S, 3, H, W] what the model saw
    cams = read_cameras_json(out / "cameras.json")
    colmap = read_colmap_model(out / "sparse" / "0")
    assert (cams["image_size_hw"] == np.array(hw0)).all() and (colmap.image_size_hw == np.array(hw0)).all()

    worst_pixels = worst_written = 0.0
    for i in range(3):
        # pixels: the blobs sit where the model-resolution camera puts the points
        Km = np.array(cams["frames_extra"][i]["model_intrinsics"])
        uv = _project(Km, cams["camera_from_world"][i][:3], X)
        r = int(np.ceil(3 * SIGMA * max(sx, sy))) + 1
        x0, y0 = max(ox, 0), max(oy, 0)  # the photo's part of the model's input (pad mode: inside the border)
        x1, y1 = min(W, x0 + round(hw0[1] * sx)), min(H, y0 + round(hw0[0] * sy))
        inside = (uv[:, 0] > x0 + r + 1) & (uv[:, 0] < x1 - r - 2) & (uv[:, 1] > y0 + r + 1) & (uv[:, 1] < y1 - r - 2)
        gaps = np.linalg.norm(uv[:, None] - uv[None], axis=-1) + np.eye(len(uv)) * 1e9  # [25, 25]
        inside &= gaps.min(1) > 2 * r + 4 * SIGMA * max(sx, sy)  # no other blob reaches the window
        assert inside.sum() >= 10
        gray = images[i, 0].numpy().astype(np.float64)
        for (u, v) in uv[inside]:
            cu, cv = _centroid(gray, u, v, r)
            worst_pixels = max(worst_pixels, float(np.hypot(cu - u, cv - v)))
        # cameras: the written original-resolution cameras project onto the photo where the blobs were drawn
        for K, Ew in ((cams["intrinsics"][i], cams["camera_from_world"][i][:3]),
                      (colmap.intrinsics[i], colmap.extrinsics[i])):
            worst_written = max(worst_written, float(np.abs(_project(K, Ew, X) - truth[i]).max()))
    assert worst_pixels < 0.05, f"blob centroids {worst_pixels:.3f} px from the model-resolution projection"
    assert worst_written < 1e-3, f"written cameras reproject {worst_written:.2e} px from the ground truth"

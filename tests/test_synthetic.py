"""Synthetic scenes: determinism, self-consistent ground truth, trajectories, writing, argument checks."""

import json
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from litevggt.data import (
    TRAJECTORIES,
    Material,
    Scene,
    SyntheticScene,
    camera_trajectory,
    load_textures,
    pinhole_intrinsics,
    render_scene,
    write_image_folder,
)
from litevggt.data.synthetic import ASSET_DIR, TEXTURE_NAMES
from litevggt.utils.geometry import unproject_depth_map_to_point_map

H, W = 56, 84  # small frames keep every test well under a second


@pytest.fixture(scope="module", params=TRAJECTORIES)
def scene(request) -> SyntheticScene:
    return render_scene(4, H, W, trajectory=request.param, seed=1, num_points=4000)


def project(X: torch.Tensor, E: torch.Tensor, K: torch.Tensor):
    """``X [N, 3]`` world -> ``u, v, z [N]`` in a camera ``E [3, 4]``, ``K [3, 3]``."""
    Xc = X @ E[:, :3].T + E[:, 3]  # [N, 3]
    z = Xc[:, 2]
    return K[0, 0] * Xc[:, 0] / z + K[0, 2], K[1, 1] * Xc[:, 1] / z + K[1, 2], z


def sample(img: torch.Tensor, u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Bilinear lookup of ``img [C, H, W]`` at integer-centred pixel coordinates ``u, v [N]`` -> ``[C, N]``."""
    h, w = img.shape[-2:]
    grid = torch.stack((2 * u / (w - 1) - 1, 2 * v / (h - 1) - 1), -1)[None, None]  # [1, 1, N, 2]
    return F.grid_sample(img[None], grid, mode="bilinear", align_corners=True)[0, :, 0]  # [C, N]


def test_shapes_ranges_and_texture(scene):
    S = 4
    assert scene.images.shape == (S, 3, H, W) and scene.images.dtype == torch.float32
    assert scene.depth.shape == (S, H, W)
    assert scene.intrinsics.shape == (S, 3, 3) and scene.extrinsics.shape == (S, 3, 4)
    assert scene.points.shape == (4000, 3) and scene.colors.shape == (4000, 3)
    assert scene.names == [f"frame_{i:04d}" for i in range(S)]
    assert torch.isfinite(scene.depth).all() and (scene.depth > 0.1).all()  # closed room, no camera in a wall
    assert (scene.depth < scene.scene.size).all()
    assert scene.images.min() >= 0 and scene.images.max() <= 1
    assert (scene.images.std(dim=(1, 2, 3)) > 0.05).all()  # textured, not flat
    assert (scene.colors >= 0).all() and (scene.colors <= 1).all()
    K = scene.intrinsics[0]
    assert K[0, 2] == W / 2 and K[1, 2] == H / 2 and K[0, 0] == K[1, 1] and K[0, 1] == 0


def test_depth_reprojects_consistently(scene):
    """Unproject frame i, project into frame j: where visible in both, frame j's depth agrees."""
    size = scene.scene.size
    world = scene.world_points()  # [S, H, W, 3]
    for i, j in [(0, 1), (1, 3), (3, 0)]:
        u, v, z = project(world[i].reshape(-1, 3), scene.extrinsics[j], scene.intrinsics[j])
        inside = (z > 0) & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
        # 1/depth is affine in the pixel coordinates on a plane, so interpolate that
        z_j = 1.0 / sample(1.0 / scene.depth[j][None], u, v)[0]
        err = (z_j - z).abs()
        visible = inside & (err < 0.01 * z)
        assert visible.float().mean() > 0.5, (i, j)  # strong overlap
        assert err[visible].median() < 1e-5 * size, (i, j)
        assert torch.quantile(err[visible], 0.9) < 1e-4 * size, (i, j)


def test_world_points_match_geometry_utils(scene):
    ref = unproject_depth_map_to_point_map(scene.depth, scene.extrinsics, scene.intrinsics)
    torch.testing.assert_close(scene.world_points(), ref, atol=1e-5, rtol=1e-5)


def test_reference_points_lie_on_surfaces_and_match_images(scene):
    lo = torch.tensor(scene.scene.room_lo)
    hi = torch.tensor(scene.scene.room_hi)
    assert ((scene.points >= lo - 1e-4) & (scene.points <= hi + 1e-4)).all()
    # points seen by frame 0 have the colour frame 0 shows there (Lambert shading is view independent)
    u, v, z = project(scene.points, scene.extrinsics[0], scene.intrinsics[0])
    inside = (z > 0) & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    z0 = 1.0 / sample(1.0 / scene.depth[0][None], u, v)[0]
    seen = inside & ((z0 - z).abs() < 1e-3 * z)
    assert seen.sum() > 100
    image_colour = sample(scene.images[0], u[seen], v[seen]).t()  # [N, 3]
    assert (image_colour - scene.colors[seen]).abs().mean(1).median() < 0.08


def test_analytic_depth_of_an_empty_room():
    room = Scene((-2.0, -1.5, -3.0), (2.0, 1.0, 3.0), walls=Material("brick", tile=1.0),
                 floor=Material("gravel", tile=1.0), ceiling=Material("grass", tile=1.0))
    E = torch.tensor([[[1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]])  # at the origin, looking along +z
    K = pinhole_intrinsics(1, 7, 9)
    _, depth = room.render(E, K, 7, 9)
    assert depth[0, 3, 4] == pytest.approx(3.0, abs=1e-6)  # z-depth of the wall z = 3 is 3 at every pixel
    # the bottom row sees the floor y = 1: z = fy / (v - cy) with v = 6, cy = H / 2 (integer pixel centres)
    assert depth[0, 6, 4] == pytest.approx(K[0, 1, 1].item() / (6 - 3.5), rel=1e-6)
    # a 180 degree turn about y sees the wall at z = -3
    E2 = torch.tensor([[[-1.0, 0, 0, 0], [0, 1, 0, 0], [0, 0, -1, 0]]])
    _, depth2 = room.render(E2, K, 7, 9)
    assert depth2[0, 3, 4] == pytest.approx(3.0, abs=1e-6)


def test_determinism_and_seeds():
    a = render_scene(2, H, W, trajectory="handheld", seed=3, num_points=500)
    b = render_scene(2, H, W, trajectory="handheld", seed=3, num_points=500, chunk_rays=W * 5)
    for name in ("images", "depth", "extrinsics", "intrinsics", "points", "colors"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    c = render_scene(2, H, W, trajectory="handheld", seed=4, num_points=500)
    assert not torch.equal(a.images, c.images)
    assert not torch.equal(a.extrinsics, c.extrinsics)
    assert Scene.random(3) == Scene.random(3) and Scene.random(3) != Scene.random(4)


@pytest.mark.parametrize("kind", TRAJECTORIES)
def test_trajectories(kind):
    scene = Scene.random(0)
    E = camera_trajectory(scene, kind, 30, seed=0, dtype=torch.float64)  # [S, 3, 4]
    R, t = E[:, :, :3], E[:, :, 3]
    eye = torch.eye(3, dtype=torch.float64)
    torch.testing.assert_close(R @ R.transpose(1, 2), eye.expand(30, 3, 3), atol=1e-9, rtol=0)
    assert torch.allclose(torch.det(R), torch.ones(30, dtype=torch.float64))
    assert not torch.allclose(E[0], torch.eye(3, 4, dtype=torch.float64))  # camera 0 is not the identity
    centres = -(R.transpose(1, 2) @ t[..., None])[..., 0]  # [S, 3]
    assert all(scene.camera_is_free(c.tolist(), margin=0.1) for c in centres)
    step = (centres[1:] - centres[:-1]).norm(dim=-1)
    rel = R[1:] @ R[:-1].transpose(1, 2)
    angle = torch.rad2deg(torch.acos(((rel.diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2).clamp(-1, 1)))
    assert (step > 1e-3).all() and (step < 0.25).all()  # moving, with strong overlap between neighbours
    assert (angle < 8).all()
    if kind == "handheld":  # jitter is seeded
        assert not torch.equal(E, camera_trajectory(scene, kind, 30, seed=1, dtype=torch.float64))
    assert camera_trajectory(scene, kind, 1).shape == (1, 3, 4)


def test_float64_and_single_frame():
    s64 = render_scene(1, 14, 28, seed=2, num_points=10, dtype=torch.float64)
    s32 = render_scene(1, 14, 28, seed=2, num_points=10)
    assert s64.images.dtype == s64.depth.dtype == s64.extrinsics.dtype == torch.float64
    torch.testing.assert_close(s64.depth.float(), s32.depth, atol=1e-4, rtol=1e-5)


def test_write_image_folder(tmp_path):
    sc = render_scene(2, H, W, seed=5, num_points=100)
    out = write_image_folder(sc, tmp_path / "scene")
    files = sorted(p.name for p in out.iterdir())
    assert files == ["cameras.json", "colors.npy", "depth", "frame_0000.png", "frame_0001.png", "points.npy"]
    assert sorted(p.name for p in (out / "depth").iterdir()) == ["frame_0000.npy", "frame_0001.npy"]
    meta = json.loads((out / "cameras.json").read_text())
    assert meta["names"] == sc.names and meta["height"] == H and meta["width"] == W
    np.testing.assert_allclose(np.array(meta["extrinsics"]), sc.extrinsics.numpy(), rtol=0, atol=0)
    np.testing.assert_allclose(np.array(meta["intrinsics"]), sc.intrinsics.numpy(), rtol=0, atol=0)
    np.testing.assert_array_equal(np.load(out / "depth" / "frame_0001.npy"), sc.depth[1].numpy())
    import cv2

    img = cv2.cvtColor(cv2.imread(str(out / "frame_0000.png")), cv2.COLOR_BGR2RGB)
    expect = (sc.images[0].permute(1, 2, 0) * 255).round().to(torch.uint8).numpy()
    np.testing.assert_array_equal(img, expect)
    write_image_folder(sc, out, image_format="jpg", write_points=False)  # rewriting in place is fine
    assert (out / "frame_0001.jpg").is_file()
    assert not [p for p in out.rglob("*") if p.name.endswith(".tmp")]


def test_assets_are_bundled_and_small():
    total = sum((ASSET_DIR / f"{n}.jpg").stat().st_size for n in TEXTURE_NAMES)
    assert total < 250_000
    assert (ASSET_DIR / "LICENSES.md").is_file()
    atlas = load_textures()
    assert atlas.shape == (1, 3, len(TEXTURE_NAMES) * 256, 384)
    assert 0 <= atlas.min() and atlas.max() <= 1


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(num_frames=0), "num_frames"),
        (dict(num_frames=2.0), "num_frames"),
        (dict(height=0), "height"),
        (dict(width=-5), "width"),
        (dict(height=True), "height"),
        (dict(trajectory="spiral"), "trajectory"),
        (dict(seed=-1), "seed"),
        (dict(num_points=0), "num_points"),
        (dict(fov_x_degrees=0.0), "fov_x_degrees"),
    ],
)
def test_bad_arguments(kwargs, match):
    args = dict(num_frames=1, height=14, width=14, num_points=10)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        render_scene(**args)


def test_bad_render_inputs():
    scene = Scene.random(0)
    K = pinhole_intrinsics(2, 14, 14)
    with pytest.raises(ValueError, match="extrinsics"):
        scene.render(torch.zeros(2, 4, 4), K, 14, 14)
    with pytest.raises(ValueError, match="intrinsics"):
        scene.render(torch.zeros(2, 3, 4), K[:1], 14, 14)
    with pytest.raises(ValueError, match="texture"):
        Material("marble")
    with pytest.raises(TypeError, match="dtype"):
        render_scene(1, 14, 14, dtype=torch.int32)
    with pytest.raises(ValueError, match="trajectory"):
        camera_trajectory(scene, "fly", 3)
    assert math.isfinite(scene.size) and scene.size > 5

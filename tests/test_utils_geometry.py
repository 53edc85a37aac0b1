"""Camera geometry utilities: parity with the upstream vectors and algebraic properties."""

from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors import safe_open
from torch.testing import assert_close

from litevggt.utils import (
    closed_form_inverse_se3,
    depth_to_cam_points,
    extri_intri_to_pose_encoding,
    extrinsics_to_4x4,
    mat_to_quat,
    pose_encoding_to_extri_intri,
    quat_to_mat,
    unproject_depth_map_to_point_map,
)

VECTORS = Path(__file__).parent / "data" / "utils_vectors.safetensors"
TOL = dict(rtol=1e-5, atol=1e-5)


@pytest.fixture(scope="module")
def vec():
    assert VECTORS.exists(), f"the shipped vectors are missing: {VECTORS}"
    with safe_open(str(VECTORS), "pt") as f:
        out = {k: f.get_tensor(k) for k in f.keys()}
        out["image_size_hw"] = tuple(int(v) for v in f.metadata()["image_size_hw"].split(","))
    return out


def _random_quats(n, generator):
    q = torch.randn(n, 4, generator=generator, dtype=torch.float64)
    return q / q.norm(dim=-1, keepdim=True)


def _standardise(q):
    return torch.where(q[..., 3:4] < 0, -q, q)


def _random_se3(n, generator, dtype=torch.float64):
    R = quat_to_mat(_random_quats(n, generator))
    t = torch.randn(n, 3, 1, generator=generator, dtype=torch.float64)
    return torch.cat((R, t), -1).to(dtype)  # [n, 3, 4]


# ------------------------------------------------------------------------------------------------
# parity with upstream (reached: extrinsics, intrinsics and round trip bit-identical (0.0); world
# points 0.0 for numpy input on the machine that made the vectors, 1.2e-7 (one float32 step of the
# translation) on an AMD EPYC, 3.0e-7 max abs for float32 torch input)
# ------------------------------------------------------------------------------------------------
def test_pose_encoding_to_extri_intri_matches_vectors(vec):
    E, K = pose_encoding_to_extri_intri(vec["pose_enc"], vec["image_size_hw"])
    assert E.shape == (1, 3, 3, 4) and K.shape == (1, 3, 3, 3)
    assert E.dtype == K.dtype == torch.float32
    assert_close(E, vec["extrinsics"], **TOL)
    assert_close(K, vec["intrinsics"], **TOL)
    # Elementwise ops only, in upstream's order (quaternion products, tan of the field of view): bit-exact
    # against the stored vectors under every kernel and thread variation of README's "Numerical
    # portability" (no reduction, no BLAS; tensors of 3 elements take the scalar path of any SIMD build).
    assert (E - vec["extrinsics"]).abs().max() == 0 and (K - vec["intrinsics"]).abs().max() == 0


def test_extri_intri_to_pose_encoding_matches_vectors(vec):
    enc = extri_intri_to_pose_encoding(vec["extrinsics"], vec["intrinsics"], vec["image_size_hw"])
    assert enc.shape == (1, 3, 9)
    assert_close(enc, vec["pose_enc_roundtrip"], **TOL)
    assert (enc[..., 6] >= 0).all()


def test_roundtrip_equals_pose_enc_up_to_quaternion_sign(vec):
    # The vectors' README says the round trip "matches pose_enc to 1.5e-8"; that holds only after
    # flipping q to q_w >= 0 (then 1.2e-7 max abs here): frame 0 of pose_enc has q_w < 0, so the
    # raw difference is ~1.3.
    expected = vec["pose_enc"].clone()
    expected[..., 3:7] = _standardise(expected[..., 3:7])
    assert_close(vec["pose_enc_roundtrip"], expected, rtol=0, atol=5e-7)
    assert (vec["pose_enc_roundtrip"] - vec["pose_enc"]).abs().max() > 1.0
    assert (vec["pose_enc"][0, 0, 6] < 0) and (vec["pose_enc_roundtrip"][0, 0, 6] > 0)


def test_unproject_numpy_matches_vectors_to_float32_rounding(vec):
    depth = vec["depth"].numpy()
    E = vec["extrinsics"][0].numpy()
    out = unproject_depth_map_to_point_map(depth, E, vec["intrinsics"][0].numpy())
    assert isinstance(out, np.ndarray) and out.dtype == np.float64 and out.shape == (3, 28, 42, 3)
    ref = vec["world_points_float64"].numpy()
    assert_close(torch.from_numpy(out), torch.from_numpy(ref), **TOL)
    # Same op order as upstream, but not bit-exact on every processor: upstream's t_inv = -R^T t is a
    # float32 matmul (3-term dot products), whose rounding depends on the kernel numpy picks at run time
    # (FMA or not, summation order); the rest is elementwise or float64. Two such dot products differ by
    # at most 2 * gamma_3 * sum|R^T||t| (gamma_3 = 3 u, u = 2^-24 for float32): 5.3e-7 here; the float64
    # transform adds ~1e-15. Measured: 0.0 on the machine that made the vectors, 1.19e-7 (one float32 step
    # of |t| in [1, 2)) on an AMD EPYC with numpy 2.4 / OpenBLAS 0.3.31, for every OPENBLAS_CORETYPE.
    R_inv = np.swapaxes(E[..., :3, :3], -1, -2).astype(np.float64)
    bound = 2 * 3 * 2.0 ** -24 * float((np.abs(R_inv) @ np.abs(E[..., :3, 3:4].astype(np.float64))).max())
    bound += 16 * np.finfo(np.float64).eps * float(np.abs(ref).max())
    assert np.abs(out - ref).max() <= bound, (np.abs(out - ref).max(), bound)


def test_unproject_torch_matches_vectors(vec):
    out = unproject_depth_map_to_point_map(vec["depth"], vec["extrinsics"][0], vec["intrinsics"][0])
    assert isinstance(out, torch.Tensor) and out.dtype == torch.float32 and out.shape == (3, 28, 42, 3)
    assert_close(out.double(), vec["world_points_float64"], **TOL)
    # depth without the trailing channel, float64 inputs
    out64 = unproject_depth_map_to_point_map(
        vec["depth"][..., 0].double(), vec["extrinsics"][0].double(), vec["intrinsics"][0].double()
    )
    assert out64.dtype == torch.float64
    assert_close(out64, vec["world_points_float64"], **TOL)


def test_unproject_batched_equals_per_frame(vec):
    depth = vec["depth"][None].expand(2, -1, -1, -1, -1)  # [2, 3, 28, 42, 1]
    E = vec["extrinsics"].expand(2, -1, -1, -1)
    K = vec["intrinsics"].expand(2, -1, -1, -1)
    out = unproject_depth_map_to_point_map(depth, E, K)
    assert out.shape == (2, 3, 28, 42, 3)
    for s in range(3):
        sl = slice(s, s + 1)
        one = unproject_depth_map_to_point_map(vec["depth"][sl], vec["extrinsics"][0, sl], vec["intrinsics"][0, sl])
        assert_close(out[1, s], one[0], rtol=0, atol=1e-6)


def test_unproject_reprojects_to_pixels(vec):
    # float64 cameras from the encoding, so that R is orthonormal to float64 precision
    E, K = pose_encoding_to_extri_intri(vec["pose_enc"][0].double(), vec["image_size_hw"])
    world = unproject_depth_map_to_point_map(vec["depth"].double(), E, K)
    cam = torch.einsum("sij,shwj->shwi", E[:, :, :3], world) + E[:, None, None, :, 3]
    assert_close(cam[..., 2], vec["depth"][..., 0].double())
    pix = torch.einsum("sij,shwj->shwi", K, cam)
    uv = pix[..., :2] / pix[..., 2:]
    v, u = torch.meshgrid(torch.arange(28.0), torch.arange(42.0), indexing="ij")
    assert_close(uv, torch.stack((u, v), -1).double().expand_as(uv), rtol=0, atol=1e-9)


# ------------------------------------------------------------------------------------------------
# properties
# ------------------------------------------------------------------------------------------------
def test_quat_roundtrip_and_rotation_properties():
    g = torch.Generator().manual_seed(0)
    q = _random_quats(256, g)
    # include the hard branches: w ~ 0 (180 degree rotations) and axis-aligned quaternions
    hard = torch.tensor([[1.0, 1e-9, 0, 0], [0, 0.6, 0.8, 0]], dtype=torch.float64)
    q = torch.cat((q, torch.eye(4, dtype=torch.float64), hard))
    R = quat_to_mat(q)
    assert_close(R @ R.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand_as(R), rtol=0, atol=1e-12)
    assert_close(torch.linalg.det(R), torch.ones(len(q), dtype=torch.float64), rtol=0, atol=1e-12)
    q2 = mat_to_quat(R)
    assert (q2[:, 3] >= 0).all()
    # q and -q are the same rotation; where w == 0 exactly either sign is valid
    assert_close(quat_to_mat(q2), R, rtol=0, atol=1e-12)
    keep = q[:, 3].abs() > 1e-6
    assert_close(q2[keep], _standardise(q)[keep], rtol=0, atol=1e-12)


def test_quat_to_mat_non_unit_quaternion_is_normalised():
    g = torch.Generator().manual_seed(1)
    q = _random_quats(16, g)
    scale = torch.rand(16, 1, generator=g, dtype=torch.float64) * 3 + 0.2
    assert_close(quat_to_mat(q * scale), quat_to_mat(q), rtol=0, atol=1e-12)


def test_mat_to_quat_has_finite_gradients():
    g = torch.Generator().manual_seed(2)
    R = quat_to_mat(_random_quats(8, g)).requires_grad_(True)
    mat_to_quat(R).sum().backward()
    assert torch.isfinite(R.grad).all()


def test_pose_encoding_roundtrip_and_shapes():
    g = torch.Generator().manual_seed(3)
    for lead in [(), (5,), (2, 4)]:
        enc = torch.cat(
            (
                torch.randn(lead + (3,), generator=g, dtype=torch.float64),
                _standardise(_random_quats(int(np.prod(lead)) or 1, g).reshape(lead + (4,))),
                torch.rand(lead + (2,), generator=g, dtype=torch.float64) * 1.5 + 0.3,
            ),
            -1,
        )
        E, K = pose_encoding_to_extri_intri(enc, (392, 518))
        assert E.shape == lead + (3, 4) and K.shape == lead + (3, 3) and E.dtype == K.dtype == torch.float64
        assert_close(K[..., 0, 2], torch.full(lead, 259.0, dtype=torch.float64))
        assert_close(K[..., 1, 2], torch.full(lead, 196.0, dtype=torch.float64))
        assert_close(extri_intri_to_pose_encoding(E, K, (392, 518)), enc, rtol=0, atol=1e-12)
        E2, K2 = pose_encoding_to_extri_intri(enc, (392, 518), build_intrinsics=False)
        assert K2 is None and torch.equal(E2, E)


def test_pose_encoding_accepts_numpy():
    enc = np.array([[0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 1.0, 1.0, 1.2]], dtype=np.float32)
    E, K = pose_encoding_to_extri_intri(enc, (28, 42))
    assert isinstance(E, np.ndarray) and isinstance(K, np.ndarray) and E.dtype == np.float32
    np.testing.assert_allclose(E[0, :, :3], np.eye(3), atol=1e-7)
    back = extri_intri_to_pose_encoding(E, K, (28, 42))
    np.testing.assert_allclose(back, enc, atol=1e-6)


def test_closed_form_inverse_se3():
    g = torch.Generator().manual_seed(4)
    T = _random_se3(10, g)  # [10, 3, 4]
    inv = closed_form_inverse_se3(T)
    assert inv.shape == (10, 4, 4) and inv.dtype == torch.float64
    assert_close(inv @ extrinsics_to_4x4(T), torch.eye(4, dtype=torch.float64).expand(10, 4, 4), rtol=0, atol=1e-12)
    assert_close(closed_form_inverse_se3(extrinsics_to_4x4(T)), inv)
    # leading dims and float32
    inv32 = closed_form_inverse_se3(T.float().reshape(2, 5, 3, 4))
    assert inv32.shape == (2, 5, 4, 4) and inv32.dtype == torch.float32
    # numpy in, float64 out (as upstream)
    inv_np = closed_form_inverse_se3(T.float().numpy())
    assert isinstance(inv_np, np.ndarray) and inv_np.dtype == np.float64
    np.testing.assert_allclose(inv_np, inv.numpy(), atol=1e-5)


def test_extrinsics_to_4x4():
    T = torch.arange(24.0).reshape(2, 3, 4)
    M = extrinsics_to_4x4(T)
    assert M.shape == (2, 4, 4)
    assert torch.equal(M[:, :3], T) and torch.equal(M[:, 3], torch.tensor([0.0, 0, 0, 1]).expand(2, 4))
    assert torch.equal(extrinsics_to_4x4(M), M)


def test_depth_to_cam_points_values():
    depth = torch.full((1, 4, 5), 2.0)
    K = torch.tensor([[[10.0, 0, 2.0], [0, 20.0, 1.0], [0, 0, 1]]])
    cam = depth_to_cam_points(depth, K)
    assert cam.shape == (1, 4, 5, 3)
    # pixel (u=4, v=3): integer grid, no half-pixel offset
    assert_close(cam[0, 3, 4], torch.tensor([(4 - 2.0) * 2 / 10, (3 - 1.0) * 2 / 20, 2.0]))
    cam_np = depth_to_cam_points(depth[..., None].numpy(), K.numpy())
    assert isinstance(cam_np, np.ndarray) and cam_np.dtype == np.float32
    np.testing.assert_allclose(cam_np, cam.numpy(), atol=1e-7)


def test_follows_dtype():
    g = torch.Generator().manual_seed(5)
    T = _random_se3(2, g)
    K = torch.tensor([[30.0, 0, 10], [0, 30, 8], [0, 0, 1]], dtype=torch.float64).expand(2, 3, 3)
    out = unproject_depth_map_to_point_map(torch.ones(2, 16, 20), T, K)
    assert out.dtype == torch.float64  # promoted with the float64 cameras
    out = unproject_depth_map_to_point_map(torch.ones(2, 16, 20), T.float(), K.float())
    assert out.dtype == torch.float32


# ------------------------------------------------------------------------------------------------
# errors
# ------------------------------------------------------------------------------------------------
def test_errors_for_bad_shapes_and_arguments():
    with pytest.raises(ValueError, match=r"pose_enc must be \[\.\.\., 9\].*\(2, 8\)"):
        pose_encoding_to_extri_intri(torch.zeros(2, 8), (28, 42))
    with pytest.raises(ValueError, match="image_size_hw"):
        pose_encoding_to_extri_intri(torch.zeros(2, 9), (28,))
    with pytest.raises(ValueError, match="image_size_hw"):
        pose_encoding_to_extri_intri(torch.zeros(2, 9), (0, 42))
    with pytest.raises(ValueError, match="pose_encoding_type"):
        pose_encoding_to_extri_intri(torch.zeros(2, 9), (28, 42), pose_encoding_type="relT_quaR_FoV")
    with pytest.raises(TypeError, match="pose_enc must be a torch.Tensor or numpy.ndarray; got list"):
        pose_encoding_to_extri_intri([0.0] * 9, (28, 42))
    with pytest.raises(ValueError, match="quat"):
        quat_to_mat(torch.zeros(3))
    with pytest.raises(ValueError, match="matrix"):
        mat_to_quat(torch.zeros(2, 3, 4))
    with pytest.raises(ValueError, match="se3"):
        closed_form_inverse_se3(torch.zeros(2, 3, 3))
    with pytest.raises(ValueError, match="leading dims"):
        extri_intri_to_pose_encoding(torch.zeros(2, 3, 4), torch.zeros(3, 3, 3), (28, 42))
    E = torch.eye(3, 4).expand(2, 3, 4)
    K = torch.eye(3).expand(2, 3, 3)
    with pytest.raises(ValueError, match=r"depth_map must be .*lead = \(2,\).*\(3, 8, 8\)"):
        unproject_depth_map_to_point_map(torch.ones(3, 8, 8), E, K)
    with pytest.raises(ValueError, match=r"depth_map .*\(2, 8, 8, 2\)"):
        unproject_depth_map_to_point_map(torch.ones(2, 8, 8, 2), E, K)
    with pytest.raises(ValueError, match="intrinsics_cam"):
        unproject_depth_map_to_point_map(torch.ones(2, 8, 8), E, torch.eye(4).expand(2, 4, 4))
    with pytest.raises(ValueError, match="share leading dims"):
        unproject_depth_map_to_point_map(torch.ones(2, 8, 8), E, torch.eye(3).expand(3, 3, 3))
    skewed = K.clone()
    skewed[1, 0, 1] = 0.5
    with pytest.raises(ValueError, match="zero skew"):
        unproject_depth_map_to_point_map(torch.ones(2, 8, 8), E, skewed)

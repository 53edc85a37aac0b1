"""Camera geometry: pose encoding <-> camera matrices, SE(3) inverse, depth unprojection.

Conventions (SPEC sections 4, 9.2 and 9.3):

- Extrinsics are **camera-from-world** ``[R | t]`` (``X_cam = R @ X_world + t``) in OpenCV camera axes
  (x right, y down, z forward), shape ``[..., 3, 4]``.
- Intrinsics are pinhole ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``, shape ``[..., 3, 3]``, in pixels.
- Quaternions are **scalar-last (XYZW)**.
- The pose encoding ``"absT_quaR_FoV"`` has 9 numbers: ``[t_x, t_y, t_z, q_x, q_y, q_z, q_w, fov_h, fov_w]``
  with the field of view in radians, vertical first.

Every function is batched over arbitrary leading dimensions and follows the input's device and dtype.
Functions that accept numpy arrays say so and return numpy arrays for numpy input.
"""

from __future__ import annotations

from typing import Sequence, Tuple, Union

import numpy as np
import torch

ArrayLike = Union[torch.Tensor, np.ndarray]

__all__ = [
    "quat_to_mat",
    "mat_to_quat",
    "pose_encoding_to_extri_intri",
    "extri_intri_to_pose_encoding",
    "closed_form_inverse_se3",
    "extrinsics_to_4x4",
    "depth_to_cam_points",
    "unproject_depth_map_to_point_map",
]

_POSE_ENCODING_TYPES = ("absT_quaR_FoV",)


# ------------------------------------------------------------------------------------------------
# input helpers
# ------------------------------------------------------------------------------------------------
def _to_tensor(x: ArrayLike, name: str) -> Tuple[torch.Tensor, bool]:
    """Return ``(tensor, was_numpy)``; numpy arrays are wrapped without a copy when possible."""
    if isinstance(x, torch.Tensor):
        return x, False
    if isinstance(x, np.ndarray):
        arr = x if x.flags.writeable else x.copy()
        return torch.from_numpy(np.ascontiguousarray(arr)), True
    raise TypeError(f"{name} must be a torch.Tensor or numpy.ndarray; got {type(x).__name__}")


def _floating(x: torch.Tensor) -> torch.Tensor:
    return x if x.is_floating_point() else x.to(torch.get_default_dtype())


def _check_last_dims(x: torch.Tensor, name: str, expected: Sequence[Tuple[int, ...]], text: str) -> None:
    if x.ndim < len(expected[0]) or tuple(x.shape[-len(expected[0]):]) not in expected:
        raise ValueError(f"{name} must be {text}; got {tuple(x.shape)}")


def _cameras(extrinsics: ArrayLike, intrinsics: ArrayLike, e_name: str, k_name: str,
             lead: str) -> Tuple[Tuple[torch.Tensor, bool], Tuple[torch.Tensor, bool]]:
    """``(E, E was numpy), (K, K was numpy)``: ``[lead, 3|4, 4]`` extrinsics and ``[lead, 3, 3]`` intrinsics."""
    E, K = _to_tensor(extrinsics, e_name), _to_tensor(intrinsics, k_name)
    _check_last_dims(E[0], e_name, [(3, 4), (4, 4)], f"[{lead}, 3, 4] or [{lead}, 4, 4]")
    _check_last_dims(K[0], k_name, [(3, 3)], f"[{lead}, 3, 3]")
    if E[0].shape[:-2] != K[0].shape[:-2]:
        raise ValueError(f"{e_name} and {k_name} must share leading dims; got {tuple(E[0].shape)} and "
                         f"{tuple(K[0].shape)}")
    return E, K


def _image_size(image_size_hw: Sequence[float]) -> Tuple[float, float]:
    try:
        H, W = image_size_hw
        H, W = float(H), float(W)
    except (TypeError, ValueError):
        raise ValueError(f"image_size_hw must be a pair (H, W) of positive numbers; got {image_size_hw!r}") from None
    if not (H > 0 and W > 0):
        raise ValueError(f"image_size_hw must be a pair (H, W) of positive numbers; got {image_size_hw!r}")
    return H, W


def _check_encoding_type(pose_encoding_type: str) -> None:
    if pose_encoding_type not in _POSE_ENCODING_TYPES:
        raise ValueError(f"pose_encoding_type must be one of {_POSE_ENCODING_TYPES}; got {pose_encoding_type!r}")


# ------------------------------------------------------------------------------------------------
# quaternions
# ------------------------------------------------------------------------------------------------
def quat_to_mat(quat: ArrayLike) -> ArrayLike:
    """Rotation matrices from scalar-last quaternions.

    Uses ``s = 2 / |q|^2``, so a non-unit quaternion gives the rotation of its normalised version
    (the network's quaternions are not normalised).

    Args:
        quat: ``[..., 4]`` quaternions ``(x, y, z, w)``; torch or numpy.

    Returns:
        ``[..., 3, 3]`` rotation matrices, same kind, device and dtype as ``quat``.
    """
    q, was_np = _to_tensor(quat, "quat")
    _check_last_dims(q, "quat", [(4,)], "[..., 4] (x, y, z, w)")
    q = _floating(q)
    i, j, k, r = q.unbind(-1)
    two_s = 2.0 / (q * q).sum(-1)
    m = torch.stack(
        (
            1 - two_s * (j * j + k * k), two_s * (i * j - k * r), two_s * (i * k + j * r),
            two_s * (i * j + k * r), 1 - two_s * (i * i + k * k), two_s * (j * k - i * r),
            two_s * (i * k - j * r), two_s * (j * k + i * r), 1 - two_s * (i * i + j * j),
        ),
        dim=-1,
    ).reshape(q.shape[:-1] + (3, 3))  # [..., 3, 3]
    return m.numpy() if was_np else m


def _sqrt_positive_part(x: torch.Tensor) -> torch.Tensor:
    """sqrt(max(x, 0)) with a zero (not NaN) gradient at x <= 0."""
    pos = x > 0
    return torch.where(pos, torch.sqrt(torch.where(pos, x, torch.ones_like(x))), torch.zeros_like(x))


def mat_to_quat(matrix: ArrayLike) -> ArrayLike:
    """Scalar-last quaternions from rotation matrices, standardised to ``q_w >= 0``.

    All four algebraic candidates (led by ``w``, ``x``, ``y`` or ``z``) are formed and the one whose
    leading component is largest (the best-conditioned division) is kept.

    Args:
        matrix: ``[..., 3, 3]`` rotation matrices; torch or numpy.

    Returns:
        ``[..., 4]`` quaternions ``(x, y, z, w)`` with ``w >= 0``, same kind, device and dtype.
    """
    m, was_np = _to_tensor(matrix, "matrix")
    _check_last_dims(m, "matrix", [(3, 3)], "[..., 3, 3]")
    m = _floating(m)
    lead = m.shape[:-2]
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = m.reshape(lead + (9,)).unbind(-1)

    # |2w|, |2x|, |2y|, |2z|
    q_abs = _sqrt_positive_part(
        torch.stack(
            (
                1.0 + m00 + m11 + m22,
                1.0 + m00 - m11 - m22,
                1.0 - m00 + m11 - m22,
                1.0 - m00 - m11 + m22,
            ),
            dim=-1,
        )
    )  # [..., 4]

    # Row n is 4*q_n*(w, x, y, z) for the candidate led by component n (w, x, y, z).
    cand = torch.stack(
        (
            torch.stack((q_abs[..., 0] ** 2, m21 - m12, m02 - m20, m10 - m01), dim=-1),
            torch.stack((m21 - m12, q_abs[..., 1] ** 2, m10 + m01, m02 + m20), dim=-1),
            torch.stack((m02 - m20, m10 + m01, q_abs[..., 2] ** 2, m12 + m21), dim=-1),
            torch.stack((m10 - m01, m20 + m02, m21 + m12, q_abs[..., 3] ** 2), dim=-1),
        ),
        dim=-2,
    )  # [..., 4, 4]
    # The floor only guards a division by ~0 in the rows that are not selected.
    cand = cand / (2.0 * q_abs[..., None].clamp_min(0.1))

    best = q_abs.argmax(dim=-1)  # [...]
    index = best[..., None, None].expand(lead + (1, 4))
    wxyz = cand.gather(-2, index).squeeze(-2)  # [..., 4] as (w, x, y, z)

    xyzw = torch.cat((wxyz[..., 1:], wxyz[..., :1]), dim=-1)  # [..., 4] as (x, y, z, w)
    xyzw = torch.where(xyzw[..., 3:4] < 0, -xyzw, xyzw)
    return xyzw.numpy() if was_np else xyzw


# ------------------------------------------------------------------------------------------------
# pose encoding
# ------------------------------------------------------------------------------------------------
def pose_encoding_to_extri_intri(
    pose_enc: ArrayLike,
    image_size_hw: Sequence[float],
    pose_encoding_type: str = "absT_quaR_FoV",
    build_intrinsics: bool = True,
) -> Tuple[ArrayLike, ArrayLike | None]:
    """Camera matrices from the 9-number pose encoding (SPEC 9.2).

    ``fy = (H/2) / tan(fov_h/2)``, ``fx = (W/2) / tan(fov_w/2)``, principal point ``(W/2, H/2)``.
    Unlike upstream (which always builds float32 intrinsics), the intrinsics follow ``pose_enc``'s
    dtype; for float32 input they are identical.

    Args:
        pose_enc: ``[..., 9]`` (usually ``[B, S, 9]``) ``[t(3), q_xyzw(4), fov_h, fov_w]``; torch or numpy.
        image_size_hw: ``(H, W)`` of the images the encoding refers to, in pixels.
        pose_encoding_type: only ``"absT_quaR_FoV"``.
        build_intrinsics: if False, the second return value is None.

    Returns:
        ``(extrinsics [..., 3, 4], intrinsics [..., 3, 3] or None)``, camera-from-world, same kind,
        device and dtype as ``pose_enc``.
    """
    _check_encoding_type(pose_encoding_type)
    enc, was_np = _to_tensor(pose_enc, "pose_enc")
    _check_last_dims(enc, "pose_enc", [(9,)], "[..., 9] (absT_quaR_FoV)")
    enc = _floating(enc)
    H, W = _image_size(image_size_hw) if build_intrinsics else (None, None)

    t = enc[..., :3]  # [..., 3]
    R = quat_to_mat(enc[..., 3:7])  # [..., 3, 3]
    extrinsics = torch.cat((R, t[..., None]), dim=-1)  # [..., 3, 4]

    intrinsics = None
    if build_intrinsics:
        fov_h, fov_w = enc[..., 7], enc[..., 8]
        fy = (H / 2.0) / torch.tan(fov_h / 2.0)
        fx = (W / 2.0) / torch.tan(fov_w / 2.0)
        zero = torch.zeros_like(fx)
        one = torch.ones_like(fx)
        intrinsics = torch.stack(
            (fx, zero, zero + W / 2.0, zero, fy, zero + H / 2.0, zero, zero, one), dim=-1
        ).reshape(enc.shape[:-1] + (3, 3))  # [..., 3, 3]

    if was_np:
        return extrinsics.numpy(), (None if intrinsics is None else intrinsics.numpy())
    return extrinsics, intrinsics


def extri_intri_to_pose_encoding(
    extrinsics: ArrayLike,
    intrinsics: ArrayLike,
    image_size_hw: Sequence[float],
    pose_encoding_type: str = "absT_quaR_FoV",
) -> ArrayLike:
    """The 9-number pose encoding from camera matrices (inverse of `pose_encoding_to_extri_intri`).

    The quaternion is standardised to ``q_w >= 0``; ``fov_h = 2 atan((H/2)/fy)``, ``fov_w = 2 atan((W/2)/fx)``.

    Args:
        extrinsics: ``[..., 3, 4]`` (or ``[..., 4, 4]``) camera-from-world; torch or numpy.
        intrinsics: ``[..., 3, 3]`` with the same leading dims.
        image_size_hw: ``(H, W)`` in pixels.
        pose_encoding_type: only ``"absT_quaR_FoV"``.

    Returns:
        ``[..., 9]`` pose encoding, same kind, device and dtype as ``extrinsics``.
    """
    _check_encoding_type(pose_encoding_type)
    (E, was_np), (K, _) = _cameras(extrinsics, intrinsics, "extrinsics", "intrinsics", "...")
    E = _floating(E)
    K = K.to(device=E.device, dtype=E.dtype)
    H, W = _image_size(image_size_hw)

    quat = mat_to_quat(E[..., :3, :3])  # [..., 4]
    t = E[..., :3, 3]  # [..., 3]
    fov_h = 2.0 * torch.atan((H / 2.0) / K[..., 1, 1])
    fov_w = 2.0 * torch.atan((W / 2.0) / K[..., 0, 0])
    enc = torch.cat((t, quat, fov_h[..., None], fov_w[..., None]), dim=-1)  # [..., 9]
    return enc.numpy() if was_np else enc


# ------------------------------------------------------------------------------------------------
# SE(3)
# ------------------------------------------------------------------------------------------------
def extrinsics_to_4x4(extrinsics: ArrayLike) -> ArrayLike:
    """Append the row ``[0, 0, 0, 1]`` (a ``[..., 4, 4]`` input is returned as a copy).

    Args:
        extrinsics: ``[..., 3, 4]`` or ``[..., 4, 4]``; torch or numpy.

    Returns:
        ``[..., 4, 4]``, same kind, device and dtype.
    """
    E, was_np = _to_tensor(extrinsics, "extrinsics")
    _check_last_dims(E, "extrinsics", [(3, 4), (4, 4)], "[..., 3, 4] or [..., 4, 4]")
    bottom = torch.zeros(E.shape[:-2] + (1, 4), dtype=E.dtype, device=E.device)
    bottom[..., 0, 3] = 1
    out = torch.cat((E[..., :3, :], bottom), dim=-2)  # [..., 4, 4]
    return out.numpy() if was_np else out


def _inverse_se3_parts(T: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """``(R^T [..., 3, 3], -R^T t [..., 3])`` of ``T [..., 3|4, 4]``, in T's dtype."""
    R_inv = T[..., :3, :3].transpose(-1, -2)  # [..., 3, 3]
    t_inv = -(R_inv @ T[..., :3, 3:4])[..., 0]  # [..., 3]
    return R_inv, t_inv


def closed_form_inverse_se3(se3: ArrayLike) -> ArrayLike:
    """Inverse of rigid transforms in closed form: ``[R | t]^-1 = [R^T | -R^T t]``.

    The bottom row of a 4x4 input is ignored (assumed ``[0, 0, 0, 1]``).

    Args:
        se3: ``[..., 3, 4]`` or ``[..., 4, 4]``; torch or numpy.

    Returns:
        ``[..., 4, 4]``. Torch input: same device and dtype. Numpy input: **float64**, as upstream
        (the result is written into ``np.eye(4)``), with the values computed in the input's precision.
    """
    T, was_np = _to_tensor(se3, "se3")
    _check_last_dims(T, "se3", [(3, 4), (4, 4)], "[..., 3, 4] or [..., 4, 4]")
    if was_np:
        T_np = np.asarray(se3)
        if not np.issubdtype(T_np.dtype, np.floating):
            T_np = T_np.astype(np.float32)
        R_inv = np.swapaxes(T_np[..., :3, :3], -1, -2)  # [..., 3, 3]
        out = np.zeros(T_np.shape[:-2] + (4, 4), dtype=np.float64)
        out[..., :3, :3] = R_inv
        out[..., :3, 3:4] = -np.matmul(R_inv, T_np[..., :3, 3:4])  # numpy matmul, as upstream
        out[..., 3, 3] = 1.0
        return out
    T = _floating(T)
    R_inv, t_inv = _inverse_se3_parts(T)
    top = torch.cat((R_inv, t_inv[..., None]), dim=-1)  # [..., 3, 4]
    return extrinsics_to_4x4(top)  # [..., 4, 4]


# ------------------------------------------------------------------------------------------------
# depth unprojection
# ------------------------------------------------------------------------------------------------
def _split_depth(depth: torch.Tensor, lead: torch.Size, name: str = "depth") -> torch.Tensor:
    """``depth [*lead, H, W]`` or ``[*lead, H, W, 1]`` -> ``[*lead, H, W]``."""
    n = len(lead)
    if depth.ndim == n + 3 and depth.shape[-1] == 1:
        depth = depth[..., 0]
    if depth.ndim != n + 2 or depth.shape[:n] != lead:
        raise ValueError(
            f"{name} must be [*lead, H, W] or [*lead, H, W, 1] with lead = {tuple(lead)} "
            f"(the camera matrices' leading dims); got {tuple(depth.shape)}"
        )
    return depth


def _cam_points(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """``depth [*L, H, W]``, ``K [*L, 3, 3]`` (same dtype/device) -> ``[*L, H, W, 3]``."""
    if bool(((K[..., 0, 1] != 0) | (K[..., 1, 0] != 0)).any()):
        raise ValueError("intrinsics must have zero skew (K[..., 0, 1] == K[..., 1, 0] == 0)")
    H, W = depth.shape[-2:]
    u = torch.arange(W, device=depth.device, dtype=depth.dtype)  # [W]
    v = torch.arange(H, device=depth.device, dtype=depth.dtype)[:, None]  # [H, 1]
    fx = K[..., 0, 0, None, None]  # [*L, 1, 1]
    fy = K[..., 1, 1, None, None]
    cx = K[..., 0, 2, None, None]
    cy = K[..., 1, 2, None, None]
    x = (u - cx) * depth / fx  # [*L, H, W]
    y = (v - cy) * depth / fy  # [*L, H, W]
    return torch.stack((x, y, depth), dim=-1)  # [*L, H, W, 3]


def depth_to_cam_points(depth: ArrayLike, intrinsics: ArrayLike) -> ArrayLike:
    """Camera-frame 3D points of every pixel of a depth map.

    Pixel ``(u, v)`` is the integer column/row index (no half-pixel offset):
    ``x = (u - cx) d / fx``, ``y = (v - cy) d / fy``, ``z = d``.

    Args:
        depth: ``[*L, H, W]`` or ``[*L, H, W, 1]``; torch or numpy.
        intrinsics: ``[*L, 3, 3]`` with zero skew.

    Returns:
        ``[*L, H, W, 3]``. Torch: device/dtype of ``depth`` (promoted with the intrinsics' dtype).
        Numpy: float32, computed in float64 and then cast, as upstream.
    """
    d, was_np = _to_tensor(depth, "depth")
    K, _ = _to_tensor(intrinsics, "intrinsics")
    _check_last_dims(K, "intrinsics", [(3, 3)], "[..., 3, 3]")
    d = _split_depth(d, K.shape[:-2])
    if was_np:
        return _cam_points(d.double(), K.double()).float().numpy()
    dtype = torch.promote_types(_floating(d).dtype, _floating(K).dtype)
    return _cam_points(d.to(dtype), K.to(device=d.device, dtype=dtype))


def unproject_depth_map_to_point_map(
    depth_map: ArrayLike, extrinsics_cam: ArrayLike, intrinsics_cam: ArrayLike
) -> ArrayLike:
    """World-frame point map from depth maps and cameras (SPEC 9.3), vectorised over frames.

    ``X_cam`` as in `depth_to_cam_points`, then ``X_world = R^T (X_cam - t)`` for the
    camera-from-world extrinsics ``[R | t]``.

    Numerics:
        - numpy input (any of the three): follows upstream exactly: camera points computed in
          float64 and cast to float32, ``R^T`` and ``-R^T t`` computed in the extrinsics' precision,
          the final transform in float64. The result is a **float64** numpy array, as upstream.
        - torch input: computed and returned in the promoted floating dtype of the inputs
          (float32 for float32 inputs) on ``depth_map``'s device; a torch tensor is returned.

    Args:
        depth_map: ``[S, H, W, 1]`` or ``[S, H, W]`` (any leading dims ``*L`` work: ``[*L, H, W(, 1)]``).
        extrinsics_cam: ``[*L, 3, 4]`` (or ``[*L, 4, 4]``) camera-from-world.
        intrinsics_cam: ``[*L, 3, 3]`` with zero skew.

    Returns:
        ``[*L, H, W, 3]`` world points.
    """
    d, d_np = _to_tensor(depth_map, "depth_map")
    (E, e_np), (K, k_np) = _cameras(extrinsics_cam, intrinsics_cam, "extrinsics_cam", "intrinsics_cam", "*L")
    d = _split_depth(d, E.shape[:-2], "depth_map")

    if d_np or e_np or k_np:
        # Upstream numpy numerics, reproduced bit for bit; torch inputs are moved to the CPU first.
        d, K = d.detach().cpu(), K.detach().cpu()
        cam = _cam_points(d.double(), K.double()).float().numpy()  # [*L, H, W, 3] float32
        E_np = E.detach().cpu().numpy()
        if not np.issubdtype(E_np.dtype, np.floating):
            E_np = E_np.astype(np.float32)
        R_inv = np.swapaxes(E_np[..., :3, :3], -1, -2)  # [*L, 3, 3]
        t_inv = -np.matmul(R_inv, E_np[..., :3, 3:4])  # [*L, 3, 1], in the extrinsics' precision
        R_inv = R_inv.astype(np.float64)
        t_inv = t_inv[..., 0].astype(np.float64)  # [*L, 3]
        H, W = cam.shape[-3:-1]
        flat = cam.reshape(cam.shape[:-3] + (H * W, 3))  # [*L, H*W, 3]
        world = np.matmul(flat, np.swapaxes(R_inv, -1, -2)) + t_inv[..., None, :]  # [*L, H*W, 3] float64
        return world.reshape(cam.shape)  # [*L, H, W, 3]

    dtype = torch.promote_types(
        torch.promote_types(_floating(d).dtype, _floating(E).dtype), _floating(K).dtype
    )
    d = d.to(dtype)
    E = E.to(device=d.device, dtype=dtype)
    K = K.to(device=d.device, dtype=dtype)
    cam = _cam_points(d, K)  # [*L, H, W, 3]
    R_inv, t_inv = _inverse_se3_parts(E)  # [*L, 3, 3], [*L, 3]
    # X_world = X_cam @ R_inv^T + t_inv, per frame.
    return torch.einsum("...hwj,...ij->...hwi", cam, R_inv) + t_inv[..., None, None, :]  # [*L, H, W, 3]

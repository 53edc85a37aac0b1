"""The geometry-aware (GA) map of LiteVGGT (section 3.4, "Geometry-aware Feature Map").

``ga_map = grad_weight * norm(gradient_map) + var_weight * norm(variance_map)``, one score per patch
token, vectorised over all B*S frames. Scores only rank tokens, so every map here is computed in at
least float32 (half-precision inputs give float32 maps) and follows the inputs' device.

Differences from the official code, on purpose (the full list, plans included, is in docs/performance.md,
"Official-compatible plans"; `litevggt.merge.official` reproduces the official map):
- Sobel borders use edge-replicate padding of the gradient (zero padding invents edges along the
  image border, so protection piled up there); see `gradient_map`.
- The variance projection is a fixed Gaussian matrix drawn from an explicit, seeded generator (the
  official one is orthogonal, drawn from the global RNG).
- The variance windows are replicate-padded and averaged over channels (official: border windows over
  the pixels inside, summed over channels); the images are in [0, 1] and the tokens are the first
  global block's input (official: ImageNet-normalised bf16 images, bf16 DINO tokens).
- The official final exponent (score ** 1.4) and bf16 cast are dropped: the exponent is monotone and
  does not change rankings; the cast creates ties.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .config import MergeConfig

# ITU-R BT.601 luma weights.
LUMA_WEIGHTS = (0.299, 0.587, 0.114)


def _work_dtype(dtype: torch.dtype) -> torch.dtype:
    """At least float32: maps rank tokens, and half precision creates ties."""
    if not dtype.is_floating_point:
        raise TypeError(f"expected a floating-point tensor; got dtype {dtype}")
    return torch.promote_types(dtype, torch.float32)


_SOBEL_FRAMES = 8  # frames per full-resolution Sobel pass (bounds its temporaries; results do not depend on it)


def gradient_map(images: torch.Tensor, patch_size: int) -> torch.Tensor:
    """Sobel gradient magnitude of the grayscale images, average-pooled to the patch grid.

    The Sobel operator is evaluated with shifted-slice differences (separable: [1, 2, 1] smoothing
    then a central difference), which is much faster than a 1-channel conv2d on CPU. It is taken
    on the interior pixels, and the one-pixel border then takes the gradient of its nearest interior
    pixel (edge-replicate padding of the gradient). So a constant image gives exactly 0 and any
    linear ramp a uniform map: zero padding would invent edges on the border, and replicating the
    image instead of the gradient would halve border gradients.

    Args:
        images: [B, S, 3, H, W] RGB in [0, 1]; H and W multiples of ``patch_size``, at least 3.
        patch_size: pixels per patch side.

    Returns:
        [B, S, H // patch_size, W // patch_size], dtype at least float32.
    """
    if images.dim() != 5 or images.shape[2] != 3:
        raise ValueError(f"images must be [B, S, 3, H, W]; got {tuple(images.shape)}")
    if not (isinstance(patch_size, int) and patch_size >= 1):
        raise ValueError(f"patch_size must be an int >= 1; got {patch_size!r}")
    B, S, _, H, W = images.shape
    if H % patch_size or W % patch_size or H < 3 or W < 3:
        raise ValueError(f"images must have H and W multiples of patch_size={patch_size} and >= 3; "
                         f"got {tuple(images.shape)}")
    Hp, Wp = H // patch_size, W // patch_size
    flat = images.reshape(B * S, 3, H, W)
    out = torch.empty(B * S, 1, Hp, Wp, dtype=_work_dtype(images.dtype), device=images.device)
    wr, wg, wb = LUMA_WEIGHTS
    for f0 in range(0, B * S, _SOBEL_FRAMES):  # frames are independent: full-resolution maps of a few at a time
        x = flat[f0:f0 + _SOBEL_FRAMES].to(out.dtype)  # [F, 3, H, W]
        gray = wr * x[:, 0] + wg * x[:, 1] + wb * x[:, 2]  # [F, H, W] (slices beat einsum on CPU)
        # Separable Sobel on the interior, [F, H-2, W-2] each.
        vs = gray[:, :-2] + 2 * gray[:, 1:-1] + gray[:, 2:]  # vertical smoothing, [F, H-2, W]
        gx = vs[:, :, 2:] - vs[:, :, :-2]  # [F, H-2, W-2]
        hs = gray[:, :, :-2] + 2 * gray[:, :, 1:-1] + gray[:, :, 2:]  # horizontal smoothing, [F, H, W-2]
        gy = hs[:, 2:] - hs[:, :-2]  # [F, H-2, W-2]
        mag = torch.hypot(gx, gy)  # [F, H-2, W-2]
        mag = F.pad(mag.unsqueeze(1), (1, 1, 1, 1), mode="replicate")  # [F, 1, H, W]
        out[f0:f0 + _SOBEL_FRAMES] = F.avg_pool2d(mag, patch_size)  # [F, 1, Hp, Wp], non-overlapping patch means
    return out.view(B, S, Hp, Wp)


def make_projection(channels: int, dim: int, seed: int, device: torch.device | str | None = None,
                    dtype: torch.dtype = torch.float32) -> torch.Tensor | None:
    """The fixed random projection applied to tokens before their variance.

    Drawn on the CPU from ``torch.Generator(device="cpu").manual_seed(seed)`` (so it is the same on
    every device and never touches the global RNG), then moved to ``device``/``dtype``.

    Args:
        channels: token channels C.
        dim: projected channels D; 0 means no projection (returns None).
        seed: generator seed.

    Returns:
        [C, D] with N(0, 1/D) entries, or None when ``dim == 0``.
    """
    if not (isinstance(channels, int) and channels >= 1):
        raise ValueError(f"channels must be an int >= 1; got {channels!r}")
    if not (isinstance(dim, int) and dim >= 0):
        raise ValueError(f"dim must be an int >= 0; got {dim!r}")
    if dim == 0:
        return None
    gen = torch.Generator(device="cpu").manual_seed(int(seed))
    proj = torch.randn(channels, dim, generator=gen, dtype=torch.float32) / dim ** 0.5  # [C, D]
    return proj.to(device=device, dtype=dtype)


def variance_map(patch_tokens: torch.Tensor, window: int, proj: torch.Tensor | None = None,
                 grid: tuple[int, int] | None = None) -> torch.Tensor:
    """Local token variance on the patch grid: mean over channels of E[x^2] - E[x]^2 in a window.

    The grid is replicate-padded by ``window // 2`` before a stride-1 average pool with no pool
    padding, so every window holds ``window**2`` real (replicated) values: no zero padding pulls
    border variances up or down. Tokens are centred per frame first (variance is shift-invariant;
    this avoids cancellation in E[x^2] - E[x]^2).

    Args:
        patch_tokens: [B, S, Hp*Wp, C] (then ``grid=(Hp, Wp)`` is required) or [B, S, Hp, Wp, C].
        window: odd window side.
        proj: optional [C, D] projection applied to the channels first (see `make_projection`).
        grid: (Hp, Wp) for flat patch tokens.

    Returns:
        [B, S, Hp, Wp], dtype at least float32.
    """
    if not (isinstance(window, int) and window >= 1 and window % 2 == 1):
        raise ValueError(f"window must be an odd int >= 1; got {window!r}")
    if patch_tokens.dim() == 5:
        B, S, Hp, Wp, C = patch_tokens.shape
        if grid is not None and tuple(grid) != (Hp, Wp):
            raise ValueError(f"grid {tuple(grid)} does not match patch_tokens {tuple(patch_tokens.shape)}")
    elif patch_tokens.dim() == 4:
        if grid is None:
            raise ValueError("grid=(Hp, Wp) is required for patch_tokens of shape [B, S, Hp*Wp, C]")
        B, S, HW, C = patch_tokens.shape
        Hp, Wp = int(grid[0]), int(grid[1])
        if Hp * Wp != HW:
            raise ValueError(f"grid {tuple(grid)} does not match patch_tokens {tuple(patch_tokens.shape)}")
    else:
        raise ValueError(f"patch_tokens must be [B, S, Hp*Wp, C] or [B, S, Hp, Wp, C]; "
                         f"got {tuple(patch_tokens.shape)}")
    dt = _work_dtype(patch_tokens.dtype)
    x = patch_tokens.reshape(B * S, Hp * Wp, C).to(dt)  # [B*S, Hp*Wp, C]
    if proj is not None:
        if proj.dim() != 2 or proj.shape[0] != C:
            raise ValueError(f"proj must be [C={C}, D]; got {tuple(proj.shape)}")
        x = x @ proj.to(device=x.device, dtype=dt)  # [B*S, Hp*Wp, D]
    D = x.shape[-1]
    x = x - x.mean(dim=1, keepdim=True)  # centred per frame, [B*S, Hp*Wp, D]
    x = x.transpose(1, 2).reshape(B * S, D, Hp, Wp)  # [B*S, D, Hp, Wp]
    r = window // 2
    if r > 0:
        x = F.pad(x, (r, r, r, r), mode="replicate")  # [B*S, D, Hp+2r, Wp+2r]
    mean = F.avg_pool2d(x, window, stride=1)  # [B*S, D, Hp, Wp]
    mean_sq = F.avg_pool2d(x * x, window, stride=1)  # [B*S, D, Hp, Wp]
    var = (mean_sq - mean * mean).clamp_min(0).mean(dim=1)  # [B*S, Hp, Wp]
    return var.view(B, S, Hp, Wp)


def normalize_per_frame(m: torch.Tensor) -> torch.Tensor:
    """Min-max normalise each frame's map to [0, 1]; a constant frame gives 0 (never NaN).

    Args:
        m: [..., Hp, Wp].

    Returns:
        [..., Hp, Wp], same dtype.
    """
    if m.dim() < 2:
        raise ValueError(f"m must be [..., Hp, Wp]; got {tuple(m.shape)}")
    flat = m.flatten(-2)  # [..., Hp*Wp]
    lo = flat.amin(dim=-1, keepdim=True)
    rng = flat.amax(dim=-1, keepdim=True) - lo
    tiny = torch.finfo(m.dtype).tiny
    out = torch.where(rng > 0, (flat - lo) / rng.clamp_min(tiny), torch.zeros_like(flat))
    return out.view(m.shape)


def ga_map(images: torch.Tensor | None, patch_tokens: torch.Tensor | None, cfg: MergeConfig,
           proj: torch.Tensor | torch.Generator | None = None, *, patch_size: int | None = None
           ) -> torch.Tensor:
    """The GA map ``grad_weight * norm(grad) + var_weight * norm(var)``, per patch token.

    A term with weight 0 is skipped (its input may then be None).

    Args:
        images: [B, S, 3, H, W] in [0, 1] (needed when ``cfg.grad_weight > 0``).
        patch_tokens: [B, S, Hp, Wp, C], or [B, S, Hp*Wp, C] with ``patch_size`` and images given
            (needed when ``cfg.var_weight > 0``). Patch tokens only: no special tokens.
        cfg: merge configuration (weights, window, projection size and seed).
        proj: the variance projection: a [C, D] tensor, a ``torch.Generator`` (CPU) to draw one, or
            None to build ``make_projection(C, cfg.var_proj_dim, cfg.seed, ...)``. Ignored when
            ``cfg.var_proj_dim == 0`` unless a tensor is passed.
        patch_size: pixels per patch side; required with flat patch tokens or without tokens.

    Returns:
        [B, S, Hp, Wp] in [0, grad_weight + var_weight], dtype at least float32.
    """
    use_grad, use_var = cfg.grad_weight > 0, cfg.var_weight > 0
    grid: tuple[int, int] | None = None
    if patch_tokens is not None and patch_tokens.dim() == 5:
        grid = (patch_tokens.shape[2], patch_tokens.shape[3])
    if images is not None:
        if images.dim() != 5:
            raise ValueError(f"images must be [B, S, 3, H, W]; got {tuple(images.shape)}")
        H, W = images.shape[-2:]
        if patch_size is None:
            if grid is None or H % grid[0] or W % grid[1] or H // grid[0] != W // grid[1]:
                raise ValueError("patch_size is required unless patch_tokens are [B, S, Hp, Wp, C] "
                                 f"matching images {tuple(images.shape)}")
            patch_size = H // grid[0]
        img_grid = (H // patch_size, W // patch_size)
        if grid is not None and grid != img_grid:
            raise ValueError(f"patch grid {grid} of patch_tokens does not match images "
                             f"{tuple(images.shape)} with patch_size={patch_size}")
        grid = img_grid
    if use_grad and images is None:
        raise ValueError(f"images are required when cfg.grad_weight > 0; got grad_weight={cfg.grad_weight}")
    if use_var and patch_tokens is None:
        raise ValueError(f"patch_tokens are required when cfg.var_weight > 0; got var_weight={cfg.var_weight}")
    out: torch.Tensor | None = None
    if use_grad:
        assert images is not None and patch_size is not None
        out = cfg.grad_weight * normalize_per_frame(gradient_map(images, patch_size))
    if use_var:
        assert patch_tokens is not None
        C = patch_tokens.shape[-1]
        dt = _work_dtype(patch_tokens.dtype)
        if isinstance(proj, torch.Tensor):
            p: torch.Tensor | None = proj
        elif cfg.var_proj_dim == 0:
            p = None
        elif isinstance(proj, torch.Generator):
            p = (torch.randn(C, cfg.var_proj_dim, generator=proj, device=proj.device, dtype=torch.float32)
                 / cfg.var_proj_dim ** 0.5).to(device=patch_tokens.device, dtype=dt)  # [C, D]
        elif proj is None:
            p = make_projection(C, cfg.var_proj_dim, cfg.seed, patch_tokens.device, dt)
        else:
            raise TypeError(f"proj must be a Tensor, a torch.Generator or None; got {type(proj).__name__}")
        v = cfg.var_weight * normalize_per_frame(variance_map(patch_tokens, cfg.var_window, p, grid=grid))
        if out is not None and v.shape != out.shape:
            raise ValueError(f"gradient map {tuple(out.shape)} and variance map {tuple(v.shape)} differ in "
                             "shape: images and patch_tokens disagree")
        out = v if out is None else out + v.to(out.dtype)
    assert out is not None  # cfg guarantees one positive weight
    return out

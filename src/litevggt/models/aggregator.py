"""The alternating-attention aggregator: DINOv2 patch tokens, camera/register tokens, and
`depth` pairs of frame-wise and global attention blocks."""

from __future__ import annotations

from typing import Any, Callable

import torch
from torch import Tensor, nn

from ..config import VGGTConfig
from ..layers import Block, ConvPatchEmbed, RotaryEmbedding2D, patch_positions
from .dinov2 import DinoVisionTransformer

_RESNET_MEAN = (0.485, 0.456, 0.406)
_RESNET_STD = (0.229, 0.224, 0.225)


def expand_special(token: Tensor, B: int, S: int) -> Tensor:
    """[1, 2, X, C] -> [B*S, X, C]: index 0 for frame 0 of each scene, index 1 for the others."""
    first = token[:, :1].expand(B, 1, *token.shape[2:])
    others = token[:, 1:].expand(B, S - 1, *token.shape[2:])
    return torch.cat([first, others], dim=1).flatten(0, 1)  # [B*S, X, C]


def block_schedule(cfg: VGGTConfig):
    """The blocks of a forward in order: ``(kind, layer)`` with kind ``"frame"`` or ``"global"``; layer ``l``
    is frame block ``l`` and global block ``l`` (``cfg.aa_order`` within groups of ``cfg.aa_block_size``)."""
    for group in range(cfg.depth // cfg.aa_block_size):
        for kind in cfg.aa_order:
            for i in range(cfg.aa_block_size):
                yield kind, group * cfg.aa_block_size + i


def kept_layers(cfg: VGGTConfig, keep_all_layers: bool | None = None) -> set[int]:
    """Layers whose outputs (frame | global) a forward returns: ``cfg.kept_layers``, or all of them with
    ``keep_all_layers`` (None: ``cfg.keep_all_layers``)."""
    keep_all = cfg.keep_all_layers if keep_all_layers is None else keep_all_layers
    return set(range(cfg.depth)) if keep_all else set(cfg.kept_layers)


class DenseRunner:
    """How the blocks of one forward run by default: each block over all tokens at once, as upstream
    does (with ``gradient_checkpointing`` in training, recomputed in backward).

    `Aggregator.forward` runs one schedule of frame and global steps through a runner; other
    runners (low-memory chunks, merged global attention, frames over several processes:
    `litevggt.engine.Runner`) are handed in by the layers above and have the same methods:
    ``embed(images) -> x [B, S, P, C]``, ``frame(block, x)``, ``prepare(block, x, layer)`` (what the
    global step of ``layer`` needs beyond its block and input, e.g. a merge plan; None here) and
    ``global_(block, x, prepared)`` (each step returns the new ``x``), ``keep(layer, half, x)`` and
    ``result() -> outputs``. The loop hands each step its block; the layer index goes only to
    ``prepare``, which runs outside compiled graphs, so ``torch.compile`` makes one graph per block kind,
    not one per layer, whether or not it specialises integers.
    """

    def __init__(self, agg: "Aggregator", images: Tensor, kept: set[int]) -> None:
        self.agg = agg
        self.kept = kept
        self.outputs: list[Tensor | None] = [None] * agg.cfg.depth
        self._halves: dict[int, list[Tensor | None]] = {}  # layer -> its frame and global outputs, until both exist
        self.pos: Tensor | None = None  # [B*S, P, 2] positions of the frame blocks
        self.pos_global: Tensor | None = None  # [B, S*P, 2] positions of the global blocks

    def embed(self, images: Tensor) -> Tensor:
        B, S = images.shape[:2]
        tokens, self.pos, _ = self.agg.embed(images)  # [B*S, P, C]
        self.pos_global = None if self.pos is None else self.pos.reshape(B, -1, 2)
        return tokens.view(B, S, *tokens.shape[1:])

    def run(self, fn: Callable[..., Tensor], x: Tensor, pos: Tensor | None, **kwargs: Any) -> Tensor:
        """``fn(x, pos, **kwargs)``; with ``gradient_checkpointing`` in training, recomputed in backward
        (non-reentrant)."""
        agg = self.agg
        if agg.gradient_checkpointing and agg.training and torch.is_grad_enabled():
            from torch.utils.checkpoint import checkpoint

            return checkpoint(fn, x, pos, use_reentrant=False, **kwargs)
        return fn(x, pos, **kwargs)

    def frame(self, block: nn.Module, x: Tensor) -> Tensor:
        B, S, P, C = x.shape
        return self.run(block, x.reshape(B * S, P, C), self.pos).view(B, S, P, C)

    def prepare(self, block: nn.Module, x: Tensor, layer: int) -> Any:
        return None

    def global_(self, block: nn.Module, x: Tensor, prepared: Any = None) -> Tensor:
        B, S, P, C = x.shape
        return self.run(block, x.reshape(B, S * P, C), self.pos_global).view(B, S, P, C)

    def keep(self, layer: int, half: int, x: Tensor) -> None:
        """The frame (0) or global (1) output of ``layer``: a kept layer's output is both, concatenated."""
        halves = self._halves.setdefault(layer, [None, None])
        halves[half] = x
        f, g = halves
        if f is not None and g is not None:
            del self._halves[layer]
            if layer in self.kept:
                self.outputs[layer] = torch.cat([f, g], dim=-1)

    def result(self) -> list[Tensor | None]:
        return self.outputs


class Aggregator(nn.Module):
    """VGGT's trunk.

    forward(images [B, S, 3, H, W] in [0, 1]) -> (outputs, patch_start_idx), where outputs is a
    list of `depth` entries [B, S, P, 2C] (frame-block output | global-block output); entries
    not in ``cfg.kept_layers`` are None unless ``keep_all_layers`` (upstream behaviour).

    ``gradient_checkpointing = True`` recomputes every frame and global block in backward (training
    only; ``torch.utils.checkpoint`` with ``use_reentrant=False``), merged blocks with the very plan
    of their forward.
    """

    def __init__(self, cfg: VGGTConfig) -> None:
        super().__init__()
        self.cfg = cfg
        C = cfg.embed_dim
        self.patch_size = cfg.patch_size
        self.patch_start_idx = cfg.patch_start_idx
        self.patch_embed: nn.Module
        if cfg.patch_embed == "conv":  # upstream's patch_embed="conv": keys patch_embed.proj.*
            self.patch_embed = ConvPatchEmbed(cfg.patch_size, C)
        else:  # DINOv2 register ViT (VGGT-1B)
            self.patch_embed = DinoVisionTransformer(cfg.dino, cfg.patch_size)
        self.rope = RotaryEmbedding2D(cfg.rope_freq) if cfg.rope_freq > 0 else None

        def make_block() -> Block:
            return Block(C, cfg.num_heads, cfg.mlp_ratio, init_values=cfg.init_values, qk_norm=cfg.qk_norm, rope=self.rope)

        self.frame_blocks = nn.ModuleList(make_block() for _ in range(cfg.depth))
        self.global_blocks = nn.ModuleList(make_block() for _ in range(cfg.depth))
        self.camera_token = nn.Parameter(torch.zeros(1, 2, 1, C))
        self.register_token = nn.Parameter(torch.zeros(1, 2, cfg.num_register_tokens, C))
        self.gradient_checkpointing = False  # recompute each block in backward (training memory)
        self.low_memory: Any = None  # the low-memory configuration (litevggt.lowmem.LowMemoryConfig), or None
        self.attention: Any = None  # a training-free global-attention method handed in from above, or None
        self.runner: Callable[..., Any] | None = None  # the default runner factory handed in from above
        # (VGGT.enable_low_memory sets litevggt.engine.Runner with that configuration); None: DenseRunner
        self.register_buffer("_resnet_mean", torch.tensor(_RESNET_MEAN).view(1, 1, 3, 1, 1), persistent=False)
        self.register_buffer("_resnet_std", torch.tensor(_RESNET_STD).view(1, 1, 3, 1, 1), persistent=False)

    # ------------------------------------------------------------------ pieces reused by LiteAggregator
    def normalize(self, images: Tensor) -> Tensor:
        """ImageNet normalisation of [..., 3, H, W] images in [0, 1], in the images' precision (at least
        the model's), then cast to the patch embedding's dtype: a 16-bit model given float32 images
        normalises in float32 first, as upstream does under autocast."""
        dtype = self._resnet_mean.dtype
        if images.dtype != dtype and images.dtype in (torch.float32, torch.float64):
            mean = torch.tensor(_RESNET_MEAN, dtype=images.dtype, device=images.device).view(1, 1, 3, 1, 1)
            std = torch.tensor(_RESNET_STD, dtype=images.dtype, device=images.device).view(1, 1, 3, 1, 1)
            return ((images - mean) / std).to(dtype)
        return (images - self._resnet_mean) / self._resnet_std

    def embed(self, images: Tensor) -> tuple[Tensor, Tensor | None, tuple[int, int]]:
        """Normalise, patch-embed and prepend special tokens.

        Returns tokens [B*S, P, C], positions int64 [B*S, P, 2] (None without RoPE) and the grid (h, w).
        """
        B, S, _, H, W = images.shape
        x = self.normalize(images)
        patch = self.patch_embed(x.reshape(B * S, 3, H, W))  # [B*S, h*w, C] (DINOv2 or conv; same contract)
        h, w = H // self.patch_size, W // self.patch_size
        camera = expand_special(self.camera_token, B, S).to(patch.dtype)
        register = expand_special(self.register_token, B, S).to(patch.dtype)
        tokens = torch.cat([camera, register, patch], dim=1)  # [B*S, P, C]
        pos = None
        if self.rope is not None:
            pos = patch_positions(B * S, (h, w), self.patch_start_idx, images.device)
        return tokens, pos, (h, w)

    def embed_frames(self, images: Tensor, first: int = 0) -> Tensor:
        """Tokens [B, Sc, P, C] of frames ``first .. first+Sc-1`` of every scene (images [B, Sc, 3, H, W]);
        frame 0 gets the first-frame camera/register tokens. The same values as `embed`, per chunk."""
        B, Sc, _, H, W = images.shape
        x = self.normalize(images)
        patch = self.patch_embed(x.reshape(B * Sc, 3, H, W))  # [B*Sc, h*w, C]
        which = torch.ones(Sc, dtype=torch.long, device=patch.device)
        if first == 0:
            which[0] = 0
        special = torch.cat([self.camera_token[0, which], self.register_token[0, which]], dim=1)  # [Sc, T, C]
        special = special.to(patch.dtype).unsqueeze(0).expand(B, -1, -1, -1).reshape(B * Sc, -1, patch.shape[-1])
        return torch.cat([special, patch], dim=1).view(B, Sc, -1, patch.shape[-1])  # [B, Sc, P, C]

    def forward(
        self, images: Tensor, keep_all_layers: bool | None = None, runner: Callable[..., Any] | None = None
    ) -> tuple[list[Tensor | None], int]:
        """Args:
        images: [B, S, 3, H, W] in [0, 1], H and W multiples of the patch size.
        keep_all_layers: override ``cfg.keep_all_layers`` for this call.
        runner: how the blocks run, ``runner(agg, images, kept) -> runner`` (see `DenseRunner`);
            None: ``self.runner`` when one was handed in, else `DenseRunner`.
        """
        cfg = self.cfg
        kept = kept_layers(cfg, keep_all_layers)
        runner = runner or self.runner or DenseRunner
        steps = runner(self, images, kept)
        x = steps.embed(images)  # [B, S, P, C]
        for kind, layer in block_schedule(cfg):
            if kind == "frame":
                x = steps.frame(self.frame_blocks[layer], x)
            else:
                block = self.global_blocks[layer]
                x = steps.global_(block, x, steps.prepare(block, x, layer))
            steps.keep(layer, int(kind == "global"), x)
        return steps.result(), self.patch_start_idx

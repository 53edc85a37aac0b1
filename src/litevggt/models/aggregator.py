"""The alternating-attention aggregator: DINOv2 patch tokens, camera/register tokens, and
`depth` pairs of frame-wise and global attention blocks."""

from __future__ import annotations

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
            return Block(C, cfg.num_heads, cfg.mlp_ratio, init_values=cfg.init_values, qk_norm=cfg.qk_norm,
                         rope=self.rope)

        self.frame_blocks = nn.ModuleList(make_block() for _ in range(cfg.depth))
        self.global_blocks = nn.ModuleList(make_block() for _ in range(cfg.depth))
        self.camera_token = nn.Parameter(torch.zeros(1, 2, 1, C))
        self.register_token = nn.Parameter(torch.zeros(1, 2, cfg.num_register_tokens, C))
        self.gradient_checkpointing = False  # recompute each block in backward (training memory)
        self.low_memory = None  # a strategy with run_aggregator(agg, images, keep_all_layers): litevggt.lowmem's
        # LowMemoryConfig (VGGT.enable_low_memory); None: the loop below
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
        frame 0 gets the first-frame camera/register tokens. The same values as :meth:`embed`, per chunk."""
        B, Sc, _, H, W = images.shape
        x = self.normalize(images)
        patch = self.patch_embed(x.reshape(B * Sc, 3, H, W))  # [B*Sc, h*w, C]
        which = torch.ones(Sc, dtype=torch.long, device=patch.device)
        if first == 0:
            which[0] = 0
        special = torch.cat([self.camera_token[0, which], self.register_token[0, which]], dim=1)  # [Sc, T, C]
        special = special.to(patch.dtype).unsqueeze(0).expand(B, -1, -1, -1).reshape(B * Sc, -1, patch.shape[-1])
        return torch.cat([special, patch], dim=1).view(B, Sc, -1, patch.shape[-1])  # [B, Sc, P, C]

    def _run(self, block: nn.Module, x: Tensor, pos: Tensor | None) -> Tensor:
        """One block; with ``gradient_checkpointing`` in training, recomputed in backward (non-reentrant)."""
        if self.gradient_checkpointing and self.training and torch.is_grad_enabled():
            from torch.utils.checkpoint import checkpoint

            return checkpoint(block, x, pos, use_reentrant=False)
        return block(x, pos)

    def forward(self, images: Tensor, keep_all_layers: bool | None = None) -> tuple[list[Tensor | None], int]:
        """Args:
            images: [B, S, 3, H, W] in [0, 1], H and W multiples of the patch size.
            keep_all_layers: override ``cfg.keep_all_layers`` for this call.
        """
        if self.low_memory is not None:  # a forward strategy handed in by VGGT.enable_low_memory
            return self.low_memory.run_aggregator(self, images, keep_all_layers)
        cfg = self.cfg
        B, S, _, H, W = images.shape
        tokens, pos, _ = self.embed(images)
        P, C = tokens.shape[1], tokens.shape[2]
        kept = kept_layers(cfg, keep_all_layers)
        pos_global = None if pos is None else pos.reshape(B, S * P, 2)
        outputs: list[Tensor | None] = [None] * cfg.depth
        halves: dict[int, list[Tensor]] = {}  # layer -> its frame and global outputs, until both exist
        for kind, layer in block_schedule(cfg):
            if kind == "frame":
                tokens = self._run(self.frame_blocks[layer], tokens.reshape(B * S, P, C), pos)  # [B*S, P, C]
            else:
                tokens = self._run(self.global_blocks[layer], tokens.reshape(B, S * P, C), pos_global)  # [B, S*P, C]
            halves.setdefault(layer, [None, None])[kind == "global"] = tokens
            f, g = halves[layer]
            if f is not None and g is not None:
                del halves[layer]
                if layer in kept:
                    outputs[layer] = torch.cat([f.reshape(B, S, P, C), g.reshape(B, S, P, C)], dim=-1)
        return outputs, self.patch_start_idx

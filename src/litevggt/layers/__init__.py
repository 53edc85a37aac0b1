"""Building blocks shared by the aggregator, the DINOv2 encoder and the camera head."""

from .attention import Attention, Block, LayerScale, Mlp
from .patch_embed import ConvPatchEmbed
from .rope import RotaryEmbedding2D, patch_positions

__all__ = ["Attention", "Block", "ConvPatchEmbed", "LayerScale", "Mlp", "RotaryEmbedding2D", "patch_positions"]

"""Building blocks shared by the aggregator, the DINOv2 encoder and the camera head."""

from .attention import Attention, Block, LayerScale, Mlp
from .rope import RotaryEmbedding2D, patch_positions

__all__ = ["Attention", "Block", "LayerScale", "Mlp", "RotaryEmbedding2D", "patch_positions"]

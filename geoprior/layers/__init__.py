"""Paper-agnostic building blocks, one concept per module."""
from .attention import Attention
from .axis_attention import AttentionAxis, AxisAttentionBlock, from_sequences, to_sequences
from .block import Block
from .mlp import LayerScale, Mlp
from .patch_embed import ConvPatchEmbed
from .rope import RotaryPositionEmbedding2D, patch_positions
from .set_attention import PMA, SAB, AggregationBlock, CommunicationBlock, MultiHeadAttentionBlock
from .uv import uv_sincos_embedding, view_plane_uv

__all__ = [
    "Attention", "AttentionAxis", "AxisAttentionBlock", "Block", "ConvPatchEmbed", "LayerScale", "Mlp",
    "RotaryPositionEmbedding2D",
    "patch_positions", "to_sequences", "from_sequences", "MultiHeadAttentionBlock", "SAB", "PMA",
    "CommunicationBlock", "AggregationBlock", "view_plane_uv", "uv_sincos_embedding",
]

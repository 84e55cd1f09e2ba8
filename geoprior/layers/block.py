"""Pre-norm transformer block (VGGT / DINOv2 layout and key names)."""
from __future__ import annotations

from torch import Tensor, nn

from .attention import Attention
from .mlp import LayerScale, Mlp
from .rope import RotaryPositionEmbedding2D

__all__ = ["Block"]


class Block(nn.Module):
    """x <- x + ls1(attn(norm1(x), pos)); x <- x + ls2(mlp(norm2(x))).

    Keys: norm1, attn.{qkv, q_norm, k_norm, proj}, ls1.gamma, norm2, mlp.{fc1, fc2}, ls2.gamma.
    DINOv2 blocks use ``norm_eps=1e-6`` and no qk-norm/RoPE; VGGT aggregator blocks use 1e-5, qk-norm, RoPE.

    Shapes: x [B, N, C], pos [B, N, 2] or None -> [B, N, C].
    """

    def __init__(
        self,
        dim: int,
        num_heads: int,
        *,
        mlp_ratio: float = 4.0,
        qkv_bias: bool = True,
        proj_bias: bool = True,
        ffn_bias: bool = True,
        init_values: float = 0.01,
        qk_norm: bool = False,
        norm_eps: float = 1e-5,
        rope: RotaryPositionEmbedding2D | None = None,
        device=None,
        dtype=None,
    ) -> None:
        super().__init__()
        factory = {"device": device, "dtype": dtype}
        self.norm1 = nn.LayerNorm(dim, eps=norm_eps, **factory)
        self.attn = Attention(
            dim, num_heads, qkv_bias=qkv_bias, proj_bias=proj_bias, qk_norm=qk_norm, rope=rope, **factory
        )
        self.ls1 = LayerScale(dim, init_values=init_values, **factory)
        self.norm2 = nn.LayerNorm(dim, eps=norm_eps, **factory)
        self.mlp = Mlp(dim, hidden_features=int(dim * mlp_ratio), bias=ffn_bias, **factory)
        self.ls2 = LayerScale(dim, init_values=init_values, **factory)

    def forward(self, x: Tensor, pos: Tensor | None = None) -> Tensor:
        x = x + self.ls1(self.attn(self.norm1(x), pos))
        return x + self.ls2(self.mlp(self.norm2(x)))

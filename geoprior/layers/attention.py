"""Multi-head self-attention of ViT/VGGT blocks, on ``scaled_dot_product_attention``."""
from __future__ import annotations

import torch.nn.functional as F
from einops import rearrange
from torch import Tensor, nn

from .rope import RotaryPositionEmbedding2D

__all__ = ["Attention"]


class Attention(nn.Module):
    """Fused-qkv attention with optional per-head q/k LayerNorm and 2-D RoPE.

    The qkv output is laid out [q | k | v], each head-major. q/k norms run over the head dimension
    (weights shared by the heads); RoPE is applied after them; v is never rotated.

    Shapes: x [B, N, C], pos [B, N, 2] or None -> [B, N, C].
    """

    def __init__(
        self,
        dim: int,
        num_heads: int,
        *,
        qkv_bias: bool = True,
        proj_bias: bool = True,
        qk_norm: bool = False,
        norm_eps: float = 1e-5,
        rope: RotaryPositionEmbedding2D | None = None,
        device=None,
        dtype=None,
    ) -> None:
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"dim {dim} is not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        factory = {"device": device, "dtype": dtype}
        self.qkv = nn.Linear(dim, 3 * dim, bias=qkv_bias, **factory)
        norm = (lambda: nn.LayerNorm(self.head_dim, eps=norm_eps, **factory)) if qk_norm else nn.Identity
        self.q_norm = norm()
        self.k_norm = norm()
        self.proj = nn.Linear(dim, dim, bias=proj_bias, **factory)
        self.rope = rope

    def forward(self, x: Tensor, pos: Tensor | None = None) -> Tensor:
        qkv = rearrange(self.qkv(x), "b n (three h d) -> three b h n d", three=3, h=self.num_heads)
        q, k, v = qkv.unbind(0)
        q, k = self.q_norm(q), self.k_norm(k)
        if self.rope is not None and pos is not None:
            q, k = self.rope(q, pos), self.rope(k, pos)
        out = F.scaled_dot_product_attention(q, k, v)
        return self.proj(rearrange(out, "b h n d -> b n (h d)"))

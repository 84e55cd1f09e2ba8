"""Set-transformer blocks of the SDM-UniPS pixel decoder (MAB, SAB, PMA and their stacks).

Official quirks kept because the weights depend on them:
* only the query input is LayerNorm'ed (``ln0``); keys and values read the raw input;
* the attention residual adds the *projected* query: O = W_q LN0(x) + Attn;
* "full-width" attention (the decoder's GLC stages) scales scores by 1/sqrt(dim_out), not
  1/sqrt(head_dim); "head-width" attention (the cross-pixel regressors) uses 1/sqrt(head_dim).
"""
from __future__ import annotations

import math
from typing import Literal

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import Tensor, nn

__all__ = ["MultiHeadAttentionBlock", "SAB", "PMA", "CommunicationBlock", "AggregationBlock", "AttentionScale"]

AttentionScale = Literal["full_width", "head_width"]


class MultiHeadAttentionBlock(nn.Module):
    """MAB(x, y): multi-head attention of queries x over keys/values y, then a bias-free FFN.

    Keys: fc_q, fc_k, fc_v, [ln0, ln1,] fc_o1, fc_o2 (all linears bias-free).
    Shapes: x [B, Nq, dim_in], y [B, Nk, dim_in] -> [B, Nq, dim_out].
    """

    def __init__(
        self,
        dim_in: int,
        dim_out: int,
        num_heads: int = 8,
        *,
        ln: bool = True,
        dim_feedforward: int = 512,
        dropout: float = 0.1,
        scale: AttentionScale = "full_width",
        device=None,
        dtype=None,
    ) -> None:
        super().__init__()
        if dim_out % num_heads:
            raise ValueError(f"dim_out {dim_out} is not divisible by num_heads {num_heads}")
        factory = {"device": device, "dtype": dtype}
        self.num_heads = num_heads
        self.dim_out = dim_out
        self.scale_mode = scale
        head_dim = dim_out // num_heads
        self.scale = 1.0 / math.sqrt(dim_out if scale == "full_width" else head_dim)
        self.dropout = dropout
        self.fc_q = nn.Linear(dim_in, dim_out, bias=False, **factory)
        self.fc_k = nn.Linear(dim_in, dim_out, bias=False, **factory)
        self.fc_v = nn.Linear(dim_in, dim_out, bias=False, **factory)
        self.ln0 = nn.LayerNorm(dim_in, **factory) if ln else nn.Identity()
        self.ln1 = nn.LayerNorm(dim_out, **factory) if ln else nn.Identity()
        self.fc_o1 = nn.Linear(dim_out, dim_feedforward, bias=False, **factory)
        self.fc_o2 = nn.Linear(dim_feedforward, dim_out, bias=False, **factory)
        self.drop1 = nn.Dropout(dropout)
        self.drop2 = nn.Dropout(dropout)

    def _heads(self, t: Tensor) -> Tensor:
        return rearrange(t, "... n (h d) -> ... h n d", h=self.num_heads)

    def forward(self, x: Tensor, y: Tensor) -> Tensor:
        q = self._heads(self.fc_q(self.ln0(x)))
        k, v = self._heads(self.fc_k(y)), self._heads(self.fc_v(y))
        p = self.dropout if self.training else 0.0
        o = q + F.scaled_dot_product_attention(q, k, v, dropout_p=p, scale=self.scale)
        o = rearrange(o, "... h n d -> ... n (h d)")
        return o + self.drop2(self.fc_o2(self.drop1(F.gelu(self.fc_o1(self.ln1(o))))))

    def extra_repr(self) -> str:
        return f"heads={self.num_heads}, scale={self.scale_mode}"


class SAB(nn.Module):
    """Set attention block: MAB(X, X). Shapes: [B, N, dim_in] -> [B, N, dim_out]."""

    def __init__(self, dim_in: int, dim_out: int, num_heads: int = 8, **mab_kwargs) -> None:
        super().__init__()
        self.mab = MultiHeadAttentionBlock(dim_in, dim_out, num_heads, **mab_kwargs)

    def forward(self, x: Tensor) -> Tensor:
        return self.mab(x, x)


class PMA(nn.Module):
    """Pooling by multi-head attention with learned seeds ``S`` [1, num_seeds, dim] (no LayerNorms).

    Shapes: [B, N, dim] -> [B, num_seeds, dim].
    """

    def __init__(self, dim: int, num_heads: int = 8, num_seeds: int = 1, *, dim_feedforward: int = 512,
                 dropout: float = 0.1, scale: AttentionScale = "full_width", device=None, dtype=None) -> None:
        super().__init__()
        self.S = nn.Parameter(torch.empty(1, num_seeds, dim, device=device, dtype=dtype))
        self.mab = MultiHeadAttentionBlock(dim, dim, num_heads, ln=False, dim_feedforward=dim_feedforward,
                                           dropout=dropout, scale=scale, device=device, dtype=dtype)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        nn.init.xavier_uniform_(self.S)

    def forward(self, x: Tensor) -> Tensor:
        return self.mab(self.S.expand(x.shape[0], -1, -1), x)


def _sab_stack(dim_in: int, dim_hidden: int, num_sab: int, **sab_kwargs) -> nn.Sequential:
    """SAB(dim_in -> dim_hidden) followed by ``num_sab`` SAB(dim_hidden -> dim_hidden)."""
    dims = [dim_in] + [dim_hidden] * (num_sab + 1)
    return nn.Sequential(*(SAB(a, b, **sab_kwargs) for a, b in zip(dims[:-1], dims[1:])))


class CommunicationBlock(nn.Module):
    """``enc``: 1 + num_enc_sab SABs. Shapes: [B, N, dim_in] -> [B, N, dim_hidden]."""

    def __init__(self, dim_in: int, dim_hidden: int, *, num_enc_sab: int = 1, num_heads: int = 8,
                 ln: bool = True, dim_feedforward: int = 1024, scale: AttentionScale = "full_width",
                 dropout: float = 0.1, device=None, dtype=None) -> None:
        super().__init__()
        self.enc = _sab_stack(dim_in, dim_hidden, num_enc_sab, num_heads=num_heads, ln=ln,
                              dim_feedforward=dim_feedforward, scale=scale, dropout=dropout,
                              device=device, dtype=dtype)

    def forward(self, x: Tensor) -> Tensor:
        return self.enc(x)


class AggregationBlock(nn.Module):
    """``enc`` (1 + num_enc_sab SABs) then ``dec`` (PMA, FFN 512).

    Shapes: [B, N, dim_in] -> [B, num_outputs*dim_hidden].
    """

    def __init__(self, dim_in: int, dim_hidden: int, *, num_enc_sab: int = 2, num_outputs: int = 1,
                 num_heads: int = 8, ln: bool = True, dim_feedforward: int = 1024, pma_feedforward: int = 512,
                 scale: AttentionScale = "full_width", dropout: float = 0.1, device=None, dtype=None) -> None:
        super().__init__()
        factory = {"device": device, "dtype": dtype}
        self.enc = _sab_stack(dim_in, dim_hidden, num_enc_sab, num_heads=num_heads, ln=ln,
                              dim_feedforward=dim_feedforward, scale=scale, dropout=dropout, **factory)
        self.dec = nn.Sequential(PMA(dim_hidden, num_heads, num_outputs, dim_feedforward=pma_feedforward,
                                     dropout=dropout, scale=scale, **factory))

    def forward(self, x: Tensor) -> Tensor:
        return self.dec(self.enc(x)).flatten(1)

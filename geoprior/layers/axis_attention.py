"""Alternating attention along one axis of a token stack [B, K, P, C].

* ``frame``:  each image attends within itself        -> sequences [B*K, P, C]
* ``global``: all tokens of all images attend jointly -> sequences [B, K*P, C]
* ``light``:  each token slot attends across the K images (light-axis attention) -> [B*P, K, C]

The shuffles are einops patterns (:data:`SEQUENCE_PATTERNS`), so each axis reads as what it groups.
"""
from __future__ import annotations

from typing import Literal

from einops import rearrange
from torch import Tensor

from .block import Block

__all__ = ["AxisAttentionBlock", "AttentionAxis", "SEQUENCE_PATTERNS", "to_sequences", "from_sequences"]

AttentionAxis = Literal["frame", "global", "light"]

#: The attention sequences of each axis as an einops pattern over [B, K, P, ...] (``...``: channels, or the
#: 2 RoPE coordinates of ``pos``). The batch of sequences comes first, the sequence itself second.
SEQUENCE_PATTERNS: dict[str, str] = {
    "frame": "b k p ... -> (b k) p ...",
    "global": "b k p ... -> b (k p) ...",
    "light": "b k p ... -> (b p) k ...",
}


def _pattern(axis: str) -> str:
    try:
        return SEQUENCE_PATTERNS[axis]
    except KeyError:
        raise ValueError(f"unknown attention axis {axis!r}; expected 'frame', 'global' or 'light'") from None


def to_sequences(x: Tensor, axis: AttentionAxis) -> Tensor:
    """[B, K, P, ...] -> the attention sequences of ``axis`` (see module doc)."""
    return rearrange(x, _pattern(axis))


def from_sequences(x: Tensor, axis: AttentionAxis, B: int, K: int, P: int) -> Tensor:
    """Inverse of :func:`to_sequences`: back to a contiguous [B, K, P, ...]."""
    source, target = _pattern(axis).split(" -> ")
    return rearrange(x, f"{target} -> {source}", b=B, k=K, p=P).contiguous()


class AxisAttentionBlock(Block):
    """A :class:`Block` applied along one axis of an image stack.

    Shapes: tokens [B, K, P, C], pos [B, K, P, 2] -> [B, K, P, C]. Keys are those of :class:`Block`.
    """

    def __init__(self, dim: int, num_heads: int, *, axis: AttentionAxis, **block_kwargs) -> None:
        if axis not in ("frame", "global", "light"):
            raise ValueError(f"unknown attention axis {axis!r}; expected 'frame', 'global' or 'light'")
        super().__init__(dim, num_heads, **block_kwargs)
        self.axis: AttentionAxis = axis

    def forward(self, tokens: Tensor, pos: Tensor | None = None) -> Tensor:  # type: ignore[override]
        B, K, P, _ = tokens.shape
        seq_pos = None if pos is None else to_sequences(pos, self.axis)
        out = super().forward(to_sequences(tokens, self.axis), seq_pos)
        return from_sequences(out, self.axis, B, K, P)

    def extra_repr(self) -> str:
        return f"axis={self.axis}"

"""The transformer block's feed-forward parts: a two-layer MLP and LayerScale (keys ``fc1``/``fc2``, ``gamma``)."""
from __future__ import annotations

import torch
from torch import Tensor, nn

__all__ = ["LayerScale", "Mlp"]


class Mlp(nn.Module):
    """Linear -> GELU (exact) -> Linear on the last axis: [..., in_features] -> [..., out_features].

    Keys: ``fc1``, ``fc2`` (the names timm's ``Mlp`` and the official checkpoints use).
    """

    def __init__(self, in_features: int, hidden_features: int | None = None, out_features: int | None = None, *,
                 bias: bool = True, device=None, dtype=None) -> None:
        super().__init__()
        hidden_features = hidden_features or in_features
        factory = {"device": device, "dtype": dtype}
        self.fc1 = nn.Linear(in_features, hidden_features, bias=bias, **factory)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden_features, out_features or in_features, bias=bias, **factory)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


class LayerScale(nn.Module):
    """A learned per-channel scale on the last axis: x [..., dim] -> x * gamma. Key: ``gamma`` [dim]."""

    def __init__(self, dim: int, init_values: float = 1e-5, *, device=None, dtype=None) -> None:
        super().__init__()
        self.init_values = init_values
        self.gamma = nn.Parameter(torch.empty(dim, device=device, dtype=dtype))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        nn.init.constant_(self.gamma, self.init_values)

    def forward(self, x: Tensor) -> Tensor:
        return x * self.gamma

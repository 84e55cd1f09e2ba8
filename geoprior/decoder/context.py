"""Global lighting context (GLC): branch maps resized to a canonical grid, concatenated, Gaussian-smoothed."""
from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["gaussian_kernel", "smoothing_kernel_size", "build_glc", "smooth_glc"]


def _gaussian_1d(size: int, sigma: float, device=None) -> Tensor:
    i = torch.arange(size, dtype=torch.float32, device=device)
    g = torch.exp(-0.5 * ((i - (size - 1) / 2) / sigma) ** 2) / (sigma * math.sqrt(2 * math.pi))
    return g


def gaussian_kernel(size: int, sigma: float = 1.0, device=None) -> Tensor:
    """Normalised 2-D Gaussian [size, size] (product of two 1-D Gaussians divided by its sum)."""
    g = _gaussian_1d(size, sigma, device)
    k = g[:, None] * g[None, :]
    return k / k.sum()


def smoothing_kernel_size(decoder_resolution: int, canonical_resolution: int) -> int:
    """Official rule: 10 * (decoder_resolution // canonical_resolution) + 1 (21 at 512/256)."""
    return 10 * (int(decoder_resolution) // int(canonical_resolution)) + 1


def build_glc(maps: Sequence[Tensor], resolution: int) -> Tensor:
    """Branch maps [B, K, Ci, h, w] -> GLC [B, K, sum Ci, resolution, resolution] (bilinear, align_corners=False).

    Each map is resized straight into its channel slice of the output (no concatenation copy).
    """
    B, K = maps[0].shape[:2]
    out = maps[0].new_empty(B, K, sum(m.shape[2] for m in maps), resolution, resolution)
    c0 = 0
    for m in maps:
        c1 = c0 + m.shape[2]
        out[:, :, c0:c1] = F.interpolate(m.flatten(0, 1), size=(resolution, resolution), mode="bilinear",
                                         align_corners=False).unflatten(0, (B, K))
        c0 = c1
    return out


def smooth_glc(glc: Tensor, kernel_size: int, sigma: float = 1.0, *, channels_per_pass: int = 32) -> Tensor:
    """Depthwise Gaussian smoothing with zero padding, same size out. glc [..., C, h, w] -> new tensor, same shape.

    The normalised 2-D kernel is separable, so it runs as two 1-D passes (same result up to rounding), on
    ``channels_per_pass`` channels at a time so that the transient memory stays small.
    """
    lead, (C, h, w) = glc.shape[:-3], glc.shape[-3:]
    x = glc.reshape(-1, C, h, w)
    out = torch.empty_like(x)
    g = _gaussian_1d(kernel_size, sigma, glc.device)
    g = (g / g.sum()).to(glc.dtype)
    pad = kernel_size // 2
    for c0 in range(0, C, channels_per_pass):
        part = x[:, c0:c0 + channels_per_pass]
        n = part.shape[1]
        part = F.conv2d(part, g.view(1, 1, 1, -1).expand(n, 1, 1, kernel_size), padding=(0, pad), groups=n)
        out[:, c0:c0 + n] = F.conv2d(part, g.view(1, 1, -1, 1).expand(n, 1, kernel_size, 1), padding=(pad, 0), groups=n)
    return out.reshape(*lead, C, h, w)

"""2-D rotary position embedding (RoPE) and patch positions, as used by VGGT's aggregator blocks."""
from __future__ import annotations

import torch
from torch import Tensor, nn

__all__ = ["RotaryPositionEmbedding2D", "patch_positions"]


def _rotate_half(x: Tensor) -> Tensor:
    first, second = x.chunk(2, dim=-1)
    return torch.cat((-second, first), dim=-1)


class RotaryPositionEmbedding2D(nn.Module):
    """Rotate query/key features by their (row, column) position.

    The head dimension D is split in two halves: the first half is rotated by the row ``pos[..., 0]``,
    the second by the column ``pos[..., 1]``. Within a half of width m, the frequencies are
    ``frequency ** (-2j / m)`` for j < m/2, applied in rotate-half pairs (i, i + m/2).

    Shapes: x [B, h, N, D], pos [B, N, 2] (integer) -> [B, h, N, D].
    """

    def __init__(self, frequency: float = 100.0) -> None:
        super().__init__()
        self.frequency = float(frequency)

    def _rotate_axis(self, x: Tensor, coord: Tensor) -> Tensor:
        width = x.shape[-1]
        exponents = torch.arange(0, width, 2, device=x.device, dtype=torch.float32) / width
        inv_freq = 1.0 / (self.frequency**exponents)
        angles = coord.to(torch.float32)[..., None] * inv_freq  # [B, N, m/2]
        angles = torch.cat((angles, angles), dim=-1)[:, None]  # [B, 1, N, m]
        cos, sin = angles.cos().to(x.dtype), angles.sin().to(x.dtype)
        return x * cos + _rotate_half(x) * sin

    def forward(self, x: Tensor, pos: Tensor) -> Tensor:
        if x.shape[-1] % 4:
            raise ValueError(f"RoPE-2D needs a head dim divisible by 4, got {x.shape[-1]}")
        rows, cols = x.chunk(2, dim=-1)
        return torch.cat((self._rotate_axis(rows, pos[..., 0]), self._rotate_axis(cols, pos[..., 1])), dim=-1)

    def extra_repr(self) -> str:
        return f"frequency={self.frequency:g}"


def patch_positions(batch: int, grid_h: int, grid_w: int, num_special: int,
                    device: torch.device | None = None) -> Tensor:
    """Integer positions of special + patch tokens, [batch, num_special + grid_h * grid_w, 2] as (row, col).

    Patches get (y + 1, x + 1) in row-major order; the special tokens get (0, 0), i.e. no rotation.
    """
    ys, xs = torch.meshgrid(torch.arange(grid_h, device=device), torch.arange(grid_w, device=device), indexing="ij")
    patches = torch.stack((ys.flatten(), xs.flatten()), dim=-1) + 1
    special = torch.zeros(num_special, 2, dtype=patches.dtype, device=device)
    return torch.cat((special, patches), dim=0).expand(batch, -1, -1)

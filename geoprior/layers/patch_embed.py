"""Convolutional patch tokenizer: images [N, 3, H, W] -> tokens [N, (H/p)(W/p), C], row-major."""
from __future__ import annotations

from torch import Tensor, nn

__all__ = ["ConvPatchEmbed"]


class ConvPatchEmbed(nn.Module):
    """Conv2d(k = s = ``patch_size``), flattened row-major; any H, W divisible by ``patch_size``. Key: ``proj``.

    ``img_size`` is the size the weights were trained at (DINOv2's 518); it fixes no input size.
    """

    def __init__(self, patch_size: int = 14, embed_dim: int = 1024, in_chans: int = 3, *, img_size: int = 518,
                 device=None, dtype=None) -> None:
        super().__init__()
        self.patch_size = patch_size
        self.img_size = img_size
        self.proj = nn.Conv2d(in_chans, embed_dim, patch_size, stride=patch_size, device=device, dtype=dtype)

    def forward(self, x: Tensor) -> Tensor:
        H, W = x.shape[-2:]
        if H % self.patch_size or W % self.patch_size:
            raise ValueError(f"image size {H}x{W} is not divisible by the patch size {self.patch_size}")
        return self.proj(x).flatten(2).transpose(1, 2)

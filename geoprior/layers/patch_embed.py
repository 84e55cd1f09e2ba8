"""Convolutional patch tokenizer (re-exported from timm): images [N, 3, H, W] -> tokens [N, (H/p)(W/p), C]."""
from __future__ import annotations

from timm.layers import PatchEmbed as _TimmPatchEmbed

__all__ = ["ConvPatchEmbed"]


def ConvPatchEmbed(patch_size: int = 14, embed_dim: int = 1024, in_chans: int = 3, *, img_size: int = 518,
                   device=None, dtype=None) -> _TimmPatchEmbed:
    """Conv2d(k = s = patch_size), flattened row-major; any H, W divisible by ``patch_size``. Key: ``proj``."""
    return _TimmPatchEmbed(img_size=img_size, patch_size=patch_size, in_chans=in_chans, embed_dim=embed_dim,
                           strict_img_size=False, device=device, dtype=dtype)

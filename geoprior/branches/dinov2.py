"""DINOv2 ViT with register tokens, as VGGT's geometry tokenizer (original DINOv2 key names)."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..layers import Block, ConvPatchEmbed

__all__ = ["DinoV2"]


class DinoV2(nn.Module):
    """ViT-*/14 with registers returning the normalised patch tokens (``x_norm_patchtokens``).

    Keys: cls_token, pos_embed [1, 1 + g*g, C] (g = img_size / patch_size), register_tokens, mask_token
    (unused at inference, kept for strict loading), patch_embed.proj, blocks.{i}, norm.
    The patch part of ``pos_embed`` is resized bicubically with antialiasing when the input grid is not g×g.

    Shapes: images [N, 3, H, W] (H, W multiples of patch_size) -> [N, (H/p)(W/p), C].
    """

    def __init__(self, embed_dim: int = 1024, depth: int = 24, num_heads: int = 16, *, mlp_ratio: float = 4.0,
                 num_register_tokens: int = 4, patch_size: int = 14, img_size: int = 518,
                 init_values: float = 1.0, device=None, dtype=None) -> None:
        super().__init__()
        factory = {"device": device, "dtype": dtype}
        self.patch_size = patch_size
        self.grid = img_size // patch_size
        self.cls_token = nn.Parameter(torch.empty(1, 1, embed_dim, **factory))
        self.pos_embed = nn.Parameter(torch.empty(1, 1 + self.grid**2, embed_dim, **factory))
        self.register_tokens = nn.Parameter(torch.empty(1, num_register_tokens, embed_dim, **factory))
        self.mask_token = nn.Parameter(torch.empty(1, embed_dim, **factory))
        self.patch_embed = ConvPatchEmbed(patch_size, embed_dim, img_size=img_size, **factory)
        self.blocks = nn.ModuleList(
            Block(embed_dim, num_heads, mlp_ratio=mlp_ratio, init_values=init_values, norm_eps=1e-6, **factory)
            for _ in range(depth)
        )
        self.norm = nn.LayerNorm(embed_dim, eps=1e-6, **factory)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)
        nn.init.normal_(self.register_tokens, std=1e-6)
        nn.init.zeros_(self.mask_token)

    def patch_pos_embed(self, grid_h: int, grid_w: int) -> Tensor:
        """Positional embedding of the patches for a grid_h × grid_w grid, [1, grid_h*grid_w, C]."""
        patch = self.pos_embed[:, 1:]
        if (grid_h, grid_w) == (self.grid, self.grid):
            return patch
        C = patch.shape[-1]
        square = patch.float().reshape(1, self.grid, self.grid, C).permute(0, 3, 1, 2)
        resized = F.interpolate(square, size=(grid_h, grid_w), mode="bicubic", antialias=True, align_corners=False)
        return resized.permute(0, 2, 3, 1).reshape(1, grid_h * grid_w, C).to(patch.dtype)

    def forward(self, images: Tensor) -> Tensor:
        N, _, H, W = images.shape
        x = self.patch_embed(images)
        pos = self.patch_pos_embed(H // self.patch_size, W // self.patch_size)
        cls = (self.cls_token + self.pos_embed[:, :1]).expand(N, -1, -1)
        x = torch.cat((cls, self.register_tokens.expand(N, -1, -1), x + pos), dim=1)
        for block in self.blocks:
            x = block(x)
        return self.norm(x)[:, 1 + self.register_tokens.shape[1]:]

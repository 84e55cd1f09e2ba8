"""DINOv2 ViT (original DINOv2 key names): VGGT's geometry tokenizer (4 registers) and MoGe's backbone (none)."""
from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..layers import Block, ConvPatchEmbed

__all__ = ["DinoV2", "PosInterp"]

PosInterp = Literal["size", "legacy"]


class DinoV2(nn.Module):
    """ViT-*/14 with ``num_register_tokens`` registers (0 allowed: then there is no ``register_tokens`` key).

    Keys: cls_token, pos_embed [1, 1 + g*g, C] (g = img_size / patch_size), register_tokens (if any), mask_token
    (unused at inference, kept for strict loading), patch_embed.proj, blocks.{i}, norm.

    Position embedding on a grid other than g×g (``pos_interp``):
    * ``"size"`` (VGGT's DINOv2-reg copy): bicubic to the target size with antialias.
    * ``"legacy"`` (the no-register hub models MoGe uses): bicubic with *scale factors* ((h+0.1)/g, (w+0.1)/g)
      and no antialias. The two agree only on the trained g×g grid (518² for patch 14).

    Shapes: :meth:`forward` images [N, 3, H, W] (H, W multiples of patch_size) -> normed patch tokens
    [N, (H/p)(W/p), C]; :meth:`intermediate_layers` -> per chosen block [N, 1 + R + (H/p)(W/p), C].
    """

    def __init__(self, embed_dim: int = 1024, depth: int = 24, num_heads: int = 16, *, mlp_ratio: float = 4.0,
                 num_register_tokens: int = 4, patch_size: int = 14, img_size: int = 518,
                 init_values: float = 1.0, pos_interp: PosInterp = "size", device=None, dtype=None) -> None:
        super().__init__()
        if pos_interp not in ("size", "legacy"):
            raise ValueError(f"pos_interp must be 'size' or 'legacy', got {pos_interp!r}")
        factory = {"device": device, "dtype": dtype}
        self.patch_size = patch_size
        self.embed_dim = embed_dim
        self.depth = depth
        self.grid = img_size // patch_size
        self.pos_interp = pos_interp
        self.num_register_tokens = num_register_tokens
        self.cls_token = nn.Parameter(torch.empty(1, 1, embed_dim, **factory))
        self.pos_embed = nn.Parameter(torch.empty(1, 1 + self.grid**2, embed_dim, **factory))
        if num_register_tokens:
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
        if self.cls_token.is_meta:  # built for a checkpoint to fill (normal_ on meta would import torch._dynamo)
            return
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)
        if self.num_register_tokens:
            nn.init.normal_(self.register_tokens, std=1e-6)
        nn.init.zeros_(self.mask_token)

    def patch_pos_embed(self, grid_h: int, grid_w: int) -> Tensor:
        """Positional embedding of the patches for a grid_h × grid_w grid, [1, grid_h*grid_w, C]."""
        patch = self.pos_embed[:, 1:]
        if (grid_h, grid_w) == (self.grid, self.grid):
            return patch
        C, g = patch.shape[-1], self.grid
        square = patch.float().reshape(1, g, g, C).permute(0, 3, 1, 2)
        if self.pos_interp == "size":
            resized = F.interpolate(square, size=(grid_h, grid_w), mode="bicubic", antialias=True,
                                    align_corners=False)
        else:
            resized = F.interpolate(square, scale_factor=((grid_h + 0.1) / g, (grid_w + 0.1) / g), mode="bicubic",
                                    antialias=False, align_corners=False)
            if resized.shape[-2:] != (grid_h, grid_w):
                raise RuntimeError(f"legacy pos-embed resample gave {tuple(resized.shape[-2:])}, "
                                   f"expected {(grid_h, grid_w)}")
        return resized.permute(0, 2, 3, 1).reshape(1, grid_h * grid_w, C).to(patch.dtype)

    def _embed(self, images: Tensor) -> Tensor:
        """images [N, 3, H, W] -> tokens [N, 1 + R + Np, C] before the first block."""
        N, _, H, W = images.shape
        x = self.patch_embed(images)
        pos = self.patch_pos_embed(H // self.patch_size, W // self.patch_size)
        cls = (self.cls_token + self.pos_embed[:, :1]).expand(N, -1, -1)
        parts = [cls, x + pos]
        if self.num_register_tokens:
            parts.insert(1, self.register_tokens.expand(N, -1, -1))
        return torch.cat(parts, dim=1)

    def forward(self, images: Tensor) -> Tensor:
        x = self._embed(images)
        for block in self.blocks:
            x = block(x)
        return self.norm(x)[:, 1 + self.num_register_tokens:]

    def intermediate_layers(self, images: Tensor, layers: Sequence[int], *, norm: bool = True) -> list[Tensor]:
        """Outputs of blocks ``layers`` (in that order), each [N, 1 + R + Np, C], passed through the final
        ``norm`` when ``norm`` (as MoGe taps them). Blocks after the deepest requested one are not run."""
        wanted = [int(i) for i in layers]
        if not wanted or any(not 0 <= i < self.depth for i in wanted):
            raise ValueError(f"layer indices {wanted} out of range for depth {self.depth}")
        x = self._embed(images)
        keep: dict[int, Tensor] = {}
        for i in range(max(wanted) + 1):
            x = self.blocks[i](x)
            if i in wanted:
                keep[i] = self.norm(x) if norm else x
        return [keep[i] for i in wanted]

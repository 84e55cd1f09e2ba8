"""Alternating-attention aggregator (VGGT): tokenise each image, then alternate frame attention with a
second attention (``global`` across all images' tokens, or ``light`` across the images at each token slot).
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Literal

import torch
from torch import Tensor, nn

from ..checkpoint import CheckpointError, strip_prefix
from ..layers import AxisAttentionBlock, ConvPatchEmbed, RotaryPositionEmbedding2D, patch_positions
from .dinov2 import DinoV2

__all__ = ["Aggregator", "IMAGENET_MEAN", "IMAGENET_STD", "filter_vggt_1b", "standardize"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def standardize(images: Tensor, mean: Sequence[float] = IMAGENET_MEAN, std: Sequence[float] = IMAGENET_STD) -> Tensor:
    """Per-channel standardisation of [..., 3, H, W] images (constants, not state): ImageNet mean/std unless
    told otherwise (VGGT, MoGe and DINOv2 alike; a timm backbone passes its own)."""
    mean_t = torch.tensor(mean, device=images.device, dtype=images.dtype).view(3, 1, 1)
    std_t = torch.tensor(std, device=images.device, dtype=images.dtype).view(3, 1, 1)
    return (images - mean_t) / std_t


class Aggregator(nn.Module):
    """Images -> per-layer tokens [B, K, P, 2C] (channels: frame-attention output | second-axis output).

    The first image of every stack receives special camera/register tokens of its own (index 0 of
    ``camera_token`` / ``register_token``), the others share index 1: the output depends on which image
    comes first. P = 1 + num_register_tokens + (H/p)(W/p); ``patch_start_idx`` = 1 + num_register_tokens.

    ``second_axis="global"`` with ``frame_only=True`` skips the global blocks (cost linear in K); the
    second half of each layer output then repeats the frame-attention output.
    """

    def __init__(
        self,
        *,
        embed_dim: int = 1024,
        depth: int = 24,
        num_heads: int = 16,
        mlp_ratio: float = 4.0,
        num_register_tokens: int = 4,
        second_axis: Literal["global", "light"] = "global",
        tokenizer: Literal["dinov2", "conv"] = "dinov2",
        tokenizer_depth: int = 24,
        tokenizer_heads: int | None = None,
        patch_size: int = 14,
        img_size: int = 518,
        qk_norm: bool = True,
        rope_freq: float = 100.0,
        init_values: float = 0.01,
        frame_only: bool = False,
        device=None,
        dtype=None,
    ) -> None:
        super().__init__()
        factory = {"device": device, "dtype": dtype}
        self.patch_size = patch_size
        self.embed_dim = embed_dim
        self.depth = depth
        self.second_axis = second_axis
        self.frame_only = frame_only
        self.patch_start_idx = 1 + num_register_tokens
        self.camera_token = nn.Parameter(torch.empty(1, 2, 1, embed_dim, **factory))
        self.register_token = nn.Parameter(torch.empty(1, 2, num_register_tokens, embed_dim, **factory))
        if tokenizer == "dinov2":
            self.patch_embed: nn.Module = DinoV2(embed_dim, tokenizer_depth, tokenizer_heads or num_heads,
                                                 mlp_ratio=mlp_ratio, num_register_tokens=num_register_tokens,
                                                 patch_size=patch_size, img_size=img_size, **factory)
        elif tokenizer == "conv":
            self.patch_embed = ConvPatchEmbed(patch_size, embed_dim, img_size=img_size, **factory)
        else:
            raise ValueError(f"unknown tokenizer {tokenizer!r}; expected 'dinov2' or 'conv'")
        self.rope = RotaryPositionEmbedding2D(rope_freq) if rope_freq > 0 else None
        block_kwargs = dict(mlp_ratio=mlp_ratio, init_values=init_values, qk_norm=qk_norm, rope=self.rope, **factory)
        self.frame_blocks = nn.ModuleList(
            AxisAttentionBlock(embed_dim, num_heads, axis="frame", **block_kwargs) for _ in range(depth))
        second = nn.ModuleList(
            AxisAttentionBlock(embed_dim, num_heads, axis=second_axis, **block_kwargs) for _ in range(depth))
        setattr(self, f"{second_axis}_blocks", second)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        if self.camera_token.is_meta:  # built for a checkpoint to fill (normal_ on meta would import torch._dynamo)
            return
        nn.init.normal_(self.camera_token, std=1e-6)
        nn.init.normal_(self.register_token, std=1e-6)

    standardize = staticmethod(standardize)

    @property
    def token_dim(self) -> int:
        """Width of each returned token: frame-attention output | second-axis output."""
        return 2 * self.embed_dim

    @property
    def mixes_frames(self) -> bool:
        """Whether a frame's tokens depend on the other images of its stack (False only for frame_only)."""
        return not (self.frame_only and self.second_axis == "global")

    @property
    def second_blocks(self) -> nn.ModuleList:
        return getattr(self, f"{self.second_axis}_blocks")

    def _special_tokens(self, B: int, K: int, dtype: torch.dtype) -> Tensor:
        special = torch.cat((self.camera_token, self.register_token), dim=2).to(dtype)  # [1, 2, 1+R, C]
        first, others = special[:, :1], special[:, 1:]
        return torch.cat((first.expand(B, 1, -1, -1), others.expand(B, K - 1, -1, -1)), dim=1)

    def forward(self, images: Tensor, layers: Sequence[int] | None = None) -> list[Tensor]:
        """images [B, K, 3, H, W] (H, W multiples of patch_size, ~[0, 1]) -> tokens of ``layers``.

        Returns a list aligned with ``layers`` (default: every layer) of [B, K, P, 2C] tensors. Layers after
        the last requested one are not computed and unrequested outputs are not kept.
        """
        B, K, _, H, W = images.shape
        p = self.patch_size
        if H % p or W % p:
            raise ValueError(f"image size {H}x{W} is not a multiple of the patch size {p}")
        wanted = list(range(self.depth)) if layers is None else [int(i) for i in layers]
        if any(not 0 <= i < self.depth for i in wanted):
            raise ValueError(f"layer indices {wanted} out of range for depth {self.depth}")
        x = self.standardize(images).flatten(0, 1)
        patches = self.patch_embed(x).unflatten(0, (B, K))  # [B, K, Np, C]
        tokens = torch.cat((self._special_tokens(B, K, patches.dtype), patches), dim=2)
        P = tokens.shape[2]
        pos = patch_positions(B * K, H // p, W // p, self.patch_start_idx, images.device).view(B, K, P, 2)
        keep: dict[int, Tensor] = {}
        for i in range(max(wanted) + 1):
            tokens = self.frame_blocks[i](tokens, pos)
            frame_out = tokens
            if self.mixes_frames:
                tokens = self.second_blocks[i](tokens, pos)
            if i in wanted:
                keep[i] = torch.cat((frame_out, tokens), dim=-1)
        return [keep[i] for i in wanted]


def filter_vggt_1b(state_dict: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """Meta's VGGT-1B ``model.pt`` -> aggregator keys (prefix ``aggregator.`` removed, heads dropped)."""
    sd = strip_prefix(state_dict)
    if "aggregator.camera_token" not in sd:
        raise CheckpointError("not a VGGT checkpoint: key 'aggregator.camera_token' is missing")
    return {k[len("aggregator."):]: v for k, v in sd.items() if k.startswith("aggregator.")}


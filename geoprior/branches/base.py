"""A feature branch: a token backbone (images -> chosen layers' tokens) followed by a DPT projector."""
from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol, runtime_checkable

from torch import Tensor, nn

from ..config import BranchConfig
from .aggregator import Aggregator
from .dpt import DPTHead

__all__ = ["TokenBackbone", "FeatureBranch", "build_aggregator", "build_backbone", "build_dpt"]


@runtime_checkable
class TokenBackbone(Protocol):
    """What a branch needs from its backbone; any foundation model exposing this can replace VGGT.

    token_dim: width D of each returned token (VGGT: 2 × embed, frame | global; MoGe: embed).
    patch_start_idx: prefix tokens before the patches (VGGT: camera + 4 registers = 5; MoGe: CLS = 1).
    patch_size: pixels per patch side. depth: number of addressable layers (valid indices 0..depth-1).
    mixes_frames: whether an image's tokens depend on the other images of its stack (VGGT: yes; MoGe: no,
    so its cost is linear in K). The chosen layers are the caller's (``FeatureBranch.layers``).
    """

    token_dim: int
    patch_start_idx: int
    patch_size: int
    depth: int
    mixes_frames: bool

    def __call__(self, images: Tensor, layers: Sequence[int]) -> list[Tensor]:
        """images [B, K, 3, H, W] in [0, 1] -> tokens [B, K, P, token_dim] of each requested layer, in order."""
        ...


def build_aggregator(cfg: BranchConfig, *, device=None, dtype=None) -> Aggregator:
    a = cfg.aggregator
    return Aggregator(
        embed_dim=a.embed_dim, depth=a.depth, num_heads=a.num_heads, mlp_ratio=a.mlp_ratio,
        num_register_tokens=a.num_register_tokens, second_axis=a.second_axis, tokenizer=a.tokenizer,
        tokenizer_depth=a.tokenizer_depth, tokenizer_heads=a.tokenizer_heads, patch_size=a.patch_size,
        img_size=a.img_size, qk_norm=a.qk_norm, rope_freq=a.rope_freq, init_values=a.init_values,
        frame_only=cfg.frame_only, device=device, dtype=dtype,
    )


def build_backbone(cfg: BranchConfig, *, device=None, dtype=None) -> nn.Module:
    """The branch's backbone: a MoGe encoder when ``cfg.moge`` is set, a timm ViT when ``cfg.timm`` is (timm is
    imported then, not before), else the aggregator."""
    if cfg.moge is not None:
        from .moge import MoGeBackbone

        return MoGeBackbone(cfg.moge, device=device, dtype=dtype)
    if cfg.timm is not None:
        from .vit import TimmBackbone

        return TimmBackbone(cfg.timm, device=device, dtype=dtype)
    return build_aggregator(cfg, device=device, dtype=dtype)


def build_dpt(cfg: BranchConfig, backbone: TokenBackbone, *, device=None, dtype=None) -> DPTHead:
    """The DPT projector of ``cfg``, reading ``backbone.token_dim``-wide tokens of ``backbone.patch_size``."""
    d = cfg.dpt
    return DPTHead(backbone.token_dim, features=d.features, out_channels=d.out_channels,
                   layer_indices=d.layer_indices, patch_size=backbone.patch_size, down_ratio=d.down_ratio,
                   frames_chunk_size=d.frames_chunk_size, device=device, dtype=dtype)


class FeatureBranch(nn.Module):
    """images [B, K, 3, H, W] (H, W multiples of the patch size) -> maps [B, K, F, H/2, W/2]."""

    def __init__(self, backbone: nn.Module, projector: DPTHead) -> None:
        super().__init__()
        missing = [a for a in ("token_dim", "patch_start_idx", "patch_size", "depth", "mixes_frames")
                   if not hasattr(backbone, a)]
        if missing:
            raise TypeError(f"{type(backbone).__name__} is not a TokenBackbone: it lacks {', '.join(missing)}")
        width = projector.norm.normalized_shape[0]
        if width != backbone.token_dim:
            raise ValueError(f"projector reads {width}-wide tokens but {type(backbone).__name__} gives "
                             f"{backbone.token_dim}")
        bad = [i for i in projector.layer_indices if not 0 <= i < backbone.depth]
        if bad:
            raise ValueError(f"projector layers {list(projector.layer_indices)} out of range for a "
                             f"{backbone.depth}-layer {type(backbone).__name__}")
        self.backbone = backbone
        self.projector = projector

    @property
    def out_channels(self) -> int:
        return self.projector.out_channels

    @property
    def layers(self) -> tuple[int, ...]:
        """The backbone layers the projector reads, in projector order."""
        return self.projector.layer_indices

    def tokens(self, images: Tensor) -> list[Tensor]:
        """The backbone tokens the projector reads, aligned with ``projector.layer_indices``."""
        return self.backbone(images, list(self.projector.layer_indices))

    def project(self, tokens: list[Tensor], image_size: tuple[int, int]) -> Tensor:
        return self.projector(tokens, image_size, self.backbone.patch_start_idx, select=False)

    def forward(self, images: Tensor) -> Tensor:
        if images.ndim != 5 or images.shape[2] != 3:
            raise ValueError(f"expected images [B, K, 3, H, W], got {tuple(images.shape)}")
        return self.project(self.tokens(images), tuple(images.shape[-2:]))

"""A feature branch: a token backbone (images -> chosen layers' tokens) followed by a DPT projector."""
from __future__ import annotations

from typing import Protocol, runtime_checkable

from torch import Tensor, nn

from ..config import BranchConfig
from .aggregator import Aggregator
from .dpt import DPTHead

__all__ = ["TokenBackbone", "FeatureBranch", "build_aggregator", "build_dpt"]


@runtime_checkable
class TokenBackbone(Protocol):
    """What a branch needs from its backbone; any foundation model exposing this can replace VGGT."""

    patch_size: int
    patch_start_idx: int

    def __call__(self, images: Tensor, layers: list[int]) -> list[Tensor]:
        """images [B, K, 3, H, W] -> tokens [B, K, P, D] of each requested layer."""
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


def build_dpt(cfg: BranchConfig, *, device=None, dtype=None) -> DPTHead:
    d = cfg.dpt
    return DPTHead(2 * cfg.aggregator.embed_dim, features=d.features, out_channels=d.out_channels,
                   layer_indices=d.layer_indices, patch_size=cfg.aggregator.patch_size, down_ratio=d.down_ratio,
                   frames_chunk_size=d.frames_chunk_size, device=device, dtype=dtype)


class FeatureBranch(nn.Module):
    """images [B, K, 3, H, W] (H, W multiples of the patch size) -> maps [B, K, F, H/2, W/2]."""

    def __init__(self, backbone: nn.Module, projector: DPTHead) -> None:
        super().__init__()
        self.backbone = backbone
        self.projector = projector

    @property
    def out_channels(self) -> int:
        return self.projector.out_channels

    def tokens(self, images: Tensor) -> list[Tensor]:
        """The backbone tokens the projector reads, aligned with ``projector.layer_indices``."""
        return self.backbone(images, list(self.projector.layer_indices))

    def project(self, tokens: list[Tensor], image_size: tuple[int, int]) -> Tensor:
        return self.projector(tokens, image_size, self.backbone.patch_start_idx, select=False)

    def forward(self, images: Tensor) -> Tensor:
        if images.ndim != 5 or images.shape[2] != 3:
            raise ValueError(f"expected images [B, K, 3, H, W], got {tuple(images.shape)}")
        return self.project(self.tokens(images), tuple(images.shape[-2:]))

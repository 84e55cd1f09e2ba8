"""VGGT's own depth: aggregator + ``depth_head`` + ``camera_head`` of one VGGT ``model.pt``, and normals from it."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from torch import Tensor, nn

from ...branches import Aggregator
from ...branches.base import build_aggregator
from ...branches.dpt import DPTHead
from ...config import AggregatorConfig, BranchConfig
from ...depth_normals import depth_to_normals
from .camera_head import CameraHead, pose_encoding_to_cameras

__all__ = ["VGGTDepthConfig", "VGGTDepth", "VGGTDepthOutput", "VGGT_1B", "VGGT_DEPTH_TINY"]


@dataclass(frozen=True)
class VGGTDepthConfig:
    """Sizes of the aggregator and the two heads (VGGT-1B by default)."""

    aggregator: AggregatorConfig = AggregatorConfig()
    depth_features: int = 256
    depth_out_channels: tuple[int, int, int, int] = (256, 512, 1024, 1024)
    depth_layers: tuple[int, int, int, int] = (4, 11, 17, 23)
    camera_trunk_depth: int = 4
    camera_heads: int = 16
    frames_chunk_size: int = 8


VGGT_1B = VGGTDepthConfig()
# The vggt_depth_tiny fixture: fixture 3's aggregator with small heads.
VGGT_DEPTH_TINY = VGGTDepthConfig(
    aggregator=AggregatorConfig(embed_dim=64, depth=4, num_heads=4, tokenizer_depth=2),
    depth_features=32, depth_out_channels=(16, 32, 64, 64), depth_layers=(0, 1, 2, 3), camera_trunk_depth=2,
    camera_heads=4)


@dataclass
class VGGTDepthOutput:
    """depth [B, S, H, W] z-depth (exp of the logit, VGGT's scene scale), confidence [B, S, H, W] (1 + exp, ≥ 1),
    pose_enc [B, S, 9], extrinsics [B, S, 3, 4], intrinsics [B, S, 3, 3] in pixels of the input grid."""

    depth: Tensor
    confidence: Tensor
    pose_enc: Tensor
    extrinsics: Tensor
    intrinsics: Tensor


class VGGTDepth(nn.Module):
    """VGGT's depth and camera predictions (keys ``aggregator.*``, ``depth_head.*``, ``camera_head.*``).

    The aggregator can be shared with a GeoUniPS geometry branch
    (``VGGTDepth(cfg, aggregator=model.geometry.backbone)``);
    the heads then come from VGGT-1B's file. Shapes: images [B, S, 3, H, W] in [0, 1] (H, W multiples of 14)
    -> :class:`VGGTDepthOutput`; :meth:`normals` -> DiLiGenT-frame normals [B, S, H, W, 3] and valid [B, S, H, W].
    """

    def __init__(self, config: VGGTDepthConfig = VGGT_1B, *, aggregator: Aggregator | None = None) -> None:
        super().__init__()
        self.config = config
        self.aggregator = aggregator or build_aggregator(BranchConfig(config.aggregator))
        dim = self.aggregator.token_dim
        self.depth_head = DPTHead(dim, features=config.depth_features, out_channels=config.depth_out_channels,
                                  layer_indices=config.depth_layers, patch_size=self.aggregator.patch_size,
                                  down_ratio=1, frames_chunk_size=config.frames_chunk_size, output_dim=2,
                                  pos_embed=True)
        self.camera_head = CameraHead(dim, trunk_depth=config.camera_trunk_depth, num_heads=config.camera_heads)

    @classmethod
    def from_vggt(cls, path: str | Path, config: VGGTDepthConfig = VGGT_1B) -> "VGGTDepth":
        """All three parts from one VGGT ``model.pt`` / ``.safetensors`` (read once, strict over those prefixes;
        the point and track heads are ignored). Returned in eval mode."""
        from ...checkpoint import CheckpointError, load_strict, read_state_dict, strip_prefix

        sd = strip_prefix(read_state_dict(path))
        if "aggregator.camera_token" not in sd or "depth_head.norm.weight" not in sd:
            raise CheckpointError(f"{path}: not a VGGT checkpoint with a depth head "
                                  "('aggregator.camera_token' / 'depth_head.norm.weight' missing)")
        keep = {k: v for k, v in sd.items() if k.startswith(("aggregator.", "depth_head.", "camera_head."))}
        model = cls(config)
        load_strict(model, keep, source=str(path))
        return model.eval()

    @classmethod
    def heads_from_vggt(cls, path: str | Path, aggregator: Aggregator,
                        config: VGGTDepthConfig = VGGT_1B) -> "VGGTDepth":
        """Share ``aggregator`` (e.g. ``GeoUniPS.geometry.backbone``, already VGGT's) and read only the two heads
        from the VGGT file (strict over ``depth_head.*`` and ``camera_head.*``). For the paper's comparison figure:
        GeoUniPS's normals next to the normals of its own backbone's depth."""
        from ...checkpoint import CheckpointError, load_strict, read_state_dict, strip_prefix

        sd = strip_prefix(read_state_dict(path))
        heads = {k: v for k, v in sd.items() if k.startswith(("depth_head.", "camera_head."))}
        if "depth_head.norm.weight" not in heads:
            raise CheckpointError(f"{path}: no VGGT depth head ('depth_head.norm.weight' missing)")
        model = cls(config, aggregator=aggregator)
        for name in ("depth_head", "camera_head"):
            part = {k[len(name) + 1:]: v for k, v in heads.items() if k.startswith(name + ".")}
            load_strict(getattr(model, name), part, source=f"{path} ({name})")
        return model.eval()

    def forward(self, images: Tensor) -> VGGTDepthOutput:
        if images.ndim != 5 or images.shape[2] != 3:
            raise ValueError(f"expected images [B, S, 3, H, W], got {tuple(images.shape)}")
        H, W = images.shape[-2:]
        last = self.aggregator.depth - 1
        wanted = sorted({*self.depth_head.layer_indices, last})
        tokens = dict(zip(wanted, self.aggregator(images, wanted)))
        pose_enc = self.camera_head(tokens[last])[-1]
        raw = self.depth_head([tokens[i] for i in self.depth_head.layer_indices], (H, W),
                              self.aggregator.patch_start_idx, select=False)
        extrinsics, intrinsics = pose_encoding_to_cameras(pose_enc, (H, W))
        return VGGTDepthOutput(raw[:, :, 0].exp(), 1 + raw[:, :, 1].exp(), pose_enc, extrinsics, intrinsics)

    def normals(self, images: Tensor, mask: Tensor | None = None, *, focal: float | tuple[float, float] | None = None,
                edge_rtol: float | None = None) -> tuple[Tensor, Tensor]:
        """images [B, S, 3, H, W], mask [B, S, H, W] or [B, 1, H, W] -> (normals [B, S, H, W, 3] DiLiGenT frame,
        valid [B, S, H, W]). Intrinsics from VGGT's FoV, or ``focal`` (fx[, fy] in pixels of this grid, principal
        point at the centre) when the camera is known."""
        out = self(images)
        K = out.intrinsics
        if focal is not None:
            fx, fy = (focal, focal) if isinstance(focal, (int, float)) else focal
            K = K.clone()
            K[..., 0, 0], K[..., 1, 1] = float(fx), float(fy)
        if mask is not None:
            mask = mask.bool().expand_as(out.depth)
        return depth_to_normals(out.depth, K, mask, edge_rtol=edge_rtol)

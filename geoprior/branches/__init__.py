"""Image stack -> per-image feature maps: geometry (frozen VGGT, MoGe or a timm ViT) and light branches."""
from .aggregator import Aggregator
from .base import FeatureBranch, TokenBackbone
from .dinov2 import DinoV2
from .dpt import DPTHead
from .geometry import GeometryBranch
from .light import LightBranch
from .moge import MoGeBackbone
from .vit import DinoV2Backbone, TimmBackbone

__all__ = ["Aggregator", "DinoV2", "DinoV2Backbone", "DPTHead", "FeatureBranch", "GeometryBranch", "LightBranch",
           "MoGeBackbone", "TimmBackbone", "TokenBackbone"]

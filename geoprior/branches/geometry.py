"""GeometryBranch: a frozen 3-D foundation backbone (VGGT aggregator or MoGe encoder) + a trainable DPT projector."""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import torch
from torch import Tensor, nn

from ..checkpoint import load_strict, parameters_on_meta, read_state_dict
from ..config import BranchConfig, DPTConfig, MoGeConfig, TimmConfig
from ..hub import resolve_weights
from ..presets import get_config
from .aggregator import filter_vggt_1b
from .base import FeatureBranch, build_backbone, build_dpt
from .dpt import DPTHead
from .moge import default_moge_layers, filter_moge_backbone, moge_encoder_config, moge_variant, read_moge_file
from .vit import spread_taps

__all__ = ["GeometryBranch"]


class GeometryBranch(FeatureBranch):
    """Geometric prior per image: images [B, K, 3, H, W] -> [B, K, 128, H/2, W/2].

    With ``frozen=True`` (default) the backbone's parameters never require grad, it stays in eval mode
    when a parent calls ``.train()``, and it runs without autograd; only the projector trains. This holds for
    whatever :class:`~geoprior.branches.base.TokenBackbone` the branch holds (VGGT aggregator, MoGe encoder,
    a timm ViT: :meth:`from_timm`).
    """

    def __init__(self, backbone: nn.Module, projector: DPTHead, *, frozen: bool = True) -> None:
        super().__init__(backbone, projector)
        self.frozen = frozen
        if frozen:
            self.backbone.requires_grad_(False)
            self.backbone.eval()

    def train(self, mode: bool = True) -> "GeometryBranch":
        super().train(mode)
        if self.frozen:
            self.backbone.eval()
        return self

    def tokens(self, images: Tensor) -> list[Tensor]:
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.frozen):
            return super().tokens(images)

    @property
    def frame_only(self) -> bool:
        """True when each image is encoded alone (VGGT with global attention skipped, or any MoGe backbone)."""
        return not self.backbone.mixes_frames

    @frame_only.setter
    def frame_only(self, value: bool) -> None:
        if hasattr(self.backbone, "frame_only"):
            self.backbone.frame_only = bool(value)
        elif not value and not self.backbone.mixes_frames:
            raise ValueError(f"{type(self.backbone).__name__} encodes every image alone; it cannot mix frames")

    @classmethod
    def from_config(cls, cfg: BranchConfig, *, frozen: bool = True, device=None, dtype=None) -> "GeometryBranch":
        backbone = build_backbone(cfg, device=device, dtype=dtype)
        return cls(backbone, build_dpt(cfg, backbone, device=device, dtype=dtype), frozen=frozen)

    @staticmethod
    def _preset_config(name: str, frame_only: bool) -> BranchConfig:
        cfg = get_config(name).geometry
        if cfg is None:
            raise ValueError(f"preset {name!r} has no geometry branch")
        return replace(cfg, frame_only=frame_only)

    @classmethod
    def from_preset(cls, name: str = "paper", *, frozen: bool = True, frame_only: bool = False, device=None,
                    dtype=None) -> "GeometryBranch":
        """Fresh weights of the geometry branch of a GeoUniPS preset ("paper", "tiny", ...)."""
        return cls.from_config(cls._preset_config(name, frame_only), frozen=frozen, device=device, dtype=dtype)

    @classmethod
    def from_vggt(cls, name_or_path: str | Path = "vggt-1b", *, preset: str = "paper", frame_only: bool = False,
                  frozen: bool = True, filename: str | None = None, revision: str | None = None,
                  sha256: str | None = None, device=None, dtype=None) -> "GeometryBranch":
        """Backbone from Meta's VGGT-1B ``model.pt`` (or ``.safetensors``): its ``aggregator.*`` tensors are
        loaded one to one (strict); the camera/depth/point/track heads are never read (the file is
        memory-mapped). The projector keeps fresh weights.

        ``name_or_path``: a file, a folder, ``"vggt-1b"`` / ``"facebook/VGGT-1B"`` (file ``model.pt``) or
        another Hub repo id, see :func:`geoprior.hub.resolve_weights`. The backbone is built on the meta
        device and takes the file's tensors (one copy; ``dtype`` converts them one at a time).
        """
        path = resolve_weights(name_or_path, filename=filename, revision=revision, sha256=sha256)
        cfg = cls._preset_config(preset, frame_only)
        with parameters_on_meta():
            backbone = build_backbone(cfg)
        branch = cls(backbone, build_dpt(cfg, backbone), frozen=frozen)
        load_strict(branch.backbone, filter_vggt_1b(read_state_dict(path)), source=str(path), dtype=dtype,
                    device=device)
        return branch.to(device=device, dtype=dtype)

    @classmethod
    def from_moge(cls, name_or_path: str | Path, *, version: int | None = None, layers: Sequence[int] | None = None,
                  encoder: MoGeConfig | str | None = None, dpt: DPTConfig | None = None,
                  frozen: bool = True) -> "GeometryBranch":
        """Backbone from a MoGe ``model.pt`` (``{'model_config', 'model'}``, MoGe-1 or MoGe-2; or a bare state
        dict / ``.safetensors`` re-save): only its DINOv2 tensors (``backbone.*`` / ``encoder.backbone.*``) are
        kept, loaded strictly (a missing, extra or mis-shaped backbone key raises, naming it).

        ``version``: 1 or 2, checked against the file (default: read from it). ``encoder``: a
        :class:`~geoprior.config.MoGeConfig` or variant name (``moge2_vitb`` ...) overriding the one read from
        ``model_config`` (needed for files with non-standard sizes). ``layers``: the 4 taps the projector reads
        (default :func:`~geoprior.branches.moge.default_moge_layers`). ``dpt``: projector settings (default
        the paper's, with ``layer_indices`` replaced by ``layers``). The projector keeps fresh weights.
        ``name_or_path``: a file, a folder or a Hub repo id, see :func:`geoprior.hub.resolve_weights`.
        """
        path = resolve_weights(name_or_path)
        model_config, state_dict = read_moge_file(path)
        if isinstance(encoder, str):
            encoder = moge_variant(encoder)
        cfg = moge_encoder_config(model_config, state_dict, version=version, encoder=encoder, source=str(path))
        taps = tuple(int(i) for i in layers) if layers is not None else default_moge_layers(cfg.depth)
        branch_cfg = BranchConfig(dpt=replace(dpt or DPTConfig(), layer_indices=taps), moge=cfg)
        branch = cls.from_config(branch_cfg, frozen=frozen)
        load_strict(branch.backbone.backbone, filter_moge_backbone(state_dict, cfg.version), source=str(path))
        return branch

    @classmethod
    def from_timm(cls, name: str = "vit_large_patch14_reg4_dinov2", *, weights: str | Path | None = None,
                  pretrained: bool = False, layers: Sequence[int] | None = None, dpt: DPTConfig | None = None,
                  img_size: int | None = None, norm_taps: bool = True, frozen: bool = True,
                  **timm_kwargs) -> "GeometryBranch":
        """A timm ViT made by name as the frozen backbone (needs the ``timm`` extra); the projector is fresh.

        ``weights``: a file (or Hub repo id, :func:`geoprior.hub.resolve_weights`) loaded strictly: DINOv2 keys
        (Meta's ``dinov2_*_pretrain.pth``, converted exactly), a VGGT-1B file (its DINOv2 tokenizer) or timm keys.
        ``pretrained``: timm fetches the model's own weights instead (network). ``layers``: the 4 taps (default
        :func:`~geoprior.branches.vit.spread_taps` of the depth). ``img_size``: the position embedding's layout
        (None: the model's own). ``norm_taps``: taps pass the final LayerNorm. ``timm_kwargs`` go to
        ``timm.create_model`` (``depth=4, embed_dim=64, num_heads=4`` for a small model). Shapes: images
        [B, K, 3, H, W] in [0, 1], H and W multiples of the patch size -> [B, K, F, H/2, W/2].
        """
        if weights is not None and pretrained:
            raise ValueError("give weights or pretrained=True, not both")
        timm_cfg = TimmConfig(name, pretrained=pretrained, img_size=img_size, norm_taps=norm_taps,
                              overrides=tuple(sorted(timm_kwargs.items())))
        backbone = build_backbone(BranchConfig(timm=timm_cfg))
        if weights is not None:
            path = resolve_weights(weights)
            backbone.load_weights(read_state_dict(path), source=str(path))
        taps = tuple(int(i) for i in layers) if layers is not None else spread_taps(backbone.depth)
        cfg = BranchConfig(dpt=replace(dpt or DPTConfig(), layer_indices=taps), timm=timm_cfg)
        return cls(backbone, build_dpt(cfg, backbone), frozen=frozen)

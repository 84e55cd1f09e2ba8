"""Plain ViTs as frozen geometry backbones, one image at a time: our DINOv2 or a timm ViT by name; DINOv2 ⇄ timm keys.

timm is the ``timm`` extra and is imported only when a :class:`TimmBackbone` is built (its import costs seconds).
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from contextlib import nullcontext

import torch
from torch import Tensor, nn

from ..checkpoint import CheckpointError, load_strict, strip_prefix
from ..config import TimmConfig
from ..extras import require
from .aggregator import IMAGENET_MEAN, IMAGENET_STD, standardize
from .dinov2 import DinoV2

__all__ = ["TIMM_DINOV2", "FrameBackbone", "DinoV2Backbone", "TimmBackbone", "dinov2_to_timm", "timm_to_dinov2",
           "timm_state_dict", "spread_taps"]

#: timm's name of DINOv2 ViT-L/14 with 4 registers (VGGT's tokenizer architecture).
TIMM_DINOV2 = "vit_large_patch14_reg4_dinov2"

_DINOV2_ONLY = ("mask_token", "register_tokens", "cls_token", "pos_embed")
_TIMM_ONLY = ("reg_token", "cls_token", "pos_embed")


def spread_taps(depth: int, *, what: str = "a backbone") -> tuple[int, int, int, int]:
    """Four taps spread shallow to deep, as the DPT projector's resize ladder expects: (4, 11, 17, 23) for 24
    blocks (GeoUniPS's VGGT taps), otherwise (depth/4 − 1, depth/2 − 1, 3·depth/4 − 1, depth − 1), e.g.
    (2, 5, 8, 11) for 12 blocks (floor division)."""
    if depth == 24:
        return (4, 11, 17, 23)
    if depth < 4:
        raise ValueError(f"{what} needs at least 4 blocks for 4 taps, got {depth}")
    return (max(0, depth // 4 - 1), depth // 2 - 1, (3 * depth) // 4 - 1, depth - 1)


def dinov2_to_timm(state_dict: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """Original DINOv2 keys (:class:`~geoprior.branches.DinoV2`, Meta's files) -> timm ``VisionTransformer`` keys.

    With registers (timm's ``no_embed_class``): ``register_tokens`` -> ``reg_token``, ``cls_token`` +
    ``pos_embed[:, :1]`` -> ``cls_token`` (the sum our forward adds, so outputs agree exactly),
    ``pos_embed[:, 1:]`` -> ``pos_embed`` [1, g*g, C]. Without registers cls and pos_embed stay. ``mask_token``
    (unused at inference) is dropped; block, patch-embed and norm keys keep their names.
    """
    if "mask_token" not in state_dict or "cls_token" not in state_dict:
        raise CheckpointError("not a DINOv2 state dict: 'mask_token' / 'cls_token' missing")
    out = {k: v for k, v in state_dict.items() if k not in _DINOV2_ONLY}
    cls, pos = state_dict["cls_token"], state_dict["pos_embed"]
    if "register_tokens" in state_dict:
        out.update(cls_token=cls + pos[:, :1], reg_token=state_dict["register_tokens"], pos_embed=pos[:, 1:])
    else:
        out.update(cls_token=cls, pos_embed=pos)
    return out


def timm_to_dinov2(state_dict: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """timm DINOv2 keys -> original DINOv2 keys; the inverse of :func:`dinov2_to_timm` up to what timm does not keep.

    timm holds only the sum cls + its position entry: it becomes ``cls_token`` and the position entry is 0
    (the forward adds them, so outputs agree exactly). ``mask_token`` is 0 (unused at inference).
    """
    if "cls_token" not in state_dict or "mask_token" in state_dict:
        raise CheckpointError("not a timm ViT state dict: 'cls_token' missing or a DINOv2 'mask_token' present")
    out = {k: v for k, v in state_dict.items() if k not in _TIMM_ONLY}
    cls, pos = state_dict["cls_token"], state_dict["pos_embed"]
    if "reg_token" in state_dict:
        pos = torch.cat((pos.new_zeros(1, 1, pos.shape[-1]), pos), dim=1)
        out["register_tokens"] = state_dict["reg_token"]
    out.update(cls_token=cls, pos_embed=pos, mask_token=cls.new_zeros(1, cls.shape[-1]))
    return out


def timm_state_dict(state_dict: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """Any file's ViT weights as timm keys: DINOv2 keys (``mask_token``) are converted, a VGGT-1B file gives its
    tokenizer (``aggregator.patch_embed.*``), timm keys pass through. A leading ``module.`` is removed."""
    sd = strip_prefix(state_dict)
    if "aggregator.patch_embed.mask_token" in sd:
        prefix = "aggregator.patch_embed."
        sd = {k[len(prefix):]: v for k, v in sd.items() if k.startswith(prefix)}
    return dinov2_to_timm(sd) if "mask_token" in sd else sd


class FrameBackbone(nn.Module):
    """A :class:`~geoprior.branches.base.TokenBackbone` that standardises and encodes every image on its own
    (``mixes_frames`` False: the cost is linear in K, an image's tokens never depend on the others).

    Shapes: images [B, K, 3, H, W] in [0, 1] (H, W multiples of ``patch_size``), layers -> per layer
    [B, K, patch_start_idx + Np, token_dim]. Subclasses give :meth:`encode`.
    """

    mixes_frames = False
    token_dim: int
    patch_start_idx: int
    patch_size: int
    depth: int

    def __init__(self, mean: Sequence[float] = IMAGENET_MEAN, std: Sequence[float] = IMAGENET_STD) -> None:
        super().__init__()
        self.mean, self.std = tuple(mean), tuple(std)

    def encode(self, images: Tensor, layers: Sequence[int]) -> list[Tensor]:
        """Standardised images [N, 3, H, W] -> tokens [N, P, C] of each of ``layers`` (valid, in that order)."""
        raise NotImplementedError

    def forward(self, images: Tensor, layers: Sequence[int]) -> list[Tensor]:
        if images.ndim != 5 or images.shape[2] != 3:
            raise ValueError(f"expected images [B, K, 3, H, W], got {tuple(images.shape)}")
        B, K, _, H, W = images.shape
        p = self.patch_size
        if H % p or W % p:
            raise ValueError(f"image size {H}x{W} is not a multiple of the patch size {p}")
        wanted = [int(i) for i in layers]
        if not wanted or any(not 0 <= i < self.depth for i in wanted):
            raise ValueError(f"layer indices {wanted} out of range for depth {self.depth}")
        x = standardize(images, self.mean, self.std).flatten(0, 1)
        return [t.unflatten(0, (B, K)) for t in self.encode(x, wanted)]


class DinoV2Backbone(FrameBackbone):
    """Our :class:`~geoprior.branches.DinoV2` as a frame backbone (keys under ``backbone.``); token 0 is the CLS,
    then the registers (``patch_start_idx`` = 1 + registers). ``norm_taps``: taps pass the final LayerNorm."""

    def __init__(self, backbone: DinoV2, *, norm_taps: bool = True) -> None:
        super().__init__()
        self.backbone = backbone
        self.norm_taps = norm_taps
        self.token_dim, self.depth, self.patch_size = backbone.embed_dim, backbone.depth, backbone.patch_size
        self.patch_start_idx = 1 + backbone.num_register_tokens

    def encode(self, images: Tensor, layers: Sequence[int]) -> list[Tensor]:
        return self.backbone.intermediate_layers(images, layers, norm=self.norm_taps)


class TimmBackbone(FrameBackbone):
    """A timm ViT made by name (``timm.create_model(name, num_classes=0, dynamic_img_size=True, ...)``, keys under
    ``vit.`` in timm's names) as a frame backbone, standardised with the model's own mean/std.

    Tokens: timm's prefix tokens (CLS, registers) then the patches, row-major; ``patch_start_idx`` = their count.
    With :data:`TIMM_DINOV2` and weights converted by :func:`dinov2_to_timm` it gives exactly the tokens of
    :class:`DinoV2Backbone` (the same arithmetic, position-embedding resampling included).
    """

    def __init__(self, config: TimmConfig = TimmConfig(), *, device=None, dtype=None) -> None:
        timm = require("timm", f"a timm backbone ({config.name})")
        kwargs = dict(config.overrides, **({} if config.img_size is None else {"img_size": config.img_size}))
        with torch.device(device) if device is not None else nullcontext():  # on "meta": no memory, no init cost
            vit = timm.create_model(config.name, pretrained=config.pretrained, num_classes=0, dynamic_img_size=True,
                                    **kwargs)
        missing = [a for a in ("forward_intermediates", "blocks", "patch_embed", "num_prefix_tokens", "embed_dim")
                   if not hasattr(vit, a)]
        if missing:
            raise ValueError(f"timm model {config.name!r} is not a plain ViT (it lacks {', '.join(missing)})")
        cfg = getattr(vit, "pretrained_cfg", None) or {}
        super().__init__(cfg.get("mean", IMAGENET_MEAN), cfg.get("std", IMAGENET_STD))
        self.config = config
        self.vit = vit.to(dtype=dtype) if dtype is not None else vit
        patch = vit.patch_embed.patch_size
        self.patch_size = int(patch[0] if isinstance(patch, (tuple, list)) else patch)
        self.token_dim, self.depth = int(vit.embed_dim), len(vit.blocks)
        self.patch_start_idx = int(vit.num_prefix_tokens)

    def encode(self, images: Tensor, layers: Sequence[int]) -> list[Tensor]:
        taps = sorted(set(layers))
        outs = self.vit.forward_intermediates(images, indices=taps, norm=self.config.norm_taps, stop_early=True,
                                              output_fmt="NLC", intermediates_only=True,
                                              return_prefix_tokens=self.patch_start_idx > 0)
        if self.patch_start_idx:
            outs = [torch.cat((prefix, patches), dim=1) for patches, prefix in outs]
        by_layer = dict(zip(taps, outs))
        return [by_layer[i] for i in layers]

    def load_weights(self, state_dict: Mapping[str, Tensor], *, source: str = "state dict") -> None:
        """Load a file's ViT weights strictly (DINOv2, VGGT-1B or timm keys, see :func:`timm_state_dict`)."""
        load_strict(self.vit, timm_state_dict(state_dict), source=source)

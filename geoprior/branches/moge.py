"""MoGe's DINOv2 encoder (MoGe-1 / MoGe-2) as a frozen geometry backbone that sees one image at a time."""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path

from torch import Tensor

from ..checkpoint import CheckpointError, read_weights_file, state_dict_of
from ..config import MoGeConfig
from .dinov2 import DinoV2
from .vit import DinoV2Backbone, spread_taps

__all__ = ["MoGeBackbone", "MOGE_ENCODERS", "MOGE_VARIANTS", "moge_variant", "default_moge_layers", "read_moge_file",
           "moge_file_version", "moge_encoder_config", "filter_moge_backbone"]

# DINOv2 hub names used in MoGe's ``model_config`` -> (embed_dim, depth, num_heads).
MOGE_ENCODERS: dict[str, tuple[int, int, int]] = {
    "dinov2_vits14": (384, 12, 6),
    "dinov2_vitb14": (768, 12, 12),
    "dinov2_vitl14": (1024, 24, 16),
}


def _variant(version: int, encoder: str) -> MoGeConfig:
    dim, depth, heads = MOGE_ENCODERS[encoder]
    return MoGeConfig(version=version, embed_dim=dim, depth=depth, num_heads=heads)


# The released checkpoints: Ruicheng/moge-vitl, moge-2-vitl(-normal), moge-2-vitb-normal, moge-2-vits-normal.
MOGE_VARIANTS: dict[str, MoGeConfig] = {
    "moge1_vitl": _variant(1, "dinov2_vitl14"),
    "moge2_vitl": _variant(2, "dinov2_vitl14"),
    "moge2_vitb": _variant(2, "dinov2_vitb14"),
    "moge2_vits": _variant(2, "dinov2_vits14"),
}


def moge_variant(name: str, **overrides) -> MoGeConfig:
    """A named MoGe encoder configuration (``moge1_vitl``, ``moge2_vitl``, ``moge2_vitb``, ``moge2_vits``)."""
    try:
        return replace(MOGE_VARIANTS[name], **overrides)
    except KeyError:
        raise ValueError(f"unknown MoGe variant {name!r}; known: {', '.join(MOGE_VARIANTS)}") from None


def default_moge_layers(depth: int) -> tuple[int, int, int, int]:
    """The projector's four taps for a ``depth``-block MoGe encoder: :func:`~geoprior.branches.vit.spread_taps`
    ((4, 11, 17, 23) for 24 blocks, as GeoUniPS taps VGGT)."""
    return spread_taps(depth, what="a MoGe backbone")


class MoGeBackbone(DinoV2Backbone):
    """TokenBackbone over MoGe's DINOv2 ViT (no registers; key names of the ``backbone.*`` / ``encoder.backbone.*``
    entries of MoGe's ``model.pt``, under this module's ``backbone.``).

    Every image is standardised (ImageNet mean/std) and encoded on its own, so the cost is linear in K and the
    tokens of one image never depend on the others (``mixes_frames`` is False). At 518² (37×37 patches) this is
    exactly MoGe's own encoder path; other grids use MoGe's pos-embed resampling.

    Shapes: images [B, K, 3, H, W] in [0, 1] (H, W multiples of 14), layers -> per layer [B, K, 1 + Np, C]
    (token 0 is the normed CLS; ``patch_start_idx`` = 1).
    """

    def __init__(self, config: MoGeConfig = MoGeConfig(), *, device=None, dtype=None) -> None:
        super().__init__(DinoV2(config.embed_dim, config.depth, config.num_heads, mlp_ratio=config.mlp_ratio,
                                num_register_tokens=0, patch_size=config.patch_size, img_size=config.img_size,
                                pos_interp="legacy", device=device, dtype=dtype), norm_taps=config.norm_taps)
        self.config = config


# ------------------------------------------------------------------------------------------ MoGe files


_MOGE_BACKBONE = {1: "backbone.", 2: "encoder.backbone."}


def read_moge_file(path: str | Path) -> tuple[dict | None, dict[str, Tensor]]:
    """(``model_config`` or None, state dict) of a MoGe ``model.pt`` (``{'model_config', 'model'}``, read with
    ``weights_only=True`` and memory-mapped, so tensors nobody keeps are never read) or of a bare re-save."""
    obj = read_weights_file(path)
    config = None
    if isinstance(obj, Mapping) and isinstance(obj.get("model"), Mapping):
        config = obj.get("model_config")
        if config is not None and not isinstance(config, Mapping):
            raise CheckpointError(f"{path}: 'model_config' is a {type(config).__name__}, expected a dict")
        obj = obj["model"]
    if not isinstance(obj, Mapping) or not obj:
        raise CheckpointError(f"{path}: expected a MoGe file {{'model_config', 'model'}} or a mapping of tensors")
    return (dict(config) if config is not None else None), state_dict_of(obj, source=str(path))


def moge_file_version(state_dict: Mapping[str, Tensor], *, source: str = "state dict") -> int:
    """1 for MoGe-1 (``backbone.*``), 2 for MoGe-2 (``encoder.backbone.*``); raises on anything else."""
    found = [v for v, prefix in _MOGE_BACKBONE.items() if f"{prefix}cls_token" in state_dict]
    if len(found) != 1:
        raise CheckpointError(f"{source}: not a MoGe checkpoint: neither 'backbone.cls_token' (MoGe-1) nor "
                              f"'encoder.backbone.cls_token' (MoGe-2) found")
    return found[0]


def moge_encoder_config(model_config: Mapping | None, state_dict: Mapping[str, Tensor], *,
                        version: int | None = None, encoder=None, source: str = "state dict"):
    """The :class:`~geoprior.config.MoGeConfig` of a MoGe file: ``encoder`` if given (version set from the file),
    else the DINOv2 named in ``model_config`` (``encoder`` for MoGe-1, ``encoder.backbone`` for MoGe-2), else
    the sizes read off the tensors (head width 64, as in every DINOv2). ``version`` must agree with the file."""
    found = moge_file_version(state_dict, source=source)
    if version is not None and version != found:
        raise CheckpointError(f"{source}: asked for MoGe-{version}, but the file is MoGe-{found} "
                              f"(its backbone sits under '{_MOGE_BACKBONE[found]}')")
    if encoder is not None:
        return replace(encoder, version=found)
    prefix = _MOGE_BACKBONE[found]
    grid = int(round((state_dict[f"{prefix}pos_embed"].shape[1] - 1) ** 0.5))
    patch = int(state_dict[f"{prefix}patch_embed.proj.weight"].shape[-1])
    if model_config is not None:
        name = model_config.get("encoder")
        if found == 2 and isinstance(name, Mapping):
            name = name.get("backbone")
        if name not in MOGE_ENCODERS:
            raise CheckpointError(f"{source}: model_config names encoder {name!r}; supported: "
                                  f"{', '.join(MOGE_ENCODERS)} (pass encoder= for other sizes)")
        dim, depth, heads = MOGE_ENCODERS[name]
    else:
        dim = int(state_dict[f"{prefix}cls_token"].shape[-1])
        depth = 1 + max(int(k[len(prefix) + 7:].split(".")[0]) for k in state_dict if k.startswith(f"{prefix}blocks."))
        heads = max(1, dim // 64)
    return MoGeConfig(version=found, embed_dim=dim, depth=depth, num_heads=heads, patch_size=patch,
                      img_size=grid * patch)


def filter_moge_backbone(state_dict: Mapping[str, Tensor], version: int) -> dict[str, Tensor]:
    """MoGe ``model.pt`` state dict -> DINOv2 keys (``backbone.`` / ``encoder.backbone.`` removed); every head,
    neck and buffer entry is dropped. Raises when the file is not MoGe-``version``."""
    if version not in _MOGE_BACKBONE:
        raise ValueError(f"MoGe version must be 1 or 2, got {version!r}")
    if moge_file_version(state_dict) != version:
        raise CheckpointError(f"not a MoGe-{version} checkpoint: key '{_MOGE_BACKBONE[version]}cls_token' missing")
    prefix = _MOGE_BACKBONE[version]
    return {k[len(prefix):]: v for k, v in state_dict.items() if k.startswith(prefix)}


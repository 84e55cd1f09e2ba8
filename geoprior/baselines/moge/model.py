"""MoGe-1 and MoGe-2 models (official module trees and keys) with MoGe's own preprocessing and raw forward.

Outputs are in MoGe's OpenCV camera frame (x right, y down, z forward); :func:`geoprior.frames.opencv_to_diligent`
converts normals. ``infer``'s focal/shift recovery is not reproduced: normals need neither.
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ...branches.aggregator import IMAGENET_MEAN, IMAGENET_STD, standardize
from ...branches.dinov2 import DinoV2
from ...branches.moge import MOGE_ENCODERS
from .modules import ConvStack, MoGe1Head, uv_planes

__all__ = ["MoGeOutput", "MoGe1", "MoGe2", "load_moge"]

_BUFFERS = ("image_mean", "image_std")


@dataclass
class MoGeOutput:
    """Raw forward at the input size. points [B, H, W, 3] (affine-invariant, exp-remapped), mask [B, H, W] (MoGe-1:
    raw, threshold 0.5; MoGe-2: sigmoid), normal [B, H, W, 3] unit or None, metric_scale [B] or None. OpenCV frame.
    ``taps``: the backbone taps [B, h·w, C] (patches) and ``cls`` [B, C] per tap; ``head_input``: MoGe-1's first
    head map [B, dim_proj + 2, h, w] or MoGe-2's encoder map [B, dim_out, h, w]; ``grid``: (h, w)."""

    points: Tensor
    mask: Tensor
    normal: Tensor | None
    metric_scale: Tensor | None
    taps: list[Tensor]
    cls: list[Tensor]
    head_input: Tensor
    grid: tuple[int, int]


def _backbone(encoder: str | Mapping, **sizes) -> DinoV2:
    if sizes:
        dim, depth, heads = sizes["embed_dim"], sizes["depth"], sizes["num_heads"]
    elif encoder in MOGE_ENCODERS:
        dim, depth, heads = MOGE_ENCODERS[encoder]
    else:
        raise ValueError(f"unsupported MoGe encoder {encoder!r}; supported: {', '.join(MOGE_ENCODERS)}")
    return DinoV2(dim, depth, heads, num_register_tokens=0, pos_interp="legacy")


def _taps(backbone: DinoV2, x: Tensor, layers: list[int]) -> tuple[list[Tensor], list[Tensor]]:
    out = backbone.intermediate_layers(x, layers, norm=True)
    return [t[:, 1:] for t in out], [t[:, 0] for t in out]


def _remap_exp(points: Tensor) -> Tensor:
    xy, z = points.split([2, 1], dim=-1)
    z = z.exp()
    return torch.cat((xy * z, z), dim=-1)


class MoGe1(nn.Module):
    """MoGe-1 (``backbone.*``, ``head.*``). forward(image [B, 3, H, W] in [0, 1], num_tokens) -> :class:`MoGeOutput`.

    Preprocessing: bicubic (antialias) to √(N·196/(H·W))·(H, W), standardise, bilinear (antialias) down to
    multiples of 14; the head works at the bicubic size, outputs go bilinearly back to (H, W).
    """

    version = 1

    def __init__(self, *, encoder: str = "dinov2_vitl14", intermediate_layers: int | list[int] = 4,
                 dim_proj: int = 512, dim_upsample: list[int] = (256, 128, 64), dim_times_res_block_hidden: int = 2,
                 num_res_blocks: int = 2, last_conv_channels: int = 32, last_conv_size: int = 1,
                 remap_output: str = "exp", num_tokens_range: list[int] = (1200, 2500), backbone_sizes=None,
                 res_block_norm: str = "group_norm", last_res_blocks: int = 0, **ignored) -> None:
        super().__init__()
        if remap_output != "exp" or res_block_norm != "group_norm" or last_res_blocks != 0:
            raise ValueError(f"unsupported MoGe-1 options remap_output={remap_output!r}, res_block_norm="
                             f"{res_block_norm!r}, last_res_blocks={last_res_blocks} (released: 'exp', "
                             f"'group_norm', 0)")
        self.backbone = _backbone(encoder, **(backbone_sizes or {}))
        depth = self.backbone.depth
        n = intermediate_layers
        self.layers = list(range(depth - n, depth)) if isinstance(n, int) else [int(i) for i in n]
        self.num_tokens_range = tuple(num_tokens_range)
        self.head = MoGe1Head(len(self.layers), self.backbone.embed_dim, (3, 1), dim_proj=dim_proj,
                              dim_upsample=list(dim_upsample), dim_times_res_block_hidden=dim_times_res_block_hidden,
                              num_res_blocks=num_res_blocks, last_conv_channels=last_conv_channels,
                              last_conv_size=last_conv_size)

    def preprocess(self, image: Tensor, num_tokens: int) -> tuple[Tensor, tuple[int, int]]:
        """image [B, 3, H, W] -> (backbone input [B, 3, 14h, 14w] standardised, head image size (H', W'))."""
        H, W = image.shape[-2:]
        f = math.sqrt(num_tokens * 14**2 / (H * W))
        rh, rw = int(H * f), int(W * f)
        x = F.interpolate(image, (rh, rw), mode="bicubic", align_corners=False, antialias=True)
        x = standardize(x)
        x = F.interpolate(x, (rh // 14 * 14, rw // 14 * 14), mode="bilinear", align_corners=False, antialias=True)
        return x, (rh, rw)

    def forward(self, image: Tensor, num_tokens: int) -> MoGeOutput:
        H, W = image.shape[-2:]
        x, size = self.preprocess(image, num_tokens)
        grid = (x.shape[-2] // 14, x.shape[-1] // 14)
        taps, cls = _taps(self.backbone, x, self.layers)
        head_in = self.head.head_input(taps, grid, size[1] / size[0])
        points, mask = self.head(taps, grid, size)
        points = F.interpolate(points, (H, W), mode="bilinear", align_corners=False)
        mask = F.interpolate(mask, (H, W), mode="bilinear", align_corners=False)
        return MoGeOutput(_remap_exp(points.permute(0, 2, 3, 1)), mask.squeeze(1), None, None, taps, cls,
                          head_in, grid)


class MoGe2(nn.Module):
    """MoGe-2 (``encoder.*``, ``neck.*``, ``points_head.*``, ``mask_head.*``, optional ``normal_head.*`` and
    ``scale_head.*``). forward(image [B, 3, H, W] in [0, 1], num_tokens) -> :class:`MoGeOutput`.

    Token grid h = round(√(N/ar)), w = round(√(N·ar)) (ar = W/H); bilinear (antialias) to (14h, 14w), then
    standardise; heads output at 16h × 16w, resized bilinearly to (H, W).
    """

    version = 2

    def __init__(self, *, encoder: Mapping, neck: Mapping, points_head: Mapping, mask_head: Mapping,
                 normal_head: Mapping | None = None, scale_head: Mapping | None = None, remap_output: str = "exp",
                 num_tokens_range: list[int] = (1200, 3600), backbone_sizes=None, **ignored) -> None:
        super().__init__()
        if remap_output != "exp":
            raise ValueError(f"only remap_output='exp' is supported, got {remap_output!r}")
        self.encoder = nn.Module()
        self.encoder.backbone = _backbone(encoder["backbone"], **(backbone_sizes or {}))
        self.layers = [int(i) for i in encoder["intermediate_layers"]]
        dim = self.encoder.backbone.embed_dim
        self.encoder.output_projections = nn.ModuleList(nn.Conv2d(dim, encoder["dim_out"], 1) for _ in self.layers)
        self.num_tokens_range = tuple(num_tokens_range)
        self.neck = ConvStack(**neck)
        self.points_head = ConvStack(**points_head)
        self.mask_head = ConvStack(**mask_head)
        self.normal_head = ConvStack(**normal_head) if normal_head else None
        if scale_head:
            d = list(scale_head["dims"])
            layers: list[nn.Module] = []
            for i, (a, b) in enumerate(zip(d[:-1], d[1:])):
                layers += [nn.Linear(a, b)] + ([nn.ReLU()] if i < len(d) - 2 else [])
            self.scale_head: nn.Module | None = nn.Sequential(*layers)
        else:
            self.scale_head = None

    @staticmethod
    def token_grid(H: int, W: int, num_tokens: int) -> tuple[int, int]:
        ar = W / H
        return round(math.sqrt(num_tokens / ar)), round(math.sqrt(num_tokens * ar))

    def preprocess(self, image: Tensor, num_tokens: int) -> Tensor:
        """image [B, 3, H, W] -> standardised backbone input [B, 3, 14h, 14w]."""
        h, w = self.token_grid(*image.shape[-2:], num_tokens)
        x = F.interpolate(image, (14 * h, 14 * w), mode="bilinear", align_corners=False, antialias=True)
        return standardize(x)

    def forward(self, image: Tensor, num_tokens: int) -> MoGeOutput:
        H, W = image.shape[-2:]
        x = self.preprocess(image, num_tokens)
        grid = (x.shape[-2] // 14, x.shape[-1] // 14)
        taps, cls = _taps(self.encoder.backbone, x, self.layers)
        fmap = torch.stack([proj(t.transpose(1, 2).unflatten(2, grid))
                            for proj, t in zip(self.encoder.output_projections, taps)], dim=1).sum(dim=1)
        levels: list[Tensor | None] = [fmap, None, None, None, None]
        for lvl in range(5):
            uv = uv_planes(fmap.new_empty(fmap.shape[0], 0, grid[0] * 2**lvl, grid[1] * 2**lvl), W / H)
            levels[lvl] = uv if levels[lvl] is None else torch.cat((levels[lvl], uv), dim=1)
        neck = self.neck(levels)

        def head(module: nn.Module | None) -> Tensor | None:
            if module is None:
                return None
            return F.interpolate(module(neck)[-1], (H, W), mode="bilinear", align_corners=False)

        points, normal, mask = head(self.points_head), head(self.normal_head), head(self.mask_head)
        scale = self.scale_head(cls[-1]).squeeze(1).exp() if self.scale_head is not None else None
        if normal is not None:
            normal = F.normalize(normal.permute(0, 2, 3, 1), dim=-1)
        return MoGeOutput(_remap_exp(points.permute(0, 2, 3, 1)), mask.squeeze(1).sigmoid(), normal, scale, taps,
                          cls, fmap, grid)


def _strip_buffers(state_dict: Mapping[str, Tensor], prefix: str, source: str) -> dict[str, Tensor]:
    """Drop MoGe's ImageNet mean/std buffers after checking they hold the constants we use."""
    sd = dict(state_dict)
    for name, ref in zip(_BUFFERS, (IMAGENET_MEAN, IMAGENET_STD)):
        key = prefix + name
        if key not in sd:
            raise _error(f"{source}: missing buffer {key!r}")
        value = sd.pop(key).flatten().double()
        if value.shape != (3,) or not torch.allclose(value, torch.tensor(ref, dtype=torch.float64), atol=1e-6):
            raise _error(f"{source}: {key} = {value.tolist()} is not the ImageNet {name[6:]} {list(ref)}")
    return sd


def _error(msg: str):
    from ...checkpoint import CheckpointError

    return CheckpointError(msg)


def load_moge(path: str | Path, *, version: int | None = None, backbone_sizes: Mapping | None = None,
              model_config: Mapping | None = None) -> MoGe1 | MoGe2:
    """A whole MoGe model from its ``model.pt`` (``{'model_config', 'model'}``), loaded strictly (every key of the
    file used, none missing; problems named). ``backbone_sizes`` (embed_dim, depth, num_heads) overrides the ViT
    size the config names; ``model_config`` replaces a missing or wrong one. Returned in eval mode."""
    from ...branches.moge import moge_file_version, read_moge_file
    from ...checkpoint import load_strict

    config, state_dict = read_moge_file(path)
    config = dict(model_config or config or {})
    found = moge_file_version(state_dict, source=str(path))
    if version is not None and version != found:
        raise _error(f"{path}: asked for MoGe-{version}, but the file is MoGe-{found}")
    if not config:
        raise _error(f"{path}: no 'model_config' in the file; pass model_config=")
    if found == 1:
        model: nn.Module = MoGe1(**config, backbone_sizes=backbone_sizes)
        sd = _strip_buffers(state_dict, "", str(path))
    else:
        has_normal = any(k.startswith("normal_head.") for k in state_dict)
        if has_normal != bool(config.get("normal_head")):
            raise _error(f"{path}: model_config and tensors disagree on the normal head "
                         f"({'present' if has_normal else 'absent'} in the tensors)")
        model = MoGe2(**config, backbone_sizes=backbone_sizes)
        sd = _strip_buffers(state_dict, "encoder.", str(path))
    load_strict(model, sd, source=str(path))
    return model.eval()

"""MoGe's convolutional heads (key names as in microsoft/MoGe): the MoGe-1 upsampling head and MoGe-2's ConvStack."""
from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ...layers import view_plane_uv

__all__ = ["ResidualConvBlock", "MoGe1Head", "Resampler", "ConvStack", "uv_planes"]


def _conv3(cin: int, cout: int) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 3, padding=1, padding_mode="replicate")


def uv_planes(x: Tensor, aspect_ratio: float) -> Tensor:
    """The view-plane UV of x's grid as two channels, [B, 2, h, w] in x's dtype/device."""
    B, _, h, w = x.shape
    uv = view_plane_uv(w, h, aspect_ratio, dtype=x.dtype, device=x.device)
    return uv.permute(2, 0, 1).unsqueeze(0).expand(B, -1, -1, -1)


class ResidualConvBlock(nn.Module):
    """x + conv(relu(norm(conv(relu(norm(x)))))) with 3×3 replicate-padded convs (keys ``layers.{0,2,3,5}``).

    ``in_groups`` / ``hidden_groups`` = 0 means no norm there (MoGe-2). The skip adds the block input as is.
    Shapes: [B, C, h, w] -> [B, C, h, w].
    """

    def __init__(self, channels: int, hidden: int, *, in_groups: int = 1, hidden_groups: int = 0) -> None:
        super().__init__()
        self.layers = nn.Sequential(
            nn.GroupNorm(in_groups, channels) if in_groups else nn.Identity(), nn.ReLU(),
            _conv3(channels, hidden),
            nn.GroupNorm(hidden_groups, hidden) if hidden_groups else nn.Identity(), nn.ReLU(),
            _conv3(hidden, channels))

    def forward(self, x: Tensor) -> Tensor:
        return x + self.layers(x)


class MoGe1Head(nn.Module):
    """MoGe-1 head: taps -> summed 1×1 projections ‖ UV -> 3 × (ConvT×2, conv, residual blocks, ‖ UV) ->
    bilinear to the image size ‖ UV -> one conv stack per output (points 3, mask 1).

    Shapes: taps list of [B, h·w, C] patch tokens, grid (h, w), image_size (H, W) (the resized image the head
    works for) -> list of [B, c, H, W] raw outputs. :meth:`head_input` is the first map [B, dim_proj + 2, h, w].
    """

    def __init__(self, num_taps: int, dim_in: int, dim_out: Sequence[int] = (3, 1), *, dim_proj: int = 512,
                 dim_upsample: Sequence[int] = (256, 128, 64), dim_times_res_block_hidden: int = 2,
                 num_res_blocks: int = 2, last_conv_channels: int = 32, last_conv_size: int = 1) -> None:
        super().__init__()
        self.projects = nn.ModuleList(nn.Conv2d(dim_in, dim_proj, 1) for _ in range(num_taps))
        widths = [dim_proj, *dim_upsample]
        self.upsample_blocks = nn.ModuleList(
            nn.Sequential(
                nn.Sequential(nn.ConvTranspose2d(cin + 2, cout, 2, stride=2), _conv3(cout, cout)),
                *(ResidualConvBlock(cout, dim_times_res_block_hidden * cout,
                                    hidden_groups=dim_times_res_block_hidden * cout // 32)
                  for _ in range(num_res_blocks)))
            for cin, cout in zip(widths[:-1], widths[1:]))
        self.output_block = nn.ModuleList(
            nn.Sequential(_conv3(widths[-1] + 2, last_conv_channels), nn.ReLU(),
                          nn.Conv2d(last_conv_channels, c, last_conv_size, padding=last_conv_size // 2,
                                    padding_mode="replicate"))
            for c in dim_out)

    def head_input(self, taps: Sequence[Tensor], grid: tuple[int, int], aspect_ratio: float) -> Tensor:
        x = torch.stack([proj(t.transpose(1, 2).unflatten(2, grid)) for proj, t in zip(self.projects, taps)],
                        dim=1).sum(dim=1)
        return torch.cat((x, uv_planes(x, aspect_ratio)), dim=1)

    def forward(self, taps: Sequence[Tensor], grid: tuple[int, int], image_size: tuple[int, int]) -> list[Tensor]:
        H, W = image_size
        x = self.head_input(taps, grid, W / H)
        for i, block in enumerate(self.upsample_blocks):
            if i:
                x = torch.cat((x, uv_planes(x, W / H)), dim=1)
            x = block(x)
        x = F.interpolate(x, (H, W), mode="bilinear", align_corners=False)
        x = torch.cat((x, uv_planes(x, W / H)), dim=1)
        return [block(x) for block in self.output_block]


class Resampler(nn.Sequential):
    """×2 upsampler: ``conv_transpose`` (ConvT k2 s2, conv) or ``bilinear`` (upsample, conv);
    [B,Ci,h,w] -> [B,Co,2h,2w]."""

    def __init__(self, cin: int, cout: int, kind: str) -> None:
        if kind == "conv_transpose":
            super().__init__(nn.ConvTranspose2d(cin, cout, 2, stride=2), _conv3(cout, cout))
        elif kind == "bilinear":
            super().__init__(nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False), _conv3(cin, cout))
        else:
            raise ValueError(f"unsupported MoGe resampler {kind!r}; expected 'conv_transpose' or 'bilinear'")


class ConvStack(nn.Module):
    """MoGe-2 multi-level stack: level l adds ``input_blocks[l]`` (1×1) of its input, runs residual blocks,
    emits ``output_blocks[l]`` and resamples ×2 to level l+1. No norms (MoGe-2's configs).

    ``dim_in`` / ``dim_out`` may be one value (or None) for every level.
    Shapes: list of L inputs, level l [B, dim_in[l], h·2^l, w·2^l] (or None) -> list of L outputs.
    """

    def __init__(self, dim_in: Sequence[int | None], dim_res_blocks: Sequence[int], dim_out: Sequence[int | None],
                 resamplers: Sequence[str], num_res_blocks: Sequence[int], dim_times_res_block_hidden: int = 1,
                 **unused_norms) -> None:
        super().__init__()
        levels = len(dim_res_blocks)
        dim_in = list(dim_in) if isinstance(dim_in, Sequence) else [dim_in] * levels
        dim_out = list(dim_out) if isinstance(dim_out, Sequence) else [dim_out] * levels
        for key, value in unused_norms.items():
            if key not in ("res_block_in_norm", "res_block_hidden_norm") or value != "none":
                raise ValueError(f"unsupported ConvStack option {key}={value!r} (MoGe-2 uses no norms)")
        self.input_blocks = nn.ModuleList(nn.Conv2d(c, d, 1) if c is not None else nn.Identity()
                                          for c, d in zip(dim_in, dim_res_blocks))
        self.resamplers = nn.ModuleList(Resampler(a, b, k)
                                        for a, b, k in zip(dim_res_blocks[:-1], dim_res_blocks[1:], resamplers))
        self.res_blocks = nn.ModuleList(
            nn.Sequential(*(ResidualConvBlock(d, dim_times_res_block_hidden * d, in_groups=0) for _ in range(n)))
            for d, n in zip(dim_res_blocks, num_res_blocks))
        self.output_blocks = nn.ModuleList(nn.Conv2d(d, c, 1) if c is not None else nn.Identity()
                                           for c, d in zip(dim_out, dim_res_blocks))

    def forward(self, inputs: Sequence[Tensor | None]) -> list[Tensor]:
        outs: list[Tensor] = []
        x = None
        for level, res in enumerate(self.res_blocks):
            if inputs[level] is not None:
                feature = self.input_blocks[level](inputs[level])
                x = feature if x is None else x + feature
            x = res(x)
            outs.append(self.output_blocks[level](x))
            if level < len(self.resamplers):
                x = self.resamplers[level](x)
        return outs

"""Faithful minimal stand-ins for Uni MS-PS, for testing grafts without the upstream code; not the networks.

:class:`UniMSPSStandIn` is not Uni MS-PS: ``up_block{1,2,3}`` and ``output_block`` are the real layers (names,
shapes, LeakyReLU 0.1, the forward's concat order and the ``{"n", "loss"}`` output), while the encoder (PVTv2
blocks, light blocks) is reduced to one strided convolution and one attention pooling over the images per
stage, under the real ``patch_embed{i}`` / ``pool_block{i}`` names. :class:`UniMSPSDriverStandIn` mirrors the
driver's calling convention. Both classes set ``encoder_is_stand_in``, so
:func:`geoprior_adapters.uni_msps.load_uni_msps` loads only the decoder of a file by default (the file's
encoder is not this one).
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from geoprior.layers import PMA

__all__ = ["UniMSPSStandIn", "UniMSPSDriverStandIn"]


class _PatchEmbed(nn.Module):
    """3x3 conv (stride 1 or 2) + LayerNorm over channels. [B', C, H, W] -> [B', D, H/s, W/s]."""

    def __init__(self, cin: int, dim: int, stride: int, *, device=None, dtype=None) -> None:
        super().__init__()
        self.proj = nn.Conv2d(cin, dim, 3, stride=stride, padding=1, device=device, dtype=dtype)
        self.norm = nn.LayerNorm(dim, device=device, dtype=dtype)

    def forward(self, x: Tensor) -> Tensor:
        return self.norm(self.proj(x).permute(0, 2, 3, 1)).permute(0, 3, 1, 2)


class _PoolBlock(nn.Module):
    """Attention pooling over the N images of each pixel (stand-in for TransformerLayer_pooling).

    [B, N, D, h, w] -> [B, D, h, w]. Mirrors upstream ``Transformer_8.forward_stage``: the input is
    ``x.permute(0, 3, 4, 1, 2).reshape(-1, N, D)``, a *non-contiguous view* when B = 1 (always at inference),
    which the attention's ``fc_k`` / ``fc_v`` read raw; CPU ``Linear`` on such an input folds it into one
    matrix product only when the weight requires grad, so the output depends (by ~1e-6) on the flags.
    """

    def __init__(self, dim: int, num_heads: int = 4, *, device=None, dtype=None) -> None:
        super().__init__()
        self.pma = PMA(dim, num_heads, 1, dim_feedforward=2 * dim, device=device, dtype=dtype)

    def forward(self, x: Tensor) -> Tensor:
        B, N, D, h, w = x.shape
        pooled = self.pma(x.permute(0, 3, 4, 1, 2).reshape(B * h * w, N, D))  # [B h w, 1, D]
        return pooled.view(B, h, w, D).permute(0, 3, 1, 2)


class UniMSPSStandIn(nn.Module):
    """Minimal ``Transformer_8`` with the real decoder (see the module docstring).

    forward(x = (inputs [B, N, c_in, H, W], mask [B, 1, H, W] bool, True = background)) ->
    {"n": unit normals [B, 3, H, W] (0 on the background), "loss": []}; H, W multiples of 8.
    """

    #: Its encoder is not the real one: a file's encoder tensors do not fit it (the loader's default).
    encoder_is_stand_in = True

    def __init__(self, c_in: int = 3, dims: Sequence[int] = (64, 128, 256, 512), *, device=None, dtype=None) -> None:
        super().__init__()
        f = {"device": device, "dtype": dtype}
        self.num_stages = len(dims)
        for i, d in enumerate(dims):
            setattr(self, f"patch_embed{i + 1}",
                    _PatchEmbed(c_in if i == 0 else dims[i - 1], d, 1 if i == 0 else 2, **f))
            setattr(self, f"pool_block{i + 1}", _PoolBlock(d, **f))
        rev = [0, *dims[::-1]]  # up_block{i+1}: (previous output + pool) -> next pool's width
        for i in range(self.num_stages - 1):
            up = nn.ConvTranspose2d(rev[i] + rev[i + 1], rev[i + 1], 4, stride=2, padding=1, **f)
            setattr(self, f"up_block{i + 1}", nn.Sequential(up, nn.LeakyReLU(0.1)))
        self.output_block = nn.Conv2d(rev[-2] + dims[0], 3, 3, padding=1, **f)

    def forward(self, x: tuple[Tensor, Tensor]) -> dict:
        inputs, mask = x
        B, N = inputs.shape[:2]
        feats, pools = inputs.flatten(0, 1), []
        for i in range(self.num_stages):
            feats = getattr(self, f"patch_embed{i + 1}")(feats)
            pools.append(getattr(self, f"pool_block{i + 1}")(feats.unflatten(0, (B, N))))
        pools = pools[::-1]
        y = pools[0]
        for i in range(self.num_stages - 1):
            y = torch.cat((getattr(self, f"up_block{i + 1}")(y), pools[i + 1]), dim=1)
        normal = F.normalize(self.output_block(y), p=2, dim=1)
        return {"n": normal.masked_fill(mask, 0), "loss": []}


class UniMSPSDriverStandIn(nn.Module):
    """Minimal ``Transformer_multi_res_7``: ``Net_first`` (c_in channels) and ``Net_stage`` (c_in + 3: RGB ⊕ the
    previous scale's normal), run coarse to fine by ``process(x, nb_stage)``.

    ``x = {"imgs": [B, c_in, N, H, W], "mask": [B, 1, H, W] bool (True = object)}`` -> ``{"n": [B, 3, H, W]}``
    (unit normals, 0 on the background); H = W = 32 * 2**(nb_stage - 1). Mirrors upstream in what a graft
    meets: stage i runs at H / 2**(nb_stage - 1 - i) (inputs halved by 2x2 averaging; the mask, inverted to
    True = background, grows by "any"), the previous normal is resized (bilinear, align_corners=True),
    renormalised and concatenated after the image channels, and the stage network is called as
    ``self.Net_first.forward([imgs, mask])`` / ``self.Net_stage.forward(...)`` -- directly, so module hooks on
    the stage networks never run. Parameters stay trainable (upstream inference only uses ``torch.no_grad()``).
    Omitted: the 256² patch loop of stages >= ``initial_stage_number`` (4), each patch being one more
    ``Net_stage.forward`` call, and the numpy / OpenCV round trip of the resizes. ``forward`` runs ``process``
    (upstream's own ``forward`` is not usable: it calls ``prepareInputs`` without its arguments).
    """

    #: Its encoder is not the real one: a file's encoder tensors do not fit it (the loader's default).
    encoder_is_stand_in = True

    def __init__(self, c_in: int = 3, dims: Sequence[int] = (64, 128, 256, 512), *, device=None, dtype=None) -> None:
        super().__init__()
        self.Net_first = UniMSPSStandIn(c_in, dims, device=device, dtype=dtype)
        self.Net_stage = UniMSPSStandIn(c_in + 3, dims, device=device, dtype=dtype)

    @staticmethod
    def _levels(x: Mapping[str, Tensor], nb_stage: int) -> list[tuple[Tensor, Tensor]]:
        imgs = torch.moveaxis(x["imgs"], 2, 0)  # [N, B, c, H, W], as upstream's prepareInputs
        background = ~x["mask"]
        levels = [(imgs, background)]
        for _ in range(nb_stage - 1):
            imgs = F.avg_pool2d(imgs.flatten(0, 1), 2).unflatten(0, imgs.shape[:2])
            background = F.avg_pool2d(background.float(), 2) > 0
            levels.append((imgs, background))
        return levels[::-1]

    def forward_stage(self, imgs: Tensor, mask: Tensor, index_scale: int, normal: Tensor | None) -> Tensor:
        """One scale: imgs [N, B, c, h, w], mask [B, 1, h, w] (True = background) -> unit normals [B, 3, h, w]."""
        if index_scale > 0:
            normal = F.interpolate(normal.detach(), size=imgs.shape[-2:], mode="bilinear", align_corners=True)
            normal = F.normalize(normal, 2, 1)
            imgs = torch.cat((imgs, normal.expand(imgs.shape[0], -1, -1, -1, -1)), dim=2)
        temp = imgs.permute(1, 0, 2, 3, 4)  # [B, N, c, h, w]
        net = self.Net_first if index_scale == 0 else self.Net_stage
        pred = net.forward([temp, mask])  # direct call, as upstream: bypasses the stage network's hooks
        return F.normalize(pred["n"], 2, 1)

    def process(self, x: Mapping[str, Tensor], nb_stage: int) -> dict:
        normal, mask = None, None
        for i, (imgs, mask) in enumerate(self._levels(x, nb_stage)):
            normal = self.forward_stage(imgs, mask, i, normal)
        return {"n": F.normalize(normal, 2, 1).masked_fill(mask, 0)}

    def forward(self, x: Mapping[str, Tensor], nb_stage: int) -> dict:
        return self.process(x, nb_stage)

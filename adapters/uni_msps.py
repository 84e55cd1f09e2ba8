"""Uni MS-PS adapter: concatenate geometry into the per-pixel convolutional decoder (baselines.md §3, attachment a).

Uni MS-PS (``Transformer_8``, one per scale in ``Transformer_multi_res_7``) pools its per-image encoder
features over the images into p1 64@H, p2 128@H/2, p3 256@H/4, p4 512@H/8 and decodes them with
``up_block{1,2,3}`` (ConvTranspose2d 4/2/1 + LeakyReLU, each followed by a concat with the next pool) and
``output_block`` (3x3 conv -> 3). No normalisation sits in front of these convolutions, so zero-initialised
new input channels are exact. ``site`` picks where the geometry map is concatenated:

==============  =========  ===================================  ===================
site            scale      widened layer                        default in-width
==============  =========  ===================================  ===================
``up_block2``   H/4        ``up_block2.0`` (ConvTranspose2d)    768 -> 768 + C
``up_block3``   H/2        ``up_block3.0`` (ConvTranspose2d)    384 -> 384 + C
``output_block``  H        ``output_block`` (Conv2d)            192 -> 192 + C
==============  =========  ===================================  ===================

The decoder has no image axis, so the geometry map is the mean over the K images of the branch's maps
(the images of a PS stack share one viewpoint). A forward pre-hook on the host computes it from the
first three input channels (RGB; Net_stage / calibrated nets carry more) once per call; a pre-hook on the
site appends it. For the multi-scale model graft each per-scale network (``Net_first``, ``Net_stage``):
the driver calls them per scale and per 256 patch, and each call gets the geometry of its own input.

:class:`UniMSPSStandIn` is a *faithful minimal stand-in*, not Uni MS-PS: ``up_block{1,2,3}`` and
``output_block`` are the real layers (names, shapes, LeakyReLU 0.1, the forward's concat order and the
``{"n", "loss"}`` output), while the encoder (PVTv2 blocks, light blocks) is reduced to one strided
convolution and one attention pooling over the images per stage, under the real ``patch_embed{i}`` /
``pool_block{i}`` names.
"""
from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from geoprior.checkpoint import CheckpointError, load_strict, read_state_dict, strip_prefix
from geoprior.layers import PMA

from .grafting import GraftedNetwork
from .widen import get_module, memory_format_of, widen_module

__all__ = ["UniMSPSStandIn", "GraftedUniMSPS", "graft", "filter_uni_msps", "load_uni_msps", "SITES",
           "DECODER_PREFIXES"]

SITES: dict[str, str] = {"up_block2": "up_block2.0", "up_block3": "up_block3.0", "output_block": "output_block"}
DECODER_PREFIXES = ("up_block1.", "up_block2.", "up_block3.", "output_block.")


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

    [B, N, D, h, w] -> [B, D, h, w].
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

    def __init__(self, c_in: int = 3, dims: Sequence[int] = (64, 128, 256, 512), *, device=None, dtype=None) -> None:
        super().__init__()
        f = {"device": device, "dtype": dtype}
        self.num_stages = len(dims)
        for i, d in enumerate(dims):
            setattr(self, f"patch_embed{i + 1}", _PatchEmbed(c_in if i == 0 else dims[i - 1], d, 1 if i == 0 else 2, **f))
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


class GraftedUniMSPS(GraftedNetwork):
    """A ``Transformer_8`` (real or stand-in) + geometry at one decoder ``site``; ``forward`` is the host's.

    New key: ``host.<widened layer>.weight_extra`` (e.g. ``host.up_block2.0.weight_extra`` [C, 256, 4, 4]).
    """

    def __init__(self, net: nn.Module, geometry: nn.Module, *, site: str = "up_block2",
                 geometry_resolution: int | tuple[int, int] = 518, train_baseline: bool = False,
                 input_scaling: str = "max") -> None:
        if site not in SITES:
            raise ValueError(f"unknown site {site!r}; expected one of {sorted(SITES)}")
        get_module(net, site)
        widen_module(net, SITES[site], int(geometry.out_channels))
        super().__init__(net, geometry, geometry_resolution=geometry_resolution, train_baseline=train_baseline,
                         input_scaling=input_scaling)
        self.site = site
        self._maps: Tensor | None = None
        self._hook(net, self._compute_geometry, pre=True)
        self._hook(net, self._release)
        self._hook(get_module(net, site), self._append_geometry, pre=True)

    def _compute_geometry(self, module, args: tuple, kwargs: dict):
        x = args[0] if args else next(iter(kwargs.values()))
        inputs = x[0]  # [B, N, c_in, H, W]
        self._maps = self.geometry_maps(inputs[:, :, :3]).mean(dim=1)  # [B, C, h, w]
        return None

    def _release(self, module, args: tuple, kwargs: dict, out):
        self._maps = None
        return None

    def _append_geometry(self, module, args: tuple, kwargs: dict):
        if self._maps is None:
            raise RuntimeError(f"{self.site} was called outside the host's forward; call the grafted network "
                               "(or its host) so the geometry of the current input is computed first")
        y = args[0]
        maps = F.interpolate(self._maps, size=y.shape[-2:], mode="bilinear", align_corners=False).to(y.dtype)
        maps = maps.contiguous(memory_format=memory_format_of(y))  # keep the host's layout through the concat
        return (torch.cat((y, maps), dim=1), *args[1:]), kwargs


def graft(net: nn.Module, branch: nn.Module, *, site: str = "up_block2",
          geometry_resolution: int | tuple[int, int] = 518, train_baseline: bool = False,
          input_scaling: str = "max", inplace: bool = False) -> GraftedUniMSPS:
    """Graft ``branch`` onto one Uni MS-PS ``Transformer_8`` at ``site`` (see the table above).

    Inputs of any size are resized to ``geometry_resolution`` (a multiple of 14) for the branch; the mean map
    is resized to the site's grid. ``inplace=False`` deep-copies ``net``.
    """
    return GraftedUniMSPS(net if inplace else copy.deepcopy(net), branch, site=site,
                          geometry_resolution=geometry_resolution, train_baseline=train_baseline,
                          input_scaling=input_scaling)


def filter_uni_msps(state_dict: Mapping[str, Tensor], sub_network: str | None = None) -> dict[str, Tensor]:
    """Uni MS-PS weights -> ``Transformer_8`` keys. ``sub_network`` ("Net_first" / "Net_stage") selects one
    network of a ``Transformer_multi_res_7`` file by its key prefix. Raises without ``output_block.weight``."""
    sd = state_dict
    for wrapper in ("state_dict", "model"):
        if wrapper in sd and isinstance(sd[wrapper], Mapping):
            sd = sd[wrapper]
    sd = strip_prefix(sd)
    if sub_network is not None:
        prefix = sub_network.rstrip(".") + "."
        sd = {k[len(prefix):]: v for k, v in sd.items() if k.startswith(prefix)}
    if "output_block.weight" not in sd:
        hint = "" if sub_network else " (a multi-scale file needs sub_network='Net_first' or 'Net_stage')"
        raise CheckpointError(f"not a Uni MS-PS Transformer_8 state dict: 'output_block.weight' missing{hint}")
    return sd


def load_uni_msps(model: nn.Module, path_or_state: str | Path | Mapping[str, Tensor], *,
                  sub_network: str | None = None) -> nn.Module:
    """Load Uni MS-PS weights strictly; into the stand-in only the decoder keys (``up_block*``, ``output_block``)
    apply, since its encoder is not the real one."""
    raw = dict(path_or_state) if isinstance(path_or_state, Mapping) else read_state_dict(path_or_state)
    sd = filter_uni_msps(raw, sub_network)
    host = model.host if isinstance(model, GraftedNetwork) else model
    stand_in = isinstance(host, UniMSPSStandIn)
    if isinstance(model, GraftedNetwork):
        if stand_in:
            sd = {k: v for k, v in sd.items() if k.startswith(DECODER_PREFIXES)}
            own = host.state_dict()
            sd.update({k: v for k, v in own.items() if not k.startswith(DECODER_PREFIXES)})
        return model.load_baseline_state_dict(sd)
    if stand_in:
        sd = {k: v for k, v in sd.items() if k.startswith(DECODER_PREFIXES)}
        sd.update({k: v for k, v in model.state_dict().items() if not k.startswith(DECODER_PREFIXES)})
    return load_strict(model, sd, source="Uni MS-PS checkpoint")

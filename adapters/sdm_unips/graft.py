"""Graft a geometry branch onto SDM-UniPS: GLC 256 -> 256 + C channels at H/4 (baselines.md §1.6).

The host's forward is untouched. A forward hook on ``image_encoder`` appends the geometry maps of the
masked images (per object, resized to ``geometry_resolution``, then to the GLC grid H/4) to the GLC; the
official smoothing and ``grid_sample`` are channel-agnostic, so the first decoder concat becomes
[RGB 3, GLC 256, geometry C] and only ``glc_upsample.comm.enc.0.mab`` must grow (259 -> 259 + C, split
LayerNorm, zero columns). With ``widen_aggregation`` a hook on ``glc_upsample`` also forwards the geometry
slice, so the second concat is [RGB, upsampled 256, geometry C] into a widened
``glc_aggregation.aggregation.enc.0.mab``.
"""
from __future__ import annotations

import torch
from torch import Tensor, nn

from ..grafting import AGGREGATION_BLOCK, UPSAMPLE_BLOCK, GraftedNetwork, split_counts, widen_glc_consumers

__all__ = ["GraftedSDMUniPS", "graft", "UPSAMPLE_BLOCK", "AGGREGATION_BLOCK"]

_REQUIRED = ("image_encoder", "glc_upsample", "glc_aggregation", "regressor", UPSAMPLE_BLOCK, AGGREGATION_BLOCK)


class GraftedSDMUniPS(GraftedNetwork):
    """SDM-UniPS ``Net`` (official object or :class:`geoprior.baselines.SDMUniPSNet`) + geometry branch.

    ``forward`` = the host's forward: (I, M, nImgArray, decoder_resolution, canonical_resolution, ...) ->
    the host's outputs. New keys: ``host.glc_upsample.comm.enc.0.mab.{fc_q,fc_k,fc_v}.weight_extra``,
    ``...ln0.{weight,bias}_extra`` (and the same under ``glc_aggregation`` when widened).
    """

    def __init__(self, net: nn.Module, geometry: nn.Module, *, geometry_resolution: int | tuple[int, int] = 518,
                 widen_aggregation: bool = False, train_baseline: bool = False, input_scaling: str = "max") -> None:
        base_in = widen_glc_consumers(net, _REQUIRED, int(geometry.out_channels), widen_aggregation=widen_aggregation)
        super().__init__(net, geometry, geometry_resolution=geometry_resolution, train_baseline=train_baseline,
                         input_scaling=input_scaling)
        self.base_in, self.widen_aggregation = base_in, widen_aggregation
        self._hook(net.image_encoder, self._append_geometry)
        if widen_aggregation:
            self._hook(net.glc_upsample, self._pass_geometry_on)

    def _append_geometry(self, module: nn.Module, args: tuple, kwargs: dict, glc: Tensor) -> Tensor:
        """image_encoder(data [sum N, 4, H, W], nImgArray, c) -> GLC [sum N, 256, h, w] becomes [sum N, 256 + C, h, w]."""
        data = args[0] if args else kwargs.get("x", kwargs.get("data"))
        num_images = args[1] if len(args) > 1 else kwargs["nImgArray"]
        counts = split_counts(num_images, data.shape[0])
        maps = [self.geometry_maps(part[None, :, :3], glc.shape[-2:])[0] for part in data.split(counts)]
        return torch.cat((glc, torch.cat(maps).to(glc.dtype)), dim=1)

    def _pass_geometry_on(self, module: nn.Module, args: tuple, kwargs: dict, out: Tensor) -> Tensor:
        """glc_upsample([m, N, 259 + C]) -> [m, N, 256] becomes [m, N, 256 + C] (its geometry slice appended)."""
        x = args[0] if args else next(iter(kwargs.values()))
        return torch.cat((out, x[..., self.base_in:]), dim=-1)


def graft(net: nn.Module, branch: nn.Module, *, geometry_resolution: int | tuple[int, int] = 518,
          widen_aggregation: bool = False, train_baseline: bool = False, input_scaling: str = "max",
          inplace: bool = False) -> GraftedSDMUniPS:
    """Graft ``branch`` (a GeometryBranch) onto an SDM-UniPS ``net``; exact baseline output at initialisation.

    ``geometry_resolution``: side the images are resized to for the branch (a multiple of 14; 518 for VGGT).
    ``inplace=False`` deep-copies ``net`` first, so the original stays a usable reference.
    """
    import copy

    return GraftedSDMUniPS(net if inplace else copy.deepcopy(net), branch, geometry_resolution=geometry_resolution,
                           widen_aggregation=widen_aggregation, train_baseline=train_baseline,
                           input_scaling=input_scaling)

"""Graft a geometry branch onto SDM-UniPS: GLC 256 -> 256 + C channels at H/4 (baselines.md §1.6).

The host's forward is untouched. A forward hook on ``image_encoder`` appends the geometry maps of the
masked images (per object, resized to ``geometry_resolution``, then to the GLC grid H/4) to the GLC, in the
GLC's dtype and memory format; the official smoothing and ``grid_sample`` are channel-agnostic, so the first
decoder concat becomes [RGB 3, GLC 256, geometry C] and only ``glc_upsample.comm.enc.0.mab`` must grow
(259 -> 259 + C, split LayerNorm, zero columns). With ``widen_aggregation`` a hook on ``glc_upsample`` also
forwards the geometry slice, so the second concat is [RGB, upsampled 256, geometry C] into a widened
``glc_aggregation.aggregation.enc.0.mab``. What is shared with LINO-UniPS lives in :mod:`..glc_graft`.
"""
from __future__ import annotations

from torch import nn

from ..glc_graft import AGGREGATION_BLOCK, UPSAMPLE_BLOCK, GLCGraft
from ..grafting import build_graft, split_counts

__all__ = ["GraftedSDMUniPS", "graft", "UPSAMPLE_BLOCK", "AGGREGATION_BLOCK"]


class GraftedSDMUniPS(GLCGraft):
    """SDM-UniPS ``Net`` (official object or :class:`geoprior.baselines.SDMUniPSNet`) + geometry branch.

    ``forward`` = the host's forward: (I, M, nImgArray, decoder_resolution, canonical_resolution, ...) ->
    the host's outputs. New keys: see :class:`GLCGraft`.
    """

    def _image_counts(self, args: tuple, kwargs: dict, total: int) -> list[int]:
        return split_counts(args[1] if len(args) > 1 else kwargs["nImgArray"], total)

    def _add_decoder_hooks(self, net: nn.Module) -> None:
        if self.widen_aggregation:
            self._hook(net.glc_upsample, self._pass_geometry_on)


def graft(net: nn.Module, branch: nn.Module, *, geometry_resolution: int | tuple[int, int] = 518,
          widen_aggregation: bool = False, train_baseline: bool = False, input_scaling: str = "max",
          inplace: bool = False) -> GraftedSDMUniPS:
    """Graft ``branch`` (a GeometryBranch) onto an SDM-UniPS ``net``; exact baseline output at initialisation.

    ``geometry_resolution``: side the images are resized to for the branch (a multiple of 14; 518 for VGGT).
    ``inplace=False`` deep-copies ``net`` first, so the original stays a usable reference. The host's
    ``requires_grad`` flags are left as they are (see :class:`~geoprior_adapters.GraftedNetwork`).
    """
    return build_graft(GraftedSDMUniPS, net, branch, inplace=inplace,  # type: ignore[return-value]
                       geometry_resolution=geometry_resolution, input_scaling=input_scaling,
                       widen_aggregation=widen_aggregation, train_baseline=train_baseline)

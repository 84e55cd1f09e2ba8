"""The geometry priors alone as normal estimators ("does GeoUniPS just copy its backbone?", Supp. 2.6, Table 4).

Both baselines see what GeoUniPS's geometry branch sees: the official crop around the mask, masked, resized to
``resolution``² (518). ``vggt-depth``: VGGT's depth of the reference frame (all K images go through VGGT) ->
normals by unprojection with VGGT's FoV (or a given focal length). ``moge-normal``: MoGe on the reference image
alone; its normal head when the file has one (MoGe-2-normal), else normals of its point map. Every output is
converted to the DiLiGenT frame (x right, y up, z toward the camera) and pasted back into the full frame.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from geoprior.depth_normals import point_map_normals
from geoprior.frames import opencv_to_diligent
from geoprior.predict import prepare_images, uncrop_prediction

__all__ = ["PriorBaseline", "PriorResult"]


@dataclass
class PriorResult:
    """normals [H, W, 3] float32 (DiLiGenT frame, 0 where invalid), mask [H, W] bool, indices [K] images used."""

    normals: np.ndarray
    mask: np.ndarray
    indices: np.ndarray


class PriorBaseline:
    """A :class:`~geoprior.baselines.vggt_depth.VGGTDepth` or MoGe model (:func:`~geoprior.baselines.moge.load_moge`)
    wrapped for object stacks. ``focal``: focal length in pixels of the original images (VGGT only; default: VGGT's
    own FoV). ``predict(images [N, H, W, 3], mask [H, W] | None, seed, max_images)`` -> :class:`PriorResult`."""

    def __init__(self, model: nn.Module, *, resolution: int = 518, focal: float | None = None) -> None:
        from geoprior.baselines.vggt_depth import VGGTDepth

        self.model = model.eval()
        self.is_vggt = isinstance(model, VGGTDepth)
        if focal is not None and not self.is_vggt:
            raise ValueError("focal applies to the vggt-depth baseline only (MoGe's normals need none)")
        self.resolution = resolution
        self.focal = focal

    @property
    def name(self) -> str:
        return "vggt-depth" if self.is_vggt else "moge-normal"

    def _normals(self, x: torch.Tensor, mask: torch.Tensor, focal: tuple[float, float] | None) -> torch.Tensor:
        """x [1, K, 3, r, r] masked, mask [r, r] bool -> DiLiGenT normals [r, r, 3] of the reference frame."""
        if self.is_vggt:
            normals, valid = self.model.normals(x, mask[None, None], focal=focal)
            return normals[0, 0] * valid[0, 0, ..., None]
        r = self.resolution
        out = self.model(x[:, 0], (r // 14) ** 2)
        if out.normal is not None:
            n = opencv_to_diligent(out.normal[0])
            return n * mask[..., None]
        n, valid = point_map_normals(out.points[0], mask)
        return opencv_to_diligent(n) * valid[..., None]

    @torch.inference_mode()
    def predict(self, images: np.ndarray, mask: np.ndarray | None = None, *, seed: int = 0,
                max_images: int | None = None) -> PriorResult:
        prepared = prepare_images(images, mask, max_images=max_images, seed=seed)
        param = next(self.model.parameters())
        x = torch.from_numpy(prepared.images).permute(0, 3, 1, 2).to(param)  # [K, 3, h, h]
        m = torch.from_numpy(prepared.mask).to(param)
        r = self.resolution
        x = F.interpolate((x * m)[None].flatten(0, 1), size=(r, r), mode="bilinear", align_corners=False)[None]
        m_r = F.interpolate(m[None, None], size=(r, r), mode="nearest")[0, 0] > 0.5
        focal = None
        if self.focal is not None:
            r_s, r_e, c_s, c_e = prepared.roi
            top, bottom, left, right = prepared.pad
            focal = (self.focal * r / (c_e - c_s + left + right), self.focal * r / (r_e - r_s + top + bottom))
        normals = self._normals(x, m_r, focal).float().cpu().numpy()
        full, valid = uncrop_prediction(normals, prepared)
        return PriorResult(full, valid, prepared.indices)

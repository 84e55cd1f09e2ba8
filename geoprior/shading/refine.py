"""``refine_with_shading``, the explicit switch (``--refine-shading``): the uncalibrated stage applied regardless.

The stage itself (robust rank-3 factorisation, integrability to the GBR family, the network's normals and the
highlights to one member, the auto decision) lives in :mod:`geoprior.shading`; this module keeps the older
names: ``refine_with_shading(images, mask, prior)`` is ``uncalibrated_ps(images, mask, prior, mode="on")``.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from geoprior.shading import MIN_IMAGES, UncalibratedResult, uncalibrated_ps

__all__ = ["MIN_REFINE_IMAGES", "ShadingRefinement", "refine_with_shading"]

#: Fewer images than this return the prior (the stage's :data:`geoprior.shading.MIN_IMAGES`).
MIN_REFINE_IMAGES = MIN_IMAGES
#: The result of :func:`refine_with_shading` (:class:`geoprior.shading.UncalibratedResult`).
ShadingRefinement = UncalibratedResult


def refine_with_shading(images: np.ndarray, mask: np.ndarray, prior: np.ndarray, *,
                        depth_scale: Literal["prior", "highlights"] = "highlights") -> UncalibratedResult:
    """The stage on ``images`` [K, H, W, 3] / [K, H, W], ``mask`` [H, W], ``prior`` [H, W, 3], applied whenever
    something could be fitted (mode "on"); see :func:`geoprior.shading.uncalibrated_ps`."""
    return uncalibrated_ps(images, mask, prior, mode="on", depth_scale=depth_scale)

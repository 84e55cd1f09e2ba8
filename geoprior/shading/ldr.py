"""The depth scale from local diffuse reflectance maxima (after Papadhimitri & Favaro 2013): where an image's
diffuse shading peaks, the normal points at its light.

A GBR map that keeps the prior's (mu, nu) only scales depth: normals (n1, n2, n3 / s), lights (l1, l2, s l3),
with tilts kept. The pixels where an image's fitted (diffuse, rank-3) shading is brightest are found in the
shading itself, which no GBR map changes; there the normal's elevation must be the light's, which fixes s per
image in closed form (the median over the images is taken). Shading brightest because of a bright albedo
rather than an aligned normal makes the cue loose; it needs no highlights.
"""

from __future__ import annotations

import numpy as np

from geoprior.shading.factor import unit

__all__ = ["ldr_depth_scale"]


def ldr_depth_scale(b: np.ndarray, lights: np.ndarray, *, share: float = 1 / 300,
                    scales: tuple[float, float] = (1 / 3, 3.0)) -> float | None:
    """Depth scale s from pseudo-normals b [P, 3] and lights [3, K] (b @ lights the diffuse fit): per image, the
    mean unit normal of the ``share`` brightest fitted pixels must have the light's slope, n3 / |n12| / s =
    s l3 / |l12|, so s^2 = (n3 / |n12|) (|l12| / l3). The median over images, clipped to ``scales``; None when
    no image gives a usable estimate (light or peak normal at the pole or below the horizon)."""
    shading = b @ lights  # [P, K]
    count = min(max(5, int(len(b) * share)), len(b))
    top = np.argpartition(shading, -count, axis=0)[-count:]  # [count, K]
    peaks = unit(unit(b)[top].mean(axis=0))  # [K, 3]
    light = lights.T
    peak_side, light_side = np.linalg.norm(peaks[:, :2], axis=1), np.linalg.norm(light[:, :2], axis=1)
    usable = (peaks[:, 2] > 0) & (light[:, 2] > 0) & (peak_side > 1e-6) & (light_side > 1e-6)
    if not usable.any():
        return None
    squares = peaks[usable, 2] / peak_side[usable] * light_side[usable] / light[usable, 2]
    return float(np.clip(np.sqrt(np.median(squares)), *scales))

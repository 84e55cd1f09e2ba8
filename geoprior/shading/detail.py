"""The shading's detail on the network's frame: what auto keeps when the fit is sound but its frame is not.

Integrability leaves the stage's normals one GBR map away from the truth, and a low integrability gap says the
images did not fix that map: the normals' slow variation (the object's tilt, how deep it is) is unsure, while their
fast variation (edges, bumps, weave, the shape of each small part) follows from the shading whatever the map. When
the decision refuses a fit (that gap, the lights' strengths, or its residual past the stage's bound) that is still
sound (its lights in front of the object and distinct, the clamped model explaining most of the images), auto
keeps the network's low frequencies and adds the stage's high ones::

    n = unit(blur(prior) + stage - blur(stage)),   blur: Gaussian over the mask (the stage's over its fitted
                                                   pixels), sigma = DETAIL_SCALE * sqrt(pixels)

and the network's own normal where the stage fitted nothing.

The bounds (:data:`DETAIL_BOUNDS`) and the scale were set on Table 4's rendered held-out scenes, the stage's own
bounds kept where they were. Of the 19 scenes the decision refuses: with a clamped residual of at most 0.3 and the
lights in front (7 scenes) the detail is -1.9 to +1.8 deg against the network's (mean -0.2); with more residual
(6) +0.4 to +16.0 deg, with lights below the object (6) +0.8 to +16.4 deg. On DiLiGenT runs the stage refuses
(rank forced, K = 16) it is -3.3 to +0.4 deg (docs/demo_model.md, "The shading's detail").
"""

from __future__ import annotations

from typing import Any

import numpy as np

from geoprior.shading.factor import masked_blur, unit

__all__ = ["DETAIL_BOUNDS", "DETAIL_SCALE", "detail_allowed", "detail_on_prior"]

#: Detail is taken when the fit leaves at most this clamped residual, at most this share of its lights below the
#: object and its light directions spread at least this much (the stage's own bounds for the last two).
DETAIL_BOUNDS = {"lambertian_residual": 0.3, "lights_below_fraction": 0.2, "light_spread_deg": 8.0}
#: The blur's sigma as a share of the square root of the object's pixel count (its size): 48 px on a 960² frame.
DETAIL_SCALE = 0.05


def detail_allowed(stats: dict[str, Any]) -> bool:
    """Whether a fit the decision refused is sound enough for its detail (:data:`DETAIL_BOUNDS` on ``stats``)."""
    residual = stats.get("lambertian_residual")
    return (residual is not None and residual <= DETAIL_BOUNDS["lambertian_residual"]
            and stats.get("lights_below_fraction", 1.0) <= DETAIL_BOUNDS["lights_below_fraction"]
            and stats.get("light_spread_deg", 0.0) >= DETAIL_BOUNDS["light_spread_deg"])


def detail_on_prior(prior: np.ndarray, normals: np.ndarray, mask: np.ndarray, fitted: np.ndarray | None = None, *,
                    scale: float = DETAIL_SCALE) -> tuple[np.ndarray, float]:
    """(unit normals [H, W, 3], 0 off the mask; the blur's sigma in px): on the ``fitted`` pixels [H, W] bool
    (default: all of ``mask``) the low frequencies of ``prior`` (blurred over ``mask``) and the high ones of
    ``normals`` (blurred over ``fitted`` alone); elsewhere on ``mask`` the prior itself. prior, normals [H, W, 3]
    unit on ``mask`` [H, W] bool."""
    fitted = mask if fitted is None else fitted & mask
    sigma = max(1.0, scale * float(np.sqrt(mask.sum())))
    prior, normals = prior.astype(np.float64), normals.astype(np.float64)
    mixed = masked_blur(prior, mask, sigma) + normals - masked_blur(normals, fitted, sigma)
    mixed = np.where(fitted[..., None], unit(mixed), prior)
    mixed = np.where(np.linalg.norm(mixed, axis=-1, keepdims=True) > 0, mixed, prior)  # no zero normal on the mask
    out = np.zeros(prior.shape, np.float32)
    out[mask] = mixed[mask]
    return out, sigma

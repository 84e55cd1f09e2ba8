"""Near lights: whether an image's light changes strength or direction across the object (detection only).

The stage fits one distant light per image. A lamp close to the object lights its parts from different
directions and with different strengths (the inverse square of the distance). With the normals fixed, each
image's light is refitted on each quarter of the object (split at the fitted pixels' median x and y); a distant
light gives the same vector in every quarter, up to the fit's noise, a near one does not. Recorded, not corrected.
"""

from __future__ import annotations

import numpy as np

from geoprior.shading.factor import solve_lights, unit

__all__ = ["NEAR_DIRECTION_DEG", "NEAR_STRENGTH", "light_variation"]

#: The lights count as near when the quarters' lights differ by more than this angle (median over images) or
#: their strengths by more than NEAR_STRENGTH (max / min - 1, median over images). DiLiGenT's ball, cat and
#: reading (K = 16, seeds 0-2, with and without an added ambient): 0.3-2.7 deg, 0.003-0.026; the 96² blob under
#: point lights 2 / 4 / 20 object radii away: 3.9 / 2.4 / 0.8 deg, 0.24 / 0.10 / 0.03.
NEAR_DIRECTION_DEG = 4.0
NEAR_STRENGTH = 0.08


def light_variation(intensity: np.ndarray, b: np.ndarray, inliers: np.ndarray, positions: np.ndarray, *,
                    min_pixels: int = 50) -> dict[str, float | bool | None]:
    """How much the lights vary across the object: intensity [P, K], resolved pseudo-normals b [P, 3], inliers
    [P, K] bool, pixel positions [P, 2] (x, y). Returns light_direction_variation_deg (median over images of the
    largest angle between a quarter's light and the whole object's), light_strength_variation (median over images
    of max / min - 1 of the quarters' strengths), near_light (either above its bound) and quarters (how many had
    ``min_pixels``); None values with fewer than two such quarters."""
    middle = np.median(positions, axis=0)
    cells = [((positions[:, 0] < middle[0]) == left) & ((positions[:, 1] < middle[1]) == low)
             for left in (True, False) for low in (True, False)]
    whole = solve_lights(intensity, inliers.astype(np.float64), b)  # [3, K]
    found = []
    for cell in cells:
        if cell.sum() >= min_pixels:
            found.append(solve_lights(intensity[cell], inliers[cell].astype(np.float64), b[cell]))
    if len(found) < 2:
        return {"light_direction_variation_deg": None, "light_strength_variation": None, "near_light": None,
                "quarters": len(found)}
    quarters = np.stack(found)  # [Q, 3, K]
    usable = (inliers.sum(axis=0) > 0) & (np.linalg.norm(whole, axis=0) > 0)
    cosine = np.sum(unit(np.moveaxis(quarters, 1, 2)) * unit(whole.T)[None], axis=2)  # [Q, K]
    angle = np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))).max(axis=0)[usable]
    strength = np.linalg.norm(quarters, axis=1)[:, usable]  # [Q, K']
    ratio = strength.max(axis=0) / np.maximum(strength.min(axis=0), 1e-12) - 1.0
    direction, spread = float(np.median(angle)), float(np.median(ratio))
    return {"light_direction_variation_deg": direction, "light_strength_variation": spread,
            "near_light": bool(direction > NEAR_DIRECTION_DEG or spread > NEAR_STRENGTH), "quarters": len(found)}

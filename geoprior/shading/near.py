"""Near lights: whether an image's light changes strength or direction across the object, and a lamp per image.

The stage fits one distant light per image. A lamp close to the object lights its parts from different
directions and with different strengths (the inverse square of the distance). With the normals fixed, each
image's light is refitted on each quarter of the object (split at the fitted pixels' median x and y); a distant
light gives the same vector in every quarter, up to the fit's noise, a near one does not. Where it is near,
:func:`refine_near_lights` refits each image's light as a lamp (position and strength, inverse square).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geoprior.shading.factor import solve3, solve_lights, unit

__all__ = ["NEAR_DIRECTION_DEG", "NEAR_STRENGTH", "NearLights", "light_variation", "point_light_field",
           "refine_near_lights"]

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


@dataclass(frozen=True)
class NearLights:
    """A near-light refit: b [P, 3] pseudo-normals under the point lights, positions [K, 3] of the lamps (in the
    frame of the pixel positions given, x right, y up, z toward the camera, the object on the plane z = 0; NaN
    where an image had too few inliers or nothing was refitted), strengths [K] (intensity at one pixel's
    distance), residual_before / residual_after (relative squared residual of the distant and the point-light
    model on the inliers), iterations."""

    b: np.ndarray
    positions: np.ndarray
    strengths: np.ndarray
    residual_before: float
    residual_after: float
    iterations: int


def point_light_field(positions: np.ndarray, strengths: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Light vectors [P, K, 3] at ``points`` [P, 3] of lamps at ``positions`` [K, 3] of ``strengths`` [K]:
    strength (s - x) / |s - x|^3 (inverse-square fall-off, the direction toward the lamp)."""
    towards = positions[None] - points[:, None]  # [P, K, 3]
    distance = np.linalg.norm(towards, axis=-1, keepdims=True)
    return strengths[None, :, None] * towards / np.maximum(distance, 1e-9) ** 3


def _lamp_steps(values: np.ndarray, weights: np.ndarray, b: np.ndarray, points: np.ndarray, lamps: np.ndarray,
                lowest: float, steps: int = 3) -> np.ndarray:
    """Damped Gauss-Newton steps on every image's lamp at once: lamps [K, 4] (x, y, z, strength) fitted to
    ``values`` [N, K] (``weights`` [N, K]) as strength b . (s - x) / |s - x|^3; z is kept at ``lowest`` or above
    (in front of the object)."""
    damping = np.full(len(lamps), 1e-3)

    def cost(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        towards = theta[None, :, :3] - points[:, None]  # [N, K, 3]
        distance = np.maximum(np.linalg.norm(towards, axis=-1), 1e-9)
        facing = np.einsum("ni,nki->nk", b, towards)
        residual = theta[None, :, 3] * facing / distance**3 - values
        return np.sum(weights * residual**2, axis=0), residual, towards, distance

    current, residual, towards, distance = cost(lamps)
    for _ in range(steps):
        facing = np.einsum("ni,nki->nk", b, towards)
        d_position = lamps[None, :, 3, None] * (b[:, None] / distance[..., None] ** 3
                                                - 3 * (facing / distance**5)[..., None] * towards)
        jacobian = np.concatenate([d_position, (facing / distance**3)[..., None]], axis=-1)  # [N, K, 4]
        gram = np.einsum("nk,nki,nkj->kij", weights, jacobian, jacobian)
        rhs = -np.einsum("nk,nk,nki->ki", weights, residual, jacobian)
        scaled = gram + (damping[:, None, None] * np.diagonal(gram, axis1=1, axis2=2)[:, :, None]) * np.eye(4)
        trial = lamps + np.linalg.solve(scaled + 1e-12 * np.eye(4), rhs[..., None])[..., 0]
        trial[:, 2] = np.maximum(trial[:, 2], lowest)
        found, trial_residual, trial_towards, trial_distance = cost(trial)
        better = found < current
        lamps = np.where(better[:, None], trial, lamps)
        damping = np.where(better, damping / 3, damping * 10)
        current = np.where(better, found, current)
        residual = np.where(better[None], trial_residual, residual)
        towards = np.where(better[None, :, None], trial_towards, towards)
        distance = np.where(better[None], trial_distance, distance)
    return lamps


def refine_near_lights(intensity: np.ndarray, b: np.ndarray, lights: np.ndarray, inliers: np.ndarray,
                       positions: np.ndarray, *, iterations: int = 20, tol: float = 1e-3, start_distance: float = 10.0,
                       max_pixels: int = 4000) -> NearLights:
    """The fit with a lamp per image instead of a distant light: intensity [P, K], resolved b [P, 3] and
    lights [3, K] (the start), inliers [P, K], pixel positions [P, 2] (x right, y up). Alternates each image's
    lamp (position and strength: damped Gauss-Newton on an even subsample of ``max_pixels`` pixels, started
    ``start_distance`` object radii away along its distant light) and each pixel's b under the lamps' light at
    its position on the plane z = 0, until the residual improves by less than ``tol`` (relative) or after
    ``iterations``. Both residuals are over the images with a lamp (16 inliers or more); with fewer than 3 such
    images nothing is refitted (residual_after = residual_before). A point light has no GBR ambiguity, so the
    alternation also moves the frame toward the lamps' one."""
    centre = positions.mean(axis=0)
    points = np.concatenate([positions - centre, np.zeros((len(positions), 1))], axis=1)
    radius = max(float(np.sqrt(len(positions) / np.pi)), 1.0)
    usable = inliers.sum(axis=0) >= 16  # images with enough values to place a lamp; the rest are left out
    weights = inliers.astype(np.float64) * usable[None]
    total = float(np.sum(weights * intensity**2)) or 1.0
    before = float(np.sum(weights * (intensity - b @ lights) ** 2)) / total
    strength = np.linalg.norm(lights, axis=0)
    distance = start_distance * radius
    lamps = np.concatenate([unit(lights.T) * distance, (strength * distance**2)[:, None]], axis=1)  # [K, 4]
    lamps[~usable] = np.nan
    if usable.sum() < 3:  # too few lamps to fix a pseudo-normal: nothing refitted
        return NearLights(b, np.full((len(lamps), 3), np.nan), np.full(len(lamps), np.nan), before, before, 0)
    sample = np.linspace(0, len(points) - 1, min(len(points), max_pixels)).astype(int)  # an even subsample
    values, w = intensity[:, usable], weights[:, usable]  # [P, K'], fixed through the rounds
    sample_values, sample_weights, sample_points = values[sample], w[sample], points[sample]
    enough = (w > 0).sum(axis=1) >= 3  # pixels whose b the lamps fix; the others get NaN (not refitted)
    residual, done, best = before, 0, (b, lamps.copy())
    for done in range(1, iterations + 1):
        lamps[usable] = _lamp_steps(sample_values, sample_weights, b[sample], sample_points, lamps[usable],
                                    0.1 * radius)
        field = point_light_field(lamps[usable, :3], lamps[usable, 3], points)  # [P, K', 3]
        gram = np.einsum("pk,pki,pkj->pij", w, field, field)
        b = solve3(gram, np.einsum("pk,pk,pki->pi", w, values, field))
        new = float(np.sum(w * (values - np.einsum("pi,pki->pk", b, field)) ** 2)) / total
        if new < residual:
            best = (b, lamps.copy())
        if residual - new < tol * residual:
            residual = min(residual, new)
            break
        residual = new
    b, lamps = best
    b = np.where(enough[:, None], b, np.nan)
    positions_out = lamps[:, :3] + np.array([centre[0], centre[1], 0.0])
    return NearLights(b, positions_out, lamps[:, 3], before, residual, done)

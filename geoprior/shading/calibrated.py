"""The calibrated photometric-stereo stage: normals from the images under known lights, robust per value, with a
network's normals where the images cannot decide.

Per pixel, albedo x normal b [3] is the weighted least-squares solution of I_k = b . l_k over its values, the
weights found iteratively (Cauchy weights of the residual, one robust scale over the object): values that are
saturated, unreadable or in shadow (zero, or with ``dark`` > 0 dark in their image:
:func:`geoprior.shading.factor.intensity_matrix`; or where the fit puts the light at a grazing angle, an attached
shadow) weigh nothing, and values far from the fit
(highlights above it, cast shadows below) little. It starts twice, leaving out each pixel's darkest quarter and
brightest eighth of its values, or its brightest 3/8, and keeps per pixel the run of lower robust cost. Where
fewer than 3 values, or lights too close to a plane, remain, the network's normal stays. No GBR
step: the lights fix the frame. Normals are in the DiLiGenT frame (x right, y up, z toward the camera).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from geoprior.io.images import RGB2GRAY_WEIGHTS
from geoprior.shading.decide import lambertian_residual
from geoprior.shading.factor import intensity_matrix, solve_normals, unit
from geoprior.shading.stage import StageResult, _albedo, usable_prior  # the uncalibrated stage's albedo fit and result

__all__ = ["CALIBRATED_THRESHOLDS", "MIN_CALIBRATED_IMAGES", "CalibratedResult", "calibrated_ps"]

#: Fewer images than this cannot fix albedo x normal.
MIN_CALIBRATED_IMAGES = 3
#: Bounds of the auto decision: lambertian_residual at most (the lights explain the images), fitted_fraction at
#: least (the images decide most of the object).
CALIBRATED_THRESHOLDS = {"lambertian_residual": 0.25, "fitted_fraction": 0.5}


@dataclass(frozen=True)
class CalibratedResult(StageResult):
    """normals [H, W, 3] float32 unit on ``mask`` (the prior's unless ``applied``; where applied, the prior's at
    pixels not ``fitted``); mask [H, W] bool: the input mask where the prior is a finite non-zero normal, and
    where applied also where the images decide (``fitted``); albedo
    [H, W, 3] float32 (None unless applied); lights [K, 3] the given directions x grey intensity; fitted [H, W]
    bool: pixels the images decide; applied, reason: whether the stage's normals were kept and why; statistics:
    what the decision read (lambertian_residual, fitted_fraction) and the fit's (inlier_fraction, change_deg from
    the prior, images_used)."""

    @property
    def thresholds(self) -> dict[str, float]:
        """The bounds of the auto decision (:data:`CALIBRATED_THRESHOLDS`)."""
        return dict(CALIBRATED_THRESHOLDS)


def _check(images: np.ndarray, mask: np.ndarray, prior: np.ndarray, directions: np.ndarray,
           intensities: np.ndarray | None) -> None:
    if images.ndim not in (3, 4) or (images.ndim == 4 and images.shape[3] != 3):
        raise ValueError(f"images must be [K, H, W, 3] or [K, H, W], got {images.shape}")
    num, height, width = images.shape[:3]
    if mask.shape != (height, width) or prior.shape != (height, width, 3):
        raise ValueError(f"mask {mask.shape} and prior {prior.shape} must be [{height}, {width}] and "
                         f"[{height}, {width}, 3] for these images")
    if directions.shape != (num, 3) or not np.isfinite(directions).all():
        raise ValueError(f"light directions must be finite [{num}, 3] for {num} images, got {directions.shape}")
    channels = (num, 3) if images.ndim == 4 else (num,)
    if intensities is not None and (intensities.shape not in (channels, (num, 3)) or not (intensities > 0).all()):
        raise ValueError(f"light intensities must be positive {list(channels)}, got {intensities.shape}")


def _grey(images: np.ndarray, pixels: np.ndarray, intensities: np.ndarray | None) -> np.ndarray:
    """[P, K] grey values of ``pixels``, each channel divided by its light's intensity first (as Woodham's
    DiLiGenT protocol does); 0 where not finite."""
    values = images[:, pixels].astype(np.float64)  # [K, P, C] or [K, P]
    if intensities is not None:
        values = values / (intensities[:, None, :] if values.ndim == 3 else intensities.reshape(-1, 1))
    grey = values @ RGB2GRAY_WEIGHTS if values.ndim == 3 else values
    return np.where(np.isfinite(grey), grey, 0.0).T


def _trimmed(intensity: np.ndarray, usable: np.ndarray, trim: tuple[float, float]) -> np.ndarray:
    """``usable`` without each pixel's ``trim[0]`` darkest and ``trim[1]`` brightest shares of its usable values
    (all of them where fewer than 3 would remain)."""
    rank = np.argsort(np.argsort(intensity, axis=1), axis=1)
    count = np.full((len(intensity), 1), intensity.shape[1])
    low, high = np.floor(trim[0] * count), np.floor(trim[1] * count)
    kept = usable & (rank >= low) & (rank < count - high)
    return np.where((kept.sum(axis=1) >= 3)[:, None], kept, usable)


def _irls(intensity: np.ndarray, usable: np.ndarray, lights: np.ndarray, weights: np.ndarray, *, iterations: int,
          spread: float, grazing: float, floor: float, min_eigen: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Iteratively reweighted least squares per pixel from the start ``weights`` [P, K]: (b [P, 3], weights,
    the robust scale s of the last step)."""
    scale = floor
    for _ in range(iterations):
        b = solve_normals(intensity, weights, lights)
        fit = b @ lights
        residual = intensity - fit
        used = weights > 0
        scale = max(float(np.median(np.abs(residual[used]))) if used.any() else 0.0, floor)
        lit = usable & (fit > grazing * np.linalg.norm(b, axis=1, keepdims=True))
        new = lit / (1.0 + (residual / max(spread * scale, 1e-9)) ** 2)
        weights = np.where(_well_posed(new, lights, min_eigen)[:, None], new, weights)
    return solve_normals(intensity, weights, lights), weights, scale


def _robust_normals(intensity: np.ndarray, usable: np.ndarray, lights: np.ndarray, *, iterations: int,
                    spread: float, grazing: float, trims: tuple[tuple[float, float], ...],
                    min_eigen: float) -> tuple[np.ndarray, np.ndarray]:
    """Robust albedo x normal per pixel: (b [P, 3], weights [P, K]) from I [P, K], usable [P, K], lights [3, K].
    Cauchy weights 1 / (1 + (r / (spread s))^2), s the median absolute residual over the object (at least 0.3 % of
    the bright values: a near-exact fit must not single out a few values); values whose fitted shading is below
    ``grazing`` x |b| weigh nothing (attached shadow); a pixel keeps its previous weights when the new ones would
    leave it ill-posed (:func:`_well_posed`). One run from each trimmed start of ``trims``; per pixel the one of
    lowest Cauchy cost over its usable values is kept (several highlights can mislead one start)."""
    floor = 0.003 * float(np.percentile(intensity[usable], 99)) if usable.any() else 0.0
    best_b = best_w = best_cost = None
    for trim in trims:
        start = _trimmed(intensity, usable, trim).astype(np.float64)
        b, weights, scale = _irls(intensity, usable, lights, start, iterations=iterations, spread=spread,
                                  grazing=grazing, floor=floor, min_eigen=min_eigen)
        fit = b @ lights
        lit = usable & (fit > grazing * np.linalg.norm(b, axis=1, keepdims=True))
        cost = np.where(usable, np.log1p(((intensity - fit) / max(spread * scale, 1e-9)) ** 2), 0.0).sum(axis=1)
        cost += np.log1p(1.0 / spread**2) * (usable & ~lit).sum(axis=1)  # a value left out costs a unit residual
        if best_cost is None:
            best_b, best_w, best_cost = b, weights, cost
        else:
            better = cost < best_cost
            best_b = np.where(better[:, None], b, best_b)
            best_w = np.where(better[:, None], weights, best_w)
            best_cost = np.minimum(cost, best_cost)
    return best_b, best_w


def _well_posed(weights: np.ndarray, lights: np.ndarray, min_eigen: float) -> np.ndarray:
    """[P] bool: at least 3 values weigh and the weighted lights span 3-D (the Gram matrix's smallest
    eigenvalue, per unit weight, at least ``min_eigen``)."""
    directions = lights / np.maximum(np.linalg.norm(lights, axis=0, keepdims=True), 1e-12)
    outer = (directions.T[:, :, None] * directions.T[:, None, :]).reshape(-1, 9)  # [K, 9]
    gram = (weights @ outer).reshape(-1, 3, 3)
    total = np.maximum(weights.sum(axis=1), 1e-12)
    smallest = np.linalg.eigvalsh(gram)[:, 0] / total
    return ((weights > 0.05).sum(axis=1) >= 3) & (smallest >= min_eigen)


def calibrated_ps(images: np.ndarray, mask: np.ndarray, prior: np.ndarray, light_dirs: np.ndarray,
                  light_intensities: np.ndarray | None = None, *, mode: Literal["auto", "on"] = "auto",
                  dark: float = 0.0, iterations: int = 6, spread: float = 3.0, grazing: float = 0.15,
                  trims: tuple[tuple[float, float], ...] = ((0.25, 0.125), (0.0, 0.375)),
                  min_eigen: float = 0.003) -> CalibratedResult:
    """Calibrated photometric stereo on ``images`` [K, H, W, 3] / [K, H, W] (linear, any type and scale) over
    ``mask`` [H, W] bool under ``light_dirs`` [K, 3] (x right, y up, z toward the camera) with per-channel
    ``light_intensities`` [K, 3] ([K] for grey images; None: all 1); ``prior`` [H, W, 3] normals are kept where
    the images cannot decide (where the prior is zero or not finite too, the pixel is left out of the result).

    mode "on" applies whatever is fitted; "auto" keeps the prior everywhere unless the lights explain the images
    (the clamped Lambertian fit's relative residual within :data:`CALIBRATED_THRESHOLDS`) over most of the object.
    dark: values below this share of their image's 99th percentile are shadow (default: only zeros; the
    trimmed first solve and the weights find the shadows). spread, grazing, trims, iterations:
    the robust weights (module docstring). Fewer than :data:`MIN_CALIBRATED_IMAGES` images return the prior with
    the reason; ValueError only for inconsistent shapes, non-positive intensities or an unknown mode.
    """
    images, mask = np.asarray(images), np.asarray(mask, dtype=bool)
    prior = np.asarray(prior, dtype=np.float64)
    directions = np.asarray(light_dirs, dtype=np.float64)
    intensities = None if light_intensities is None else np.asarray(light_intensities, dtype=np.float64)
    _check(images, mask, prior, directions, intensities)
    if mode not in ("auto", "on"):
        raise ValueError(f"mode must be 'auto' or 'on', got {mode!r}")
    num, height, width = images.shape[:3]
    valid, target = usable_prior(mask, prior)
    directions = unit(directions)
    grey_strength = (intensities @ RGB2GRAY_WEIGHTS if intensities is not None and intensities.ndim == 2
                     else intensities if intensities is not None else np.ones(num))
    lights_out = (directions * grey_strength[:, None]).astype(np.float32)

    def keep(reason: str, stats: dict[str, Any] | None = None, fitted: np.ndarray | None = None) -> CalibratedResult:
        return CalibratedResult.prior_kept(target, valid, lights_out, reason, stats, fitted)

    if num < MIN_CALIBRATED_IMAGES:
        return keep(f"needs at least {MIN_CALIBRATED_IMAGES} images, got {num}")
    if not mask.any():
        return keep("no object pixels in the mask")
    matrix = intensity_matrix(images, mask, dark=dark)  # shadows, saturation, unreadable values
    intensity = _grey(images, mask, intensities)
    usable = matrix.usable
    b, weights = _robust_normals(intensity, usable, directions.T, iterations=iterations, spread=spread,
                                 grazing=grazing, trims=trims, min_eigen=min_eigen)
    normals = unit(b)
    fitted = _well_posed(weights, directions.T, min_eigen) & (normals[:, 2] > 0)  # a surface seen faces the camera
    fitted_map = np.zeros((height, width), bool)
    fitted_map[mask] = fitted
    observed = np.where(usable, intensity, np.nan)
    residual = lambertian_residual(observed[fitted], b[fitted], directions.T) if fitted.any() else float("inf")
    normals = np.where(fitted[:, None], normals, target[mask])
    compared = fitted & valid[mask]
    change = np.degrees(np.arccos(np.clip(np.sum(normals * target[mask], axis=1)[compared], -1.0, 1.0)))
    stats: dict[str, Any] = {
        "stage": "calibrated", "images_used": int(matrix.images.sum()), "fitted_fraction": float(fitted.mean()),
        "inlier_fraction": float((weights > 0.5).mean()), "lambertian_residual": residual,
        "saturated_fraction": matrix.saturated_fraction,
        "change_deg": float(change.mean()) if change.size else 0.0,
    }
    bounds = CALIBRATED_THRESHOLDS
    if mode == "auto" and not residual <= bounds["lambertian_residual"]:
        return keep(f"kept the network: with these lights the Lambertian fit leaves {residual:.3f} of the images "
                    f"unexplained (> {bounds['lambertian_residual']}; lights of other images, or another frame?)",
                    stats, fitted_map)
    if mode == "auto" and stats["fitted_fraction"] < bounds["fitted_fraction"]:
        return keep(f"kept the network: the images decide only {stats['fitted_fraction']:.2f} of the object "
                    f"(< {bounds['fitted_fraction']})", stats, fitted_map)
    reason = ("applied: shading 'on'" if mode == "on" else
              f"applied: calibrated, the fit leaves {residual:.3f} unexplained (<= {bounds['lambertian_residual']}), "
              f"{stats['fitted_fraction']:.2f} of the object fitted")
    out = np.zeros((height, width, 3), np.float32)
    out[mask] = normals
    solved = valid | fitted_map  # the prior's pixels, and those the images decide where the prior has none
    shaded = images if intensities is None else images / (intensities[:, None, None, :] if images.ndim == 4
                                                          else intensities[:, None, None])
    albedo = np.zeros((height, width, 3), np.float32)
    albedo[mask] = _albedo(shaded, mask, normals, directions.T, (weights > 0.5) & fitted[:, None],
                           np.zeros(len(directions)))  # no ambient: the lights are calibrated
    albedo[~solved] = 0.0
    return CalibratedResult(out, solved, albedo, lights_out, fitted_map, True, reason, stats)

"""Robust rank-3 factorisation of a stack of images: intensities I [P, K] ~ B [P, 3] L [3, K] on the inliers.

The inliers are the values a Lambertian model can explain: lit (not an attached or cast shadow), not saturated,
not much brighter than the fit (a highlight). Shadows and saturation are found per value and per image (a
threshold relative to each image's own brightness); highlights per value, against the fit; an image that the fit
does not explain at all (another lighting, a flash, an empty frame) is left out whole.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from geoprior.io.images import RGB2GRAY_WEIGHTS

__all__ = ["Factorisation", "IntensityMatrix", "factorise", "intensity_matrix", "masked_blur", "solve3",
           "solve_lights", "solve_normals", "unit"]


def unit(x: np.ndarray) -> np.ndarray:
    """Rows of ``x`` [..., 3] scaled to unit length (zero rows stay zero)."""
    norm = np.linalg.norm(x, axis=-1, keepdims=True)
    return np.divide(x, norm, out=np.zeros_like(x), where=norm > 0)


def masked_blur(e: np.ndarray, where: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian smoothing (``sigma`` px, truncated at 2 sigma) of e [H, W, C] over the pixels ``where`` [H, W] bool
    only (0 where no such pixel is near); a linear map, so it commutes with a 3 x 3 frame."""
    if sigma <= 0:
        return e
    size = int(2 * np.ceil(2 * sigma) + 1)
    weight = cv2.GaussianBlur(where.astype(np.float64), (size, size), sigma)
    blurred = cv2.GaussianBlur(e * where[..., None], (size, size), sigma)
    return np.divide(blurred, weight[..., None], out=np.zeros_like(e), where=weight[..., None] > 1e-6)


@dataclass(frozen=True)
class IntensityMatrix:
    """intensity [P, K] grey values of the P selected pixels (float64, the stack's 99th lit percentile = 1),
    usable [P, K] bool: lit, finite and not saturated; images [K] bool: images with enough usable values;
    saturated_fraction: share of values left out as saturated; readable [P, K] bool: finite and not saturated
    (None: as usable), so dark values are readable but not usable."""

    intensity: np.ndarray
    usable: np.ndarray
    images: np.ndarray
    saturated_fraction: float
    readable: np.ndarray | None = None


def _saturation_level(images: np.ndarray) -> float:
    """The value at which the stack clips: the integer type's maximum, else (float) its maximum value."""
    if np.issubdtype(images.dtype, np.integer):
        return float(np.iinfo(images.dtype).max)
    finite = images[np.isfinite(images)]
    return float(finite.max()) if finite.size else 0.0


def intensity_matrix(images: np.ndarray, pixels: np.ndarray, *, dark: float = 0.02,
                     min_lit_fraction: float = 0.05, ambient_photo: np.ndarray | None = None) -> IntensityMatrix:
    """Grey intensities of ``pixels`` [H, W] bool from ``images`` [K, H, W, 3] or [K, H, W] (linear, any type).

    A value is usable when finite, lit (above ``dark`` x its image's 99th percentile) and below the clipping
    level in every channel (saturated values say nothing about the shading). An image is used when at least
    ``min_lit_fraction`` of its values are usable. ``ambient_photo`` [H, W, 3] / [H, W] (the scene with the
    moving light off, same type and scale as the images) is subtracted from every image first; where it is at
    the clipping level itself, the values are unreadable.
    """
    values = images[:, pixels]  # [K, P, 3] or [K, P]
    level = _saturation_level(images)
    raw = values.astype(np.float64)
    clipped = raw >= 0.998 * level if level > 0 else np.zeros(raw.shape, bool)
    if ambient_photo is not None:
        if ambient_photo.shape != images.shape[1:]:
            raise ValueError(f"ambient photo {ambient_photo.shape} does not match the images {images.shape[1:]}")
        off = ambient_photo[pixels].astype(np.float64)  # [P, 3] or [P]
        clipped = clipped | (off >= 0.998 * level)[None] if level > 0 else clipped
        raw = raw - off[None]
    if raw.ndim == 3:
        clipped = clipped.any(axis=2)
        grey = raw @ RGB2GRAY_WEIGHTS
    else:
        grey = raw
    finite = np.isfinite(grey)
    grey = np.where(finite, grey, 0.0).T  # [P, K]
    clipped, finite = clipped.T, finite.T
    top = np.percentile(grey, 99, axis=0) if grey.shape[0] else np.zeros(grey.shape[1])  # [K]
    lit = (grey > dark * top) & (grey > 0)
    usable = lit & finite & ~clipped
    scale = np.percentile(grey[usable], 99) if usable.any() else 0.0
    intensity = grey / scale if scale > 0 else grey
    used_images = usable.mean(axis=0) >= min_lit_fraction if grey.shape[0] else np.zeros(grey.shape[1], bool)
    return IntensityMatrix(intensity, usable & used_images, used_images, float(clipped.mean()) if clipped.size
                           else 0.0, finite & ~clipped)


def _outer(x: np.ndarray) -> np.ndarray:
    """Row-wise outer products: [N, 3] -> [N, 9]."""
    return (x[:, :, None] * x[:, None, :]).reshape(len(x), 9)


def solve3(gram: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Batched 3 x 3 solves by cofactors (gram [N, 3, 3] symmetric positive semi-definite, rhs [N, 3]);
    several times faster than ``np.linalg.solve`` for many small systems; singular systems give 0."""
    a, b, c = gram[:, 0, 0], gram[:, 0, 1], gram[:, 0, 2]
    d, e, f = gram[:, 1, 1], gram[:, 1, 2], gram[:, 2, 2]
    cof = np.stack([d * f - e * e, c * e - b * f, b * e - c * d, a * f - c * c, b * c - a * e, a * d - b * b], 1)
    det = a * cof[:, 0] + b * cof[:, 1] + c * cof[:, 2]
    inv = np.divide(1.0, det, out=np.zeros_like(det), where=np.abs(det) > 1e-30)
    x, y, z = rhs[:, 0], rhs[:, 1], rhs[:, 2]
    return np.stack([cof[:, 0] * x + cof[:, 1] * y + cof[:, 2] * z, cof[:, 1] * x + cof[:, 3] * y + cof[:, 4] * z,
                     cof[:, 2] * x + cof[:, 4] * y + cof[:, 5] * z], 1) * inv[:, None]


def solve_lights(intensity: np.ndarray, weights: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Weighted least squares per image: L [3, K] from I [P, K], W [P, K], B [P, 3]."""
    gram = (weights.T @ _outer(b)).reshape(-1, 3, 3) + 1e-9 * np.eye(3)
    rhs = (weights * intensity).T @ b  # [K, 3]
    return np.linalg.solve(gram, rhs[..., None])[..., 0].T


def solve_normals(intensity: np.ndarray, weights: np.ndarray, lights: np.ndarray) -> np.ndarray:
    """Weighted least squares per pixel: B [P, 3] from I [P, K], W [P, K], L [3, K]."""
    gram = (weights @ _outer(lights.T)).reshape(-1, 3, 3) + 1e-9 * np.eye(3)
    rhs = (weights * intensity) @ lights.T  # [P, 3]
    return solve3(gram, rhs)


@dataclass(frozen=True)
class Factorisation:
    """b [P, 3] albedo-scaled pseudo-normals, lights [3, K] (b @ lights fits the inliers; both up to a 3 x 3
    map), inliers [P, K] bool values of the last solve, images [K] bool images used, explained: share of the
    inliers' energy the rank-3 product explains (1 - |I - BL|^2 / |I|^2 over inliers)."""

    b: np.ndarray
    lights: np.ndarray
    inliers: np.ndarray
    images: np.ndarray
    explained: float


def _highlight_free(intensity: np.ndarray, fit: np.ndarray, usable: np.ndarray, spread: float,
                    floor: float) -> np.ndarray:
    """Usable values not brighter than the fit by more than ``spread`` median absolute residuals (nor by more
    than ``floor``, which keeps a near-exact fit from dropping values over rounding-sized residuals)."""
    residual = intensity - fit
    scale = float(np.median(np.abs(residual[usable]))) if usable.any() else 0.0
    return usable & (residual < max(spread * scale, floor))


def factorise(matrix: IntensityMatrix, start: np.ndarray, *, iterations: int = 6, spread: float = 2.5,
              floor: float = 0.02, image_outlier: float = 4.0) -> Factorisation:
    """Alternating weighted least squares from the pseudo-normals ``start`` [P, 3] (e.g. the prior's normals).

    After the first half of the iterations, images whose median relative residual on their inliers exceeds
    ``image_outlier`` x the images' median are left out (their lighting is not one distant light).
    """
    intensity, usable = matrix.intensity, matrix.usable
    images = matrix.images.copy()
    b, weights = start.astype(np.float64), usable.astype(np.float64)
    lights = np.zeros((3, intensity.shape[1]))
    for step in range(iterations):
        weights = weights * images  # left-out images weigh nothing
        lights = solve_lights(intensity, weights, b)
        b = solve_normals(intensity, weights, lights)
        fit = np.clip(b @ lights, 0, None)
        used = weights > 0
        if step == iterations // 2 - 1:
            images &= ~_outlier_images(intensity, fit, used, images, image_outlier)
        if step < iterations - 1:
            weights = _highlight_free(intensity, fit, usable & images, spread, floor).astype(np.float64)
    inliers = weights > 0
    energy = float(np.sum(intensity[inliers] ** 2))
    fit = b @ lights
    residual = float(np.sum((intensity - fit)[inliers] ** 2))
    explained = 1.0 - residual / energy if energy > 0 else 0.0
    return Factorisation(b, lights, inliers, images, explained)


def _outlier_images(intensity: np.ndarray, fit: np.ndarray, used: np.ndarray, images: np.ndarray,
                    factor: float) -> np.ndarray:
    """[K] bool: images whose relative residual on their own inliers is far above the others'."""
    errors = np.full(intensity.shape[1], np.nan)
    for k in np.flatnonzero(images & (used.sum(0) > 0)):
        rows = used[:, k]
        errors[k] = np.median(np.abs(intensity[rows, k] - fit[rows, k])) / (np.median(intensity[rows, k]) + 1e-12)
    finite = np.isfinite(errors)
    if finite.sum() < 3:
        return np.zeros(len(errors), bool)
    typical = np.median(errors[finite])
    return finite & (errors > factor * max(typical, 1e-6))

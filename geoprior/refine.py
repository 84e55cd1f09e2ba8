"""Shading refinement: many images sharpen a network's normals, the network settles what the images cannot.

With K directional lights, a Lambertian object's grey images form a rank-3 matrix I [P, K] = B L: B [P, 3]
albedo-scaled normals, L [3, K] light vectors. From the images alone, B and L are known only up to an invertible
3 x 3 map A (B A, A^-1 L fit the same images), the ambiguity of uncalibrated photometric stereo. This module
fits B and L to the images, leaving out shadows (too dark) and highlights (brighter than the fit), starting from
and then aligned with the prior normals (a network's prediction): A is the linear map that brings the fitted
normals closest to the prior (least squares). So the images give the detail and the prior picks the frame, with no light
information.

The prior cannot settle one direction of A well: a network trained by regression tends to flatten (n_z too
large), and a depth scaling (n_x, n_y, n_z / s) with lights (l_x, l_y, s l_z) fits the images equally. Where the
object has highlights, their positions do: a highlight of light l lies where the normal is halfway between l and
the viewer. ``depth_scale="highlights"`` picks the scale s that lines them up, and keeps s = 1 when the
highlights disagree or there are none.

When the refined normals end up far from the prior on average (``max_change_deg``), the fit has gone astray
(lighting that is not one distant light per image, too few usable values) and the prior is returned unchanged.

Normals are in the DiLiGenT frame: x right, y up, z toward the camera; the viewer is taken at +z (orthographic).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from geoprior.io.images import RGB2GRAY_WEIGHTS

__all__ = ["MIN_REFINE_IMAGES", "ShadingRefinement", "refine_with_shading"]

#: Fewer images than this leave too few lit, highlight-free observations per pixel for a reliable fit.
MIN_REFINE_IMAGES = 6

_DEPTH_SCALES = np.exp(np.linspace(np.log(1 / 3), np.log(3), 97))  # tried by the highlights, 1.0 among them


@dataclass(frozen=True)
class ShadingRefinement:
    """normals [H, W, 3] float32 unit (the prior's where a pixel had < 3 usable images); mask [H, W] bool: the
    input mask where the prior is a finite non-zero normal; lights [K, 3] light vectors (direction x intensity,
    up to one common factor; NaN when nothing was fitted); fitted [H, W] bool pixels fitted from the images;
    inlier_fraction: share of (pixel, image) values used; depth_scale: s applied (1.0: none);
    highlight_error_deg: mean angle between highlight normals and half vectors at s (None: no highlights found);
    change_deg: mean angle between the refined normals and the prior; applied: False when that exceeded
    ``max_change_deg`` (or nothing could be fitted) and ``normals`` are the prior's."""

    normals: np.ndarray
    mask: np.ndarray
    lights: np.ndarray
    fitted: np.ndarray
    inlier_fraction: float
    depth_scale: float
    highlight_error_deg: float | None
    change_deg: float
    applied: bool


def _unit(x: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(x, axis=-1, keepdims=True)
    return np.divide(x, norm, out=np.zeros_like(x), where=norm > 0)


def _outer(x: np.ndarray) -> np.ndarray:
    """Row-wise outer products: [N, 3] -> [N, 9]."""
    return (x[:, :, None] * x[:, None, :]).reshape(len(x), 9)


def _solve_lights(intensity: np.ndarray, weights: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Weighted least squares per image: L [3, K] from I [P, K], W [P, K], B [P, 3]."""
    gram = (weights.T @ _outer(b)).reshape(-1, 3, 3) + 1e-9 * np.eye(3)
    rhs = (weights * intensity).T @ b  # [K, 3]
    return np.linalg.solve(gram, rhs[..., None])[..., 0].T


def _solve_normals(intensity: np.ndarray, weights: np.ndarray, lights: np.ndarray) -> np.ndarray:
    """Weighted least squares per pixel: B [P, 3] from I [P, K], W [P, K], L [3, K]."""
    gram = (weights @ _outer(lights.T)).reshape(-1, 3, 3) + 1e-9 * np.eye(3)
    rhs = (weights * intensity) @ lights.T  # [P, 3]
    return np.linalg.solve(gram, rhs[..., None])[..., 0]


def _inliers(intensity: np.ndarray, fit: np.ndarray, dark: float, spread: float) -> np.ndarray:
    """Values that are lit (above ``dark``) and not brighter than the fit by more than ``spread`` x the median
    absolute residual, nor by more than ``dark`` (highlights; the second bound keeps a near-exact fit from
    dropping values over rounding-sized residuals)."""
    residual = intensity - fit
    scale = float(np.median(np.abs(residual)))
    return (intensity > dark) & (residual < max(spread * scale, dark))


def _aligning_map(b: np.ndarray, prior: np.ndarray) -> np.ndarray:
    """The 3 x 3 map A minimising sum_p |unit(b_p) A - prior_p|^2: least squares with the prior's noise in the
    target, where it does not bias A (rows of b [P, 3], prior [P, 3] unit)."""
    return np.linalg.lstsq(_unit(b), prior, rcond=None)[0]


def _highlight_scale(intensity: np.ndarray, b: np.ndarray, lights: np.ndarray,
                     max_error_deg: float) -> tuple[float, float | None]:
    """The depth scale s that puts each image's brightest residuals where the normal is its half vector."""
    residual = intensity - np.clip(b @ lights, 0, None)
    count = min(max(5, intensity.shape[0] // 1000), intensity.shape[0])
    top = np.argpartition(residual, -count, axis=0)[-count:]  # [count, K], in no order
    strength = np.take_along_axis(residual, top, axis=0)
    lit = np.take_along_axis(intensity, top, axis=0)
    images = np.flatnonzero(strength.mean(0) > 0.25 * lit.mean(0))  # a real highlight stands out of the shading
    if len(images) < 3:
        return 1.0, None
    view = np.array([0.0, 0.0, 1.0])
    candidates = b[top[:, images]]  # [count, k, 3]
    errors = []
    for s in _DEPTH_SCALES:
        normals = _unit(candidates / np.array([1.0, 1.0, s]))
        halves = _unit(_unit((lights * np.array([[1.0], [1.0], [s]])).T) + view)  # [K, 3]
        peaks = _unit(np.einsum("ck,cki->ki", strength[:, images], normals))  # [k, 3]
        cos = np.clip(np.sum(peaks * halves[images], axis=1), -1.0, 1.0)
        errors.append(float(np.degrees(np.arccos(cos)).mean()))
    best = int(np.argmin(errors))
    if errors[best] > max_error_deg:
        return 1.0, errors[best]
    return float(_DEPTH_SCALES[best]), errors[best]


def refine_with_shading(
    images: np.ndarray,
    mask: np.ndarray,
    prior: np.ndarray,
    *,
    depth_scale: Literal["prior", "highlights"] = "highlights",
    iterations: int = 6,
    dark: float = 0.02,
    spread: float = 2.5,
    max_highlight_error_deg: float = 12.0,
    max_change_deg: float = 20.0,
) -> ShadingRefinement:
    """Refine ``prior`` normals with the shading of ``images``, with no light information.

    images: [K, H, W, 3] (RGB) or [K, H, W] (grey), linear, any scale. mask: [H, W] bool object pixels.
    prior: [H, W, 3] normals (e.g. ``Prediction.normals``), used where non-zero. depth_scale: "prior" keeps the
    prior's depth scale, "highlights" lets the highlights set it (see the module docstring). dark: values below
    this share of the object's 99th-percentile brightness count as shadow. spread: residuals above this many
    median absolute residuals count as highlights. max_change_deg: a refinement that moves the normals more than
    this on average is not applied.
    Non-finite image values count as shadow. Returns a :class:`ShadingRefinement` (the prior, ``applied`` False,
    when the fit finds nothing to align: fewer than 3 fitted pixels, or fitted normals all in one plane); raises
    ValueError on inconsistent shapes, fewer than :data:`MIN_REFINE_IMAGES` images, fewer than 3 pixels with a
    prior normal, or ``iterations`` < 1.
    """
    images = np.asarray(images)
    if images.ndim not in (3, 4) or (images.ndim == 4 and images.shape[3] != 3):
        raise ValueError(f"images must be [K, H, W, 3] or [K, H, W], got {images.shape}")
    num, height, width = images.shape[:3]
    if num < MIN_REFINE_IMAGES:
        raise ValueError(f"shading refinement needs at least {MIN_REFINE_IMAGES} images, got {num}")
    mask = np.asarray(mask, dtype=bool)
    prior = np.asarray(prior, dtype=np.float64)
    if mask.shape != (height, width) or prior.shape != (height, width, 3):
        raise ValueError(f"mask {mask.shape} and prior {prior.shape} must be [{height}, {width}] and "
                         f"[{height}, {width}, 3] for these images")
    if depth_scale not in ("prior", "highlights"):
        raise ValueError(f"depth_scale must be 'prior' or 'highlights', got {depth_scale!r}")
    if iterations < 1:
        raise ValueError(f"iterations must be >= 1, got {iterations}")
    valid = mask & (np.linalg.norm(prior, axis=-1) > 0) & np.isfinite(prior).all(axis=-1)
    if valid.sum() < 3:
        raise ValueError("shading refinement needs at least 3 object pixels with a prior normal")

    values = images[:, valid].astype(np.float64)  # [K, P, 3] or [K, P]
    intensity = (values @ RGB2GRAY_WEIGHTS if values.ndim == 3 else values).T  # [P, K]
    intensity = np.where(np.isfinite(intensity), intensity, 0.0)  # unreadable values count as shadow
    intensity = intensity / (np.percentile(intensity, 99) + 1e-12)
    target = _unit(prior[valid])
    b = target.copy()
    weights = (intensity > dark).astype(np.float64)
    for _ in range(iterations):
        used = weights  # the weights of this solve: they decide which pixels were fitted
        lights = _solve_lights(intensity, used, b)
        b = _solve_normals(intensity, used, lights)
        weights = _inliers(intensity, np.clip(b @ lights, 0, None), dark, spread).astype(np.float64)
    fitted = used.sum(1) >= 3
    a = _aligning_map(b[fitted], target[fitted]) if fitted.sum() >= 3 else None
    found = a is not None and np.linalg.cond(a) <= 1e8  # else nothing to fit, or fitted normals in a plane
    scale, highlight_error, refined = 1.0, None, target
    if not found:
        lights = np.full((3, num), np.nan)
    else:
        b, lights = b @ a, np.linalg.solve(a, lights)
        if depth_scale == "highlights":
            scale, highlight_error = _highlight_scale(intensity[fitted], b[fitted], lights, max_highlight_error_deg)
            b, lights = b / np.array([1.0, 1.0, scale]), lights * np.array([[1.0], [1.0], [scale]])
        refined = np.where(fitted[:, None], _unit(b), target)
    change = float(np.degrees(np.arccos(np.clip(np.sum(refined * target, axis=1), -1.0, 1.0))).mean())
    applied = found and change <= max_change_deg
    normals = np.zeros((height, width, 3), np.float32)
    normals[valid] = refined if applied else target
    fitted_map = np.zeros((height, width), bool)
    fitted_map[valid] = fitted
    return ShadingRefinement(normals, valid, lights.T.astype(np.float32), fitted_map, float(used.mean()), scale,
                             highlight_error, change, applied)

"""Light directions from a mirror (chrome) sphere in each image: the calibration of RTI domes and of DiLiGenT.

Orthographic viewer along +z (x right, y up, z toward the camera). The sphere's centre and radius come from its
mask (the centroid, and the radius of a disc of the same area). In each image the highlight is the connected
region around the brightest value inside the sphere that stays above ``level`` x that value; its weighted
centroid (weights: value minus the threshold) gives the sub-pixel point where the sphere's normal n bisects the
view direction v = (0, 0, 1) and the light, so the light is the reflection of v about n: l = 2 (n . v) n - v.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from geoprior.io.images import RGB2GRAY_WEIGHTS

__all__ = ["Highlight", "Sphere", "chrome_ball_lights", "highlight_light", "sphere_from_mask"]


@dataclass(frozen=True)
class Sphere:
    """A sphere's outline in the image: centre (column x, row y) in pixels (pixel (i, j) has its centre at
    x = j, y = i) and radius in pixels."""

    x: float
    y: float
    radius: float


@dataclass(frozen=True)
class Highlight:
    """One image's highlight: direction [3] unit light (x right, y up, z toward the camera), centroid (column,
    row) in pixels, pixels in the highlight, its distance from the centre as a share of the radius."""

    direction: np.ndarray
    centroid: tuple[float, float]
    pixels: int
    rim_distance: float


def sphere_from_mask(mask: np.ndarray, *, min_radius: float = 4.0, min_roundness: float = 0.9) -> Sphere:
    """The sphere of ``mask`` [H, W] bool (one filled disc): centroid and the radius of a disc of its area.
    ValueError when the mask is empty, too small, not one round blob (its area over that of the smallest
    enclosing disc below ``min_roundness``) or cut by the image border."""
    mask = np.asarray(mask, dtype=bool)
    if mask.ndim != 2:
        raise ValueError(f"sphere mask must be [H, W], got {mask.shape}")
    rows, cols = np.nonzero(mask)
    if not len(rows):
        raise ValueError("sphere mask is empty")
    radius = float(np.sqrt(len(rows) / np.pi))
    if radius < min_radius:
        raise ValueError(f"sphere mask too small: radius {radius:.1f} px (needs {min_radius})")
    x, y = float(cols.mean()), float(rows.mean())
    height, width = mask.shape
    if x - radius < -0.5 or y - radius < -0.5 or x + radius > width - 0.5 or y + radius > height - 0.5:
        raise ValueError(f"sphere mask touches the image border (centre {x:.1f}, {y:.1f}, radius {radius:.1f} px): "
                         "the whole sphere must be in view")
    farthest = float(np.sqrt(((cols - x) ** 2 + (rows - y) ** 2).max())) + 0.5
    roundness = (radius / farthest) ** 2
    if roundness < min_roundness:
        raise ValueError(f"sphere mask is not one round disc (area {roundness:.2f} of its enclosing circle's; "
                         f"needs {min_roundness})")
    return Sphere(x, y, radius)


def _grey(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    values = image.astype(np.float64)
    return values @ RGB2GRAY_WEIGHTS if values.ndim == 3 else values


def _saturated(image: np.ndarray, inside: np.ndarray) -> np.ndarray:
    """[H, W] bool: values at the clipping level (the integer type's maximum; float: 1 or above)."""
    image = np.asarray(image)
    level = float(np.iinfo(image.dtype).max) if np.issubdtype(image.dtype, np.integer) else 1.0
    clipped = image >= level * 0.998
    return (clipped.any(axis=2) if clipped.ndim == 3 else clipped) & inside


def highlight_light(image: np.ndarray, sphere: Sphere, *, level: float = 0.5, max_rim: float = 0.95,
                    min_contrast: float = 2.0, max_clipped: float = 0.25, name: str = "image") -> Highlight:
    """The light of one ``image`` [H, W, 3] / [H, W] (linear) from the highlight on ``sphere``.

    ValueError naming ``name`` when there is no highlight inside the sphere (its brightest value is not
    ``min_contrast`` x the sphere's median), when the highlight lies at the rim (its centroid beyond ``max_rim``
    of the radius, or touching the outline: a grazing normal, the light behind the sphere) and when the sphere is
    clipped (more than ``max_clipped`` of it saturated, or the highlight region covering that much).
    """
    grey = _grey(image)
    if grey.ndim != 2:
        raise ValueError(f"{name}: expected an image [H, W, 3] or [H, W], got {np.shape(image)}")
    rows, cols = np.indices(grey.shape)
    distance = np.hypot(cols - sphere.x, rows - sphere.y)
    inside = distance <= sphere.radius - 0.5
    if not inside.any():
        raise ValueError(f"{name}: the sphere lies outside the image")
    values = np.where(inside & np.isfinite(grey), grey, -np.inf)
    area = int(inside.sum())
    clipped = _saturated(image, inside)
    if clipped.sum() > max_clipped * area:
        raise ValueError(f"{name}: the sphere is clipped ({clipped.sum() / area:.0%} of it saturated); lower the "
                         "exposure")
    peak = float(values.max())
    median = float(np.median(grey[inside]))
    if not np.isfinite(peak) or peak <= 0 or peak < min_contrast * max(median, 0.0):
        raise ValueError(f"{name}: no highlight inside the sphere (brightest {peak:.4g} is not {min_contrast} x the "
                         f"sphere's median {median:.4g})")
    threshold = peak * level if median <= 0 else median + level * (peak - median)
    above = (values >= threshold).astype(np.uint8)
    count, labels = cv2.connectedComponents(above, connectivity=8)
    seed = np.unravel_index(int(np.argmax(values)), values.shape)
    region = labels == labels[seed]
    pixels = int(region.sum())
    if pixels > max_clipped * area:
        raise ValueError(f"{name}: the highlight covers {pixels / area:.0%} of the sphere: not a mirror's highlight "
                         "(a matte or clipped sphere?)")
    weights = (values - threshold)[region] + 1e-12 * peak
    cx = float(np.sum(weights * cols[region]) / weights.sum())
    cy = float(np.sum(weights * rows[region]) / weights.sum())
    rim = float(np.hypot(cx - sphere.x, cy - sphere.y) / sphere.radius)
    outline = distance[region].max() > sphere.radius - 1.5
    if rim > max_rim or outline:
        raise ValueError(f"{name}: the highlight is at the sphere's rim ({rim:.2f} of the radius from the centre): "
                         "the light is too far behind the sphere to be measured")
    nx, ny = (cx - sphere.x) / sphere.radius, -(cy - sphere.y) / sphere.radius
    normal = np.array([nx, ny, np.sqrt(max(0.0, 1.0 - nx * nx - ny * ny))])
    light = 2.0 * normal[2] * normal - np.array([0.0, 0.0, 1.0])
    return Highlight(light / np.linalg.norm(light), (cx, cy), pixels, rim)


def chrome_ball_lights(images: np.ndarray, mask: np.ndarray, *, names: list[str] | None = None,
                       **options: float) -> tuple[np.ndarray, list[Highlight]]:
    """Light directions [K, 3] (x right, y up, z toward the camera) of ``images`` [K, H, W, 3] / [K, H, W] from
    the mirror sphere of ``mask`` [H, W], and each image's :class:`Highlight`. ``options`` go to
    :func:`highlight_light`; its errors name ``names[k]``."""
    images = np.asarray(images)
    if images.ndim not in (3, 4) or images.shape[1:3] != np.shape(mask):
        raise ValueError(f"images {images.shape} and sphere mask {np.shape(mask)} must share H, W")
    sphere = sphere_from_mask(mask)
    found = [highlight_light(image, sphere, name=names[k] if names else f"image {k}", **options)
             for k, image in enumerate(images)]
    return np.stack([h.direction for h in found]), found

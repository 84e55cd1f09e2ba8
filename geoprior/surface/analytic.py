"""Analytic test surfaces with exact normals and depth (for tests and benchmarks).

Each returns an :class:`AnalyticSurface`: normals [H, W, 3] float32 (x right, y up, z toward the camera; 0
outside the mask), mask [H, W] bool, depth [H, W] float64 (orthographic: height toward the camera in pixels;
perspective: depth along the optical axis; NaN outside) and the camera that sees it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geoprior.surface.projection import Camera, OrthographicCamera, PerspectiveCamera

__all__ = ["AnalyticSurface", "hemisphere", "perspective_sphere", "plane_with_box", "revolution"]


@dataclass(frozen=True)
class AnalyticSurface:
    name: str
    normals: np.ndarray
    mask: np.ndarray
    depth: np.ndarray
    camera: Camera

    @property
    def depth_range(self) -> float:
        d = self.depth[self.mask]
        return float(d.max() - d.min())


def _grid(shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """x right, y up, in pixels from the image centre, at the pixel centres: ([H, W], [H, W])."""
    H, W = shape
    rows, cols = np.mgrid[0:H, 0:W].astype(np.float64)
    return cols - (W - 1) / 2, -(rows - (H - 1) / 2)


def _from_gradient(name: str, z: np.ndarray, dz_dx: np.ndarray, dz_dy: np.ndarray, mask: np.ndarray
                   ) -> AnalyticSurface:
    n = np.stack([-dz_dx, -dz_dy, np.ones_like(z)], axis=2)
    n /= np.linalg.norm(n, axis=2, keepdims=True)
    n[~mask] = 0
    return AnalyticSurface(name, n.astype(np.float32), mask, np.where(mask, z, np.nan), OrthographicCamera())


def hemisphere(size: int = 128, radius: float | None = None, centre: tuple[float, float] = (0.0, 0.0)
               ) -> AnalyticSurface:
    """Orthographic hemisphere of ``radius`` (default 0.45 * size) pixels; mask: pixel centres inside the disk."""
    radius = 0.45 * size if radius is None else radius
    x, y = _grid((size, size))
    x, y = x - centre[0], y - centre[1]
    r2 = x * x + y * y
    mask = r2 < radius * radius
    z = np.sqrt(np.clip(radius * radius - r2, 0, None))
    n = np.stack([x, y, z], axis=2) / radius
    n[~mask] = 0
    return AnalyticSurface("hemisphere", n.astype(np.float32), mask, np.where(mask, z, np.nan), OrthographicCamera())


def revolution(size: int = 128, height: float | None = None) -> AnalyticSurface:
    """Orthographic surface of revolution on the full rectangle: a Gaussian hill with a ripple,
    z(r) = h exp(-(r / s)^2) (1 + 0.2 cos(3 pi r / s)), s = size / 3."""
    h = 0.25 * size if height is None else height
    s = size / 3
    x, y = _grid((size, size))
    r = np.sqrt(x * x + y * y)
    env, ripple = np.exp(-((r / s) ** 2)), 1 + 0.2 * np.cos(3 * np.pi * r / s)
    z = h * env * ripple
    dz_dr = h * (env * (-2 * r / s**2) * ripple + env * (-0.2 * 3 * np.pi / s) * np.sin(3 * np.pi * r / s))
    with np.errstate(invalid="ignore", divide="ignore"):
        cos_t, sin_t = np.where(r > 0, x / r, 0.0), np.where(r > 0, y / r, 0.0)
    return _from_gradient("revolution", z, dz_dr * cos_t, dz_dr * sin_t, np.ones((size, size), bool))


def plane_with_box(size: int = 128, height: float | None = None) -> AnalyticSurface:
    """Orthographic plane (z = 0) with a box of ``height`` (default size / 8) pixels on it whose four edges are
    rounded with radius ``height``: the lid falls to the plane over a quarter circle, vertically at its foot.

    Its outline is an occluding contour, as on real objects: the box's normals graze there while the plane's face
    the camera, so the height step between neighbouring pixels is large and one-sided. (A box with a flat lid and
    vertical walls would leave its height out of the normals altogether: every step height fits them exactly.)
    """
    height = size / 8 if height is None else height
    x, y = _grid((size, size))
    half = size / 4
    dx, dy = half - np.abs(x), half - np.abs(y)  # distance inside the box to its vertical / horizontal edges
    box = (dx > 0) & (dy > 0)
    use_x = dx <= dy
    d = np.where(use_x, dx, dy)
    t = np.clip(height - d, 0, None)  # horizontal distance from the start of the rounding
    z = np.where(box, np.sqrt(np.clip(height**2 - t**2, 0, None)), 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        slope = np.where(box & (t > 0), t / np.maximum(z, 1e-12), 0.0)  # |dz/dd| on the rounding
    dz_dx = np.where(use_x, -np.sign(x) * slope, 0.0)
    dz_dy = np.where(use_x, 0.0, -np.sign(y) * slope)
    return _from_gradient("plane_with_box", z, dz_dx, dz_dy, np.ones((size, size), bool))


def perspective_sphere(size: int = 256, focal: float = 600.0, radius: float = 1.5,
                       centre: tuple[float, float, float] = (0.4, -0.3, 10.0)) -> AnalyticSurface:
    """A sphere seen by a pinhole camera with ``focal`` pixels (principal point at the image centre); ``centre``
    in the OpenCV camera frame (x right, y down, z forward), depth = z of the hit point."""
    camera = PerspectiveCamera.from_focal(focal, (size, size))
    rays = camera.rays((size, size))
    c = np.asarray(centre, dtype=np.float64)
    rc = rays @ c
    rr = np.sum(rays * rays, axis=2)
    disc = rc * rc - rr * (c @ c - radius * radius)
    mask = disc > 0
    t = (rc - np.sqrt(np.clip(disc, 0, None))) / rr
    points = t[..., None] * rays
    m = (points - c) / radius  # outward normal, OpenCV frame
    n = m * np.array([1.0, -1.0, -1.0])
    n[~mask] = 0
    return AnalyticSurface("perspective_sphere", n.astype(np.float32), mask, np.where(mask, t, np.nan), camera)

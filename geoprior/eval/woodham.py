"""Woodham (1980) calibrated least-squares photometric stereo with DiLiGenT's official L2 conventions.

Follows spec datasets.md 6.1, which reproduces the published L2 row (ball 4.10 deg, mean 15.39 deg):

1. images as read, integer files divided by 65535 (16-bit) or 255, RGB order;
2. each channel divided by that image's ``light_intensities.txt`` row (R, G, B);
3. grey with MATLAB ``rgb2gray`` weights, then clamped to [0, 1] as MATLAB does for double input;
4. per mask pixel, least squares over all images, ``n = pinv(L) i`` with L as given, then normalised;
5. (scoring, not here) MAE over ``mask.png`` against ``Normal_gt.mat``: ``mean_angular_error(protocol="mask")``.
"""

from __future__ import annotations

import numpy as np

from geoprior.io.images import RGB2GRAY_WEIGHTS
from geoprior.io.objects import PSObject

__all__ = ["RGB2GRAY_WEIGHTS", "woodham", "woodham_object"]


def woodham(
    images: np.ndarray,
    light_dirs: np.ndarray,
    mask: np.ndarray | None = None,
    light_intensities: np.ndarray | None = None,
    *,
    clamp: bool = True,
) -> np.ndarray:
    """Least-squares normals from K images under known directional lights.

    images: [K, H, W, 3] RGB (or [K, H, W] grey) float, linear, integer files scaled to [0, 1].
    light_dirs: [K, 3] unit directions (x right, y up, z toward the camera), used as given.
    mask: [H, W] bool pixels to solve (None: all).
    light_intensities: [K, 3] per channel (R, G, B), [K] for grey images, or None.
    clamp: clamp the grey values to [0, 1] (MATLAB ``rgb2gray`` on doubles does; needed for the published L2).
    Returns float64 [H, W, 3] unit normals, 0 outside the mask and where the solution is zero.
    """
    images = np.asarray(images)
    light_dirs = np.asarray(light_dirs, dtype=np.float64)
    if images.ndim not in (3, 4) or (images.ndim == 4 and images.shape[3] != 3):
        raise ValueError(f"images must be [K, H, W, 3] or [K, H, W], got {images.shape}")
    K, H, W = images.shape[:3]
    if light_dirs.shape != (K, 3):
        raise ValueError(f"light_dirs must be [{K}, 3] for {K} images, got {light_dirs.shape}")
    if K < 3:
        raise ValueError(f"photometric stereo needs at least 3 images, got {K}")
    mask = np.ones((H, W), bool) if mask is None else np.asarray(mask, dtype=bool)
    if mask.shape != (H, W):
        raise ValueError(f"mask {mask.shape} does not match the images {(H, W)}")

    observed = images[:, mask].astype(np.float64)  # [K, P, 3] or [K, P]
    if light_intensities is not None:
        intensities = np.asarray(light_intensities, dtype=np.float64)
        expected = (K, 3) if observed.ndim == 3 else (K,)
        if intensities.shape != expected:
            raise ValueError(f"light_intensities must be {list(expected)} for these images, got {intensities.shape}")
        observed = observed / (intensities[:, None, :] if observed.ndim == 3 else intensities[:, None])
    grey = observed @ RGB2GRAY_WEIGHTS if observed.ndim == 3 else observed  # [K, P]
    if clamp:
        grey = np.clip(grey, 0.0, 1.0)

    scaled = np.linalg.pinv(light_dirs) @ grey  # [3, P] = albedo * n
    norm = np.linalg.norm(scaled, axis=0)
    unit = np.divide(scaled, norm, out=np.zeros_like(scaled), where=norm > 0)
    normals = np.zeros((H, W, 3))
    normals[mask] = unit.T
    return normals


def woodham_object(obj: PSObject, *, clamp: bool = True) -> np.ndarray:
    """:func:`woodham` on a :class:`PSObject` that carries light directions (e.g. from ``read_diligent``)."""
    if obj.light_dirs is None:
        raise ValueError(f"{obj.name}: no light directions; Woodham needs calibrated lights")
    return woodham(obj.images, obj.light_dirs, obj.mask, obj.light_intensities, clamp=clamp)

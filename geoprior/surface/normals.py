"""Normal maps in, integration targets out: validation, repair policy and the per-pixel gradient equations.

Every integrator solves for one unknown ``y`` per masked pixel, in pixel units:

- orthographic: ``y`` is the height toward the camera (pixels);
- perspective: ``y = f * log(depth)`` with ``f = sqrt(fx * fy)`` (so a relative depth change of 1/f reads as one
  pixel, and the same stiffness ``k`` means the same for both cameras); depth = exp(y / f).

For a unit normal n (x right, y up, z toward the camera) at pixel (u, v) = (column, row) the surface satisfies,
along the image axes, ``facing * dy/du = b_u`` and ``facing * dy/dv = b_v`` where

- orthographic: facing = n_z, b_u = -n_x, b_v = n_y;
- perspective (m = (n_x, -n_y, -n_z) in the OpenCV frame, ray r = ((u - cx)/fx, (v - cy)/fy, 1)):
  facing = -m.r, b_u = n_x f / fx, b_v = -n_y f / fy.

(Derivation: the tangent d(depth * r)/du is orthogonal to m.) Multiplying through by ``facing`` instead of
dividing keeps grazing normals harmless: they simply carry little weight.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Literal

import numpy as np

from geoprior.surface.projection import Camera, OrthographicCamera, PerspectiveCamera

__all__ = ["GradientField", "check_normals", "gradient_field"]

_logger = logging.getLogger(__name__)

BackFacing = Literal["error", "clamp"]

#: Normals within this of unit length are used as they are (a 16-bit decode is within 5e-5): Cao et al.'s
#: re-weighting is sensitive at that level (DiLiGenT harvest 1.84 mm as decoded, 1.93 renormalised).
UNIT_TOLERANCE = 1e-3
#: Normals whose facing component is below -this are "facing away" (beyond 8/16-bit quantisation of a grazing one).
BACK_FACING_TOLERANCE = 0.05


@dataclass(frozen=True)
class GradientField:
    """Per-pixel equations ``facing * dy/du = b_u``, ``facing * dy/dv = b_v`` (float64 [H, W] each, 0 outside).

    unit: factor from y to the camera's natural unknown (1 orthographic, f = sqrt(fx fy) perspective).
    scale_u, scale_v: factor from these equations to Cao et al.'s, whose perspective unknown is log(depth) and
    whose equation along u (v) carries fx (fy): fx / f and fy / f (1 orthographic). Scheme "paper" solves theirs.
    """

    facing: np.ndarray
    b_u: np.ndarray
    b_v: np.ndarray
    unit: float
    scale_u: float = 1.0
    scale_v: float = 1.0


def _facing(normals: np.ndarray, camera: Camera) -> np.ndarray:
    """Cosine between each normal and the direction to the camera, [H, W] (> 0: facing the camera)."""
    if isinstance(camera, OrthographicCamera):
        return normals[:, :, 2].copy()
    rays = camera.rays(normals.shape[:2])
    rays /= np.linalg.norm(rays, axis=2, keepdims=True)
    m = normals * np.array([1.0, -1.0, -1.0])  # OpenCV frame
    return -np.sum(m * rays, axis=2)


def check_normals(
    normals: np.ndarray,
    mask: np.ndarray | None,
    camera: Camera,
    *,
    source: str = "normals",
    mask_source: str = "mask",
    back_facing: BackFacing = "error",
) -> tuple[np.ndarray, np.ndarray, dict]:
    """Validate a normal map and return (unit normals [H, W, 3] float64 (0 outside), mask [H, W] bool, report).

    mask None: the pixels with a finite, non-zero normal. Inside the mask, NaN/Inf or zero-length normals are
    refused; lengths off by more than UNIT_TOLERANCE are *normalised* (report["renormalised"] counts them).
    Normals facing away from the camera (facing < -0.05) are refused with ``back_facing="error"``, or tilted to
    grazing with ``"clamp"`` (report["clamped"]); slightly negative ones (quantised grazing normals) are always
    clamped. Errors are ValueError naming ``source`` / ``mask_source``.
    """
    normals = np.asarray(normals)
    if normals.ndim != 3 or normals.shape[2] != 3:
        raise ValueError(f"{source}: a normal map must be [H, W, 3], got shape {normals.shape}")
    if not np.issubdtype(normals.dtype, np.floating):
        raise ValueError(f"{source}: normals must be float (decoded unit vectors), got {normals.dtype}")
    if back_facing not in ("error", "clamp"):
        raise ValueError(f"back_facing must be 'error' or 'clamp', got {back_facing!r}")
    normals = normals.astype(np.float64)
    finite = np.isfinite(normals).all(axis=2)
    if not finite.all():
        normals = np.where(finite[:, :, None], normals, 0.0)  # NaN outside the mask must not leak into products
    length = np.sqrt(np.einsum("ijk,ijk->ij", normals, normals))
    if mask is None:
        mask = finite & (length > 1e-6)
    else:
        mask = np.asarray(mask)
        if mask.shape != normals.shape[:2]:
            raise ValueError(f"{mask_source}: mask is {mask.shape[0]} x {mask.shape[1] if mask.ndim > 1 else '?'}, "
                             f"but {source} is {normals.shape[0]} x {normals.shape[1]}")
        mask = mask.astype(bool)
        bad = int((mask & ~finite).sum())
        if bad:
            raise ValueError(f"{source}: {bad} normal(s) inside the mask are NaN/Inf; fix them or leave them "
                             f"out of {mask_source}")
        zero = int((mask & finite & (length <= 1e-6)).sum())
        if zero:
            raise ValueError(f"{source}: {zero} normal(s) inside the mask have zero length; fix them or leave them "
                             f"out of {mask_source}")
    if not mask.any():
        what = mask_source if mask_source != "mask" else f"{source} (no valid normal)"
        raise ValueError(f"{what}: the mask is empty, nothing to integrate")
    off = mask & (np.abs(length - 1) > UNIT_TOLERANCE)
    report = {"pixels": int(mask.sum()), "renormalised": int(off.sum()), "clamped": 0}
    unit = normals * (mask / np.where(off, length, 1.0))[:, :, None]  # unit inside, 0 outside
    if report["renormalised"]:
        _logger.info("%s: normalised %d non-unit normals", source, report["renormalised"])

    facing = _facing(unit, camera)
    away = mask & (facing < -BACK_FACING_TOLERANCE)
    if away.any() and back_facing == "error":
        raise ValueError(
            f"{source}: {int(away.sum())} of {int(mask.sum())} normals face away from the camera; geoprior normals "
            "are x right, y up, z toward the camera (convert OpenCV-frame normals with "
            "geoprior.frames.convert_normals), or pass back_facing='clamp' (CLI: --clamp-back-facing) to tilt them "
            "to grazing")
    tilt = mask & (facing < 0)
    if tilt.any():
        unit[tilt] = _tilt_to_grazing(unit, tilt, camera)
        report["clamped"] = int(tilt.sum())
        _logger.info("%s: tilted %d back-facing normals to grazing", source, report["clamped"])
    return unit, mask, report


def _tilt_to_grazing(unit: np.ndarray, where: np.ndarray, camera: Camera) -> np.ndarray:
    """Remove the away-facing component of the normals at ``where`` (-> [n, 3] unit, perpendicular to the view)."""
    n = unit[where]
    if isinstance(camera, OrthographicCamera):
        view = np.broadcast_to(np.array([0.0, 0.0, 1.0]), n.shape)
    else:
        rays = camera.rays(unit.shape[:2])[where] * np.array([1.0, -1.0, -1.0])  # toward the scene, our frame
        view = -rays / np.linalg.norm(rays, axis=1, keepdims=True)  # toward the camera
    n = n - np.sum(n * view, axis=1, keepdims=True) * view
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.where(length > 1e-9, n / np.maximum(length, 1e-12), view)


def gradient_field(normals: np.ndarray, mask: np.ndarray, camera: Camera) -> GradientField:
    """Unit normals [H, W, 3] -> the gradient equations of the module docstring (0 outside ``mask``)."""
    nx, ny, nz = normals[:, :, 0], normals[:, :, 1], normals[:, :, 2]
    if isinstance(camera, OrthographicCamera):
        facing, b_u, b_v, unit = nz.copy(), -nx, ny.copy(), 1.0
        scale_u = scale_v = 1.0
    elif isinstance(camera, PerspectiveCamera):
        unit = float(np.sqrt(camera.fx * camera.fy))
        rays = camera.rays(normals.shape[:2])  # ray_z = 1, as the equation needs
        facing = -np.sum(normals * np.array([1.0, -1.0, -1.0]) * rays, axis=2)
        b_u, b_v = nx * (unit / camera.fx), -ny * (unit / camera.fy)
        scale_u, scale_v = camera.fx / unit, camera.fy / unit
    else:
        raise TypeError(f"camera must be an OrthographicCamera or PerspectiveCamera, got {type(camera).__name__}")
    zero = ~mask
    facing = np.where(zero, 0.0, np.maximum(facing, 0.0))
    return GradientField(facing, np.where(zero, 0.0, b_u), np.where(zero, 0.0, b_v), unit, scale_u, scale_v)

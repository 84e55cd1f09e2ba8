"""Ambient light in the image model: images = albedo x (ambient_k + light_k . n), a robust rank-4 factorisation.

Light adds up: a room light that stays while the moving light moves adds the same ambient image A [P] (albedo x
ambient, darker in concavities) to every image, so the images are rank 4, A 1^T + B L, not rank 3. Unclamped,
that split is ambiguous (A + b . c with lights l - c fits the same lit values); the attached and cast shadows fix
it: where b . l_k <= 0 only the ambient lights a pixel, I = A. The fit alternates per image (l_k from its lit
values less A) and per pixel ((A, b) from its lit values and its shadowed ones), with the same per-value
rejection as rank 3 (highlights brighter than the fit, saturated and unreadable values), from the prior's normals.
The images less A are then one distant light per image again, and the rest of the stage (rank-3 factorisation,
integrability to GBR, its resolution) runs on them unchanged.

Tried and left out: a free rank-4 factorisation with the ambient as the functional w . F_k = 1 and its image set
by the shadowed values (the lights' common z-component mimics a constant ambient: share 0.4-0.7 found on renders
with none), and integrability in four dimensions for the normal part (the rank-3 equation in bivectors, twelve
unknowns; gap 3-5 on renders where the rank-3 gap is in the hundreds).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geoprior.shading.factor import IntensityMatrix, solve_lights

__all__ = ["AmbientFit", "ambient_fit", "remove_ambient"]


def _solve_batched(gram: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Batched ridge-stabilised solves: gram [N, r, r], rhs [N, r] -> [N, r]."""
    size = gram.shape[-1]
    return np.linalg.solve(gram + 1e-9 * np.eye(size), rhs[..., None])[..., 0]


@dataclass(frozen=True)
class AmbientFit:
    """image [P] the albedo of the fit (|b|, in the matrix's units), ambient [K] each image's ambient coefficient
    (image x ambient_k is the ambient part of image k), share [K] the ambient part's
    share of each image's readable brightness, explained_gain: how much of the clamped rank-3 residual the
    ambient model removes (1 - its squared residual / rank 3's, on the values it used)."""

    image: np.ndarray
    ambient: np.ndarray
    share: np.ndarray
    explained_gain: float


def ambient_fit(matrix: IntensityMatrix, prior: np.ndarray, rank3_fit: np.ndarray, *, iterations: int = 8,
                spread: float = 2.5, floor: float = 0.02) -> AmbientFit:
    """The ambient part of the images in ``matrix`` (P pixels), fitted from ``prior`` [P, 3] unit normals;
    ``rank3_fit`` [P, K] is the rank-3 factorisation's product, for the comparison. Lit values brighter than the
    fit by more than ``spread`` median residuals (nor by ``floor``) are left out as highlights."""
    intensity, images = matrix.intensity, matrix.images
    readable = (matrix.usable if matrix.readable is None else matrix.readable) & images[None]
    b = prior.astype(np.float64) * np.percentile(intensity[matrix.usable], 90) if matrix.usable.any() else prior
    darkest = np.min(np.where(readable, intensity, np.inf), axis=1)
    ambient = np.where(np.isfinite(darkest), darkest, 0.0)  # each pixel's darkest value: its ambient, if shadowed
    kept, shadow = matrix.usable & images[None], np.zeros_like(readable)
    rows = np.zeros((4, intensity.shape[1]))
    for _ in range(iterations):
        lights = solve_lights(intensity - ambient[:, None], kept.astype(np.float64), b)
        direct = b @ lights
        residual = intensity - ambient[:, None] - np.clip(direct, 0, None)
        scale = float(np.median(np.abs(residual[readable]))) if readable.any() else 0.0
        clean = readable & (residual < max(spread * scale, floor))
        kept, shadow = clean & (direct > 0), clean & (direct <= 0)
        # per pixel (A, b): lit values A + b . l_k, shadowed ones A alone
        rows = np.concatenate([np.ones((1, lights.shape[1])), lights], axis=0)  # [4, K]
        w_lit, w_shadow = kept.astype(np.float64), shadow.astype(np.float64)
        gram = np.einsum("pk,ik,jk->pij", w_lit, rows, rows)
        gram[:, 0, 0] += w_shadow.sum(axis=1)
        rhs = (w_lit * intensity) @ rows.T
        rhs[:, 0] += (w_shadow * intensity).sum(axis=1)
        solved = np.linalg.solve(gram + 1e-9 * np.eye(4), rhs[..., None])[..., 0]
        ambient, b = np.clip(solved[:, 0], 0.0, None), solved[:, 1:]
    # a pixel's own ambient trades against its normal's z (the lights all face the camera): keep the albedo
    # x one ambient coefficient, the least-squares one over the pixels
    albedo = np.linalg.norm(b, axis=1)
    coefficient = float(ambient @ albedo / max(albedo @ albedo, 1e-12))
    part = coefficient * albedo[:, None] * np.ones(intensity.shape[1])[None]
    total = np.sum(np.where(readable, intensity, 0.0), axis=0)
    share = np.divide(np.sum(np.where(readable, part, 0.0), axis=0), total, out=np.zeros(len(total)),
                      where=total > 0)
    model = ambient[:, None] + np.clip(b @ rows[1:], 0, None)
    used = kept | shadow
    residual4 = float(np.sum((intensity - model)[used] ** 2))
    residual3 = float(np.sum((intensity - np.clip(rank3_fit, 0, None))[used] ** 2))
    gain = 1.0 - residual4 / residual3 if residual3 > 0 else 0.0
    return AmbientFit(albedo, np.full(intensity.shape[1], coefficient), share, gain)


def remove_ambient(matrix: IntensityMatrix, fit: AmbientFit, *, dark: float = 0.02) -> IntensityMatrix:
    """``matrix`` less the ambient part albedo x ambient_k; a value is usable when it was and what is left of it
    is lit (above ``dark`` x its image's 99th percentile of what is left)."""
    direct = matrix.intensity - fit.image[:, None] * fit.ambient[None]
    top = np.percentile(direct, 99, axis=0) if len(direct) else np.zeros(direct.shape[1])
    usable = matrix.usable & (direct > dark * top) & (direct > 0)
    images = matrix.images & (usable.mean(axis=0) >= 0.05)
    return IntensityMatrix(direct, usable & images[None], images, matrix.saturated_fraction, matrix.readable)

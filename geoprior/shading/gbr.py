"""The 3 x 3 ambiguity of uncalibrated photometric stereo: integrability reduces it to the GBR family, a prior
(a network's normals) and the highlights pick one member.

Pseudo-normals e [P, 3] from a factorisation are b = e A for an unknown invertible A (columns a1, a2, a3). Where b
is the albedo-scaled normal of a surface z(x, y) (x right, y up, the viewer at +z), b1 / b3 and b2 / b3 are
-z_x and -z_y, so d(b1 / b3)/dy = d(b2 / b3)/dx. With (u . a)(v . c) - (u . c)(v . a) = (u x v) . (a x c), that
is one linear equation per pixel in c1 = a3 x a1 and c2 = a3 x a2 (Yuille & Snow 1997):
(e x e_y) . c1 - (e x e_x) . c2 = 0. Its null vector gives A up to the generalised bas-relief map
b -> (b1 + mu b3, b2 + nu b3, lambda b3) (Belhumeur, Kriegman & Yuille 1999), which shading cannot resolve.
The prior resolves (mu, nu, lambda) in closed form (least squares of the cross product unit(b) x prior = 0) and
then robustly; a regressing network flattens, so where the object has consistent highlights their positions
set the whole map again (a highlight of light l lies where the normal is halfway between l and the viewer);
without them the diffuse maxima set the depth scale (:mod:`geoprior.shading.ldr`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geoprior.shading.factor import masked_blur, unit

__all__ = ["GBR_DEPTH_SCALES", "Integrability", "apply_gbr", "gbr_from_prior", "gbr_matrix", "highlight_gbr",
           "integrable_frame"]

#: Depth scales the highlights try (1.0 among them).
GBR_DEPTH_SCALES = np.exp(np.linspace(np.log(1 / 3), np.log(3), 97))


@dataclass(frozen=True)
class Integrability:
    """frame [3, 3]: e @ frame is integrable up to a GBR map (None: too few pixels); gap: second-smallest over
    smallest eigenvalue of the constraints' normal matrix (large: one clear integrable frame); residual: the
    constraints' RMS at the null vector relative to the RMS of their rows (0: exactly integrable); pixels: rows
    used."""

    frame: np.ndarray | None
    gap: float
    residual: float
    pixels: int


def _constraint_rows(e: np.ndarray, fitted: np.ndarray) -> np.ndarray:
    """[N, 6] rows (e x e_y, -(e x e_x)) at pixels whose four neighbours are fitted too (central differences);
    e [H, W, 3]."""
    inner = (slice(1, -1), slice(1, -1))
    centre = fitted[inner] & fitted[1:-1, 2:] & fitted[1:-1, :-2] & fitted[2:, 1:-1] & fitted[:-2, 1:-1]
    here = e[inner][centre]
    e_x = (e[1:-1, 2:][centre] - e[1:-1, :-2][centre]) / 2
    e_y = (e[:-2, 1:-1][centre] - e[2:, 1:-1][centre]) / 2  # rows go down, y goes up
    return np.concatenate([np.cross(here, e_y), -np.cross(here, e_x)], axis=1)


def integrable_frame(e: np.ndarray, fitted: np.ndarray, *, iterations: int = 4, sigma: float = 3.0) -> Integrability:
    """The frame that makes pseudo-normals e [H, W, 3] (unit or albedo-scaled) integrable, from the pixels
    ``fitted`` [H, W] bool, smoothed by ``sigma`` pixels against noise. Robust: rows are reweighted (Cauchy) so
    depth edges and noise weigh little."""
    rows = _constraint_rows(masked_blur(unit(e), fitted, sigma), fitted)
    if len(rows) < 12:
        return Integrability(None, 0.0, 1.0, len(rows))
    norms = np.linalg.norm(rows, axis=1)
    keep = norms > 0
    rows, norms = rows[keep], norms[keep]
    rows = rows / np.median(norms)
    weights = np.ones(len(rows))
    for _ in range(iterations):
        values, vectors = np.linalg.eigh((rows * weights[:, None]).T @ rows)
        c = vectors[:, 0]
        residual = rows @ c
        scale = 1.4826 * np.median(np.abs(residual)) + 1e-12
        weights = 1.0 / (1.0 + (residual / (2.0 * scale)) ** 2)
    gap = float(values[1] / max(values[0], 1e-300))
    relative = float(np.sqrt(np.mean((rows @ c) ** 2) / np.mean(np.sum(rows**2, axis=1)) * 6))
    c1, c2 = c[:3], c[3:]
    a3 = np.cross(c1, c2)
    size = np.linalg.norm(a3)
    if size < 1e-12:
        return Integrability(None, gap, relative, len(rows))
    a3 = a3 / size
    frame = np.stack([np.cross(c1, a3), np.cross(c2, a3), a3], axis=1)  # columns a1, a2, a3
    if abs(np.linalg.det(frame)) < 1e-12:
        return Integrability(None, gap, relative, len(rows))
    return Integrability(frame, gap, relative, len(rows))


def apply_gbr(b: np.ndarray, mu: float, nu: float, lam: float) -> np.ndarray:
    """(b1 + mu b3, b2 + nu b3, lam b3) for rows b [N, 3]."""
    return np.stack([b[:, 0] + mu * b[:, 2], b[:, 1] + nu * b[:, 2], lam * b[:, 2]], axis=1)


def gbr_matrix(mu: float, nu: float, lam: float) -> np.ndarray:
    """The 3 x 3 map M with b @ M = apply_gbr(b, mu, nu, lam)."""
    return np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [mu, nu, lam]])


def gbr_from_prior(f: np.ndarray, prior: np.ndarray, *, iterations: int = 5) -> np.ndarray:
    """The map M [3, 3] (+-gbr_matrix(mu, nu, lam)) that brings unit(f @ M) closest to ``prior`` (rows [N, 3]).

    Linear in the parameters: prior x apply_gbr(unit(f)) = 0, solved by iteratively reweighted least squares
    (weights from each pixel's angle to the prior, Cauchy, so pixels where the prior is wrong weigh little).
    The sign of M is whichever puts the normals on the prior's side.
    """
    f = unit(f)
    p = prior
    # prior x (f1 + mu f3, f2 + nu f3, lam f3) = prior x (f1, f2, 0) + mu prior x (f3,0,0) + ...
    base = np.cross(p, np.stack([f[:, 0], f[:, 1], np.zeros(len(f))], axis=1))
    zeros = np.zeros(len(f))
    cols = [np.cross(p, np.stack(v, axis=1)) for v in ((f[:, 2], zeros, zeros), (zeros, f[:, 2], zeros),
                                                       (zeros, zeros, f[:, 2]))]
    design = np.stack(cols, axis=2)  # [N, 3 equations, 3 parameters]
    weights = np.ones(len(f))
    params = np.zeros(3)
    for _ in range(iterations):
        w = weights[:, None, None]
        gram = np.einsum("nep,neq->pq", design * w, design)
        rhs = -np.einsum("nep,ne->p", design * w, base)
        params = np.linalg.solve(gram + 1e-12 * np.eye(3), rhs)
        normals = unit(apply_gbr(f, *params))
        sign = 1.0 if np.sum(normals * p) >= 0 else -1.0
        angle = np.arccos(np.clip(np.sum(sign * normals * p, axis=1), -1.0, 1.0))
        weights = 1.0 / (1.0 + (angle / np.radians(15.0)) ** 2)
    sign = 1.0 if np.sum(unit(apply_gbr(f, *params)) * p) >= 0 else -1.0  # the cross product fixes M up to sign
    return sign * gbr_matrix(*params)


def _highlights(intensity: np.ndarray, b: np.ndarray, lights: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                                  np.ndarray]:
    """Each image's brightest residuals over the fit: (rows [count, k], strengths [count, k], images [k]) for the
    k images where they stand out of the shading (a highlight). intensity [P, K], b [P, 3], lights [3, K]."""
    residual = intensity - np.clip(b @ lights, 0, None)
    count = min(max(5, intensity.shape[0] // 1000), intensity.shape[0])
    top = np.argpartition(residual, -count, axis=0)[-count:]  # [count, K], in no order
    strength = np.take_along_axis(residual, top, axis=0)
    lit = np.take_along_axis(intensity, top, axis=0)
    images = np.flatnonzero(strength.mean(0) > 0.25 * lit.mean(0))
    return top[:, images], strength[:, images], images


def _highlight_error(b: np.ndarray, lights: np.ndarray, top: np.ndarray, strength: np.ndarray,
                     gbr: np.ndarray) -> float:
    """Mean angle (deg) between each highlight's strength-weighted normal and its half vector after the map
    ``gbr`` [3, 3] (normals b @ gbr, lights gbr^-1 lights [3, k])."""
    normals = unit(b[top] @ gbr)  # [count, k, 3]
    halves = unit(unit(np.linalg.solve(gbr, lights).T) + np.array([0.0, 0.0, 1.0]))  # [k, 3]
    peaks = unit(np.einsum("ck,cki->ki", strength, normals))
    return float(np.degrees(np.arccos(np.clip(np.sum(peaks * halves, axis=1), -1.0, 1.0))).mean())


def highlight_gbr(intensity: np.ndarray, b: np.ndarray, lights: np.ndarray,
                  max_error_deg: float) -> tuple[np.ndarray, float | None]:
    """The GBR map [3, 3] that puts each image's brightest residuals where the normal is the half vector of its
    light and the viewer (Drbohlav & Chantler 2005: two or more highlights fix the whole GBR): the depth scale
    alone first (normals (n1, n2, n3 / s), lights (l1, l2, s l3), s in :data:`GBR_DEPTH_SCALES`), then
    (mu, nu, s) together from there (Nelder-Mead, s in the same range). Returns (map, the highlights' mean error
    at it in degrees); the identity and None without >= 3 images with a highlight, the identity and the error
    when the map leaves them more than ``max_error_deg`` off (three free numbers fit loose highlights too, so
    the bound is tight). intensity [P, K], b [P, 3], lights [3, K]."""
    top, strength, images = _highlights(intensity, b, lights)
    if len(images) < 3:
        return np.eye(3), None
    found, lit = (top, strength), lights[:, images]
    low, high = np.log(GBR_DEPTH_SCALES[0]), np.log(GBR_DEPTH_SCALES[-1])

    def gbr(mu: float, nu: float, log_scale: float) -> np.ndarray:
        return gbr_matrix(mu, nu, float(np.exp(-np.clip(log_scale, low, high))))

    errors = [_highlight_error(b, lit, *found, gbr(0.0, 0.0, np.log(s))) for s in GBR_DEPTH_SCALES]
    start = np.array([0.0, 0.0, np.log(GBR_DEPTH_SCALES[int(np.argmin(errors))])])
    from scipy import optimize  # here, not at import: scipy.optimize costs every command's start-up ~0.4 s

    full = optimize.minimize(lambda x: _highlight_error(b, lit, *found, gbr(*x)), start, method="Nelder-Mead",
                             options={"xatol": 1e-3, "fatol": 1e-3, "maxiter": 300})
    if full.fun > max_error_deg:
        return np.eye(3), float(full.fun)
    return gbr(*full.x), float(full.fun)

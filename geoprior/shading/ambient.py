"""Ambient light in the image model: images = albedo x (ambient_k + light_k . n), a robust rank-4 factorisation.

Light adds up: a room light that stays while the moving light moves adds albedo x ambient_k to image k, so the
images are rank 4 (the albedo and the albedo-scaled normal), not rank 3. Unclamped, the split is ambiguous (the
Lorentz family of the first-order lighting model: an ambient trades against the lights' common component and
the normals); the attached and cast shadows, where only the ambient lights a pixel, and |b| = albedo fix it.
The fit, from the prior's normals, with the same per-value rejection as rank 3 (highlights brighter than the
fit, saturated and unreadable values; values the fit puts in shadow are fitted as ambient alone):

1. a start with a free ambient per pixel (per image l_k, per pixel (A, b) by least squares; A alone trades
   against the normal's z, since the lights all face the camera, so it is only a start);
2. the albedo-tied model I = |b| ambient_k + max(0, b . l_k): per image (ambient_k, l_k) by least squares on
   its lit and shadowed values, per pixel b by Gauss-Newton, alternating;
3. joint Levenberg-Marquardt steps on the same model (all unknowns at once, the pixels eliminated): the
   alternation crawls along the direction where the ambient trades against the lights' common component.

The images less |b| ambient_k are then one distant light per image again, and the rest of the stage (rank-3
factorisation, integrability to GBR, its resolution) runs on them unchanged. Once that is resolved,
:func:`refit_ambient` fits the ambient again with the resolved normals' directions fixed (the tied fit's |b|
carries the ambiguity's n_z-dependent factor, so its ambient image is misshapen where the normals tilt), and the
stage runs once more on the images less it (:mod:`.stage`).

Tried and left out: a free rank-4 factorisation with the ambient as the functional w . F_k = 1 and its image set
by the shadowed values (the lights' common z-component mimics a constant ambient: share 0.4-0.7 found on renders
with none); integrability in four dimensions for the normal part (the rank-3 equation in bivectors, twelve
unknowns; gap 3-5 on renders where the rank-3 gap is in the hundreds); the tied model alone from the prior
(diverges); the free per-pixel ambient alone (mean share right, per pixel noisy: ball at as much ambient as
light 3-6 deg against 2-3.5 with the tied model).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geoprior.blas import one_blas_thread
from geoprior.shading.factor import IntensityMatrix, solve3, solve_lights

__all__ = ["AmbientFit", "ambient_fit", "refit_ambient", "remove_ambient"]


def _solve_batched(gram: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Batched ridge-stabilised solves: gram [N, r, r], rhs [N, r] -> [N, r]."""
    size = gram.shape[-1]
    return np.linalg.solve(gram + 1e-9 * np.eye(size), rhs[..., None])[..., 0]


@dataclass(frozen=True)
class AmbientFit:
    """image [P] the albedo of the fit (|b|, in the matrix's units), ambient [K] each image's ambient coefficient
    (image x ambient_k is the ambient part of image k), share [K] the ambient part's share of each image's
    readable brightness, explained_gain: how much of the clamped rank-3 residual the ambient model removes
    (1 - its squared residual / rank 3's, on the values it used), lights [3, K] the tied model's lights (in
    the prior's frame, up to the fit's)."""

    image: np.ndarray
    ambient: np.ndarray
    share: np.ndarray
    explained_gain: float
    lights: np.ndarray


def _median_abs(residual: np.ndarray, where: np.ndarray) -> float:
    """Median |residual| over ``where`` (past 70,000 values, from an even subsample of 10,000 or more)."""
    values = np.abs(residual[where])
    return float(np.median(values[:: max(1, len(values) // 10_000)] if len(values) > 70_000 else values)) \
        if len(values) else 0.0


def _outer(x: np.ndarray) -> np.ndarray:
    """Row-wise outer products: [N, D] -> [N, D * D]."""
    return (x[:, :, None] * x[:, None, :]).reshape(len(x), -1)


def _tied(intensity: np.ndarray, readable: np.ndarray, b: np.ndarray, kept: np.ndarray, shadow: np.ndarray,
          iterations: int, spread: float, floor: float, fixed: np.ndarray | None = None
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The albedo-tied model I = |b| ambient_k + max(0, b . l_k): per image (ambient_k, l_k) by least squares on
    its lit and shadowed values (or ``fixed`` [4, K] rows ambient_k, l_k), per pixel b by Gauss-Newton steps.
    Returns (b, ambient [K], lights [3, K], kept, shadow)."""
    coefficients = np.zeros((4, intensity.shape[1])) if fixed is None else fixed
    for _ in range(iterations):
        if fixed is not None:
            ambient, lights = coefficients[0], coefficients[1:]
            b = _tied_pixels(intensity, b, kept, shadow, ambient, lights)
            kept, shadow = _classify(intensity, readable, b, ambient, lights, spread, floor)
            continue
        coefficients = _image_coefficients(intensity, b, kept, shadow)
        ambient, lights = coefficients[0], coefficients[1:]
        b = _tied_pixels(intensity, b, kept, shadow, ambient, lights)
        kept, shadow = _classify(intensity, readable, b, ambient, lights, spread, floor)
    return b, coefficients[0], coefficients[1:], kept, shadow


def _image_coefficients(intensity: np.ndarray, b: np.ndarray, kept: np.ndarray, shadow: np.ndarray) -> np.ndarray:
    """Each image's (ambient_k, l_k) [4, K] by least squares under the pixels' fixed b [P, 3]: its ``kept`` (lit)
    values are |b| ambient_k + b . l_k, its ``shadow`` ones |b| ambient_k."""
    albedo = np.linalg.norm(b, axis=1)
    lit_rows = np.concatenate([albedo[:, None], b], axis=1)  # [P, 4]
    w_lit, w_shadow = kept.astype(np.float64), shadow.astype(np.float64)
    gram = (w_lit.T @ _outer(lit_rows)).reshape(-1, 4, 4)
    gram[:, 0, 0] += w_shadow.T @ albedo**2
    rhs = (w_lit * intensity).T @ lit_rows
    rhs[:, 0] += (w_shadow * intensity).T @ albedo
    return np.linalg.solve(gram + 1e-9 * np.eye(4), rhs[..., None])[..., 0].T


def _tied_pixels(intensity: np.ndarray, b: np.ndarray, kept: np.ndarray, shadow: np.ndarray, ambient: np.ndarray,
                 lights: np.ndarray, steps: int = 2) -> np.ndarray:
    """Gauss-Newton steps on each pixel's b [P, 3] for I = |b| ambient_k + [lit] b . l_k over its ``kept`` (lit)
    and ``shadow`` values; the Jacobian of a value is u ambient_k + [lit] l_k, u = b / |b|."""
    used = (kept | shadow).astype(np.float64)
    lit = kept.astype(np.float64)
    lights_outer = (lit @ _outer(lights.T)).reshape(-1, 3, 3)
    cross = (lit * ambient[None]) @ lights.T  # [P, 3] (lit implies used)
    s0 = used @ ambient**2  # [P]
    for _ in range(steps):
        size = np.maximum(np.linalg.norm(b, axis=1, keepdims=True), 1e-12)
        u = b / size
        residual = (intensity - size * ambient[None] - lit * (b @ lights)) * used
        gram = (s0[:, None, None] * (u[:, :, None] * u[:, None, :]) + u[:, :, None] * cross[:, None, :]
                + cross[:, :, None] * u[:, None, :] + lights_outer)
        rhs = u * (residual @ ambient)[:, None] + (residual * lit) @ lights.T
        b = b + solve3(gram + 1e-9 * np.eye(3), rhs)
    return b


def _tied_cost(intensity: np.ndarray, used: np.ndarray, lit: np.ndarray, b: np.ndarray, ambient: np.ndarray,
               lights: np.ndarray) -> tuple[float, np.ndarray]:
    """(squared residual, residual [P, K]) of the tied model on the ``used`` values (``lit`` ones with the light)."""
    residual = (intensity - np.linalg.norm(b, axis=1)[:, None] * ambient[None] - lit * (b @ lights)) * used
    return float(np.sum(residual**2)), residual


def _joint_steps(intensity: np.ndarray, kept: np.ndarray, shadow: np.ndarray, b: np.ndarray, ambient: np.ndarray,
                 lights: np.ndarray, steps: int = 3, damping: float = 1e-4
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Levenberg-Marquardt steps on the tied model in all its unknowns at once: every image's (ambient_k, l_k)
    [K, 4] and every pixel's b [P, 3], the pixels eliminated by their 3 x 3 blocks (a Schur complement: a 4K x 4K
    solve per step). Alternating the two halves crawls along the direction where an ambient trades against the
    lights' common component (a few hundred rounds to settle); the joint step takes it at once. The values'
    classes (``kept``: lit, ``shadow``) stay fixed. Returns (b, ambient [K], lights [3, K])."""
    used, lit = (kept | shadow).astype(np.float64), kept.astype(np.float64)
    count, images = intensity.shape
    cost, residual = _tied_cost(intensity, used, lit, b, ambient, lights)
    for _ in range(steps):
        size = np.maximum(np.linalg.norm(b, axis=1), 1e-12)
        # each value's derivatives: by (ambient_k, l_k) [P, K, 4] and by b [P, K, 3]
        by_image = np.concatenate([np.broadcast_to(size[:, None, None], (count, images, 1)),
                                   lit[..., None] * b[:, None]], axis=-1) * used[..., None]
        by_pixel = ((b / size[:, None])[:, None] * ambient[None, :, None] + lit[..., None] * lights.T[None]) \
            * used[..., None]
        image_blocks = np.einsum("pki,pkj->kij", by_image, by_image)
        pixel_blocks = np.einsum("pki,pkj->pij", by_pixel, by_pixel)
        image_blocks += damping * np.diagonal(image_blocks, axis1=1, axis2=2)[..., None] * np.eye(4) + 1e-12 * np.eye(4)
        pixel_blocks += damping * np.diagonal(pixel_blocks, axis1=1, axis2=2)[..., None] * np.eye(3) + 1e-12 * np.eye(3)
        pixel_inverse = np.linalg.inv(pixel_blocks)  # [P, 3, 3]
        image_grad = np.einsum("pki,pk->ki", by_image, residual)
        pixel_grad = np.einsum("pki,pk->pi", by_pixel, residual)
        # the reduced system: blockdiag(image_blocks) - sum_p C_p V_p^-1 C_p^T, C_p [4K, 3] the cross terms
        scaled = np.einsum("pkj,pjl->pkl", by_pixel, pixel_inverse)  # [P, K, 3]
        reduced = np.zeros((4 * images, 4 * images))
        for j in range(3):
            reduced -= (by_image * scaled[..., j:j + 1]).reshape(count, -1).T \
                @ (by_image * by_pixel[..., j:j + 1]).reshape(count, -1)
        for k in range(images):
            reduced[4 * k:4 * k + 4, 4 * k:4 * k + 4] += image_blocks[k]
        pixel_step = np.einsum("pij,pj->pi", pixel_inverse, pixel_grad)
        rhs = image_grad - np.einsum("pki,pk->ki", by_image, np.einsum("pkj,pj->pk", by_pixel, pixel_step))
        image_step = np.linalg.lstsq(reduced, rhs.reshape(-1), rcond=1e-10)[0].reshape(images, 4)
        back = np.einsum("pkj,pk->pj", by_pixel, np.einsum("pki,ki->pk", by_image, image_step))
        trial_b = b + np.einsum("pij,pj->pi", pixel_inverse, pixel_grad - back)
        trial_ambient, trial_lights = ambient + image_step[:, 0], lights + image_step[:, 1:].T
        trial_cost, trial_residual = _tied_cost(intensity, used, lit, trial_b, trial_ambient, trial_lights)
        if trial_cost < cost:
            b, ambient, lights, cost, residual = trial_b, trial_ambient, trial_lights, trial_cost, trial_residual
            damping = max(damping / 3, 1e-9)
        else:
            damping *= 10
    return b, ambient, lights


def _classify(intensity: np.ndarray, readable: np.ndarray, b: np.ndarray, ambient: np.ndarray, lights: np.ndarray,
              spread: float, floor: float) -> tuple[np.ndarray, np.ndarray]:
    """(kept [P, K]: lit values the tied model explains, shadow: values it puts in shadow); values brighter than
    the model by more than ``spread`` median residuals (and ``floor``) are neither."""
    direct = b @ lights
    residual = intensity - np.linalg.norm(b, axis=1)[:, None] * ambient[None] - np.clip(direct, 0, None)
    clean = readable & (residual < max(spread * _median_abs(residual, readable), floor))
    return clean & (direct > 0), clean & (direct <= 0)


def ambient_fit(matrix: IntensityMatrix, prior: np.ndarray, rank3_fit: np.ndarray, *, iterations: int = 8,
                tied_iterations: int = 8, joint_rounds: int = 3, spread: float = 2.5, floor: float = 0.02,
                max_pixels: int = 40_000) -> AmbientFit:
    """The ambient part of the images in ``matrix`` (P pixels), fitted from ``prior`` [P, 3] unit normals;
    ``rank3_fit`` [P, K] is the rank-3 factorisation's product, for the comparison. First ``iterations`` of a
    free ambient per pixel (a start: it trades against the normal's z, since the lights all face the camera),
    then ``tied_iterations`` of the albedo-tied model, ambient = |b| x ambient_k, alternating, and
    ``joint_rounds`` of joint steps on it (:func:`_joint`, the values reclassified after each). Lit values
    brighter than the fit by more than ``spread`` median residuals (nor by ``floor``) are left out as highlights. Past
    ``max_pixels`` pixels, the images' coefficients are fitted on an even subsample of them, and every pixel's
    b then from those."""
    if len(matrix.intensity) > max_pixels:
        step = int(np.ceil(len(matrix.intensity) / max_pixels))
        rows = slice(None, None, step)
        sample = IntensityMatrix(matrix.intensity[rows], matrix.usable[rows], matrix.images,
                                 matrix.saturated_fraction, None if matrix.readable is None else matrix.readable[rows])
        found = ambient_fit(sample, prior[rows], rank3_fit[rows], iterations=iterations,
                            tied_iterations=tied_iterations, joint_rounds=joint_rounds, spread=spread, floor=floor,
                            max_pixels=max_pixels)
        return _all_pixels(matrix, prior, rank3_fit, found, spread, floor)
    intensity, images = matrix.intensity, matrix.images
    readable = (matrix.usable if matrix.readable is None else matrix.readable) & images[None]
    b = prior.astype(np.float64) * np.percentile(intensity[matrix.usable], 90) if matrix.usable.any() else prior
    darkest = np.min(np.where(readable, intensity, np.inf), axis=1)
    ambient = np.where(np.isfinite(darkest), darkest, 0.0)  # each pixel's darkest value: its ambient, if shadowed
    kept, shadow = matrix.usable & images[None], np.zeros_like(readable)
    for _ in range(iterations):
        lights = solve_lights(intensity - ambient[:, None], kept.astype(np.float64), b)
        direct = b @ lights
        residual = intensity - ambient[:, None] - np.clip(direct, 0, None)
        clean = readable & (residual < max(spread * _median_abs(residual, readable), floor))
        kept, shadow = clean & (direct > 0), clean & (direct <= 0)
        # per pixel (A, b): lit values A + b . l_k, shadowed ones A alone
        rows = np.concatenate([np.ones((1, lights.shape[1])), lights], axis=0)  # [4, K]
        w_lit, w_shadow = kept.astype(np.float64), shadow.astype(np.float64)
        gram = (w_lit @ _outer(rows.T)).reshape(-1, 4, 4)
        gram[:, 0, 0] += w_shadow.sum(axis=1)
        rhs = (w_lit * intensity) @ rows.T
        rhs[:, 0] += (w_shadow * intensity).sum(axis=1)
        solved = np.linalg.solve(gram + 1e-9 * np.eye(4), rhs[..., None])[..., 0]
        ambient, b = np.clip(solved[:, 0], 0.0, None), solved[:, 1:]
    b, coefficients, lights, kept, shadow = _tied(intensity, readable, b, kept, shadow, tied_iterations, spread,
                                                  floor)
    if joint_rounds:
        b, coefficients, lights, kept, shadow = _joint(intensity, readable, b, coefficients, lights, kept, shadow,
                                                       joint_rounds, spread, floor)
    return _summary(matrix, rank3_fit, b, coefficients, lights, kept, shadow)


#: The joint steps' reduced system costs about 48 P K^2 products a step; they run on an even subsample of at most
#: this many / K^2 pixels (at least JOINT_MIN_PIXELS): every pixel at K = 16 up to 62,500, 1,736 at K = 96.
JOINT_BUDGET, JOINT_MIN_PIXELS = 16_000_000, 1_000


def _joint(intensity: np.ndarray, readable: np.ndarray, b: np.ndarray, ambient: np.ndarray, lights: np.ndarray,
           kept: np.ndarray, shadow: np.ndarray, rounds: int, spread: float, floor: float
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``rounds`` of :func:`_joint_steps` (the values reclassified after each) on an even subsample of the pixels
    (:data:`JOINT_BUDGET`), then every pixel's b under the images' coefficients found. Returns (b, ambient [K],
    lights [3, K], kept, shadow)."""
    count = max(JOINT_MIN_PIXELS, JOINT_BUDGET // max(intensity.shape[1], 1) ** 2)
    rows = np.unique(np.linspace(0, len(b) - 1, min(len(b), count)).astype(int))
    part_b, part_kept, part_shadow = b[rows], kept[rows], shadow[rows]
    with one_blas_thread():  # small products: a waiting second thread makes them ten times slower
        for _ in range(rounds):
            try:
                part_b, ambient, lights = _joint_steps(intensity[rows], part_kept, part_shadow, part_b, ambient,
                                                       lights)
            except np.linalg.LinAlgError:  # a singular system: the alternation's (or the last round's) fit stands
                break
            part_kept, part_shadow = _classify(intensity[rows], readable[rows], part_b, ambient, lights, spread,
                                               floor)
    if len(rows) == len(b):
        return part_b, ambient, lights, part_kept, part_shadow
    b = b.copy()
    b[rows] = part_b
    b, kept, shadow = _pixels_under(intensity, readable, b, ambient, lights, spread, floor)
    return b, ambient, lights, kept, shadow


def _pixels_under(intensity: np.ndarray, readable: np.ndarray, b: np.ndarray, ambient: np.ndarray,
                  lights: np.ndarray, spread: float, floor: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every pixel's b [P, 3] from the start ``b`` under fixed images' coefficients (``ambient`` [K], ``lights``
    [3, K]): the values classified, then two of the tied model's Gauss-Newton rounds. Returns (b, kept, shadow)."""
    kept, shadow = _classify(intensity, readable, b, ambient, lights, spread, floor)
    fixed = np.concatenate([ambient[None], lights], axis=0)
    b, _, _, kept, shadow = _tied(intensity, readable, b, kept, shadow, 2, spread, floor, fixed=fixed)
    return b, kept, shadow


def _all_pixels(matrix: IntensityMatrix, prior: np.ndarray, rank3_fit: np.ndarray, found: AmbientFit,
                spread: float, floor: float) -> AmbientFit:
    """Every pixel's b under the coefficients ``found`` on a subsample: linearised at the prior's direction
    (|b| ~ prior . b) for a start, then the tied model's Gauss-Newton steps."""
    intensity = matrix.intensity
    readable = (matrix.usable if matrix.readable is None else matrix.readable) & matrix.images[None]
    ambient, lights = found.ambient, found.lights
    kept = matrix.usable & matrix.images[None]
    # start: I = b . (ambient_k prior + l_k) on the usable values, a 3 x 3 solve per pixel
    weights = kept.astype(np.float64)
    rows = prior[:, None, :] * ambient[None, :, None] + lights.T[None]  # [P, K, 3]
    gram = np.einsum("pk,pki,pkj->pij", weights, rows, rows) + 1e-9 * np.eye(3)
    b = solve3(gram, np.einsum("pk,pk,pki->pi", weights, intensity, rows))
    b, kept, shadow = _pixels_under(intensity, readable, b, ambient, lights, spread, floor)
    return _summary(matrix, rank3_fit, b, ambient, lights, kept, shadow)


def _summary(matrix: IntensityMatrix, rank3_fit: np.ndarray, b: np.ndarray, coefficients: np.ndarray,
             lights: np.ndarray, kept: np.ndarray, shadow: np.ndarray) -> AmbientFit:
    """The :class:`AmbientFit` of the tied model's b [P, 3], ambient_k [K] and lights [3, K]."""
    intensity = matrix.intensity
    readable = (matrix.usable if matrix.readable is None else matrix.readable) & matrix.images[None]
    albedo = np.linalg.norm(b, axis=1)
    part = albedo[:, None] * coefficients[None]
    total = np.sum(np.where(readable, intensity, 0.0), axis=0)
    share = np.divide(np.sum(np.where(readable, part, 0.0), axis=0), total, out=np.zeros(len(total)),
                      where=total > 0)
    model = part + np.clip(b @ lights, 0, None)
    used = kept | shadow
    residual4 = float(np.sum((intensity - model)[used] ** 2))
    residual3 = float(np.sum((intensity - np.clip(rank3_fit, 0, None))[used] ** 2))
    gain = 1.0 - residual4 / residual3 if residual3 > 0 else 0.0
    return AmbientFit(albedo, coefficients, share, gain, lights)


def _albedo_under(intensity: np.ndarray, normals: np.ndarray, ambient: np.ndarray, lights: np.ndarray,
                  kept: np.ndarray, shadow: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(each pixel's albedo [P] by least squares, the shading [P, K]) for I = albedo (ambient_k + [lit] n . l_k)
    on its ``kept`` (lit) and ``shadow`` values, the unit ``normals`` [P, 3], ``ambient`` [K], ``lights`` [3, K]."""
    shading = ambient[None] + kept * (normals @ lights)
    used = kept | shadow
    return np.sum(used * intensity * shading, axis=1) / np.maximum(np.sum(used * shading**2, axis=1), 1e-12), shading


def _fixed_direction_steps(intensity: np.ndarray, normals: np.ndarray, ambient: float, lights: np.ndarray,
                           kept: np.ndarray, shadow: np.ndarray, steps: int = 10, damping: float = 1e-3
                           ) -> tuple[float, np.ndarray]:
    """Levenberg-Marquardt steps on I = albedo_p (ambient + [lit] n_p . l_k) over the ``kept`` (lit) and
    ``shadow`` values, the unit ``normals`` [P, 3] fixed: one ``ambient`` for every image, ``lights`` [3, K], each
    pixel's albedo eliminated (1 x 1 blocks: a (1 + 3K)-square solve a step). Returns (ambient, lights)."""
    used, lit = (kept | shadow).astype(np.float64), kept.astype(np.float64)
    count, images = intensity.shape

    def cost_of(ambient: float, lights: np.ndarray) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
        albedo, shading = _albedo_under(intensity, normals, np.full(images, ambient), lights, kept, shadow)
        residual = (intensity - albedo[:, None] * shading) * used
        return float(np.sum(residual**2)), residual, shading, albedo

    cost, residual, shading, albedo = cost_of(ambient, lights)
    for _ in range(steps):
        # derivatives of each value's model: by the ambient albedo_p, by l_k albedo_p n_p (lit), by albedo_p s_pk
        by_pixel = np.maximum(np.sum(used * shading**2, axis=1), 1e-12)  # [P]
        pixel_grad = np.sum(used * residual * shading, axis=1)
        by_ambient = albedo[:, None] * used  # [P, K]
        by_light = albedo[:, None, None] * normals[:, None, :] * lit[..., None]  # [P, K, 3]
        size = 1 + 3 * images
        blocks = np.zeros((size, size))
        blocks[0, 0] = np.sum(by_ambient**2)
        cross = np.einsum("pk,pki->ki", by_ambient, by_light).reshape(-1)
        blocks[0, 1:], blocks[1:, 0] = cross, cross
        for k, block in enumerate(np.einsum("pki,pkj->kij", by_light, by_light)):
            blocks[1 + 3 * k:4 + 3 * k, 1 + 3 * k:4 + 3 * k] = block
        grad = np.concatenate([[np.sum(by_ambient * residual)], np.einsum("pki,pk->ki", by_light, residual).ravel()])
        couple = np.concatenate([np.sum(by_ambient * shading, axis=1)[:, None],
                                 (by_light * (shading * used)[..., None]).reshape(count, -1)], axis=1)  # [P, size]
        scaled = couple / by_pixel[:, None]
        reduced = blocks - scaled.T @ couple
        reduced += damping * np.diag(np.diag(reduced)) + 1e-12 * np.eye(size)
        try:
            step = np.linalg.solve(reduced, grad - scaled.T @ pixel_grad)
        except np.linalg.LinAlgError:
            break
        trial = (ambient + float(step[0]), lights + step[1:].reshape(images, 3).T)
        trial_cost, trial_residual, trial_shading, trial_albedo = cost_of(*trial)
        if trial_cost < cost:
            (ambient, lights), cost, residual, shading, albedo = trial, trial_cost, trial_residual, trial_shading, \
                trial_albedo
            damping = max(damping / 3, 1e-9)
        else:
            damping *= 10
    return ambient, lights


#: The refit's reduced system costs about P (1 + 3K)^2 products a step; its steps run on an even subsample of at most
#: REFIT_BUDGET / (1 + 3K)^2 fitted pixels (between REFIT_MIN_PIXELS and REFIT_PIXELS: 19,991 at K = 16, 1,000 at
#: K = 96); every pixel's albedo follows.
REFIT_BUDGET, REFIT_MIN_PIXELS, REFIT_PIXELS = 48_000_000, 1_000, 20_000


def refit_ambient(matrix: IntensityMatrix, b: np.ndarray, lights: np.ndarray, rows: np.ndarray,
                  rank3_fit: np.ndarray, *, elsewhere: np.ndarray | None = None, rounds: int = 4,
                  spread: float = 2.5, floor: float = 0.02) -> AmbientFit:
    """The ambient of ``matrix`` (P pixels) refitted in the resolved frame: the directions of the resolved
    pseudo-normals b [P, 3] stay fixed (only the ``rows`` [P] bool, the fitted pixels, are used) and ``lights``
    [3, K] give the first lit / shadowed classes; then I = albedo_p (ambient + [lit] n_p . l_k), one ambient for
    every image (a room light and the exposure stay while the moving light moves), by ``rounds`` of
    :func:`_fixed_direction_steps` on a subsample (:data:`REFIT_BUDGET`), the values reclassified after each
    (highlights left out from then on), every pixel's albedo by least squares (at least 0). Why: the tied fit's
    albedo |b| carries the Lorentz ambiguity's n_z-dependent factor (a boost trades the ambient against the
    lights' common component and tilts the normals), so the ambient image it removes is misshapen where the
    normals tilt; with the directions fixed in the resolved frame, it is not. ``elsewhere`` [P]: the ambient part
    to keep at the pixels outside ``rows`` (the first fit's; None: none). ``rank3_fit`` [P, K] is the rank-3
    product, for the comparison (:class:`AmbientFit`). Without rows or images: no ambient."""
    intensity, images = matrix.intensity, matrix.images
    readable = (matrix.usable if matrix.readable is None else matrix.readable) & images[None] & rows[:, None]
    b = np.where(np.isfinite(b), b, 0.0)
    size = np.linalg.norm(b, axis=1, keepdims=True)
    normals = np.where(size > 1e-12, b / np.maximum(size, 1e-12), np.array([0.0, 0.0, 1.0]))
    direct = b @ lights
    kept, shadow = readable & (direct > 0), readable & (direct <= 0)
    levels = np.zeros(intensity.shape[1])
    fitted = np.flatnonzero(rows)
    if len(fitted) and images.any():
        start = _image_coefficients(intensity, b, kept, shadow)
        ambient, lights = float(np.median(start[0, images])), start[1:] * images[None]
        count = min(REFIT_PIXELS, max(REFIT_MIN_PIXELS, REFIT_BUDGET // (1 + 3 * intensity.shape[1]) ** 2))
        part = fitted[np.unique(np.linspace(0, len(fitted) - 1, min(len(fitted), count)).astype(int))]
        with one_blas_thread():  # small products (see _joint)
            for _ in range(rounds):
                ambient, lights = _fixed_direction_steps(intensity[part], normals[part], ambient, lights,
                                                         kept[part], shadow[part])
                lights = lights * images[None]
                levels = np.where(images, ambient, 0.0)
                albedo, _ = _albedo_under(intensity, normals, levels, lights, kept, shadow)
                kept, shadow = _classify(intensity, readable, normals * albedo[:, None], levels, lights, spread,
                                         floor)
    albedo = np.maximum(_albedo_under(intensity, normals, levels, lights, kept, shadow)[0], 0.0)
    level = float(levels[images].mean()) if images.any() else 0.0
    if elsewhere is not None and level > 0:
        albedo = np.where(rows, albedo, np.maximum(elsewhere, 0.0) / level)
    return _summary(matrix, rank3_fit, normals * albedo[:, None], levels, lights, kept, shadow)


def remove_ambient(matrix: IntensityMatrix, fit: AmbientFit, *, dark: float = 0.02) -> IntensityMatrix:
    """``matrix`` less the ambient part albedo x ambient_k; a value is usable when it was and what is left of it
    is lit (above ``dark`` x its image's 99th percentile of what is left)."""
    direct = matrix.intensity - fit.image[:, None] * fit.ambient[None]
    top = np.percentile(direct, 99, axis=0) if len(direct) else np.zeros(direct.shape[1])
    usable = matrix.usable & (direct > dark * top) & (direct > 0)
    images = matrix.images & (usable.mean(axis=0) >= 0.05)
    return IntensityMatrix(direct, usable & images[None], images, matrix.saturated_fraction, matrix.readable)

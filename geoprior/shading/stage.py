"""The uncalibrated photometric-stereo stage: a network's normals sharpened by the images' shading, no lights.

Steps (each in its own module): the robust rank-3 factorisation of the images (:mod:`.factor`), integrability
to the GBR family and the prior and highlights to one member (:mod:`.gbr`; without consistent highlights the
diffuse maxima set the depth scale, :mod:`.ldr`), the decision whether the images support the result
(:mod:`.decide`). Normals are in the DiLiGenT frame (x right, y up, z toward the camera), orthographic viewer
at +z.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np

from geoprior.shading.ambient import AmbientFit, ambient_fit, refit_ambient, remove_ambient
from geoprior.shading.decide import Decision, decide, lambertian_residual, light_statistics
from geoprior.shading.detail import detail_allowed, detail_on_prior
from geoprior.shading.factor import Factorisation, IntensityMatrix, factorise, intensity_matrix, unit
from geoprior.shading.frame import PLANE_SHARE, Plane, frame_scores, plane_gbr, support_plane
from geoprior.shading.gbr import gbr_from_prior, gbr_matrix, highlight_gbr, integrable_frame
from geoprior.shading.ldr import ldr_depth_scale
from geoprior.shading.near import light_variation, refine_near_lights

__all__ = ["AMBIENT_SHARE", "MIN_IMAGES", "MIN_PIXELS", "UncalibratedResult", "uncalibrated_ps"]

#: Fewer images than this leave too few lit, highlight-free observations per pixel for a reliable fit.
MIN_IMAGES = 6
#: Fewer fitted object pixels than this cannot fix the 3 x 3 ambiguity.
MIN_PIXELS = 64
#: rank "auto" fits the ambient model (rank 4) when the ambient part it finds is at least this share of the
#: images' brightness (mean over the images). Found on DiLiGenT's dark-room captures (K = 16, seeds 0-2):
#: -0.33 to -0.01; with as much ambient as direct light added (0.22-0.59 added): ball 0.52-0.62, cat 0.20-0.31,
#: reading -0.11-0.09; with three times as much (0.41-0.81): ball 0.76-0.84, cat 0.39-0.48, reading -0.11-0.19
#: (benchmarks/ambient_real.py, three objects; docs/demo_model.md).
AMBIENT_SHARE = 0.1


def _choose_rank(rank: str | int, fit: AmbientFit | None) -> tuple[int, str]:
    """(3 or 4, why) from the requested ``rank`` and the ambient fit (None when rank 3 was asked for)."""
    share = float(np.mean(fit.share)) if fit is not None else float("nan")
    if rank in (3, 4):
        return int(rank), f"rank {rank}: asked for; ambient share {share:.3f}"
    if share >= AMBIENT_SHARE:
        return 4, f"rank 4: ambient share {share:.3f} >= {AMBIENT_SHARE} (an ambient light: removed before the fit)"
    return 3, f"rank 3: ambient share {share:.3f} < {AMBIENT_SHARE} (no ambient light to speak of)"


@dataclass(frozen=True)
class _Resolved:
    """The stage at one rank, up to the decision: the fit, its statistics, the resolved pseudo-normals b [P, 3]
    and lights [3, K] and normals [P, 3] (None when it stopped early, with ``reason``)."""

    fit: Factorisation
    fitted: np.ndarray
    fitted_map: np.ndarray
    stats: dict[str, Any]
    reason: str | None = None
    b: np.ndarray | None = None
    lights: np.ndarray | None = None
    normals: np.ndarray | None = None


def _resolve(matrix: IntensityMatrix, fit: Factorisation, target: np.ndarray, valid: np.ndarray, depth_scale: str,
             max_highlight_error_deg: float) -> _Resolved:
    """Integrability to GBR and its resolution (prior, then highlights or diffuse maxima) of the factorisation
    ``fit`` of ``matrix`` over the ``valid`` [H, W] pixels (``target`` [P, 3] their prior normals)."""
    height, width = valid.shape
    fitted = fit.inliers.sum(axis=1) >= 3
    fitted_map = np.zeros((height, width), bool)
    fitted_map[valid] = fitted
    stats: dict[str, Any] = {"images_used": int(fit.images.sum()), "inlier_fraction": float(fit.inliers.mean()),
                             "explained": fit.explained, "saturated_fraction": matrix.saturated_fraction}
    if fitted.sum() < MIN_PIXELS or fit.images.sum() < MIN_IMAGES:
        return _Resolved(fit, fitted, fitted_map, stats, f"too little to fit: {int(fitted.sum())} pixels with 3+ "
                         f"inlier values, {int(fit.images.sum())} images consistent with one distant light")
    grid = np.zeros((height, width, 3))
    grid[fitted_map] = fit.b[fitted]
    integrability = integrable_frame(grid, fitted_map)
    stats.update(integrability_gap=integrability.gap, integrability_residual=integrability.residual)
    if integrability.frame is None:
        return _Resolved(fit, fitted, fitted_map, stats,
                         "no integrable frame: the fitted pseudo-normals are degenerate")
    b = fit.b @ integrability.frame
    lights = np.linalg.solve(integrability.frame, fit.lights)
    gbr = gbr_from_prior(b[fitted], target[fitted])
    b, lights = b @ gbr, np.linalg.solve(gbr, lights)
    from_prior = b
    resolve, highlight_error, source = np.eye(3), None, "prior"
    if depth_scale == "highlights":
        resolve, highlight_error = highlight_gbr(matrix.intensity[fitted][:, fit.images], b[fitted],
                                                 lights[:, fit.images], max_highlight_error_deg)
        source = "highlights" if highlight_error is not None and highlight_error <= max_highlight_error_deg else ""
        diffuse = None if source else ldr_depth_scale(b[fitted], lights[:, fit.images])
        if diffuse is not None:
            resolve, source = gbr_matrix(0.0, 0.0, 1.0 / diffuse), "diffuse maxima"
        b, lights, gbr = b @ resolve, np.linalg.solve(resolve, lights), gbr @ resolve
    found = support_plane(b[fitted])
    plane = None
    if found is not None:  # its members over all valid pixels (unfitted ones are not in it)
        members = np.zeros(len(b), bool)
        members[np.flatnonzero(fitted)[found.members]] = True
        plane = Plane(found.normal, found.share, members)
    candidates = {"network": from_prior, source or "network": b}
    if plane is not None and plane.share >= PLANE_SHARE:  # scored, not used (frame.py says why)
        candidates["support plane"] = b @ plane_gbr(plane.normal)
    stats["frame"] = {"chosen": source or "network", "plane_share": plane.share if plane is not None else 0.0,
                      "candidates": {name: frame_scores(value, target, valid, fitted_map, plane)
                                     for name, value in candidates.items()}}
    rows, columns = np.nonzero(valid)
    positions = np.stack([columns, -rows], axis=1)[fitted].astype(np.float64)  # x right, y up
    stats.update(light_variation(matrix.intensity[fitted][:, fit.images], b[fitted],
                                 fit.inliers[fitted][:, fit.images], positions))
    scale = float(1.0 / resolve[2, 2])
    normals = np.where(fitted[:, None], unit(b), target)
    change = np.degrees(np.arccos(np.clip(np.sum(normals * target, axis=1), -1.0, 1.0)))
    mu, nu, lam = (float(gbr[2, i] / gbr[0, 0]) for i in range(3))  # gbr is +-gbr_matrix(mu, nu, lam)
    stats.update(gbr=[mu, nu, lam], depth_scale=scale, depth_scale_from=source or "prior",
                 highlight_error_deg=highlight_error,
                 change_deg=float(change.mean()), **light_statistics(lights[:, fit.images]),
                 lambertian_residual=lambertian_residual(matrix.intensity[fitted][:, fit.images], b[fitted],
                                                         lights[:, fit.images]))
    return _Resolved(fit, fitted, fitted_map, stats, None, b, lights, normals)


def _ambient_pass(original: IntensityMatrix, ambient: AmbientFit, target: np.ndarray, valid: np.ndarray, dark: float,
                  depth_scale: str, max_highlight_error_deg: float) -> tuple[IntensityMatrix, _Resolved]:
    """(the images less the ``ambient`` part, the stage's resolution of them): the rank-3 factorisation of
    ``original`` less albedo x ambient_k, :func:`_resolve`, and the residual of ambient + direct against the
    images themselves (``lambertian_residual``; the direct part's alone is ``lambertian_residual_direct``)."""
    matrix = remove_ambient(original, ambient, dark=dark)
    best = _resolve(matrix, factorise(matrix, target[valid]), target[valid], valid, depth_scale,
                    max_highlight_error_deg)
    if best.b is not None:
        rows, used = best.fitted, best.fit.images
        direct = np.clip(best.b[rows] @ best.lights[:, used], 0, None)
        left = float(np.abs(matrix.intensity[rows][:, used] - direct).sum())
        best.stats.update(lambertian_residual_direct=best.stats["lambertian_residual"],
                          lambertian_residual=left / max(float(np.abs(original.intensity[rows][:, used]).sum()),
                                                         1e-12))
    return matrix, best


def _refit_pass(original: IntensityMatrix, ambient: AmbientFit, rank3_fit: np.ndarray, first: _Resolved,
                target: np.ndarray, valid: np.ndarray, mode: str, dark: float, depth_scale: str,
                max_highlight_error_deg: float
                ) -> tuple[AmbientFit, tuple[IntensityMatrix, _Resolved] | None, dict[str, Any]]:
    """The ambient refitted under the ``first`` pass's resolved normals (:func:`.ambient.refit_ambient`) and the
    stage run again on the images less it, when the refit still finds an ambient light (:data:`AMBIENT_SHARE`);
    the second pass is taken when it is applied too. ``rank3_fit`` [P, K]: the rank-3 product. Returns (the
    refit, (matrix, resolution) or None: keep the first, the record: share and share_first, used, reason, and,
    when the second pass ran, both passes' lambertian_residual and integrability_gap). Pixels the first pass did
    not fit keep its ambient."""
    first_part = ambient.image * float(np.mean(ambient.ambient[original.images]))  # kept where nothing is refitted
    again = refit_ambient(original, first.b, first.lights, first.fitted, rank3_fit, elsewhere=first_part)
    share = float(np.mean(again.share))
    record: dict[str, Any] = {"share": share, "share_first": float(np.mean(ambient.share)), "used": False}
    if share < AMBIENT_SHARE:
        record["reason"] = f"the refit's ambient share {share:.3f} < {AMBIENT_SHARE}: the first pass stands"
        return again, None, record
    matrix, best = _ambient_pass(original, again, target, valid, dark, depth_scale, max_highlight_error_deg)
    decision = None if best.reason is not None or mode == "on" else decide(best.stats)
    record.update(used=best.reason is None and (decision is None or decision.apply),
                  lambertian_residual=[first.stats["lambertian_residual"], best.stats.get("lambertian_residual")],
                  integrability_gap=[first.stats["integrability_gap"], best.stats.get("integrability_gap")])
    record["reason"] = "the second pass, on the images less the refitted ambient" if record["used"] else \
        f"the second pass was refused ({best.reason or decision.reason}): the first pass stands"
    return again, (matrix, best) if record["used"] else None, record


def _near_corrected(matrix: IntensityMatrix, best: _Resolved, valid: np.ndarray) -> _Resolved:
    """``best`` with each image's light refitted as a lamp near the object (:func:`.near.refine_near_lights`)
    when that explains the images better than distant lights; ``stats["near_correction"]`` says what was done."""
    rows, used = best.fitted, best.fit.images
    image_rows, columns = np.nonzero(valid)
    positions = np.stack([columns, -image_rows], axis=1)[rows].astype(np.float64)
    try:
        near = refine_near_lights(matrix.intensity[rows][:, used], best.b[rows], best.lights[:, used],
                                  best.fit.inliers[rows][:, used], positions)
    except np.linalg.LinAlgError as err:  # a singular lamp fit: the distant one stands
        return replace(best, stats={**best.stats, "near_correction": {"applied": False, "reason": str(err)}})
    applied = near.residual_after < near.residual_before
    lamps: list[list[float] | None] = [None] * len(used)  # per image, in pixels; None where it was not fitted
    for index, position in zip(np.flatnonzero(used), near.positions):
        lamps[index] = None if np.isnan(position).any() else [round(float(v), 2) for v in position]
    record = {"applied": bool(applied), "iterations": near.iterations, "residual_distant": near.residual_before,
              "residual_near": near.residual_after, "lamp_positions": lamps}
    if not applied:
        return replace(best, stats={**best.stats, "near_correction": record})
    solved = np.isfinite(near.b).all(axis=1) & (np.linalg.norm(near.b, axis=1) > 0)  # else the distant fit's
    b = best.b.copy()
    b[np.flatnonzero(rows)[solved]] = near.b[solved]
    normals = np.where(rows[:, None], unit(b), best.normals)
    return replace(best, b=b, normals=normals, stats={**best.stats, "near_correction": record})


@dataclass(frozen=True)
class StageResult:
    """What a shading stage returns (the uncalibrated one, :class:`UncalibratedResult`; the calibrated one,
    :class:`~geoprior.shading.calibrated.CalibratedResult`): normals [H, W, 3], mask [H, W], albedo [H, W, 3] or
    None, lights [K, 3], fitted [H, W], applied, reason, statistics (each subclass says what they hold)."""

    normals: np.ndarray
    mask: np.ndarray
    albedo: np.ndarray | None
    lights: np.ndarray
    fitted: np.ndarray
    applied: bool
    reason: str
    statistics: dict[str, Any] = field(default_factory=dict)

    @property
    def outcome(self) -> str:
        """"applied" (the stage's normals), "detail" (the prior's frame with the fit's detail, :mod:`.detail`) or
        "network" (the prior's normals)."""
        return "applied" if self.applied else "detail" if "detail" in self.statistics else "network"

    @classmethod
    def prior_kept(cls, prior: np.ndarray, valid: np.ndarray, lights: np.ndarray, reason: str,
                   statistics: dict[str, Any] | None = None, fitted: np.ndarray | None = None) -> StageResult:
        """The stage's answer when it keeps the prior: normals = ``prior`` [H, W, 3] (unit on ``valid``), no
        albedo, ``fitted`` [H, W] (default none), not applied, and why."""
        fitted = np.zeros(valid.shape, bool) if fitted is None else fitted
        return cls(prior.astype(np.float32), valid, None, lights, fitted, False, reason, statistics or {})


def usable_prior(mask: np.ndarray, prior: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(valid [H, W]: the mask where the prior is a finite non-zero normal, the prior made unit there and 0
    elsewhere [H, W, 3] float64): what both stages start from and keep when they do not apply."""
    valid = mask & np.isfinite(prior).all(axis=-1) & (np.linalg.norm(np.nan_to_num(prior), axis=-1) > 0)
    target = np.zeros(prior.shape[:2] + (3,))
    target[valid] = unit(prior[valid])
    return valid, target


@dataclass(frozen=True)
class UncalibratedResult(StageResult):
    """normals [H, W, 3] float32 unit on ``mask`` (the prior's unless ``applied``, or with the fit's detail
    when ``statistics["detail"]`` is there: :mod:`.detail`); mask [H, W] bool: the input
    mask where the prior is a finite non-zero normal; albedo [H, W, 3] float32 (the 99th percentile over the
    fitted pixels = 1; None unless applied); lights [K, 3] light vectors of the resolved fit (direction x
    intensity, one common factor; NaN for images left out or when nothing was fitted); fitted [H, W] bool pixels
    fitted from the images (>= 3 inlier values); applied: the normals are the stage's; reason: why (or why
    not); statistics: the figures the decision read (see :func:`geoprior.shading.decide.decide`) and the fit's
    (inlier_fraction, depth_scale and depth_scale_from, gbr (mu, nu, lambda), highlight_error_deg, change_deg
    from the prior, images_used; rank, rank_reason, ambient_share [K], ambient [K] (lights' units, when applied),
    ambient_photo, ambient_refit (:func:`uncalibrated_ps`); frame: the candidate frames' scores (:mod:`.frame`);
    light_direction_variation_deg, light_strength_variation, near_light (:mod:`.near`))."""

    @property
    def depth_scale(self) -> float:
        """Depth scale the highlights set (1.0: the prior's)."""
        return float(self.statistics.get("depth_scale", 1.0))

    @property
    def inlier_fraction(self) -> float:
        """Share of (pixel, image) values the fit used."""
        return float(self.statistics.get("inlier_fraction", 0.0))

    @property
    def change_deg(self) -> float:
        """Mean angle between the stage's normals and the prior (recorded only; the decision does not read it)."""
        return float(self.statistics.get("change_deg", 0.0))

    @property
    def highlight_error_deg(self) -> float | None:
        """Mean angle between highlight normals and half vectors at the depth scale (None: no highlights)."""
        return self.statistics.get("highlight_error_deg")


def _check(images: np.ndarray, mask: np.ndarray, prior: np.ndarray) -> None:
    if images.ndim not in (3, 4) or (images.ndim == 4 and images.shape[3] != 3):
        raise ValueError(f"images must be [K, H, W, 3] or [K, H, W], got {images.shape}")
    height, width = images.shape[1:3]
    if mask.shape != (height, width) or prior.shape != (height, width, 3):
        raise ValueError(f"mask {mask.shape} and prior {prior.shape} must be [{height}, {width}] and "
                         f"[{height}, {width}, 3] for these images")


def _albedo(images: np.ndarray, pixels: np.ndarray, normals: np.ndarray, lights: np.ndarray,
            inliers: np.ndarray, ambient: np.ndarray) -> np.ndarray:
    """Per-channel least-squares albedo [P, C] of unit ``normals`` [P, 3] under ``lights`` [3, K] and the
    ``ambient`` [K] (in the lights' units), inliers only."""
    values = images[:, pixels].astype(np.float64)  # [K, P, C] or [K, P]
    values = np.where(np.isfinite(values), values, 0.0)
    values = values[..., None] if values.ndim == 2 else values
    shading = (np.clip(normals @ lights, 0, None) + ambient[None]) * inliers  # [P, K]
    top = np.einsum("pk,kpc->pc", shading, values)
    bottom = np.sum(shading**2, axis=1, keepdims=True)
    albedo = np.divide(top, bottom, out=np.zeros_like(top), where=bottom > 0)
    scale = np.percentile(albedo[bottom[:, 0] > 0], 99) if (bottom > 0).any() else 0.0
    albedo = albedo / scale if scale > 0 else albedo
    return np.repeat(albedo, 3, axis=1) if albedo.shape[1] == 1 else albedo


def uncalibrated_ps(images: np.ndarray, mask: np.ndarray, prior: np.ndarray, *,
                    mode: Literal["auto", "on", "detail"] = "auto",
                    depth_scale: Literal["prior", "highlights"] = "highlights",
                    max_highlight_error_deg: float = 3.0, dark: float = 0.02,
                    rank: Literal["auto", 3, 4] = "auto", ambient_photo: np.ndarray | None = None
                    ) -> UncalibratedResult:
    """Uncalibrated photometric stereo on ``images`` [K, H, W, 3] / [K, H, W] (linear, any type and scale) over
    ``mask`` [H, W] bool, resolved with ``prior`` [H, W, 3] normals (used where finite and non-zero).

    mode "on" applies whatever is fitted; "detail" keeps the prior's low frequencies with the fit's detail whenever
    something is fitted (the frame left to the prior, whatever the decision says; the ambient refit below runs only
    where auto's decision would apply); "auto" applies it only when
    :func:`geoprior.shading.decide.decide` finds the images explained by distant lights, and otherwise, when the fit
    is sound but its frame unsure (:func:`geoprior.shading.detail.detail_allowed`), keeps the prior's low
    frequencies with the fit's detail (``statistics["detail"]``; not applied: no albedo, no lights). Input the stage
    cannot use (fewer than :data:`MIN_IMAGES` images, too few lit unsaturated values, fewer than :data:`MIN_PIXELS`
    pixels) returns the prior with the reason; ValueError only for inconsistent shapes or an unknown mode. dark:
    values below this share of their image's 99th percentile count as shadow. depth_scale "highlights": the
    highlights set the whole GBR map when they agree with it within ``max_highlight_error_deg``, else the diffuse
    maxima set the depth scale; "prior": the prior's GBR is kept. rank 3: one distant light per image; 4: plus an
    ambient light (albedo x ambient_k added to image k, :mod:`.ambient`), removed before the rank-3 fit; "auto": 4
    when the ambient part is at least :data:`AMBIENT_SHARE` of the images (``statistics["rank"]``,
    ``"rank_reason"``, ``"ambient_share"`` [K], ``"ambient"`` [K] in the lights' units), and then, once the first
    pass is resolved and would apply, the ambient refitted under its normals and the stage run again on the images
    less it (``"ambient_refit"``: :func:`.ambient.refit_ambient`; None unless auto took rank 4 and the first pass
    would apply). ambient_photo [H, W, 3] / [H, W]: a photograph with the moving light off, subtracted from every
    image first (same type and scale; where it or an image is clipped the value is left out); rank "auto" then still
    checks what ambient is left.
    """
    images, mask = np.asarray(images), np.asarray(mask, dtype=bool)
    prior = np.asarray(prior, dtype=np.float64)
    _check(images, mask, prior)
    if mode not in ("auto", "on", "detail") or depth_scale not in ("prior", "highlights") \
            or rank not in ("auto", 3, 4):
        raise ValueError(f"mode must be 'auto', 'on' or 'detail', depth_scale 'prior' or 'highlights' and rank "
                         f"'auto', 3 or 4, got {mode!r}, {depth_scale!r}, {rank!r}")
    num, height, width = images.shape[:3]
    valid, target = usable_prior(mask, prior)
    lights_none = np.full((num, 3), np.nan, np.float32)

    def keep(reason: str, stats: dict[str, Any] | None = None, fitted: np.ndarray | None = None) -> UncalibratedResult:
        return UncalibratedResult.prior_kept(target, valid, lights_none, reason, stats, fitted)

    if num < MIN_IMAGES:
        return keep(f"needs at least {MIN_IMAGES} images, got {num}")
    if valid.sum() < MIN_PIXELS:
        return keep(f"needs at least {MIN_PIXELS} object pixels with a prior normal, got {int(valid.sum())}")
    off = None if ambient_photo is None else np.asarray(ambient_photo)
    matrix = intensity_matrix(images, valid, dark=dark, ambient_photo=off)
    if matrix.images.sum() < MIN_IMAGES:
        return keep(f"only {int(matrix.images.sum())} of {num} images have enough lit, unsaturated values "
                    f"(needs {MIN_IMAGES})", {"saturated_fraction": matrix.saturated_fraction})
    fit = factorise(matrix, target[valid])
    rank3_fit = fit.b @ fit.lights
    ambient = ambient_fit(matrix, target[valid], rank3_fit) if rank != 3 else None
    chosen, rank_reason = _choose_rank(rank, ambient)
    original = matrix
    if chosen == 4 and ambient is not None:
        matrix, best = _ambient_pass(original, ambient, target, valid, dark, depth_scale, max_highlight_error_deg)
    else:
        best = _resolve(matrix, fit, target[valid], valid, depth_scale, max_highlight_error_deg)
    refit: dict[str, Any] | None = None
    if chosen == 4 and rank == "auto" and best.reason is None and (mode == "on" or decide(best.stats).apply):
        again, second, refit = _refit_pass(original, ambient, rank3_fit, best, target, valid, mode, dark,
                                           depth_scale, max_highlight_error_deg)
        if second is not None:
            (matrix, best), ambient = second, again
    if best.b is not None and best.stats.get("near_light"):  # after the statistics the decision reads (distant fit)
        best = _near_corrected(matrix, best, valid)
    stats = {**best.stats, "rank": chosen, "rank_reason": rank_reason, "ambient_photo": off is not None,
             "ambient_share": [float(v) for v in ambient.share] if ambient is not None else None,
             "ambient_explained_gain": ambient.explained_gain if ambient is not None else None,
             "ambient_refit": refit}
    if best.reason is not None:
        return keep(best.reason, stats, best.fitted_map)
    fit, b, lights, normals, fitted, fitted_map = (best.fit, best.b, best.lights, best.normals, best.fitted,
                                                   best.fitted_map)
    decision: Decision = decide(stats) if mode != "on" else Decision(True, "applied: shading 'on'")
    out = np.zeros((height, width, 3), np.float32)
    out[valid] = normals
    if mode == "detail" or (not decision.apply and detail_allowed(stats)):  # a sound fit in an unsure frame
        detailed, sigma = detail_on_prior(target, out, valid, fitted_map)
        stats["detail"] = {"applied": True, "sigma_px": sigma, "asked": mode == "detail"}
        why = f"shading 'detail' asked for, the frame the prior's (auto: {decision.reason})" if mode == "detail" \
            else decision.reason
        return UncalibratedResult(detailed, valid, None, lights_none, fitted_map, False,
                                  f"{why}; with the shading's detail (finer than {sigma:.1f} px)", stats)
    if not decision.apply:
        return keep(decision.reason, stats, fitted_map)
    albedo = np.zeros((height, width, 3), np.float32)
    ambient_light = np.zeros(num)
    if chosen == 4 and ambient is not None:  # the ambient part in the lights' units: albedo |b| x ambient_light
        size = np.linalg.norm(b[fitted], axis=1)
        ambient_light = ambient.ambient * float(np.median(ambient.image[fitted] / np.maximum(size, 1e-12)))
    stats["ambient"] = [float(v) for v in ambient_light]
    direct = images if off is None else images.astype(np.float32) - off[None].astype(np.float32)
    albedo[valid] = _albedo(direct, valid, normals, lights, fit.inliers & fit.images, ambient_light)
    resolved = lights.T.astype(np.float32)
    resolved[~fit.images] = np.nan
    return UncalibratedResult(out, valid, albedo, resolved, fitted_map, True, decision.reason, stats)

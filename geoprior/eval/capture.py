"""The capture check: what a stack of photographs predicts about its result, found before the network runs.

Each check reads the images only (no network, no calibration) and returns :class:`Finding` s that name the
images concerned and say what to do: too few images, light directions too alike or too frontal (the spread of
the lights fitted by the uncalibrated stage), over- and under-exposure, a camera or object that moved, room light
(the constant share of a clamped Lambertian fit), a bright unmasked background, mixed files, duplicated images.
The bounds are in :data:`THRESHOLDS`; docs/capture.md gives their reasons and the values measured on real and
rendered captures.

Spread of a set of lights: the mean angle of their unit directions from their mean direction, in degrees (the
``light_spread_deg`` of :func:`geoprior.shading.decide.light_statistics`).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from geoprior.io.atomic import atomic_write
from geoprior.io.images import IMAGE_EXTENSIONS, RGB2GRAY_WEIGHTS, PathLike, cv2_writer, read_image_native
from geoprior.io.objects import GT_NORMAL_FILES, PSObject, read_object
from geoprior.shading import MIN_IMAGES, uncalibrated_ps
from geoprior.shading.decide import light_statistics
from geoprior.shading.factor import factorise, intensity_matrix

__all__ = ["CODES", "THRESHOLDS", "CaptureCheck", "Finding", "balloon_normals", "check_capture", "check_folder",
           "check_object", "light_coverage_image", "light_spread_deg", "write_light_coverage"]

#: The bounds of the findings (docs/capture.md says why each is where it is, and what was measured).
THRESHOLDS: dict[str, float] = {
    "min_images": float(MIN_IMAGES),  # the shading stage's minimum (geoprior.shading.MIN_IMAGES)
    "light_spread_deg": 15.0,  # fitted lights' mean angle from their mean direction, at least
    "clipped_fraction": 0.05,  # share of an image's object pixels at the clipping level, at most
    "dark_fraction": 0.90,  # share of an image's object pixels below 1 % of full scale, at most
    "shift_px": 1.5,  # an image's registration shift against the median image, at most
    "constant_share": 0.15,  # share of the object's mean brightness a per-pixel constant explains, at most
    "background_ratio": 0.25,  # (no mask) median border brightness over the object's, at most
    "duplicate_difference": 0.005,  # relative L1 difference of two images' thumbnails, at least
}

#: Finding codes, in the order they are reported.
CODES = ("mixed_files", "too_few_images", "duplicates", "moved", "overexposed", "underexposed", "lights_alike",
         "room_light", "bright_background")

_DARK_LEVEL = 0.01  # of full scale: a pixel this dark holds no shading (2.5 of 255 levels)
_CLIP_LEVEL = 0.998  # of full scale: a channel this bright is clipped
_MAX_SIDE = 384  # registration works on images at most this large (shifts scaled back to full size)
_FIT_SIDE = 160  # the light fit on images at most this large: a global fit, a few thousand pixels fix it
_LISTED = 12


@dataclass(frozen=True)
class Finding:
    """One problem of a capture. code: one of :data:`CODES`; message: what was measured against which bound;
    advice: what to do about it; images: the images concerned (file names, or ``#k`` without files; empty: the
    whole capture); value / threshold: the measured figure and its bound (None when there is none)."""

    code: str
    message: str
    advice: str
    images: tuple[str, ...] = ()
    value: float | None = None
    threshold: float | None = None

    def line(self) -> str:
        """The finding in one line: code, message, the images (the first few), advice."""
        listed = ""
        if self.images:
            more = f" and {len(self.images) - _LISTED} more" if len(self.images) > _LISTED else ""
            listed = f" [{', '.join(self.images[:_LISTED])}{more}]"
        return f"{self.code}: {self.message}{listed}; {self.advice}"

    def to_json(self) -> dict[str, Any]:
        """The finding as a JSON-ready dict (code, message, advice, images, value, threshold)."""
        return {"code": self.code, "message": self.message, "advice": self.advice, "images": list(self.images),
                "value": self.value, "threshold": self.threshold}


@dataclass(frozen=True)
class CaptureCheck:
    """The check of one object. findings: in :data:`CODES` order; measures: every figure the checks read
    (flagged or not); lights [K, 3]: the light directions fitted from the images (unit, DiLiGenT frame, NaN
    where not fitted; None when no fit ran); calibrated [K, 3]: the object's calibrated directions, for the
    picture and for comparison only (never read by a check); names: the K images."""

    name: str
    num_images: int
    findings: tuple[Finding, ...]
    measures: dict[str, Any] = field(default_factory=dict)
    lights: np.ndarray | None = None
    calibrated: np.ndarray | None = None
    names: tuple[str, ...] = ()

    @property
    def ok(self) -> bool:
        """No finding."""
        return not self.findings

    def to_json(self) -> dict[str, Any]:
        """The check as a JSON-ready dict: object, num_images, ok, findings, measures, fitted_lights [K][3]."""
        lights = None if self.lights is None else [[None if not np.isfinite(v) else round(float(v), 5) for v in row]
                                                   for row in self.lights]
        return {"object": self.name, "num_images": self.num_images, "ok": self.ok,
                "findings": [f.to_json() for f in self.findings], "measures": self.measures,
                "fitted_lights": lights}


def light_spread_deg(directions: np.ndarray) -> float:
    """Spread of light directions [K, 3] (any length): the mean angle of the unit directions from their mean
    direction, in degrees."""
    return float(light_statistics(np.asarray(directions, np.float64).T)["light_spread_deg"])


def balloon_normals(mask: np.ndarray) -> np.ndarray:
    """A shape-free guess of the normals [H, W, 3] on ``mask`` [H, W] bool: the surface inflated from the
    silhouette (a circular profile of the distance to the boundary), tilted outward at the rim, frontal
    inside; zero outside. It only resolves the uncalibrated fit's frame, as the network's normals do in
    ``predict``."""
    distance = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 5).astype(np.float64)
    radius = max(float(distance.max()), 1.0)
    height = np.sqrt(np.clip(2 * radius * distance - distance**2, 0, None))
    height = cv2.GaussianBlur(height, (0, 0), 2.0)
    grad_y, grad_x = np.gradient(height)  # rows go down, y goes up
    normals = np.stack([-grad_x, grad_y, np.ones_like(height)], axis=-1)
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    return normals * mask[..., None]


# ------------------------------------------------------------------------------------------------ the checks


def _labels(names: Sequence[str], indices: Sequence[int] | np.ndarray) -> tuple[str, ...]:
    return tuple(names[int(k)] for k in indices)


def _grey(images: np.ndarray) -> np.ndarray:
    """[K, H, W, 3] -> [K, H, W] float32 luminance."""
    return (images @ RGB2GRAY_WEIGHTS.astype(np.float32)).astype(np.float32)


def _shrink(grey: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """The stack [K, H, W] and mask at most :data:`_MAX_SIDE` px, and the factor applied."""
    height, width = mask.shape
    scale = min(1.0, _MAX_SIDE / max(height, width))
    if scale == 1.0:
        return grey, mask, 1.0
    size = (max(1, round(width * scale)), max(1, round(height * scale)))
    small = np.stack([cv2.resize(g, size, interpolation=cv2.INTER_AREA) for g in grey])
    small_mask = cv2.resize(mask.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0
    return small, small_mask, scale


def _object_region(grey: np.ndarray) -> np.ndarray:
    """Without a mask: the pixels lit in some image (the brightest value over the stack above 5 % of its 99th
    percentile); the light fit and the exposure checks read these."""
    peak = grey.max(axis=0)
    top = float(np.percentile(peak, 99))
    return peak > 0.05 * top if top > 0 else np.ones(peak.shape, bool)


def _exposure(images: np.ndarray, mask: np.ndarray, level: float, names: Sequence[str],
              measures: dict[str, Any]) -> tuple[list[Finding], np.ndarray]:
    """Per image, the shares of the object's pixels clipped (any channel at the clipping level) and black
    -> (findings, [K] bool images over- or under-exposed)."""
    values = images[:, mask]  # [K, P, 3]
    clipped = (values >= _CLIP_LEVEL * level).any(axis=2).mean(axis=1)  # [K]
    dark = (values.max(axis=2) < _DARK_LEVEL * level).mean(axis=1)
    measures.update(clipped_fraction_max=float(clipped.max()), clipped_fraction_median=float(np.median(clipped)),
                    dark_fraction_max=float(dark.max()), dark_fraction_median=float(np.median(dark)))
    rules = (("overexposed", clipped, "clipped_fraction", "clip (a channel at full scale)",
              "lower the exposure or the light until only highlights clip; clipped pixels carry no shading"),
             ("underexposed", dark, "dark_fraction", f"are black (< {_DARK_LEVEL:.0%} of full scale)",
              "raise the exposure (or the light), or check that the light was on and pointed at the object"))
    found = []
    for code, share, key, what, advice in rules:
        flagged = np.flatnonzero(share > THRESHOLDS[key])
        if len(flagged):
            found.append(Finding(code, f"{len(flagged)} of {len(share)} images {what} on more than "
                                 f"{THRESHOLDS[key]:.0%} of the object (up to {share.max():.0%})", advice,
                                 _labels(names, flagged), float(share.max()), THRESHOLDS[key]))
    bad = (clipped > THRESHOLDS["clipped_fraction"]) | (dark > THRESHOLDS["dark_fraction"])
    return found, bad


def _phase_shift(reference_spectrum: np.ndarray, image: np.ndarray, window: np.ndarray, radius: int) -> np.ndarray:
    """The (x, y) shift of ``image`` [H, W] against the reference (its windowed ``rfft2``): the peak of the
    phase correlation within ``radius`` px (a larger apparent shift is a highlight or a shadow, not motion),
    refined to a fraction of a pixel by a parabola through the peak and its neighbours on each axis."""
    height, width = image.shape
    cross = np.fft.rfft2(image * window) * np.conj(reference_spectrum)
    surface = np.fft.irfft2(cross / (np.abs(cross) + 1e-12), s=(height, width))
    steps = np.arange(-radius, radius + 1)
    near = surface[np.ix_(steps % height, steps % width)]
    row, col = np.unravel_index(int(np.argmax(near)), near.shape)

    def refine(left: float, centre: float, right: float) -> float:
        curve = left - 2 * centre + right
        return 0.0 if curve >= 0 else 0.5 * (left - right) / curve

    dy, dx = int(steps[row]), int(steps[col])
    y = dy + refine(surface[(dy - 1) % height, dx % width], surface[dy % height, dx % width],
                    surface[(dy + 1) % height, dx % width])
    x = dx + refine(surface[dy % height, (dx - 1) % width], surface[dy % height, dx % width],
                    surface[dy % height, (dx + 1) % width])
    return np.array([x, y])


def _edges(grey: np.ndarray) -> np.ndarray:
    """Edges of an image divided by its local mean (sigma 4 px, clipped at 2): texture and silhouette, which a
    change of light moves least, with the smooth shading and most of a highlight's strength taken out."""
    top = float(np.percentile(grey, 99)) or 1.0
    image = (grey / top).astype(np.float32)
    contrast = np.clip(image / (cv2.GaussianBlur(image, (0, 0), 4.0) + 0.02), 0, 2)
    return cv2.magnitude(cv2.Sobel(contrast, cv2.CV_32F, 1, 0), cv2.Sobel(contrast, cv2.CV_32F, 0, 1))


def _motion(grey: np.ndarray, mask: np.ndarray, names: Sequence[str], measures: dict[str, Any]) -> list[Finding]:
    """Phase correlation of each image's edges against the median image's (of up to about 32 images spread
    over the stack), in full-size pixels."""
    small, small_mask, scale = _shrink(grey, mask)
    edges = np.stack([_edges(g) for g in small])
    reference = np.median(edges[::max(1, len(edges) // 32)], axis=0)  # the median of up to ~32 spread images
    window = cv2.createHanningWindow((reference.shape[1], reference.shape[0]), cv2.CV_64F)
    spectrum = np.fft.rfft2(reference * window)
    radius = max(4, round(0.08 * min(reference.shape)))
    shifts = np.array([_phase_shift(spectrum, e, window, radius) for e in edges]) / scale  # [K, 2] (x, y)
    shifts -= np.median(shifts, axis=0)  # a shift of the whole stack is no motion
    distance = np.hypot(shifts[:, 0], shifts[:, 1])
    measures.update(shift_px_max=float(distance.max()), shift_px_median=float(np.median(distance)))
    moved = np.flatnonzero(distance > THRESHOLDS["shift_px"])
    if not len(moved):
        return []
    return [Finding("moved", f"{len(moved)} of {len(distance)} images are shifted against the median image by "
                    f"more than {THRESHOLDS['shift_px']:g} px (up to {distance.max():.1f} px)",
                    "fix the camera (tripod, remote release) and the object; every image must show the object at "
                    "the same pixels", _labels(names, moved), float(distance.max()), THRESHOLDS["shift_px"])]


def _duplicates(grey: np.ndarray, mask: np.ndarray, names: Sequence[str],
                measures: dict[str, Any]) -> list[Finding]:
    """Pairs of images whose 32 x 32 thumbnails of the object differ by less than the bound (relative L1)."""
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    box = grey[:, rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1] * mask[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1]
    thumbs = np.stack([cv2.resize(g, (32, 32), interpolation=cv2.INTER_AREA) for g in box]).reshape(len(grey), -1)
    thumbs = thumbs.astype(np.float64)
    size = np.abs(thumbs).sum(axis=1)
    diff = np.abs(thumbs[:, None, :] - thumbs[None, :, :]).sum(axis=2)
    relative = diff / np.maximum(np.maximum(size[:, None], size[None, :]), 1e-12)
    np.fill_diagonal(relative, np.inf)
    measures["duplicate_difference_min"] = float(relative.min()) if len(grey) > 1 else None
    pairs = [(a, b) for a, b in zip(*np.nonzero(relative < THRESHOLDS["duplicate_difference"])) if a < b]
    if not pairs:
        return []
    listed = sorted({k for pair in pairs for k in pair})
    text = "; ".join(f"{names[a]} = {names[b]}" for a, b in pairs[:_LISTED])
    return [Finding("duplicates", f"{len(pairs)} pair(s) of images are the same image ({text})",
                    "remove the copies, or move the light between shots: a repeated light adds nothing",
                    _labels(names, listed), float(relative.min()), THRESHOLDS["duplicate_difference"])]


def _constant_share(images: np.ndarray, mask: np.ndarray, start: np.ndarray) -> float:
    """The constant share of the fit: the light that stays when the image's own light is away. The rank-3 fit
    (:func:`geoprior.shading.factor.factorise`, started from ``start`` [H, W, 3]) predicts where each light
    leaves a pixel in attached shadow (b . l below -5 % of the median lit value); there a dark room leaves
    almost nothing, room light or an unsubtracted ambient frame its own brightness. Per pixel the median of
    those values, summed over the pixels that have any, over their mean values summed. images [K, H, W, 3]."""
    matrix = intensity_matrix(images, mask)
    if matrix.images.sum() < 3:
        return 0.0
    fit = factorise(matrix, start[mask])
    level = float(np.median(matrix.intensity[matrix.usable])) if matrix.usable.any() else 0.0
    shadow = (fit.b @ fit.lights < -0.05 * level) & fit.images[None, :]
    rows = shadow.any(axis=1)
    if not rows.any():
        return 0.0
    floor = np.nanmedian(np.where(shadow[rows], matrix.intensity[rows], np.nan), axis=1)
    total = float(matrix.intensity[rows].mean(axis=1).sum())
    return float(floor.sum() / total) if total > 0 else 0.0


def _lighting(images: np.ndarray, mask: np.ndarray, chosen: np.ndarray, names: Sequence[str],
              measures: dict[str, Any]) -> tuple[list[Finding], np.ndarray | None]:
    """The spread of the lights fitted by the uncalibrated stage on the images ``chosen`` [K'] (the well-exposed
    ones), resolved with :func:`balloon_normals`; then the constant share of the fit, read only when the lights
    differ enough to tell a constant from a common light. -> (findings, directions [K, 3] or None)."""
    height, width = mask.shape
    scale = min(1.0, _FIT_SIDE / max(height, width))
    small_images, small_mask = images[chosen], mask
    if scale < 1.0:
        size = (max(1, round(width * scale)), max(1, round(height * scale)))
        small_images = np.stack([cv2.resize(im, size, interpolation=cv2.INTER_AREA) for im in small_images])
        small_mask = cv2.resize(mask.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0
    prior = balloon_normals(small_mask)
    with warnings.catch_warnings():  # a degenerate stack (e.g. a flat unmasked frame) warns inside numpy
        warnings.simplefilter("ignore", RuntimeWarning)
        fit = uncalibrated_ps(small_images, small_mask, prior, mode="on")
    lights = fit.lights.astype(np.float64)
    used = np.isfinite(lights).all(axis=1)
    measures["lights_fitted"] = int(used.sum())
    advice = ("move the light further between shots: 30-60 degrees from the camera axis, all around the object "
              "(see the light-coverage picture)")
    if used.sum() < 3:
        measures["light_spread_deg"] = None
        return [Finding("lights_alike", f"the images' shading fits no set of light directions ({fit.reason})",
                        advice, (), None, THRESHOLDS["light_spread_deg"])], None
    directions = np.full((len(images), 3), np.nan)
    directions[chosen[used]] = lights[used] / np.linalg.norm(lights[used], axis=1, keepdims=True)
    fitted = directions[chosen[used]]
    spread = light_spread_deg(fitted)
    mean = fitted.mean(axis=0)
    mean /= np.linalg.norm(mean)
    polar = np.degrees(np.arccos(np.clip(fitted[:, 2], -1, 1)))
    measures.update(light_spread_deg=spread, light_mean_from_camera_deg=float(np.degrees(np.arccos(abs(mean[2])))),
                    light_polar_deg_median=float(np.median(polar)))
    if spread < THRESHOLDS["light_spread_deg"]:
        where = ("around the camera axis (too frontal)" if measures["light_mean_from_camera_deg"] < spread
                 else "from one side")
        return [Finding("lights_alike", f"the light directions fitted from the images spread {spread:.1f} deg "
                        f"(mean angle from their mean; at least {THRESHOLDS['light_spread_deg']:g} deg needed): "
                        f"the lights are too alike, {where}", advice, _labels(names, chosen[used]), spread,
                        THRESHOLDS["light_spread_deg"])], directions
    share = _constant_share(small_images, small_mask, prior)
    measures["constant_share"] = share
    if share <= THRESHOLDS["constant_share"]:
        return [], directions
    return [Finding("room_light", f"{share:.0%} of the object's brightness stays where the image's light leaves "
                    f"it in shadow (more than {THRESHOLDS['constant_share']:.0%}): room light, or an ambient frame "
                    "not subtracted", "darken the room, or take one frame with your light off and subtract it from "
                    "every image (RAW/linear files)", (), share, THRESHOLDS["constant_share"])], directions


def _background(grey: np.ndarray, region: np.ndarray, measures: dict[str, Any]) -> list[Finding]:
    """Without a mask: the median brightness of the frame's border over the object's 99th percentile (mean image)."""
    mean = grey.mean(axis=0)
    height, width = mean.shape
    ring = max(1, round(0.05 * min(height, width)))
    border = np.concatenate([mean[:ring].ravel(), mean[-ring:].ravel(), mean[:, :ring].ravel(),
                             mean[:, -ring:].ravel()])
    top = float(np.percentile(mean[region], 99)) if region.any() else float(mean.max())
    ratio = float(np.median(border) / top) if top > 0 else 0.0
    measures["background_ratio"] = ratio
    if ratio <= THRESHOLDS["background_ratio"]:
        return []
    return [Finding("bright_background", f"no mask, and the background is bright ({ratio:.0%} of the object's "
                    f"brightness at the frame's border; at most {THRESHOLDS['background_ratio']:.0%})",
                    "add mask.png (white object, black elsewhere), or shoot on a dark matte background", (),
                    ratio, THRESHOLDS["background_ratio"])]


def check_capture(images: np.ndarray, mask: np.ndarray | None = None, *, names: Sequence[str] | None = None,
                  name: str = "object", level: float | None = None,
                  calibrated: np.ndarray | None = None) -> CaptureCheck:
    """Check a stack ``images`` [K, H, W, 3] (linear, float; integer files divided by their maximum) over ``mask``
    [H, W] bool (None: the frame). ``level``: the clipping level (default 1.0, or the stack's maximum when it
    is above 1, e.g. HDR files); ``names``: the K images' names (default ``#1`` ...); ``calibrated`` [K, 3]:
    calibrated light directions kept for the picture and comparison only."""
    images = np.asarray(images, dtype=np.float32)
    if images.ndim != 4 or images.shape[3] != 3:
        raise ValueError(f"images must be [K, H, W, 3], got {images.shape}")
    num, height, width, _ = images.shape
    names = tuple(names) if names is not None else tuple(f"#{k + 1}" for k in range(num))
    if len(names) != num:
        raise ValueError(f"{len(names)} names for {num} images")
    if not np.isfinite(images.sum()):  # one pass finds any NaN / Inf; copy only then
        images = np.nan_to_num(images)
    level = level if level is not None else max(1.0, float(images.max()))
    grey = _grey(images)
    masked = mask is not None
    region = np.asarray(mask, bool) if masked else _object_region(grey)
    if region.shape != (height, width):
        raise ValueError(f"mask is {region.shape}, images are {(height, width)}")
    measures: dict[str, Any] = {"num_images": num, "masked": masked, "object_pixels": int(region.sum())}
    found: list[Finding] = []
    if num < MIN_IMAGES:
        found.append(Finding("too_few_images", f"{num} image(s); the shading stage needs at least {MIN_IMAGES}",
                             f"take {MIN_IMAGES} or more images (16-32 is a good number), each with the light "
                             "somewhere else", names, float(num), float(MIN_IMAGES)))
    lights = None
    if region.any():
        exposure, badly_exposed = _exposure(images, region, level, names, measures)
        found += exposure
        if num > 1:
            found += _duplicates(grey, region, names, measures)
            found += _motion(grey, region, names, measures)
        chosen = np.flatnonzero(~badly_exposed)  # clipped or black images would bias the light fit
        measures["lights_from_images"] = len(chosen)
        if len(chosen) >= MIN_IMAGES:
            lit, lights = _lighting(images, region, chosen, names, measures)
            found += lit
    if not masked:
        found += _background(grey, region, measures)
    order = {code: i for i, code in enumerate(CODES)}
    found.sort(key=lambda f: order[f.code])
    if calibrated is not None:
        measures["calibrated_light_spread_deg"] = light_spread_deg(calibrated)
    return CaptureCheck(name, num, tuple(found), measures, lights,
                        None if calibrated is None else np.asarray(calibrated, np.float64), names)


def check_object(obj: PSObject, indices: np.ndarray | Sequence[int] | None = None) -> CaptureCheck:
    """:func:`check_capture` on an object read by :func:`geoprior.io.objects.read_object` (its mask, file names
    and calibrated lights, which only the picture and the comparison read); ``indices`` [K']: check only these
    images (e.g. the subset ``predict --max-images`` uses), default all."""
    chosen = np.arange(obj.num_images) if indices is None else np.asarray(indices, dtype=np.int64)
    names = [obj.files[i].name for i in chosen] if obj.files else [f"#{i + 1}" for i in chosen]
    level = 1.0 if obj.bit_depth in (8, 16) else None
    calibrated = obj.light_dirs[chosen] if obj.light_dirs is not None else None
    images = obj.images if indices is None else obj.images[chosen]  # all: no copy
    return check_capture(images, obj.mask, names=names, name=obj.name, level=level,
                         calibrated=calibrated)


_NOT_IMAGES = frozenset({"mask.png", *(name.lower() for name, _ in GT_NORMAL_FILES)})


def _mixed_files(folder: Path, error: ValueError) -> CaptureCheck:
    """The finding for a folder whose images differ in size or bit depth (which no reader takes)."""
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS
                   and p.name.lower() not in _NOT_IMAGES and not p.name.startswith("."))
    kinds: dict[tuple[int, int, int], list[str]] = {}
    for file in files:
        try:
            image = read_image_native(file, allow_black=True)
        except (OSError, ValueError):
            continue
        kinds.setdefault((*image.pixels.shape[:2], image.bit_depth), []).append(file.name)
    common = max(kinds.values(), key=len) if kinds else []
    odd = tuple(n for group in kinds.values() if group is not common for n in group)
    groups = "; ".join(f"{len(v)} of {h} x {w} px, {d}-bit" for (h, w, d), v in kinds.items())
    finding = Finding("mixed_files", f"the images differ in size or bit depth ({groups or error})",
                      "shoot every image with the same camera settings and export them the same way (one size, "
                      "one bit depth; 16-bit or linear files)", odd, float(len(kinds)), 1.0)
    return CaptureCheck(folder.name, len(files), (finding,), {"num_images": len(files), "file_kinds": len(kinds)})


def check_folder(folder: PathLike) -> CaptureCheck:
    """Read an object folder as ``predict`` does (:func:`geoprior.io.objects.read_object`) and check it; a folder
    whose images differ in size or bit depth gives the ``mixed_files`` finding instead of an error."""
    folder = Path(folder)
    try:
        obj = read_object(folder)
    except ValueError as err:
        if ": size " not in str(err) and ": bit depth " not in str(err):
            raise
        return _mixed_files(folder, err)
    return check_object(obj)


# ------------------------------------------------------------------------------------------------ the picture

_FITTED_BGR = (0, 140, 255)  # orange
_CALIBRATED_BGR = (255, 200, 0)  # cyan-blue
_RINGS_DEG = (15, 30, 45, 60, 75, 90)


def light_coverage_image(check: CaptureCheck, *, size: int = 360) -> np.ndarray:
    """The light coverage as RTI capture guides draw it: the hemisphere of light directions seen from the camera
    (centre: the camera axis; radius: the angle from it, rings every 15 deg; x right, y up), the band 30-60 deg
    shaded as the place for the lights, the fitted directions as filled dots and the calibrated ones (when the
    object has them) as rings. -> [size, size + 40, 3] uint8 RGB."""
    pad, legend = 24, 40
    canvas = np.full((size + legend, size, 3), 255, np.uint8)
    centre, radius = (size // 2, size // 2), size // 2 - pad

    def point(direction: np.ndarray) -> tuple[int, int]:
        polar = np.degrees(np.arccos(np.clip(direction[2], -1, 1)))
        side = np.hypot(direction[0], direction[1])
        r = radius * min(polar, 90.0) / 90.0
        x, y = (direction[0] / side, direction[1] / side) if side > 1e-9 else (0.0, 0.0)
        return int(round(centre[0] + r * x)), int(round(centre[1] - r * y))

    cv2.circle(canvas, centre, int(radius * 60 / 90), (215, 240, 215), -1, cv2.LINE_AA)
    cv2.circle(canvas, centre, int(radius * 30 / 90), (255, 255, 255), -1, cv2.LINE_AA)
    for ring in _RINGS_DEG:
        cv2.circle(canvas, centre, int(radius * ring / 90), (170, 170, 170), 1, cv2.LINE_AA)
        cv2.putText(canvas, f"{ring}", (centre[0] + 3, centre[1] - int(radius * ring / 90) + 12),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.35, (120, 120, 120), 1, cv2.LINE_AA)
    cv2.line(canvas, (centre[0] - radius, centre[1]), (centre[0] + radius, centre[1]), (200, 200, 200), 1)
    cv2.line(canvas, (centre[0], centre[1] - radius), (centre[0], centre[1] + radius), (200, 200, 200), 1)
    if check.calibrated is not None:
        for direction in check.calibrated:
            cv2.circle(canvas, point(direction / np.linalg.norm(direction)), 5, _CALIBRATED_BGR, 1, cv2.LINE_AA)
    if check.lights is not None:
        for direction in check.lights[np.isfinite(check.lights).all(axis=1)]:
            cv2.circle(canvas, point(direction), 4, _FITTED_BGR, -1, cv2.LINE_AA)
    spread = check.measures.get("light_spread_deg")
    text = f"{check.name}: {check.num_images} images, fitted spread " + (
        f"{spread:.1f} deg" if spread is not None else "-")
    true = check.measures.get("calibrated_light_spread_deg")
    cv2.putText(canvas, text, (6, size + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.circle(canvas, (12, size + 29), 4, _FITTED_BGR, -1, cv2.LINE_AA)
    cv2.putText(canvas, "fitted", (20, size + 33), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
    if check.calibrated is not None:
        cv2.circle(canvas, (80, size + 29), 5, _CALIBRATED_BGR, 1, cv2.LINE_AA)
        label = f"calibrated (spread {true:.1f} deg)" if true is not None else "calibrated"
        cv2.putText(canvas, label, (89, size + 33), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
    return np.ascontiguousarray(canvas[:, :, ::-1])


def write_light_coverage(path: PathLike, check: CaptureCheck, *, overwrite: bool = False) -> Path:
    """Write :func:`light_coverage_image` of ``check`` as a PNG (atomically)."""
    image = light_coverage_image(check)
    return atomic_write(path, cv2_writer(np.ascontiguousarray(image[:, :, ::-1]), path), overwrite=overwrite)

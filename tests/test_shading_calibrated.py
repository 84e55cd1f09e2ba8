"""The calibrated stage (geoprior.shading.calibrated): robust per value, the prior where the images cannot decide,
an auto decision that refuses lights that do not explain the images; and on real DiLiGenT captures, better than
plain least squares (Woodham) on the same images."""

from __future__ import annotations

import numpy as np
import pytest
from fixtures_util import ROOT, shared_file_missing

from geoprior.eval import mean_angular_error
from geoprior.eval.woodham import woodham
from geoprior.io.objects import read_object
from geoprior.predict import select_images
from geoprior.shading.calibrated import calibrated_ps
from tests.helpers import angles_deg, sphere_normals

REAL = ROOT.parent / "shared" / "real_dev" / "diligent_crop"


def _lights(count: int, rng: np.random.Generator, spread_deg: float = 50.0) -> np.ndarray:
    elevation = np.radians(90.0 - rng.uniform(10.0, spread_deg, count))
    azimuth = rng.uniform(0, 2 * np.pi, count)
    return np.stack([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)], 1)


def _glossy_sphere(lights: np.ndarray, *, size: int = 64) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(images [K, H, W, 3] uint8, mask, normals): a Lambertian sphere with a sharp Blinn-Phong highlight, clipped
    at 255 where the highlight saturates, attached shadows where n . l < 0."""
    normals, mask = sphere_normals(size, size, radius=size * 0.42)
    albedo = np.array([0.75, 0.6, 0.5])
    images = []
    for light in lights:
        half = (light + [0.0, 0.0, 1.0]) / np.linalg.norm(light + [0.0, 0.0, 1.0])
        diffuse = np.clip(normals @ light, 0, None)
        specular = 0.8 * np.clip(normals @ half, 0, None) ** 60 * (diffuse > 0)
        value = (diffuse[..., None] * albedo + specular[..., None]) * mask[..., None]
        images.append(np.rint(np.clip(value, 0, 1) * 255).astype(np.uint8))
    return np.stack(images), mask, normals


def test_highlights_and_shadows_rejected_beats_least_squares() -> None:
    rng = np.random.default_rng(0)
    lights = _lights(12, rng)
    images, mask, truth = _glossy_sphere(lights)
    prior = np.zeros_like(truth)
    prior[..., 2] = 1.0  # a poor prior: the images must do the work
    result = calibrated_ps(images, mask, prior, lights)
    plain = woodham(images / 255.0, lights, mask)
    robust_error = angles_deg(result.normals[mask], truth[mask]).mean()
    plain_error = angles_deg(plain[mask], truth[mask]).mean()
    assert result.applied and result.fitted[mask].mean() > 0.95, result.reason
    assert robust_error < 0.5 * plain_error and robust_error < 2.0, (robust_error, plain_error)
    assert result.statistics["stage"] == "calibrated" and result.albedo is not None
    albedo = result.albedo[mask & result.fitted]
    np.testing.assert_allclose(np.median(albedo / albedo[:, :1], axis=0), [1.0, 0.8, 0.667], atol=0.03)


def test_network_kept_where_too_few_lights_reach() -> None:
    """Lights all from the right: the left rim of the sphere sees fewer than 3 of them, so the prior stays there."""
    rng = np.random.default_rng(1)
    lights = _lights(10, rng)
    lights[:, 0] = np.abs(lights[:, 0]) + 0.3
    lights /= np.linalg.norm(lights, axis=1, keepdims=True)
    images, mask, truth = _glossy_sphere(lights)
    prior = truth.copy()
    prior[..., 0] *= 0.8  # another normal, so that where it is kept can be seen
    prior[mask] /= np.linalg.norm(prior[mask], axis=-1, keepdims=True)
    result = calibrated_ps(images, mask, prior, lights)
    dark_side = mask & ((images.max(axis=-1) > 0).sum(axis=0) < 3)
    assert dark_side.any() and not result.fitted[dark_side].any()
    np.testing.assert_allclose(result.normals[dark_side], prior[dark_side], atol=1e-6)
    lit = mask & result.fitted
    assert angles_deg(result.normals[lit], truth[lit]).mean() < 2.0


def test_pixels_without_a_prior_normal_are_solved_from_the_images() -> None:
    """The network may leave mask pixels without a normal (its resized mask): the images still decide them; a
    pixel with neither stays out of the result's mask."""
    rng = np.random.default_rng(3)
    lights = _lights(12, rng)
    images, mask, truth = _glossy_sphere(lights)
    prior = truth.copy()
    prior[20:30, 20:30] = 0.0
    result = calibrated_ps(images, mask, prior, lights)
    hole = mask.copy()
    hole[:20], hole[30:], hole[:, :20], hole[:, 30:] = False, False, False, False
    assert result.applied and result.mask[hole].all() and result.fitted[hole].all()
    full = calibrated_ps(images, mask, truth, lights)  # the prior does not enter the solve
    np.testing.assert_allclose(result.normals[hole], full.normals[hole], atol=1e-6)
    assert np.median(angles_deg(result.normals[mask], truth[mask])) < 1.0
    dark = images.copy()
    dark[:, 20:30, 20:30] = 0  # no light reaches the hole: nothing to decide it
    unlit = calibrated_ps(dark, mask, prior, lights)
    assert not unlit.mask[hole].any() and not unlit.normals[hole].any()


def test_auto_refuses_lights_that_do_not_explain_the_images() -> None:
    """Lights given in another frame (y and z of OpenCV read as ours) leave most of the images unexplained: auto
    keeps the network and says why; "on" applies regardless. Fewer than 3 images return the prior."""
    rng = np.random.default_rng(2)
    lights = _lights(12, rng)
    images, mask, truth = _glossy_sphere(lights)
    wrong = lights * [1.0, -1.0, -1.0]
    auto = calibrated_ps(images, mask, truth, wrong)
    assert not auto.applied and "unexplained" in auto.reason and auto.albedo is None
    assert auto.statistics["lambertian_residual"] > 0.25
    np.testing.assert_allclose(auto.normals[mask], truth[mask], atol=1e-6)
    assert calibrated_ps(images, mask, truth, wrong, mode="on").applied
    few = calibrated_ps(images[:2], mask, truth, lights[:2])
    assert not few.applied and "at least 3 images" in few.reason
    with pytest.raises(ValueError, match=r"light directions must be finite \[12, 3\]"):
        calibrated_ps(images, mask, truth, lights[:5])
    with pytest.raises(ValueError, match="light intensities must be positive"):
        calibrated_ps(images, mask, truth, lights, np.zeros((12, 3)))


@pytest.mark.parametrize("name", ["ballPNG", "readingPNG"])
def test_real_diligent_better_than_least_squares(name: str) -> None:
    """DiLiGenT ball and reading (cropped, 8-bit), the 16 images ``predict --max-images 16 --seed 0`` draws,
    DiLiGenT's calibration: the calibrated stage at most 0.8 x Woodham's error on the same images (measured: ball
    2.99 vs 4.58 deg, reading 15.64 vs 21.52 deg; a flat prior, so the images alone decide)."""
    folder = REAL / name
    if not (folder / "light_directions.txt").is_file():
        shared_file_missing(f"DiLiGenT development object {folder} is absent (place shared/ beside the repo)")
    obj = read_object(folder)
    chosen = select_images(obj.num_images, 16, 0)
    images, dirs, strengths = obj.images[chosen], obj.light_dirs[chosen], obj.light_intensities[chosen]
    plain = mean_angular_error(woodham(images, dirs, obj.mask, strengths), obj.normal_gt, obj.mask,
                               protocol="mask")
    prior = np.zeros(obj.normal_gt.shape)
    prior[..., 2] = 1.0
    result = calibrated_ps(images, obj.mask, prior, dirs, strengths)
    calibrated = mean_angular_error(result.normals, obj.normal_gt, obj.mask, protocol="mask")
    assert result.applied, result.reason
    assert calibrated <= 0.8 * plain, (calibrated, plain)

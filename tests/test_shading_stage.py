"""The uncalibrated stage: factorisation, integrability to GBR, the prior's choice, the auto rule, bad input."""
from types import SimpleNamespace

import numpy as np
import pytest

from geoprior.eval import mean_angular_error
from geoprior.eval.runner import run_object
from geoprior.io.objects import PSObject
from geoprior.render.blob import render_blob
from geoprior.shading import MIN_IMAGES, MIN_PIXELS, THRESHOLDS, uncalibrated_ps
from geoprior.shading.factor import factorise, intensity_matrix, unit
from geoprior.shading.gbr import gbr_from_prior, gbr_matrix, highlight_gbr, integrable_frame
from geoprior.shading.ldr import ldr_depth_scale


def _noisy(normals, mask, degrees, seed=0, flatten=1.0):
    """GT normals with per-pixel noise of ``degrees`` per component and depth flattened (n_z x flatten)."""
    rng = np.random.default_rng(seed)
    noisy = normals * np.array([1.0, 1.0, flatten]) + np.radians(degrees) * rng.standard_normal(normals.shape)
    return np.where(mask[..., None], unit(noisy), 0.0)


def _lambertian(scene, albedo=0.5):
    """The blob's geometry and lights, Lambertian with a grey albedo (attached shadows kept), [K, H, W]."""
    shading = np.clip(np.einsum("hwc,kc->khw", scene.normals, scene.light_dirs), 0, None)
    return (albedo * shading * scene.light_intensities.mean(1)[:, None, None] * scene.mask).astype(np.float32)


def test_integrability_leaves_only_the_gbr_family():
    scene = render_blob(size=96, num_lights=16, seed=1)
    mask = scene.mask & (np.linalg.norm(scene.normals, axis=-1) > 0)
    a = np.random.default_rng(0).standard_normal((3, 3))  # any invertible map: what a factorisation leaves
    pseudo = np.zeros_like(scene.normals, dtype=np.float64)
    pseudo[mask] = scene.normals[mask] @ np.linalg.inv(a)
    assert mean_angular_error(np.where(mask[..., None], unit(pseudo), 0), scene.normals, mask) > 20
    found = integrable_frame(pseudo, mask, sigma=0.0)
    assert found.gap > 1000 and found.residual < 0.02  # one clear frame: measured 39168 / 0.005
    assert integrable_frame(pseudo, mask).gap > 100  # smoothed (the default) it is less exact: 610 measured
    frame = pseudo[mask] @ found.frame
    best = gbr_from_prior(frame, scene.normals[mask])  # the GBR member closest to the truth: the truth
    out = np.zeros_like(pseudo)
    out[mask] = unit(frame @ best)
    assert mean_angular_error(out, scene.normals, mask) < 1.0
    # not a full 3 x 3 fit in disguise: a rotation about z is not a GBR map, and it stays wrong
    turn = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    rotated = gbr_from_prior(frame, scene.normals[mask] @ turn)
    assert mean_angular_error(_grid(unit(frame @ rotated), mask), scene.normals @ turn, mask) > 20


def _grid(rows, mask):
    out = np.zeros(mask.shape + (3,))
    out[mask] = rows
    return out


def test_a_noisy_flattened_prior_is_sharpened_without_lights():
    scene = render_blob(size=96, num_lights=16, seed=0)  # textured, glossy: highlights set the depth scale
    prior = _noisy(scene.normals, scene.mask, 8.0, flatten=1.4)
    before = mean_angular_error(prior, scene.normals, scene.mask)
    out = uncalibrated_ps(scene.images, scene.mask, prior)
    after = mean_angular_error(out.normals, scene.normals, scene.mask)
    assert out.applied and out.reason.startswith("applied") and after < 0.4 * before  # measured below
    assert 1.05 < out.depth_scale < 1.6 and out.statistics["integrability_gap"] > THRESHOLDS["integrability_gap"]
    cos = np.sum(unit(out.lights.astype(np.float64)) * scene.light_dirs, axis=1)
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))).mean() < 8.0  # lights in the camera frame, no lights given
    assert out.albedo is not None and out.albedo.shape == scene.images.shape[1:] and np.isfinite(out.albedo).all()
    # the recovered albedo follows the blob's texture: correlated with the true one (channel 0) over the object
    truth = _blob_albedo(scene)
    corr = np.corrcoef(out.albedo[scene.mask][:, 0], truth[scene.mask][:, 0])[0, 1]
    assert corr > 0.8


def test_highlights_resolve_the_whole_gbr():
    scene = render_blob(size=96, num_lights=16, seed=0)  # glossy: a highlight in every image
    matrix = intensity_matrix(scene.images, scene.mask)
    truth = scene.normals[scene.mask]
    fit = factorise(matrix, truth)
    to_truth = np.linalg.lstsq(fit.b, truth * np.linalg.norm(fit.b, axis=1, keepdims=True), rcond=None)[0]
    b, lights = fit.b @ to_truth, np.linalg.solve(to_truth, fit.lights)  # the true frame
    bent = gbr_matrix(0.2, -0.15, 0.7)  # a GBR away from the truth: shading alone cannot tell
    b, lights = b @ np.linalg.inv(bent), bent @ lights

    def error(m):
        return np.degrees(np.arccos(np.clip(np.sum(unit(b @ m) * truth, axis=1), -1, 1))).mean()
    found, highlight_error = highlight_gbr(matrix.intensity, b, lights, 3.0)
    assert highlight_error < 3.0 and abs(found[2, 0] - 0.2) < 0.05 and abs(found[2, 1] + 0.15) < 0.05  # 2.1 deg
    assert error(found) < 0.4 * error(np.eye(3))  # 4.1 deg from 12.3 (the lobes bias lambda: 0.81 for 0.7)
    strict, strict_error = highlight_gbr(matrix.intensity, b, lights, 1.0)  # they do not agree that well
    assert np.array_equal(strict, np.eye(3)) and strict_error == pytest.approx(highlight_error)


def test_diffuse_maxima_give_the_depth_scale():
    scene = render_blob(size=64, num_lights=16, seed=3)
    normals = scene.normals[scene.mask]
    for flatten in (0.6, 1.0, 1.5):  # the same images: normals (n1, n2, f n3), lights (l1, l2, l3 / f)
        b, lights = normals * np.array([1.0, 1.0, flatten]), (scene.light_dirs / np.array([1.0, 1.0, flatten])).T
        assert ldr_depth_scale(b, lights) == pytest.approx(flatten, rel=0.02)  # measured within 0.5%
    assert ldr_depth_scale(normals, -np.abs(scene.light_dirs.T)) is None  # every light below the horizon
    assert ldr_depth_scale(normals * np.array([1.0, 1.0, 9.0]), scene.light_dirs.T) == 3.0  # clipped to the range


def _blob_albedo(scene):
    """The blob's albedo recovered with its true normals and lights (per channel least squares)."""
    shading = np.clip(np.einsum("hwc,kc->khw", scene.normals, scene.light_dirs), 0, None)
    shading = shading[..., None] * scene.light_intensities[:, None, None, :]
    return np.sum(shading * scene.images, 0) / np.maximum(np.sum(shading**2, 0), 1e-9)


def test_highlights_and_shadows_are_left_out_of_the_factorisation():
    scene = render_blob(size=64, num_lights=16, seed=2)  # glossy (Blinn-Phong), with attached shadows
    matrix = intensity_matrix(scene.images, scene.mask)
    start = unit(_noisy(scene.normals, scene.mask, 12.0)[scene.mask])
    robust, kept_all = factorise(matrix, start), factorise(matrix, start, spread=np.inf)
    assert robust.inliers.mean() < kept_all.inliers.mean() < matrix.usable.mean() + 1e-9
    truth = scene.normals[scene.mask]

    def error(fit):  # the best 3 x 3 map to the truth: what is left is the fit's own error
        b = unit(fit.b)
        return np.degrees(np.arccos(np.clip(np.sum(unit(b @ np.linalg.lstsq(b, truth, rcond=None)[0]) * truth, 1),
                                            -1, 1))).mean()
    assert error(robust) < 0.7 * error(kept_all) and error(robust) < 2.5


def test_an_image_under_other_lighting_is_left_out_whole():
    scene = render_blob(size=64, num_lights=16, seed=3)
    images = _lambertian(scene)
    rng = np.random.default_rng(1)
    images[5] = rng.uniform(0.2, 0.5, images[5].shape) * scene.mask  # not one distant light
    fit = factorise(intensity_matrix(images, scene.mask), unit(scene.normals[scene.mask]))
    assert not fit.images[5] and fit.images.sum() == 15


def test_auto_keeps_the_network_under_lighting_that_is_not_one_distant_light():
    scene = render_blob(size=64, num_lights=16, seed=4)
    prior = _noisy(scene.normals, scene.mask, 6.0)
    rng = np.random.default_rng(2)
    # room light: a strong ambient term and a weak light that barely moves, as under an environment
    base = np.array([0.1, 0.2, 0.97])
    images = []
    for _ in range(16):
        light = unit(base + 0.02 * rng.standard_normal(3)) * 0.3
        images.append(0.5 * (0.7 + np.clip(scene.normals @ light, 0, None)) * scene.mask)
    images = np.stack(images).astype(np.float32)
    auto = uncalibrated_ps(images, scene.mask, prior)
    assert not auto.applied and auto.reason.startswith("kept the network") and auto.albedo is None
    np.testing.assert_allclose(auto.normals[scene.mask], prior[scene.mask], atol=1e-6)
    assert auto.statistics["light_spread_deg"] < THRESHOLDS["light_spread_deg"]  # 0.25 measured: one light
    forced = uncalibrated_ps(images, scene.mask, prior, mode="on")  # "on" applies whatever it fitted
    assert forced.applied and forced.reason == "applied: shading 'on'"


@pytest.mark.parametrize("case", ["few images", "all dark", "few pixels", "saturated", "nan", "no prior"])
def test_bad_input_returns_the_prior_with_the_reason(case):
    scene = render_blob(size=48, num_lights=8, seed=5)
    images, mask, prior = np.rint(scene.images * 255).astype(np.uint8), scene.mask.copy(), scene.normals.copy()
    expected = {"few images": f"at least {MIN_IMAGES} images", "all dark": "enough lit",
                "few pixels": f"at least {MIN_PIXELS} object pixels", "saturated": "enough lit",
                "nan": "enough lit", "no prior": "object pixels"}[case]
    if case == "few images":
        images = images[:MIN_IMAGES - 1]
    elif case == "all dark":
        images = np.zeros_like(images)
    elif case == "few pixels":
        mask = np.zeros_like(mask)
        mask[22:24, 22:24] = True
    elif case == "saturated":
        images = np.full_like(images, 255)
    elif case == "nan":
        images = np.full(images.shape, np.nan, np.float32)
    else:
        prior = np.zeros_like(prior)
    out = uncalibrated_ps(images, mask, prior)
    assert not out.applied and expected in out.reason and np.isfinite(out.normals).all()
    np.testing.assert_allclose(out.normals[out.mask], prior[out.mask], atol=1e-6)
    assert out.albedo is None and np.isnan(out.lights).all()


def test_holes_unreadable_values_and_shapes():
    scene = render_blob(size=48, num_lights=16, seed=4)
    prior = _noisy(scene.normals, scene.mask, 6.0)
    images = scene.images.copy()
    images[0, 20, 20] = np.nan  # an unreadable value counts as shadow
    prior[24, 10:20] = 0.0  # no prior there: left out of the result's mask
    out = uncalibrated_ps(images, scene.mask, prior, mode="on")
    assert out.applied and np.isfinite(out.normals).all() and not out.mask[24, 10:20].any()
    assert mean_angular_error(out.normals, scene.normals, out.mask) < mean_angular_error(prior, scene.normals,
                                                                                          out.mask)
    with pytest.raises(ValueError, match="must be"):
        uncalibrated_ps(images, scene.mask[:-1], prior)
    with pytest.raises(ValueError, match="mode"):
        uncalibrated_ps(images, scene.mask, prior, mode="sometimes")


class _Network:
    """A stand-in Predictor: returns ``normals`` for the first K images, as Predictor.predict does."""

    def __init__(self, normals, mask):
        self.normals, self.mask = normals.astype(np.float32), mask

    def predict(self, images, mask, *, seed, max_images):
        count = len(images) if max_images is None else max_images
        return SimpleNamespace(normals=self.normals, mask=self.mask, indices=np.arange(count), time_s=0.0)


def test_run_object_shading_modes():
    scene = render_blob(size=64, num_lights=16, seed=0)
    obj = PSObject(name="blob", images=scene.images, mask=scene.mask, normal_gt=scene.normals, bit_depth=32)
    prior = _noisy(scene.normals, scene.mask, 8.0, flatten=1.3)
    net = _Network(prior, scene.mask)
    off = run_object(obj, "geounips", predictor=net, shading="off")
    auto = run_object(obj, "geounips", predictor=net)  # the default
    on = run_object(obj, "geounips", predictor=net, refine_shading=True)  # the old switch: "on"
    assert off.refinement is None and off.shading == "off"
    assert auto.shading == "auto" and auto.refinement.applied and auto.mae < 0.5 * off.mae
    assert on.shading == "on" and on.refinement.applied and abs(on.mae - auto.mae) < 1e-6
    short = run_object(obj, "geounips", predictor=net, k=4)  # below 6 images: the network, with the reason
    assert not short.refinement.applied and "at least 6 images" in short.refinement.reason
    assert abs(short.mae - off.mae) < 1e-6
    with pytest.raises(ValueError, match="means shading='on'"):
        run_object(obj, "geounips", predictor=net, shading="off", refine_shading=True)
    with pytest.raises(ValueError, match="unknown shading"):
        run_object(obj, "geounips", predictor=net, shading="maybe")


def test_lambertian_residual_and_its_bound_in_the_auto_rule():
    """The share of the images the clamped fit leaves unexplained: 0 for one distant light per image, 0.5 when
    every value is twice the model's; past the bound, auto keeps the network and says why."""
    from geoprior.shading.decide import decide, lambertian_residual

    rng = np.random.default_rng(5)
    b, lights = rng.standard_normal((200, 3)), rng.standard_normal((3, 12))
    model = np.clip(b @ lights, 0, None)
    assert lambertian_residual(model, b, lights) == pytest.approx(0.0, abs=1e-12)
    assert lambertian_residual(2 * model, b, lights) == pytest.approx(0.5)
    unreadable = 2 * model
    unreadable[model > 0] = np.nan  # only the shadows left, where the model is right
    assert lambertian_residual(unreadable, b, lights) == pytest.approx(0.0, abs=1e-12)
    passing = {"integrability_gap": 50.0, "light_intensity_spread": 0.4, "light_spread_deg": 30.0,
               "lights_below_fraction": 0.0}
    bound = THRESHOLDS["lambertian_residual"]
    assert decide({**passing, "lambertian_residual": bound - 0.01}).apply
    rejected = decide({**passing, "lambertian_residual": bound + 0.01})
    assert not rejected.apply and "unexplained" in rejected.reason


def test_an_ambient_light_is_measured_and_removed_rank_4():
    """A uniform ambient (albedo x a constant added to every image, as much as the mean image) makes the images
    rank 4: the ambient model finds its share, removes it and does better than rank 3; auto takes it (and refits
    the ambient in the resolved frame), and without ambient keeps rank 3."""
    scene = render_blob(size=96, num_lights=16, seed=0)
    albedo = _blob_albedo(scene)
    prior = _noisy(scene.normals, scene.mask, 8.0, flatten=1.4)
    scale = scene.images.mean(0)[scene.mask].mean() / albedo[scene.mask].mean()
    lit = (scene.images + scale * albedo[None]).astype(np.float32)
    truth = (scale * albedo[scene.mask]).sum() / lit[:, scene.mask].sum((1, 2))  # ambient share per image
    rank4, rank3 = uncalibrated_ps(lit, scene.mask, prior, rank=4), uncalibrated_ps(lit, scene.mask, prior, rank=3)
    assert rank4.statistics["rank"] == 4 and rank3.statistics["rank"] == 3
    assert abs(np.mean(rank4.statistics["ambient_share"]) - truth.mean()) < 0.01  # 0.501 for 0.502 measured
    error, error3 = (mean_angular_error(r.normals, scene.normals, scene.mask) for r in (rank4, rank3))
    assert rank4.applied and error < 0.5 * error3  # 3.5 against 8.4 measured (4.4 before the joint steps)
    assert np.all(np.asarray(rank4.statistics["ambient"]) > 0)
    auto = uncalibrated_ps(lit, scene.mask, prior)
    assert auto.statistics["rank"] == 4 and auto.statistics["rank_reason"].startswith("rank 4: ambient share 0.5")
    # auto refits the ambient in the resolved frame and runs again (a rank asked for runs once)
    refit = auto.statistics["ambient_refit"]
    assert refit["used"] and rank4.statistics["ambient_refit"] is None
    assert abs(refit["share"] - truth.mean()) < 0.01 and np.mean(auto.statistics["ambient_share"]) == refit["share"]
    # 3.9 measured against rank 4's 3.5: on exact values the refit trusts the resolved normals' 3.5 deg; on real
    # captures, where the tied fit's albedo is misshapen, it gains (docs/demo_model.md)
    assert mean_angular_error(auto.normals, scene.normals, scene.mask) < 0.5 * error3
    dark = uncalibrated_ps(scene.images, scene.mask, prior)  # no ambient: rank 3, as before
    assert dark.statistics["rank"] == 3 and "< " in dark.statistics["rank_reason"]
    with pytest.raises(ValueError, match="rank"):
        uncalibrated_ps(lit, scene.mask, prior, rank=5)


def test_an_ambient_photograph_is_subtracted_before_the_fit():
    """With the light-off photograph given, the stage sees the moving light alone again: the normals of the
    images without ambient; its clipped values are left out, and a photo of another size is refused."""
    scene = render_blob(size=64, num_lights=16, seed=0)
    prior = _noisy(scene.normals, scene.mask, 8.0, flatten=1.4)
    photo = (0.3 * _blob_albedo(scene) / _blob_albedo(scene)[scene.mask].max() * scene.mask[..., None])
    photo = photo.astype(np.float32)
    lit = np.clip(scene.images + photo[None], 0, 1).astype(np.float32)
    dark = uncalibrated_ps(scene.images, scene.mask, prior, rank=3)
    given = uncalibrated_ps(lit, scene.mask, prior, rank=3, ambient_photo=photo)
    without = uncalibrated_ps(lit, scene.mask, prior, rank=3)
    errors = [mean_angular_error(r.normals, scene.normals, scene.mask) for r in (dark, given, without)]
    assert given.statistics["ambient_photo"] and not without.statistics["ambient_photo"]
    assert abs(errors[1] - errors[0]) < 0.5 < errors[2] - errors[0]  # 4.26 and 6.94 against 4.22 measured
    clipped = photo.copy()
    clipped[20:30, 20:30] = lit.max()  # a window in the photo at the clipping level: those values unreadable
    window = uncalibrated_ps(lit, scene.mask, prior, rank=3, ambient_photo=clipped, mode="on")
    assert window.applied and not window.fitted[22:28, 22:28].any()
    with pytest.raises(ValueError, match="ambient photo"):
        uncalibrated_ps(lit, scene.mask, prior, ambient_photo=photo[:-1])

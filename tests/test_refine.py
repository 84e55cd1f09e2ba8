"""Shading refinement: the images give the detail, the prior the frame, the highlights the depth scale."""
import numpy as np
import pytest

from geoprior.eval import mean_angular_error
from geoprior.refine import MIN_REFINE_IMAGES, refine_with_shading
from geoprior.synthetic import render_blob


def _unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _noisy(normals, mask, degrees, seed=0, flatten=1.0):
    """GT normals with per-pixel noise of ``degrees`` per component (about 1.25 x that in angle) and depth
    flattened by ``flatten`` (n_z x flatten)."""
    rng = np.random.default_rng(seed)
    noisy = normals * np.array([1.0, 1.0, flatten]) + np.radians(degrees) * rng.standard_normal(normals.shape)
    return np.where(mask[..., None], _unit(noisy), 0.0)


def _lambertian(scene):
    """The blob's geometry and lights, shaded Lambertian with a grey albedo of 0.5 (attached shadows kept)."""
    shading = np.clip(np.einsum("hwc,kc->khw", scene.normals, scene.light_dirs), 0, None)
    return (0.5 * shading * scene.light_intensities.mean(1)[:, None, None] * scene.mask).astype(np.float32)


def test_noisy_prior_is_sharpened_by_the_images_without_lights():
    scene = render_blob(size=64, num_lights=16, seed=1)
    prior = _noisy(scene.normals, scene.mask, 12.0)
    assert mean_angular_error(prior, scene.normals, scene.mask) > 14.0
    out = refine_with_shading(_lambertian(scene), scene.mask, prior, depth_scale="prior")
    assert mean_angular_error(out.normals, scene.normals, scene.mask) < 1.5
    assert out.fitted[scene.mask].mean() > 0.99 and out.depth_scale == 1.0 and out.applied
    assert 8.0 < out.change_deg < 20.0  # it moved the normals by about the prior's noise
    # the lights come out in the prior's frame, up to one common factor
    cos = np.sum(_unit(out.lights) * scene.light_dirs, axis=1)
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 2.0


def test_highlights_and_shadows_are_left_out_of_the_fit():
    scene = render_blob(size=64, num_lights=16, seed=2)  # textured, glossy (Blinn-Phong), with attached shadows
    prior = _noisy(scene.normals, scene.mask, 12.0)
    out = refine_with_shading(scene.images, scene.mask, prior, depth_scale="prior")
    kept_all = refine_with_shading(scene.images, scene.mask, prior, depth_scale="prior", spread=np.inf)
    assert out.inlier_fraction < kept_all.inlier_fraction  # highlights dropped beyond the shadows ...
    error = mean_angular_error(out.normals, scene.normals, scene.mask)  # ... and the fit is better for it
    assert error < 0.7 * mean_angular_error(kept_all.normals, scene.normals, scene.mask) and error < 2.5


def test_highlights_undo_a_flattened_prior():
    scene = render_blob(size=96, num_lights=16, seed=0)
    flat = _noisy(scene.normals, scene.mask, 5.0, flatten=1.4)  # n_z too large, as a regressing network gives
    before = mean_angular_error(flat, scene.normals, scene.mask)
    kept = refine_with_shading(scene.images, scene.mask, flat, depth_scale="prior")
    fixed = refine_with_shading(scene.images, scene.mask, flat, depth_scale="highlights")
    assert mean_angular_error(kept.normals, scene.normals, scene.mask) > 0.6 * before  # the frame stays flat
    assert 1.1 < fixed.depth_scale < 1.6  # towards the true 1.4 (1.20 measured: the highlights' lobes bias it low)
    assert mean_angular_error(fixed.normals, scene.normals, scene.mask) < 0.5 * before


def test_without_highlights_the_depth_scale_is_kept():
    scene = render_blob(size=64, num_lights=16, seed=3)
    prior = _noisy(scene.normals, scene.mask, 8.0, flatten=1.3)
    out = refine_with_shading(_lambertian(scene), scene.mask, prior, depth_scale="highlights")
    assert out.depth_scale == 1.0 and out.highlight_error_deg is None  # no highlight found


def test_a_refinement_that_moves_too_far_returns_the_prior():
    scene = render_blob(size=64, num_lights=16, seed=1)
    prior = _noisy(scene.normals, scene.mask, 12.0)
    out = refine_with_shading(_lambertian(scene), scene.mask, prior, max_change_deg=5.0)
    assert not out.applied and out.change_deg > 5.0
    np.testing.assert_allclose(out.normals[scene.mask], prior[scene.mask], atol=1e-6)


def test_awkward_inputs_refine_or_return_the_prior():
    scene = render_blob(size=48, num_lights=8, seed=4)
    prior = _noisy(scene.normals, scene.mask, 6.0)
    images = scene.images.copy()
    images[0, 20, 20] = np.nan  # an unreadable value counts as shadow
    holes = prior.copy()
    holes[24, 10:20] = 0.0  # no prior there: those pixels are left out of the result's mask
    out = refine_with_shading(images, scene.mask, holes)
    assert out.applied and np.isfinite(out.normals).all() and not out.mask[24, 10:20].any()
    assert mean_angular_error(out.normals, scene.normals, out.mask) < mean_angular_error(prior, scene.normals,
                                                                                          out.mask)
    as_uint8 = refine_with_shading(np.rint(scene.images * 255).astype(np.uint8), scene.mask, prior)
    assert as_uint8.applied and mean_angular_error(as_uint8.normals, scene.normals, scene.mask) < 5.0
    dark = refine_with_shading(np.zeros_like(scene.images), scene.mask, prior)  # nothing lit: nothing to fit
    assert not dark.applied and np.isnan(dark.lights).all()
    np.testing.assert_allclose(dark.normals[scene.mask], prior[scene.mask], atol=1e-6)
    tiny = np.zeros_like(scene.mask)
    tiny[22:24, 22:24] = True  # four pixels
    small = refine_with_shading(scene.images, tiny, scene.normals)
    assert small.mask.sum() == 4 and np.isfinite(small.normals).all()


def test_bad_inputs_fail_loudly():
    scene = render_blob(size=32, num_lights=8, seed=0)
    with pytest.raises(ValueError, match=f"at least {MIN_REFINE_IMAGES} images"):
        refine_with_shading(scene.images[:MIN_REFINE_IMAGES - 1], scene.mask, scene.normals)
    with pytest.raises(ValueError, match="must be"):
        refine_with_shading(scene.images, scene.mask[:-1], scene.normals)
    with pytest.raises(ValueError, match="depth_scale"):
        refine_with_shading(scene.images, scene.mask, scene.normals, depth_scale="guess")
    with pytest.raises(ValueError, match="prior normal"):
        refine_with_shading(scene.images, scene.mask, np.zeros_like(scene.normals))
    with pytest.raises(ValueError, match="iterations"):
        refine_with_shading(scene.images, scene.mask, scene.normals, iterations=0)

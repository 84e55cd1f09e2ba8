"""``refine_with_shading`` (``--refine-shading``): the uncalibrated stage applied regardless; the depth scale
from the highlights or the diffuse maxima."""
import numpy as np

from geoprior.eval import mean_angular_error
from geoprior.render.blob import render_blob
from geoprior.shading import MIN_IMAGES, uncalibrated_ps
from geoprior.shading.factor import unit
from geoprior.shading.refine import MIN_REFINE_IMAGES, refine_with_shading


def _noisy(normals, mask, degrees, seed=0, flatten=1.0):
    rng = np.random.default_rng(seed)
    noisy = normals * np.array([1.0, 1.0, flatten]) + np.radians(degrees) * rng.standard_normal(normals.shape)
    return np.where(mask[..., None], unit(noisy), 0.0)


def test_refine_with_shading_is_the_stage_switched_on():
    scene = render_blob(size=64, num_lights=16, seed=1)
    prior = _noisy(scene.normals, scene.mask, 10.0)
    out = refine_with_shading(scene.images, scene.mask, prior)
    same = uncalibrated_ps(scene.images, scene.mask, prior, mode="on")
    assert MIN_REFINE_IMAGES == MIN_IMAGES == 6 and out.applied and out.reason == same.reason
    np.testing.assert_array_equal(out.normals, same.normals)
    assert mean_angular_error(out.normals, scene.normals, scene.mask) < 0.5 * mean_angular_error(
        prior, scene.normals, scene.mask)
    assert out.change_deg > 5.0 and 0.5 < out.inlier_fraction < 1.0  # the fields result.json reads


def test_highlights_undo_a_flattened_prior():
    scene = render_blob(size=96, num_lights=16, seed=0)
    flat = _noisy(scene.normals, scene.mask, 5.0, flatten=1.4)  # n_z too large, as a regressing network gives
    before = mean_angular_error(flat, scene.normals, scene.mask)
    kept = refine_with_shading(scene.images, scene.mask, flat, depth_scale="prior")
    fixed = refine_with_shading(scene.images, scene.mask, flat, depth_scale="highlights")
    assert kept.depth_scale == 1.0 and mean_angular_error(kept.normals, scene.normals, scene.mask) > 0.6 * before
    assert 1.1 < fixed.depth_scale < 1.6  # towards the true 1.4 (the highlights' lobes bias it low)
    assert mean_angular_error(fixed.normals, scene.normals, scene.mask) < 0.5 * before


def test_without_highlights_the_diffuse_maxima_set_the_depth_scale():
    scene = render_blob(size=64, num_lights=16, seed=3)
    prior = _noisy(scene.normals, scene.mask, 8.0, flatten=1.3)
    shading = np.clip(np.einsum("hwc,kc->khw", scene.normals, scene.light_dirs), 0, None)
    matte = (0.5 * shading * scene.mask).astype(np.float32)
    out = refine_with_shading(matte, scene.mask, prior)
    kept = refine_with_shading(matte, scene.mask, prior, depth_scale="prior")
    assert out.highlight_error_deg is None and out.statistics["depth_scale_from"] == "diffuse maxima"
    assert 1.1 < out.depth_scale < 1.4  # towards the true 1.3: 1.20 measured
    assert mean_angular_error(out.normals, scene.normals, scene.mask) < 0.3 * mean_angular_error(
        kept.normals, scene.normals, scene.mask)  # 0.42 deg against 4.83 deg
    assert kept.depth_scale == 1.0 and kept.statistics["depth_scale_from"] == "prior"


def test_too_few_images_return_the_prior():
    scene = render_blob(size=32, num_lights=8, seed=0)
    out = refine_with_shading(scene.images[:MIN_REFINE_IMAGES - 1], scene.mask, scene.normals)
    assert not out.applied and "at least 6 images" in out.reason

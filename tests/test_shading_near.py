"""Near lights: a lamp close to the object is detected (its light varies across the object), a distant one not."""
import numpy as np

from geoprior.render.blob import render_blob
from geoprior.shading import uncalibrated_ps
from geoprior.shading.factor import unit


def _near_images(scene, distance):
    """The blob lit by point lights at ``distance`` (object radii) along its light directions, inverse square."""
    size = scene.mask.shape[0]
    y, x = np.mgrid[1:-1:size * 1j, -1:1:size * 1j]
    points = np.stack([x, y, np.zeros_like(x)], -1)
    images = []
    for direction in scene.light_dirs:
        towards = direction * distance - points
        length = np.linalg.norm(towards, axis=-1, keepdims=True)
        light = towards / length * (distance / length) ** 2
        images.append(0.5 * np.clip(np.sum(scene.normals * light, -1), 0, None) * scene.mask)
    return np.stack(images).astype(np.float32)


def test_a_near_lamp_is_detected_and_a_distant_one_is_not():
    scene = render_blob(size=96, num_lights=16, seed=0)
    rng = np.random.default_rng(0)
    prior = np.where(scene.mask[..., None], unit(scene.normals * np.array([1, 1, 1.4])
                                                + 0.1 * rng.standard_normal(scene.normals.shape)), 0)
    near = uncalibrated_ps(_near_images(scene, 2.0), scene.mask, prior, mode="on").statistics
    far = uncalibrated_ps(_near_images(scene, 50.0), scene.mask, prior, mode="on").statistics
    assert near["near_light"] and not far["near_light"] and near["quarters"] == far["quarters"] == 4
    assert near["light_strength_variation"] > 3 * far["light_strength_variation"]  # 0.25 against 0.013 measured


def _blob_error(normals, scene):
    cosine = np.clip(np.sum(normals * scene.normals, -1), -1, 1)[scene.mask]
    return float(np.degrees(np.arccos(cosine)).mean())


def test_a_flagged_near_lamp_is_refitted_as_a_point_light_and_the_normals_come_nearer(monkeypatch):
    import geoprior.shading.stage as stage

    scene = render_blob(size=96, num_lights=16, seed=0)
    rng = np.random.default_rng(0)
    prior = np.where(scene.mask[..., None], unit(scene.normals * np.array([1, 1, 1.4])
                                                + 0.1 * rng.standard_normal(scene.normals.shape)), 0)
    images = _near_images(scene, 2.0)
    corrected = uncalibrated_ps(images, scene.mask, prior, mode="on")
    record = corrected.statistics["near_correction"]
    assert record["applied"] and record["residual_near"] < 0.5 * record["residual_distant"]
    assert len(record["lamp_positions"]) == 16 and all(p is None or p[2] > 0 for p in record["lamp_positions"])
    monkeypatch.setattr(stage, "_near_corrected", lambda matrix, best, valid: best)
    distant = uncalibrated_ps(images, scene.mask, prior, mode="on")
    assert "near_correction" not in distant.statistics
    # 14.2 deg with distant lights, 7.9 deg with the lamps refitted (measured)
    assert _blob_error(corrected.normals, scene) < 0.65 * _blob_error(distant.normals, scene)


def test_distant_lights_are_not_refitted():
    scene = render_blob(size=96, num_lights=16, seed=1)
    prior = np.where(scene.mask[..., None], unit(scene.normals * np.array([1, 1, 1.4])), 0)
    stats = uncalibrated_ps(_near_images(scene, 50.0), scene.mask, prior, mode="on").statistics
    assert not stats["near_light"] and "near_correction" not in stats


def test_too_few_images_with_a_lamp_refit_nothing():
    from geoprior.shading.near import refine_near_lights

    rng = np.random.default_rng(0)
    b = unit(rng.standard_normal((200, 3)) + np.array([0, 0, 2]))
    lights = unit(rng.standard_normal((3, 5)).T + np.array([0, 0, 2])).T
    intensity = np.clip(b @ lights, 0, None)
    inliers = np.zeros((200, 5), bool)
    inliers[:, :2] = True  # two images with values, three with none
    positions = rng.uniform(0, 50, (200, 2))
    near = refine_near_lights(intensity, b, lights, inliers, positions)
    assert near.iterations == 0 and near.residual_after == near.residual_before
    np.testing.assert_array_equal(near.b, b)
    assert np.isnan(near.positions).all()  # no lamp was placed

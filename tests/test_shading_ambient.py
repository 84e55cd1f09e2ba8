"""The ambient model's joint steps: on values made exactly by the tied model (I = albedo x ambient_k +
max(0, b . l_k)) and fitted from a noisy prior as the stage fits them, the alternation alone stops short along the
direction where the ambient trades against the lights' common component; the joint steps that follow it find the
ambient part exactly."""
import numpy as np
import pytest

from geoprior.render.blob import render_blob
from geoprior.shading.ambient import ambient_fit, refit_ambient
from geoprior.shading.factor import IntensityMatrix, factorise, unit


def _exact_values(seed: int, lights: int):
    """(values [P, K], b [P, 3], ambient [K]) of the blob's normals, a random albedo, its K lights (all facing the
    camera) and an ambient of 0.6 in every image."""
    scene = render_blob(size=64, num_lights=lights, seed=seed)
    normals = scene.normals[scene.mask].astype(np.float64)
    albedo = np.random.default_rng(seed).uniform(0.4, 1.0, len(normals))
    ambient = np.full(len(scene.light_dirs), 0.6)
    b = albedo[:, None] * normals
    return albedo[:, None] * ambient[None] + np.clip(b @ scene.light_dirs.T, 0, None), b, ambient


# at K = 96 the joint steps run on 1,736 of the 1,960 pixels (ambient.JOINT_BUDGET) and every b follows
@pytest.mark.parametrize(("seed", "lights"), [(0, 16), (1, 16), (0, 96)])
def test_joint_steps_find_the_ambient_part_the_alternation_stops_short_of(seed, lights):
    values, b, ambient = _exact_values(seed, lights)
    prior = unit(unit(b) + 0.1 * np.random.default_rng(seed).standard_normal(b.shape))  # about 6 deg of noise
    matrix = IntensityMatrix(values, values > 0, np.ones(values.shape[1], bool), 0.0, None)
    rank3 = factorise(matrix, prior)
    truth = np.linalg.norm(b, axis=1)[:, None] * ambient[None]  # the ambient part: what the fit can know
    errors = []
    for rounds in (0, 3):
        fit = ambient_fit(matrix, prior, rank3.b @ rank3.lights, joint_rounds=rounds)
        errors.append(float(np.median(np.abs(fit.image[:, None] * fit.ambient[None] - truth) / truth)))
    alternated, joint = errors
    # measured: alternated 0.025 / 0.031 / 0.0095, joint 4e-6 / 5e-9 / 5e-9
    assert joint < 1e-4 and alternated > 0.005 and joint < alternated / 100, errors


def test_the_refit_in_the_resolved_frame_repairs_a_misshapen_ambient_image():
    """The ambient refit keeps the resolved normals' directions and refits everything else: given pseudo-normals
    whose lengths carry an n_z-dependent factor (what a boost of the ambient's Lorentz ambiguity leaves in the tied
    fit's albedo), it finds the ambient image albedo x ambient exactly, though the given lengths' shape is off."""
    values, b, ambient = _exact_values(0, 16)
    scene = render_blob(size=64, num_lights=16, seed=0)
    lights = scene.light_dirs.T.astype(np.float64)
    normals = unit(b)
    misshapen = b * (1.6 - normals[:, 2:3])
    matrix = IntensityMatrix(values, values > 0, np.ones(values.shape[1], bool), 0.0, None)
    rank3 = factorise(matrix, normals)
    truth = np.linalg.norm(b, axis=1)[:, None] * ambient[None]
    fit = refit_ambient(matrix, misshapen, lights, np.ones(len(b), bool), rank3.b @ rank3.lights)
    given = np.linalg.norm(misshapen, axis=1)[:, None] * ambient[None]
    given = given * np.median(truth / given)  # the lengths' shape, not their common scale
    error = float(np.median(np.abs(fit.image[:, None] * fit.ambient[None] - truth) / truth))
    assert float(np.median(np.abs(given - truth) / truth)) > 0.05
    assert error < 1e-6, error  # 6e-9 measured (an alternation of the two halves stopped at 0.63)
    assert np.ptp(fit.ambient) == 0.0  # one level shared by every image


def test_the_refit_keeps_the_first_ambient_where_it_refits_nothing_and_never_fails_on_nothing():
    """Pixels outside the refitted rows keep the ambient part given for them (the first fit's: without it, the
    second pass would see their whole ambient); no rows, no images or no rounds give an answer, not an error."""
    values, b, ambient = _exact_values(0, 16)
    lights = render_blob(size=64, num_lights=16, seed=0).light_dirs.T.astype(np.float64)
    matrix = IntensityMatrix(values, values > 0, np.ones(values.shape[1], bool), 0.0, None)
    rows = np.arange(len(b)) % 2 == 0
    elsewhere = np.linspace(0.1, 0.5, len(b))
    fit = refit_ambient(matrix, b, lights, rows, values, elsewhere=elsewhere)
    part = fit.image * fit.ambient[0]
    assert np.allclose(part[~rows], elsewhere[~rows])
    truth = np.linalg.norm(b, axis=1) * ambient[0]
    assert np.allclose(part[rows], truth[rows], rtol=1e-6)  # the refitted rows: their own ambient
    for empty in (refit_ambient(matrix, b, lights, np.zeros(len(b), bool), values),
                  refit_ambient(IntensityMatrix(values, values > 0, np.zeros(values.shape[1], bool), 0.0, None), b,
                                lights, rows, values)):
        assert np.all(empty.ambient == 0.0) and np.all(empty.share == 0.0)
    assert np.isfinite(refit_ambient(matrix, b, lights, rows, values, rounds=0).share).all()

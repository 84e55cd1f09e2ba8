"""The ambient model's joint steps: on values made exactly by the tied model (I = albedo x ambient_k +
max(0, b . l_k)) and fitted from a noisy prior as the stage fits them, the alternation alone stops short along the
direction where the ambient trades against the lights' common component; the joint steps that follow it find the
ambient part exactly."""
import numpy as np
import pytest

from geoprior.render.blob import render_blob
from geoprior.shading.ambient import ambient_fit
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

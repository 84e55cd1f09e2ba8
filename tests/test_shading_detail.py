"""The shading's detail on the network's frame: kept by auto when the fit is sound but its frame is not."""
import numpy as np
import pytest

import geoprior.shading.stage as stage
from geoprior.render.blob import render_blob
from geoprior.shading import uncalibrated_ps
from geoprior.shading.decide import Decision
from geoprior.shading.detail import DETAIL_BOUNDS, detail_allowed, detail_on_prior
from geoprior.shading.factor import unit
from geoprior.shading.gbr import gbr_matrix


def _angle(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(np.sum(a * b, -1), -1, 1)))[mask].mean())


def test_detail_takes_the_frame_from_the_prior_and_the_bumps_from_the_shading():
    """A bumpy dome: the prior is the smooth dome (no bumps), the shading's normals have the bumps in a wrong GBR
    frame (the ambiguity integrability leaves); together they are nearer the truth than either."""
    size = 128
    y, x = np.mgrid[1:-1:size * 1j, -1:1:size * 1j]
    mask = x**2 + y**2 < 0.8

    def normals(depth: np.ndarray) -> np.ndarray:
        gy, gx = np.gradient(depth, y[:, 0], x[0])
        return unit(np.stack([-gx, -gy, np.ones_like(depth)], -1)) * mask[..., None]

    dome = np.sqrt(np.clip(1 - x**2 - y**2, 0, None))
    truth = normals(dome + 0.02 * np.sin(40 * x) * np.cos(40 * y))
    prior = normals(dome)
    shading = unit(truth @ np.linalg.inv(gbr_matrix(0.3, -0.2, 1.6)).T) * mask[..., None]  # normals map by G^-T
    out, sigma = detail_on_prior(prior, shading, mask)
    assert sigma == pytest.approx(0.05 * np.sqrt(mask.sum()))
    assert np.allclose(np.linalg.norm(out[mask], axis=1), 1) and not out[~mask].any()
    # measured: prior 19.2 deg, shading 11.9 deg, detail on the prior 4.0 deg
    assert _angle(out, truth, mask) < 0.5 * min(_angle(prior, truth, mask), _angle(shading, truth, mask))
    # a fifth of the pixels unfitted (the stage gives them the prior): they keep the prior, untouched by the
    # refused frame, and the fitted ones still gain the detail
    fitted = mask & (np.random.default_rng(0).random(mask.shape) > 0.2)
    stage = np.where(fitted[..., None], shading, prior)
    part, _ = detail_on_prior(prior, stage, mask, fitted)
    assert np.allclose(part[mask & ~fitted], prior[mask & ~fitted], atol=1e-6)
    assert _angle(part, truth, fitted) < _angle(out, truth, fitted) + 0.5  # 4.0 deg with all fitted


@pytest.mark.parametrize("change, allowed", [({}, True), ({"lambertian_residual": 0.31}, False),
                                             ({"lambertian_residual": None}, False),
                                             ({"lights_below_fraction": 0.25}, False),
                                             ({"light_spread_deg": 7.0}, False)])
def test_detail_needs_a_sound_fit(change, allowed):
    stats = {"lambertian_residual": 0.25, "lights_below_fraction": 0.0, "light_spread_deg": 30.0, **change}
    assert detail_allowed(stats) is allowed
    assert DETAIL_BOUNDS["lambertian_residual"] == 0.3


def test_auto_keeps_the_detail_of_a_refused_sound_fit_and_nothing_else(monkeypatch):
    """The decision refuses (its frame unsure): auto returns the prior's low frequencies with the fit's detail,
    says so, and writes no albedo or lights; where the fit is not sound, the prior itself."""
    scene = render_blob(size=64, num_lights=16, seed=0)
    prior = np.where(scene.mask[..., None], unit(scene.normals * np.array([1, 1, 1.4])), 0).astype(np.float32)
    applied = uncalibrated_ps(scene.images, scene.mask, prior)
    assert applied.applied and "detail" not in applied.statistics
    monkeypatch.setattr(stage, "decide", lambda stats: Decision(False, "kept the network: integrability gap 1.00"))
    detail = uncalibrated_ps(scene.images, scene.mask, prior)
    assert not detail.applied and detail.albedo is None and np.isnan(detail.lights).all()
    assert detail.statistics["detail"]["applied"] and "with the shading's detail" in detail.reason
    assert _angle(detail.normals, scene.normals, scene.mask) < _angle(prior, scene.normals, scene.mask)
    monkeypatch.setattr(stage, "detail_allowed", lambda stats: False)
    kept = uncalibrated_ps(scene.images, scene.mask, prior)
    assert "detail" not in kept.statistics and np.allclose(kept.normals[scene.mask], prior[scene.mask], atol=1e-6)
    assert (applied.outcome, detail.outcome, kept.outcome) == ("applied", "detail", "network")
    on = uncalibrated_ps(scene.images, scene.mask, prior, mode="on")
    assert on.applied and "detail" not in on.statistics


def test_mode_detail_takes_the_detail_whatever_the_decision_says(monkeypatch):
    """mode "detail" (``--shading detail``): the prior's frame with the fit's detail wherever something is fitted,
    even where auto would apply the stage and where auto would keep the network (the fit refused as unsound)."""
    scene = render_blob(size=64, num_lights=16, seed=0)
    prior = np.where(scene.mask[..., None], unit(scene.normals * np.array([1, 1, 1.4])), 0).astype(np.float32)
    asked = uncalibrated_ps(scene.images, scene.mask, prior, mode="detail")  # auto applies here
    assert asked.outcome == "detail" and asked.statistics["detail"]["asked"]
    assert asked.albedo is None and np.isnan(asked.lights).all() and "shading 'detail'" in asked.reason
    assert "(auto: applied" in asked.reason  # what auto would have done, quoted
    assert _angle(asked.normals, scene.normals, scene.mask) < _angle(prior, scene.normals, scene.mask)
    monkeypatch.setattr(stage, "decide", lambda stats: Decision(False, "kept the network: integrability gap 1.00"))
    monkeypatch.setattr(stage, "detail_allowed", lambda stats: False)
    assert uncalibrated_ps(scene.images, scene.mask, prior).outcome == "network"
    unsound = uncalibrated_ps(scene.images, scene.mask, prior, mode="detail")
    assert unsound.outcome == "detail" and np.allclose(unsound.normals, asked.normals)
    assert "(auto: kept the network: integrability gap 1.00)" in unsound.reason
    with pytest.raises(ValueError, match="'detail'"):
        uncalibrated_ps(scene.images, scene.mask, prior, mode="details")

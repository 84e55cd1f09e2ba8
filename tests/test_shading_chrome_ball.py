"""Chrome-ball calibration (geoprior.shading.chrome_ball) on mirror spheres rendered here analytically.

A sphere seen orthographically reflects the view direction v = (0, 0, 1) about its normal; each pixel's value is a
Gaussian lobe in the angle between that reflection and the light, plus a dim environment, averaged over 4 x 4
sub-pixel samples. The lights are drawn at random over the upper hemisphere.
"""

from __future__ import annotations

import numpy as np
import pytest

from geoprior.shading.chrome_ball import chrome_ball_lights, highlight_light, sphere_from_mask


def _render(light: np.ndarray, *, size: int = 256, centre: tuple[float, float] = (128.3, 121.7),
            radius: float = 96.0, lobe_deg: float = 2.0, ambient: float = 0.02, gain: float = 1.0,
            bits: int = 16, noise: float = 0.0,
            rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(image [H, W] uint, mask [H, W] bool) of a mirror sphere lit by the distant ``light`` (unit, our frame)."""
    offsets = (np.arange(4) + 0.5) / 4 - 0.5
    rows, cols = np.indices((size, size), dtype=np.float64)
    total = np.zeros((size, size))
    for dy in offsets:
        for dx in offsets:
            nx, ny = (cols + dx - centre[0]) / radius, -(rows + dy - centre[1]) / radius
            inside = nx**2 + ny**2 < 1
            nz = np.sqrt(np.clip(1 - nx**2 - ny**2, 0, None))
            reflected = np.stack([2 * nz * nx, 2 * nz * ny, 2 * nz * nz - 1], axis=-1)
            angle = np.arccos(np.clip(reflected @ light, -1, 1))
            total += np.where(inside, gain * np.exp(-0.5 * (angle / np.radians(lobe_deg)) ** 2) + ambient, 0.0)
    image = total / offsets.size**2
    if noise:
        image = image + (rng or np.random.default_rng(0)).normal(0, noise, image.shape)
    top = 2**bits - 1
    pixels = np.rint(np.clip(image, 0, 1) * top).astype(np.uint16 if bits == 16 else np.uint8)
    return pixels, np.hypot(cols - centre[0], rows - centre[1]) < radius


def _random_lights(count: int, rng: np.random.Generator, low_deg: float = 15.0) -> np.ndarray:
    elevation = np.radians(rng.uniform(low_deg, 85.0, count))
    azimuth = rng.uniform(0, 2 * np.pi, count)
    return np.stack([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)], 1)


def _errors_deg(found: np.ndarray, truth: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(np.sum(found * truth, axis=1), -1, 1)))


def test_sphere_from_its_mask() -> None:
    _, mask = _render(np.array([0.0, 0.0, 1.0]))
    sphere = sphere_from_mask(mask)
    assert abs(sphere.x - 128.3) < 0.05 and abs(sphere.y - 121.7) < 0.05 and abs(sphere.radius - 96.0) < 0.1


@pytest.mark.parametrize("lobe_deg", [1.0, 4.0])
def test_lights_within_one_degree_at_256(lobe_deg: float) -> None:
    """The issue's bound: within 1 degree at 256 x 256, for a sharp (1-2 px) and a broader highlight; 16-bit
    images, the light anywhere from 15 to 85 degrees above the horizon."""
    rng = np.random.default_rng(1)
    truth = _random_lights(10, rng)
    rendered = [_render(light, lobe_deg=lobe_deg) for light in truth]
    images, mask = np.stack([image for image, _ in rendered]), rendered[0][1]
    directions, highlights = chrome_ball_lights(images, mask)
    errors = _errors_deg(directions, truth)
    assert errors.max() < 1.0, errors
    assert all(h.rim_distance < 0.95 for h in highlights)


def test_five_pixel_highlight_within_two_degrees_small_noisy_sphere() -> None:
    """The issue's second bound: within 2 degrees when the highlight spans about 5 px, here on a small sphere
    (radius 30 px in a 96 px, 8-bit image with noise), where 5 px is a large share of it."""
    rng = np.random.default_rng(2)
    truth = _random_lights(8, rng, low_deg=25.0)
    spans, directions = [], []
    for light in truth:
        image, mask = _render(light, size=96, centre=(47.6, 49.2), radius=30.0, lobe_deg=7.0, bits=8,
                              noise=0.01, rng=rng)
        half = image > 0.5 * image.max()
        spans.append(2 * np.sqrt(half.sum() / np.pi))  # the diameter of a disc of the highlight's area
        directions.append(highlight_light(image, sphere_from_mask(mask)).direction)
    assert 4.0 <= np.mean(spans) <= 6.0, spans
    errors = _errors_deg(np.stack(directions), truth)
    assert errors.max() < 2.0, errors


def test_missing_rim_and_clipped_highlights_are_errors() -> None:
    light = np.array([0.3, 0.2, 0.93]) / np.linalg.norm([0.3, 0.2, 0.93])
    _, mask = _render(light)
    sphere = sphere_from_mask(mask)
    dull, _ = _render(light, gain=0.0, ambient=0.3)  # an evenly lit sphere: no highlight
    with pytest.raises(ValueError, match="L07.png: no highlight inside the sphere"):
        highlight_light(dull, sphere, name="L07.png")
    behind = np.array([0.0, np.cos(np.radians(-60)), np.sin(np.radians(-60))])  # 60 degrees behind the sphere
    rim, _ = _render(behind, lobe_deg=1.0)
    with pytest.raises(ValueError, match="at the sphere's rim"):
        highlight_light(rim, sphere)
    clipped, _ = _render(light, ambient=1.2)  # the exposure clips the whole sphere
    with pytest.raises(ValueError, match="the sphere is clipped"):
        highlight_light(clipped, sphere)
    with pytest.raises(ValueError, match="sphere mask is empty"):
        sphere_from_mask(np.zeros((32, 32), bool))
    edge = np.zeros((64, 64), bool)
    edge[np.hypot(*np.indices((64, 64)) - 5.0) < 20] = True
    with pytest.raises(ValueError, match="touches the image border"):
        sphere_from_mask(edge)


def test_a_saturated_highlight_is_still_measured() -> None:
    """Real chrome balls clip at their highlight: a small saturated blob is a highlight, its centre the light."""
    light = np.array([-0.4, 0.3, 0.866]) / np.linalg.norm([-0.4, 0.3, 0.866])
    image, mask = _render(light, gain=3.0, lobe_deg=2.0, bits=8)
    assert (image == 255).sum() > 5
    found = highlight_light(image, sphere_from_mask(mask)).direction
    assert _errors_deg(found[None], light[None])[0] < 1.0

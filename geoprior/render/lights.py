"""Lights: directional, point and environment (procedural or user HDRI), sampled per image, in the camera frame.

All directions and positions are stored in the camera frame (DiLiGenT axes: x right, y up, z toward the camera).
``direction`` always points from the scene toward the light, as in DiLiGenT's ``light_directions.txt``.
Intensities are relative: ``intensity`` is the irradiance a surface facing the light receives at the scene centre
(for point lights, radiant intensity = intensity * distance²; for environments, the irradiance of a uniform map with
the same mean radiance, π * mean * scale), so the three kinds have comparable brightness.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, Literal

import numpy as np

from geoprior.render.camera import Camera

from .files import list_files

__all__ = [
    "HDRI_EXTENSIONS",
    "LIGHTING_MODES",
    "Light",
    "environment_image",
    "light_dict",
    "list_hdri_files",
    "sample_cone",
    "sample_lighting",
]

HDRI_EXTENSIONS = (".exr", ".hdr")
LIGHTING_MODES = ("directional", "point", "environment", "mixed")
#: How often each lighting mode is drawn per image; a subset of modes keeps these weights, renormalised.
MODE_WEIGHTS = {"directional": 0.4, "point": 0.2, "environment": 0.15, "mixed": 0.25}


@dataclass(frozen=True)
class Light:
    """One light. kind: directional | point | environment.

    direction: unit vector toward the light (camera frame); for point lights, from the scene centre to the light.
    position: point-light position (camera frame, camera at the origin) or None. intensity: irradiance at the scene
    centre (see module doc). colour: linear RGB with max 1. For environments: ``source`` is "procedural" (made from
    ``env_seed``) or an HDRI path, and ``rotation`` [3, 3] maps the map's frame to the camera frame.
    """

    kind: Literal["directional", "point", "environment"]
    intensity: float
    colour: tuple[float, float, float] = (1.0, 1.0, 1.0)
    direction: tuple[float, float, float] | None = None
    position: tuple[float, float, float] | None = None
    source: str | None = None
    env_seed: int | None = None
    rotation: tuple[tuple[float, float, float], ...] | None = None

    def to_json(self) -> dict[str, Any]:
        """JSON-ready dict; ``kind`` is written as ``"type"`` and tuples become lists."""
        out = {("type" if k == "kind" else k): v for k, v in asdict(self).items()}
        return {k: (np.asarray(v).tolist() if isinstance(v, tuple) else v) for k, v in out.items()}


def sample_cone(rng: np.random.Generator, max_angle_deg: float, axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
                ) -> np.ndarray:
    """Unit vector [3] uniform on the spherical cap of half-angle ``max_angle_deg`` around ``axis``."""
    cos_max = math.cos(math.radians(max_angle_deg))
    z = rng.uniform(cos_max, 1.0)
    phi = rng.uniform(0, 2 * math.pi)
    s = math.sqrt(max(0.0, 1 - z * z))
    local = np.array([s * math.cos(phi), s * math.sin(phi), z])
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(axis, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    return local[0] * e1 + local[1] * e2 + local[2] * axis


def _light_colour(rng: np.random.Generator, tint: float = 0.15) -> tuple[float, float, float]:
    """Near-white colour (max channel 1) with a random tint of relative strength ``tint``."""
    c = np.clip(1 + tint * rng.normal(size=3), 0.3, None)
    return tuple(float(x) for x in c / c.max())


def _random_rotation_y_tilt(rng: np.random.Generator, max_tilt_deg: float = 30.0) -> np.ndarray:
    """Rotation about +y by a uniform angle, then a tilt about +x of at most ``max_tilt_deg``."""
    a = rng.uniform(0, 2 * math.pi)
    b = math.radians(rng.uniform(-max_tilt_deg, max_tilt_deg))
    ry = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    rx = np.array([[1, 0, 0], [0, math.cos(b), -math.sin(b)], [0, math.sin(b), math.cos(b)]])
    return rx @ ry


def list_hdri_files(folder: str | Path) -> list[Path]:
    """EXR/HDR files under ``folder`` (recursive), sorted."""
    return list_files(folder, HDRI_EXTENSIONS, "HDRI")


def environment_image(seed: int, height: int = 64) -> np.ndarray:
    """Procedural lat-long HDRI [height, 2 * height, 3] float32 with mean 1: a sky/ground gradient plus 1-4 bright
    Gaussian lamps (each carrying 30-80 % of the energy)."""
    rng = np.random.default_rng(seed)
    H, W = height, 2 * height
    theta = (np.arange(H) + 0.5) / H * np.pi  # polar angle from +y
    phi = (np.arange(W) + 0.5) / W * 2 * np.pi
    t, p = np.meshgrid(theta, phi, indexing="ij")
    dirs = np.stack([np.sin(t) * np.sin(p), np.cos(t), -np.sin(t) * np.cos(p)], -1)
    zenith, horizon, ground = (np.asarray(_light_colour(rng, 0.4)) * rng.uniform(0.2, 1.0) for _ in range(3))
    up = dirs[..., 1:2]
    sky = np.where(up > 0, horizon + (zenith - horizon) * up,
                   horizon + (ground * 0.5 - horizon) * np.sqrt(np.clip(-up, 0, None)))
    solid_angle = (np.sin(t) * (np.pi / H) * (2 * np.pi / W))[..., None]
    image = sky / np.sum(sky * solid_angle) * 4 * np.pi  # mean (over the sphere) 1
    for _ in range(int(rng.integers(1, 5))):
        centre = sample_cone(rng, 180.0)
        width = math.radians(rng.uniform(2, 15))
        lobe = np.exp((dirs @ centre - 1) / width**2)[..., None] * np.asarray(_light_colour(rng, 0.3))
        energy = rng.uniform(0.3, 0.8) * 4 * np.pi
        image = image + lobe / max(float(np.sum(lobe * solid_angle)), 1e-12) * energy
    image /= np.sum(image.mean(-1, keepdims=True) * solid_angle) / (4 * np.pi)
    return np.float32(image)


@lru_cache(maxsize=8)
def _hdri_mean(path: str) -> float:
    """Solid-angle-weighted mean radiance (channel mean) of a lat-long HDRI file."""
    import mitsuba as mi  # lazy

    image = np.array(mi.Bitmap(path).convert(mi.Bitmap.PixelFormat.RGB, mi.Struct.Type.Float32, False))
    H = image.shape[0]
    weight = np.sin((np.arange(H) + 0.5) / H * np.pi)[:, None]
    return float(np.sum(image.mean(-1) * weight) / (np.sum(weight) * image.shape[1]))


def check_lighting_modes(modes: tuple[str, ...]) -> None:
    """Raise ValueError unless ``modes`` is a non-empty set of :data:`LIGHTING_MODES` without repeats."""
    unknown = [m for m in modes if m not in LIGHTING_MODES]
    if not modes or unknown or len(set(modes)) != len(modes):
        raise ValueError(f"lighting modes must be distinct names out of {', '.join(LIGHTING_MODES)}; got "
                         f"{', '.join(modes) or 'none'}")


def sample_lighting(
    rng: np.random.Generator,
    num_images: int,
    *,
    scene_distance: float,
    scene_radius: float,
    hdris: list[Path] | None = None,
    modes: tuple[str, ...] = LIGHTING_MODES,
    mode_probs: tuple[float, ...] | None = None,
    max_angle_deg: float = 75.0,
    intensity_range: tuple[float, float] = (0.6, 1.4),
    log_intensity: bool = False,
) -> list[list[Light]]:
    """Lights for each of ``num_images`` images (camera frame, scene centre at (0, 0, -scene_distance)).

    Each image draws a mode: one directional light, one point light (1.5-4 scene radii from the centre), the scene's
    environment under a random rotation, or a mix (1-3 directional/point lights, plus the environment half the
    time). The scene's environment is one procedural map (seeded) or, when ``hdris`` is given, one of those files.
    Directions lie within ``max_angle_deg`` of the viewing axis. ``modes``: the modes drawn from, with
    ``mode_probs`` (None: their :data:`MODE_WEIGHTS`). Directional and point intensities are uniform over
    ``intensity_range``, or log-uniform with ``log_intensity`` (as a capture's LEDs vary: DiLiGenT's span 0.4-2.3).
    """
    check_lighting_modes(modes)
    if mode_probs is None:
        mode_probs = tuple(MODE_WEIGHTS[m] for m in modes)
    if len(modes) != len(mode_probs):
        raise ValueError(f"{len(modes)} modes but {len(mode_probs)} probabilities")
    probs = np.asarray(mode_probs, dtype=np.float64)
    source = str(hdris[int(rng.integers(len(hdris)))]) if hdris else "procedural"
    env_seed = int(rng.integers(2**31))
    centre = np.array([0.0, 0.0, -scene_distance])
    lo, hi = intensity_range
    if not 0 < lo <= hi:
        raise ValueError(f"intensity range needs 0 < lo <= hi, got {intensity_range}")

    def intensity() -> float:
        return float(np.exp(rng.uniform(np.log(lo), np.log(hi)))) if log_intensity else float(rng.uniform(lo, hi))

    def directional() -> Light:
        return Light("directional", intensity(), _light_colour(rng),
                     direction=tuple(float(v) for v in sample_cone(rng, max_angle_deg)))

    def point() -> Light:
        direction = sample_cone(rng, max_angle_deg)
        position = centre + rng.uniform(1.5, 4.0) * scene_radius * direction
        return Light("point", intensity(), _light_colour(rng),
                     direction=tuple(float(v) for v in direction), position=tuple(float(v) for v in position))

    def environment(strength: float) -> Light:
        rotation = _random_rotation_y_tilt(rng)
        return Light("environment", strength * float(rng.uniform(0.6, 1.4)), (1.0, 1.0, 1.0), source=source,
                     env_seed=env_seed if source == "procedural" else None,
                     rotation=tuple(tuple(float(v) for v in row) for row in rotation))

    images: list[list[Light]] = []
    for _ in range(num_images):
        mode = modes[int(rng.choice(len(modes), p=probs / probs.sum()))]
        if mode == "directional":
            lights = [directional()]
        elif mode == "point":
            lights = [point()]
        elif mode == "environment":
            lights = [environment(1.0)]
        elif mode == "mixed":
            lights = [directional() if rng.uniform() < 0.5 else point() for _ in range(int(rng.integers(1, 4)))]
            if rng.uniform() < 0.5:
                lights.append(environment(0.5))
        else:
            raise ValueError(f"unknown lighting mode {mode!r}; expected one of {LIGHTING_MODES}")
        images.append(lights)
    return images


def _to_world(camera: Camera, vector: tuple[float, float, float]) -> list[float]:
    return [float(v) for v in np.asarray(vector) @ camera.rotation]


def light_dict(light: Light, camera: Camera) -> dict[str, Any]:
    """Mitsuba emitter dict for ``light`` (camera-frame quantities converted to world space)."""
    import mitsuba as mi  # lazy

    rgb = [light.intensity * c for c in light.colour]
    if light.kind == "directional":
        travel = [-v for v in _to_world(camera, light.direction)]
        return {"type": "directional", "direction": travel, "irradiance": {"type": "rgb", "value": rgb}}
    if light.kind == "point":
        position = camera.origin + np.asarray(light.position) @ camera.rotation
        centre_cam = np.array([0.0, 0.0, -camera.distance])
        r2 = float(np.sum((np.asarray(light.position) - centre_cam) ** 2))
        return {"type": "point", "position": [float(v) for v in position],
                "intensity": {"type": "rgb", "value": [v * r2 for v in rgb]}}
    if light.kind == "environment":
        rotation = camera.rotation.T @ np.asarray(light.rotation)  # map frame -> camera -> world
        matrix = np.eye(4)
        matrix[:3, :3] = rotation
        out: dict[str, Any] = {"type": "envmap", "to_world": mi.ScalarTransform4f(matrix.tolist())}
        if light.source == "procedural":
            out["bitmap"] = mi.Bitmap(environment_image(int(light.env_seed)))
            mean = 1.0
        else:
            out["filename"] = str(light.source)
            mean = _hdri_mean(str(light.source))
        out["scale"] = float(light.intensity / (math.pi * max(mean, 1e-12)))
        return out
    raise ValueError(f"unknown light kind {light.kind!r}")

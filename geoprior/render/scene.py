"""Scene description and sampling: what a rendered training scene holds, drawn from a seeded generator.

``sample_scene(rng, config)`` draws a :class:`SceneSpec` (objects, materials, camera, per-image lights) from a
``np.random.Generator``; :func:`scene_rng` gives the generator of scene ``index`` under a global seed, so a scene's
content depends only on (seed, index). Rendering it is :mod:`geoprior.render.renderer`'s;
picking a Mitsuba variant, :mod:`geoprior.render.variants`'s. Nothing here imports Mitsuba.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from geoprior._moved import moved_names
from geoprior.render.camera import Camera, frame_camera, sample_focal
from geoprior.render.lights import LIGHTING_MODES, Light, check_lighting_modes, sample_lighting
from geoprior.render.materials import Material, sample_material
from geoprior.render.sensor import sample_sensor
from geoprior.render.shapes import PROCEDURAL_SHAPES, TriMesh, load_mesh, make_shape

__all__ = [
    "RenderConfig",
    "SceneObject",
    "SceneSpec",
    "random_rotation",
    "sample_scene",
    "scene_rng",
    "tessellation_for",
]

_logger = logging.getLogger(__name__)

MAX_OBJECTS = 3


@dataclass(frozen=True)
class CaptureProfile:
    """How capture scenes (``RenderConfig.capture``) are drawn, after DiLiGenT's set-up: one directional light per
    image within ``max_angle_deg`` of the view axis (DiLiGenT's: 4-43 degrees), intensities log-uniform over
    ``intensity_range`` (DiLiGenT's: 0.36-2.3 relative, spread 0.48), and a dark exposure: the scene's 99.9th
    percentile maps to a level log-uniform over ``exposure_range`` (DiLiGenT's 8-bit crops: 0.15-1.0)."""

    max_angle_deg: float = 50.0
    intensity_range: tuple[float, float] = (0.35, 2.4)
    exposure_range: tuple[float, float] = (0.15, 0.9)


CAPTURE = CaptureProfile()


@dataclass(frozen=True)
class RenderConfig:
    """What to generate. size: image side in pixels; focal_range in mm (36 mm sensor) unless ``orthographic``;
    meshes/hdris: user files (None: procedural only); mesh_prob: chance an object is a user mesh when meshes are
    given; max_objects: at most this many objects per scene; lighting: the per-image lighting modes drawn from
    (:data:`~geoprior.render.lights.LIGHTING_MODES`, e.g. ``("directional", "point")`` for a dark-room capture);
    max_depth: path length (2 = direct light only); sensor: draw a :class:`~geoprior.render.sensor.SensorModel`
    per scene (noise, 8/16-bit quantisation, soft mask edges) that the writer applies; capture: scenes like a
    dark-room capture (:data:`CAPTURE`: one object, one distant light per image; ``lighting`` and ``max_objects``
    must be left at their defaults)."""

    size: int = 128
    num_images: int = 10
    spp: int = 64
    focal_range: tuple[float, float] = (20.0, 70.0)
    orthographic: bool = False
    meshes: tuple[Path, ...] = ()
    hdris: tuple[Path, ...] = ()
    mesh_prob: float = 0.7
    max_objects: int = MAX_OBJECTS
    shapes: tuple[str, ...] = tuple(PROCEDURAL_SHAPES)
    max_depth: int = 5
    texture_prob: float = 0.5
    sensor: bool = False
    lighting: tuple[str, ...] = LIGHTING_MODES
    capture: bool = False

    def __post_init__(self) -> None:
        check_lighting_modes(self.lighting)
        if self.capture and (self.lighting != LIGHTING_MODES or self.max_objects != MAX_OBJECTS):
            raise ValueError("capture scenes fix their own lighting (one directional light per image) and objects (one)"
                             "; leave lighting and max_objects at their defaults")
        if self.size < 8:
            raise ValueError(f"size must be >= 8 pixels, got {self.size}")
        if self.num_images < 1 or self.spp < 1 or self.max_objects < 1:
            raise ValueError(f"num_images, spp and max_objects must be >= 1, got "
                             f"{self.num_images}, {self.spp}, {self.max_objects}")
        unknown = set(self.shapes) - set(PROCEDURAL_SHAPES) - {"sphere"}
        if unknown:
            raise ValueError(f"unknown shapes {sorted(unknown)}; expected some of {sorted(PROCEDURAL_SHAPES)}")


@dataclass(frozen=True)
class SceneObject:
    """One object: ``shape`` (a procedural name, regenerated from ``shape_seed``, or "file" with ``file``),
    placed by p -> scale * R p + translation (world units; the mesh is normalised into the unit sphere first)."""

    shape: str
    shape_seed: int
    rotation: tuple[tuple[float, float, float], ...]
    scale: float
    translation: tuple[float, float, float]
    material: Material
    file: str | None = None

    def mesh(self, resolution: int = 96) -> TriMesh:
        """The placed mesh (world coordinates); ``resolution``: latitude rows of procedural shapes."""
        if self.shape == "file":
            base = load_mesh(self.file)
        else:
            base = make_shape(self.shape, np.random.default_rng(self.shape_seed), resolution=resolution)
        return base.transformed(np.asarray(self.rotation), self.scale, np.asarray(self.translation))

    def to_json(self) -> dict[str, Any]:
        return {"shape": self.shape, "file": self.file, "shape_seed": self.shape_seed,
                "rotation": [list(r) for r in self.rotation], "scale": self.scale,
                "translation": list(self.translation), "material": self.material.to_json()}


@dataclass(frozen=True)
class SceneSpec:
    """Everything needed to render one scene; ``lights[k]`` are the lights of image k."""

    camera: Camera
    objects: tuple[SceneObject, ...]
    lights: tuple[tuple[Light, ...], ...]
    spp: int = 64
    max_depth: int = 5
    render_seeds: tuple[int, ...] = ()
    tessellation: int = 96
    meta: dict[str, Any] = field(default_factory=dict)

    @property
    def num_images(self) -> int:
        return len(self.lights)

    def to_json(self) -> dict[str, Any]:
        seeds = self.render_seeds or tuple(range(self.num_images))
        lights = [[light.to_json() for light in image_lights] for image_lights in self.lights]
        return {
            **self.meta,
            "camera": self.camera.to_json(),
            "objects": [o.to_json() for o in self.objects],
            "lights": lights,  # lights[k]: the lights of image L{k:02d}.png (camera frame, DiLiGenT axes)
            "images": [{"file": f"L{k:02d}.png", "render_seed": int(seeds[k]), "lights": lights[k]}
                       for k in range(self.num_images)],
            "render": {"spp": self.spp, "max_depth": self.max_depth, "integrator": "path",
                       "tessellation": self.tessellation},
        }


def scene_rng(seed: int, index: int) -> np.random.Generator:
    """Generator for scene ``index`` under global ``seed`` (independent of every other index)."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index)]))


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniformly random rotation matrix [3, 3] (from a normalised Gaussian quaternion)."""
    w, x, y, z = (q := rng.normal(size=4)) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def _place_objects(rng: np.random.Generator, num: int) -> list[tuple[float, np.ndarray]]:
    """(scale, centre) of up to ``num`` bounding spheres, rejection-sampled to overlap by at most 20 %."""
    if num == 1:
        return [(1.0, np.zeros(3))]
    placed: list[tuple[float, np.ndarray]] = []
    for _ in range(num):
        scale = float(rng.uniform(0.5, 1.0))
        for _attempt in range(50):
            centre = rng.uniform([-1.5, -1.5, -0.5], [1.5, 1.5, 0.5]) if placed else np.zeros(3)
            if all(np.linalg.norm(centre - c) >= 0.8 * (scale + s) for s, c in placed):
                placed.append((scale, centre))
                break
    return placed


def _bounding_sphere(placed: list[tuple[float, np.ndarray]]) -> tuple[np.ndarray, float]:
    lo = np.min([c - s for s, c in placed], axis=0)
    hi = np.max([c + s for s, c in placed], axis=0)
    centre = (lo + hi) / 2
    return centre, float(max(np.linalg.norm(c - centre) + s for s, c in placed))


def sample_scene(rng: np.random.Generator, config: RenderConfig) -> SceneSpec:
    """Draw a random scene: 1 object (half the scenes) or 2..max_objects, each a procedural shape or a user mesh,
    randomly rotated, with its own principled material; a camera that frames them; per-image lights."""
    single = config.max_objects == 1 or config.capture
    num = 1 if single or rng.uniform() < 0.5 else int(rng.integers(2, config.max_objects + 1))
    objects = []
    for scale, centre in _place_objects(rng, num):
        use_file = bool(config.meshes) and rng.uniform() < config.mesh_prob
        shape = "file" if use_file else str(config.shapes[int(rng.integers(len(config.shapes)))])
        file = str(config.meshes[int(rng.integers(len(config.meshes)))]) if use_file else None
        rotation = random_rotation(rng)
        objects.append(SceneObject(
            shape=shape, shape_seed=int(rng.integers(2**31)), file=file,
            rotation=tuple(tuple(float(v) for v in row) for row in rotation), scale=scale,
            translation=tuple(float(v) for v in centre),
            material=sample_material(rng, texture_prob=config.texture_prob)))
    centre, radius = _bounding_sphere([(o.scale, np.asarray(o.translation)) for o in objects])
    focal = None if config.orthographic else sample_focal(rng, config.focal_range)
    camera = frame_camera(centre, radius, (config.size, config.size), focal_mm=focal,
                          margin=float(rng.uniform(1.02, 1.15)))
    capture = {"modes": ("directional",), "max_angle_deg": CAPTURE.max_angle_deg,
               "intensity_range": CAPTURE.intensity_range, "log_intensity": True} if config.capture else {}
    lights = sample_lighting(rng, config.num_images, scene_distance=camera.distance, scene_radius=radius,
                             hdris=list(config.hdris) or None, **{"modes": config.lighting, **capture})
    seeds = tuple(int(s) for s in rng.integers(2**31, size=config.num_images))
    meta = {"sensor": sample_sensor(rng).to_json()} if config.sensor else {}  # drawn last: other draws unchanged
    if config.capture:
        lo, hi = CAPTURE.exposure_range
        meta["exposure"] = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
    return SceneSpec(camera, tuple(objects), tuple(tuple(light) for light in lights), config.spp, config.max_depth,
                     seeds, tessellation=tessellation_for(config.size), meta=meta)


def tessellation_for(size: int) -> int:
    """Latitude rows of procedural meshes for ``size``-pixel images: size / 2 clipped to [48, 128]."""
    return int(np.clip(size // 2, 48, 128))


#: Rendering and the variant probe moved to their own modules (deprecated here: geoprior._moved).
__getattr__ = moved_names(__name__)

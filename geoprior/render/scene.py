"""Scene description, sampling and rendering with Mitsuba 3.

``sample_scene(rng, config)`` draws a :class:`SceneSpec` (objects, materials, camera, per-image lights) from a
``np.random.Generator``; :func:`scene_rng` gives the generator of scene ``index`` under a global seed, so a scene's
content depends only on (seed, index). :func:`render_scene` renders it: K path-traced images plus camera-space
normals, depth and mask from a geometry pass (Mitsuba's ``aov`` integrator, one ray through each pixel centre).
Mitsuba is imported lazily; :func:`choose_variant` picks a working variant at run time.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from geoprior.extras import require
from geoprior.render.camera import Camera, frame_camera, sample_focal, sensor_dict
from geoprior.render.lights import LIGHTING_MODES, Light, check_lighting_modes, light_dict, sample_lighting
from geoprior.render.materials import Material, material_dict, sample_material
from geoprior.render.sensor import sample_sensor
from geoprior.render.shapes import PROCEDURAL_SHAPES, TriMesh, load_mesh, make_shape

__all__ = [
    "RenderConfig",
    "RenderResult",
    "SceneObject",
    "SceneSpec",
    "build_mitsuba_scene",
    "choose_variant",
    "mitsuba_shapes",
    "random_rotation",
    "render_scene",
    "sample_scene",
    "scale_images",
    "scene_rng",
    "tessellation_for",
]

_logger = logging.getLogger(__name__)

# Variants tried by choose_variant("auto"), best first. Each is probed in a subprocess, because an LLVM
# code-generation failure aborts the whole process (seen with llvm_ad_rgb on a principled-BSDF scene).
AUTO_VARIANTS = ("cuda_ad_rgb", "llvm_ad_rgb", "scalar_rgb")
_chosen_variant: str | None = None

_PROBE = """
import mitsuba as mi
mi.set_variant({variant!r})
scene = mi.load_dict({{"type": "scene", "integrator": {{"type": "path", "max_depth": 3}},
    "sensor": {{"type": "perspective", "film": {{"type": "hdrfilm", "width": 8, "height": 8}},
                "sampler": {{"type": "independent", "sample_count": 4}}}},
    "shape": {{"type": "sphere", "to_world": mi.ScalarTransform4f().translate([0, 0, 4]),
               "bsdf": {{"type": "principled", "base_color": {{"type": "rgb", "value": [0.5, 0.4, 0.3]}},
                        "roughness": 0.3, "metallic": 0.5}}}},
    "light": {{"type": "constant"}}}})
image = mi.render(scene)
import numpy as np
assert np.isfinite(np.array(image)).all()
"""


def _probe_variant(variant: str, timeout_s: float = 300.0) -> bool:
    """True if ``variant`` renders a small principled scene in a fresh Python process."""
    try:
        done = subprocess.run([sys.executable, "-c", _PROBE.format(variant=variant)], capture_output=True, check=False,
                              timeout=timeout_s, env=dict(os.environ))
    except subprocess.TimeoutExpired:
        _logger.warning("mitsuba variant %s: probe timed out after %.0f s", variant, timeout_s)
        return False
    if done.returncode != 0:
        tail = done.stderr.decode(errors="replace").strip().splitlines()[-1:] or [""]
        _logger.info("mitsuba variant %s unusable here (exit %d): %s", variant, done.returncode, tail[0][:200])
    return done.returncode == 0


def choose_variant(requested: str = "auto") -> str:
    """Set and return the Mitsuba variant. ``"auto"`` probes AUTO_VARIANTS in subprocesses (once per process) and
    falls back to ``scalar_rgb``; any other name is set directly (ValueError if this Mitsuba lacks it)."""
    global _chosen_variant
    mi = require("mitsuba")  # lazy; a message naming the extra when it is missing

    if requested == "auto":
        if _chosen_variant is None:
            available = set(mi.variants())
            _chosen_variant = next(
                (v for v in AUTO_VARIANTS if v in available and (v == "scalar_rgb" or _probe_variant(v))),
                "scalar_rgb")
            _logger.info("mitsuba variant: %s", _chosen_variant)
        requested = _chosen_variant
    if requested not in mi.variants():
        raise ValueError(f"mitsuba variant {requested!r} not available; this build has {mi.variants()}")
    if mi.variant() != requested:
        mi.set_variant(requested)
    return requested


# ---------------------------------------------------------------------------------------------------- description


#: objects per scene at most, by default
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


# ------------------------------------------------------------------------------------------------------ rendering


@dataclass
class RenderResult:
    """images [K, H, W, 3] float32 linear radiance (unscaled); normals [H, W, 3] unit, camera frame (DiLiGenT axes),
    0 outside the mask; mask [H, W] bool (pixel-centre ray hits an object); depth [H, W] float32 distance along
    the optical axis (camera-frame -z), 0 outside the mask."""

    images: np.ndarray
    normals: np.ndarray
    mask: np.ndarray
    depth: np.ndarray


def _mitsuba_mesh(mesh: TriMesh, name: str, bsdf: dict[str, Any]) -> Any:
    import mitsuba as mi  # lazy

    props = mi.Properties()
    props["bsdf"] = mi.load_dict(bsdf)
    out = mi.Mesh(name, len(mesh.vertices), len(mesh.faces), props=props, has_vertex_normals=True,
                  has_vertex_texcoords=True)
    params = mi.traverse(out)
    for key, values, dtype in (("vertex_positions", mesh.vertices, np.float32),
                               ("vertex_normals", mesh.normals, np.float32),
                               ("vertex_texcoords", mesh.uvs, np.float32), ("faces", mesh.faces, np.uint32)):
        # Same array type as the variant stores (scalar DynamicBuffer or JIT array), built from flat numpy data.
        params[key] = type(params[key])(np.ascontiguousarray(values, dtype=dtype).ravel())
    params.update()
    return out


def mitsuba_shapes(spec: SceneSpec, meshes: list[TriMesh] | None = None) -> list[Any]:
    """Mitsuba mesh objects (with their BSDFs) for the objects of ``spec``; reusable across its images."""
    meshes = meshes if meshes is not None else [o.mesh(spec.tessellation) for o in spec.objects]
    return [_mitsuba_mesh(mesh, f"object_{k}", material_dict(obj.material))
            for k, (obj, mesh) in enumerate(zip(spec.objects, meshes, strict=True))]


def build_mitsuba_scene(
    spec: SceneSpec,
    lights: tuple[Light, ...] | None,
    *,
    shapes: list[Any] | None = None,
    integrator: dict[str, Any] | None = None,
    seed: int = 0,
) -> dict[str, Any]:
    """Mitsuba scene dict for ``spec`` lit by ``lights`` (None: no emitters, for the geometry pass, which then
    uses a pixel-centre sensor). ``shapes``: from :func:`mitsuba_shapes` (built here when None)."""
    shapes = shapes if shapes is not None else mitsuba_shapes(spec)
    scene: dict[str, Any] = {
        "type": "scene",
        "integrator": integrator or {"type": "path", "max_depth": spec.max_depth, "hide_emitters": True},
        "sensor": sensor_dict(spec.camera, spp=spec.spp, seed=seed, pixel_centre=lights is None),
    }
    for k, shape in enumerate(shapes):
        scene[f"object_{k}"] = shape
    for k, light in enumerate(lights or ()):
        scene[f"light_{k}"] = light_dict(light, spec.camera)
    return scene


def _geometry(spec: SceneSpec, shapes: list[Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixel-centre pass -> camera-frame normals [H, W, 3], mask [H, W], depth [H, W]."""
    import mitsuba as mi  # lazy

    aov = {"type": "aov", "aovs": "nn:sh_normal,pp:position"}
    scene = mi.load_dict(build_mitsuba_scene(spec, None, shapes=shapes, integrator=aov))
    out = np.array(mi.render(scene, spp=1), dtype=np.float64)  # [H, W, 6]
    normals_world, points = out[..., 0:3], out[..., 3:6]
    length = np.linalg.norm(normals_world, axis=-1)
    mask = length > 0.5
    normals = spec.camera.to_camera(normals_world / np.maximum(length, 1e-12)[..., None])
    depth = -spec.camera.points_to_camera(points)[..., 2]
    mask &= depth > 0
    normals = np.where(mask[..., None], normals, 0.0)
    depth = np.where(mask, depth, 0.0)
    return np.float32(normals), mask, np.float32(depth)


def render_scene(spec: SceneSpec, *, variant: str = "auto") -> RenderResult:
    """Render ``spec``: one geometry pass, then one path-traced image per light set."""
    import mitsuba as mi  # lazy

    choose_variant(variant)
    shapes = mitsuba_shapes(spec)
    normals, mask, depth = _geometry(spec, shapes)
    seeds = spec.render_seeds or tuple(range(spec.num_images))
    images = []
    for k, lights in enumerate(spec.lights):
        scene = mi.load_dict(build_mitsuba_scene(spec, lights, shapes=shapes, seed=int(seeds[k])))
        image = np.array(mi.render(scene, seed=int(seeds[k]), spp=spec.spp), dtype=np.float32)[..., :3]
        images.append(np.nan_to_num(image, nan=0.0, posinf=0.0, neginf=0.0).clip(0, None))
    return RenderResult(np.stack(images), normals, mask, depth)


def scale_images(images: np.ndarray, mask: np.ndarray, *, target: float = 0.75, percentile: float = 99.9
                 ) -> tuple[np.ndarray, float]:
    """One scale for the whole scene: the ``percentile`` of object-pixel values over all K images maps to
    ``target``; results are clipped to [0, 1] (only outliers such as specular peaks or fireflies clip).

    images [K, H, W, 3] linear, mask [H, W] -> (scaled images, scale)."""
    values = images[:, mask] if mask.any() else images.reshape(len(images), -1, 3)
    reference = float(np.percentile(values, percentile)) if values.size else 0.0
    scale = target / reference if reference > 0 else 1.0
    return np.clip(images * scale, 0.0, 1.0).astype(np.float32), scale


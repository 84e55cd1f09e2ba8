"""Rendering a sampled scene with Mitsuba 3: K path-traced images plus camera-space normals, depth and mask.

:func:`render_scene` renders a :class:`~geoprior.render.scene.SceneSpec`: the images, and a geometry pass (Mitsuba's
``aov`` integrator, one ray through each pixel centre) for the normals, depth and mask. Mitsuba is imported
lazily; :func:`~geoprior.render.variants.choose_variant` picks a working variant at run time.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from geoprior.render.camera import sensor_dict
from geoprior.render.lights import Light, light_dict
from geoprior.render.materials import material_dict
from geoprior.render.scene import SceneSpec
from geoprior.render.shapes import TriMesh
from geoprior.render.variants import choose_variant

__all__ = ["RenderResult", "build_mitsuba_scene", "mitsuba_shapes", "render_scene", "scale_images"]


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


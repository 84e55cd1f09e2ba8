"""Synthetic photometric-stereo scene generator (Mitsuba 3; imported lazily, so ``import geoprior`` never needs it).

Layout written by :func:`render_dataset`: see :mod:`geoprior.render.writer`.
"""

from geoprior.render.camera import Camera, fov_from_focal, frame_camera, sample_focal
from geoprior.render.lights import Light, environment_image, sample_lighting
from geoprior.render.materials import Material, Texture, sample_material, texture_image
from geoprior.render.renderer import RenderResult, build_mitsuba_scene, mitsuba_shapes, render_scene, scale_images
from geoprior.render.scene import RenderConfig, SceneObject, SceneSpec, sample_scene, scene_rng, tessellation_for
from geoprior.render.shapes import PROCEDURAL_SHAPES, TriMesh, load_mesh, make_shape, sphere
from geoprior.render.variants import choose_variant
from geoprior.render.writer import (
    parse_shard,
    render_dataset,
    scene_dir_name,
    shard_indices,
    write_scene,
)

__all__ = [
    "PROCEDURAL_SHAPES",
    "Camera",
    "Light",
    "Material",
    "RenderConfig",
    "RenderResult",
    "SceneObject",
    "SceneSpec",
    "Texture",
    "TriMesh",
    "build_mitsuba_scene",
    "choose_variant",
    "environment_image",
    "fov_from_focal",
    "frame_camera",
    "load_mesh",
    "make_shape",
    "mitsuba_shapes",
    "parse_shard",
    "render_dataset",
    "render_scene",
    "sample_focal",
    "sample_lighting",
    "sample_material",
    "sample_scene",
    "scale_images",
    "scene_dir_name",
    "scene_rng",
    "shard_indices",
    "sphere",
    "tessellation_for",
    "texture_image",
    "write_scene",
]

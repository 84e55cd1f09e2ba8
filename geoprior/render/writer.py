"""On-disk layout of rendered scenes, atomic per scene, with resume and sharding.

Layout (read by ``geoprior.io.read_ps_folder`` and the training loader)::

    OUT/
      scene_000000.data/
        L00.png ... L{K-1}.png  16-bit RGB PNG, linear radiance * radiance_scale (one scale per scene, so relative
                                light intensities are kept; the 99.9-th percentile of object pixels maps to 0.75, or
                                to scene.json's ``exposure`` for capture scenes);
                                with a ``sensor`` in scene.json (``--sensor``): noisy, 8- or 16-bit
                                (:mod:`geoprior.render.sensor`)
        gt_normal.png           16-bit RGB, round((n + 1) / 2 * 65535), camera-frame normals in DiLiGenT axes
                                (x right, y up, z toward the camera); 0 outside the mask
        mask.png                8-bit, 255 on the object, 0 elsewhere (with a sensor: a soft blurred ramp outside the
                                object edge, so non-zero reaches a pixel or two beyond it)
        depth.npy               float32 [H, W], distance along the optical axis (camera-frame -z), 0 outside
        normal.exr              optional float32 R,G,B = n_x, n_y, n_z (same frame as gt_normal.png)
        scene.json              see below

``scene.json`` keys: ``format``, ``seed`` (global), ``index``; ``camera`` {type perspective|orthographic, focal_mm,
sensor_mm (36), fov_deg (horizontal), ortho_half_width, distance (camera to scene centre), resolution [H, W],
origin, target, world_to_camera [3, 3]}; ``objects`` [{shape, file, shape_seed, rotation, scale, translation,
material {type principled|diffuse, base_color, roughness, metallic, specular, clearcoat, base_texture,
roughness_texture}}]; ``lights`` [K][{type directional|point|environment, direction (unit, toward the light,
camera frame), position (point lights, camera frame, camera at the origin), intensity (irradiance at the scene
centre), colour, source / env_seed / rotation (environments)}]; ``images`` [{file, render_seed, lights}];
``render`` {spp, max_depth, integrator, tessellation}; ``radiance_scale``; ``variant``; ``files``.

Scene ``i`` depends only on (seed, i), so ``--shard i/n`` runs (scene indices i, i + n, ...) produce the same
folders as one run. A scene is written into ``OUT/.partial/scene_XXXXXX.data.<pid>-<random>`` (a hidden folder
that scene scanners ignore) and renamed into place when complete; an existing ``scene_XXXXXX.data`` is skipped
(resume), and stale partial folders of a killed job are removed when their index is visited again.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from geoprior.io.atomic import commit_folder
from geoprior.io.normal_maps import encode_normal_map, write_normal_exr
from geoprior.render.renderer import RenderResult, render_scene, scale_images
from geoprior.render.scene import RenderConfig, SceneSpec, sample_scene, scene_rng
from geoprior.render.sensor import SensorModel, apply_sensor
from geoprior.render.variants import choose_variant

__all__ = [
    "FORMAT",
    "PARTIAL_DIR",
    "SceneRecord",
    "parse_shard",
    "render_dataset",
    "scene_dir_name",
    "shard_indices",
    "write_scene",
]

_logger = logging.getLogger(__name__)

FORMAT = "geoprior-render/1"
PARTIAL_DIR = ".partial"


def scene_dir_name(index: int) -> str:
    """Folder name of scene ``index``: ``scene_{index:06d}.data``."""
    return f"scene_{index:06d}.data"


def parse_shard(text: str) -> tuple[int, int]:
    """``"i/n"`` -> (i, n) with 0 <= i < n."""
    try:
        i, n = (int(part) for part in text.split("/"))
    except ValueError as err:
        raise ValueError(f"shard must look like 'i/n' (e.g. '0/4'), got {text!r}") from err
    if not 0 <= i < n:
        raise ValueError(f"shard {text!r}: need 0 <= i < n")
    return i, n


def shard_indices(num_scenes: int, shard: tuple[int, int] = (0, 1)) -> range:
    """Scene indices of shard (i, n): i, i + n, i + 2n, ... below ``num_scenes``."""
    i, n = shard
    return range(i, num_scenes, n)


def _write_png(path: Path, rgb: np.ndarray) -> None:
    if not cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1] if rgb.ndim == 3 else rgb)):
        raise OSError(f"{path}: OpenCV could not write the image")


def write_scene(
    root: str | Path,
    index: int,
    spec: SceneSpec,
    result: RenderResult,
    *,
    seed: int,
    variant: str = "",
    exr: bool = False,
) -> Path:
    """Write one rendered scene atomically as ``root/scene_{index:06d}.data`` (see module doc) and return it.

    Raises FileExistsError if the folder already exists."""
    root = Path(root)
    final = root / scene_dir_name(index)
    if final.exists():
        raise FileExistsError(f"{final}: exists")
    tmp = root / PARTIAL_DIR / f"{final.name}.{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir(parents=True)
    try:
        images, scale = scale_images(result.images, result.mask, target=spec.meta.get("exposure", 0.75))
        if "sensor" in spec.meta:
            stored, mask_png = apply_sensor(images, result.mask, SensorModel(**spec.meta["sensor"]))
        else:
            stored, mask_png = np.rint(images * 65535).astype(np.uint16), np.where(result.mask, 255, 0).astype(np.uint8)
        files = []
        for k, image in enumerate(stored):
            files.append(f"L{k:02d}.png")
            _write_png(tmp / files[-1], image)
        _write_png(tmp / "gt_normal.png", encode_normal_map(result.normals, result.mask, bits=16))
        _write_png(tmp / "mask.png", mask_png)
        np.save(tmp / "depth.npy", np.ascontiguousarray(result.depth, dtype=np.float32))
        if exr:
            write_normal_exr(tmp / "normal.exr", result.normals, mask=result.mask)
        description = {
            "format": FORMAT, "seed": int(seed), "index": int(index),
            **spec.to_json(),
            "radiance_scale": scale, "variant": variant,
            "files": {"images": files, "normal": "gt_normal.png", "mask": "mask.png", "depth": "depth.npy",
                      "normal_exr": "normal.exr" if exr else None},
        }
        (tmp / "scene.json").write_text(json.dumps(description, indent=1))
        commit_folder(tmp, final)  # fsync, umask mode, atomic rename; fails if another writer got there first
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


@dataclass(frozen=True)
class SceneRecord:
    """What happened to one scene: status "rendered" or "skipped"; seconds spent rendering and writing."""

    index: int
    path: Path
    status: str
    seconds: float


def render_dataset(
    root: str | Path,
    config: RenderConfig,
    *,
    num_scenes: int,
    seed: int,
    shard: tuple[int, int] = (0, 1),
    variant: str = "auto",
    exr: bool = False,
) -> Iterator[SceneRecord]:
    """Render this shard's scenes of ``range(num_scenes)`` into ``root``, yielding one record per scene.

    Complete scenes are skipped; stale ``.partial`` folders of this shard's indices are removed first."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    chosen = choose_variant(variant)
    for index in shard_indices(num_scenes, shard):
        final = root / scene_dir_name(index)
        for stale in (root / PARTIAL_DIR).glob(f"{final.name}.*"):
            shutil.rmtree(stale, ignore_errors=True)
        if final.exists():
            yield SceneRecord(index, final, "skipped", 0.0)
            continue
        start = time.perf_counter()
        spec = sample_scene(scene_rng(seed, index), config)
        result = render_scene(spec, variant=chosen)
        try:
            write_scene(root, index, spec, result, seed=seed, variant=chosen, exr=exr)
        except (FileExistsError, OSError):
            if not final.exists():
                raise
            _logger.info("%s: written concurrently by another job; keeping that one", final)
        seconds = time.perf_counter() - start
        _logger.info("scene %d: %.1f s", index, seconds)
        yield SceneRecord(index, final, "rendered", seconds)
    try:
        (root / PARTIAL_DIR).rmdir()  # only when empty: other shards may still be writing
    except OSError:
        pass

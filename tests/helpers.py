"""Helpers shared by the tests: synthetic objects and scenes written to disk, the command line run in-process,
tiny training configs, a free TCP port, and the angle between normal maps."""
from __future__ import annotations

import contextlib
import json
import os
import random
import socket
from collections.abc import Callable, Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from geoprior.cli import main
from geoprior.io.normal_maps import write_normal_png
from geoprior.models import GeoUniPS
from geoprior.train import TrainConfig

REPO = Path(__file__).resolve().parents[1]


def angles_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angles between [..., 3] vectors in degrees, via atan2 (accurate near 0, unlike arccos of float32 dots)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1)))


#: Small-model flags shared by every network run in these tests.
FAST = ["--preset", "micro", "--tile-size", "32", "--max-res", "32", "--pixel-samples", "2048", "--device", "cpu"]


LIGHTS = np.array([[0.0, 0.0, 1.0], [0.4, 0.0, 0.92], [-0.4, 0.0, 0.92], [0.0, 0.4, 0.92], [0.0, -0.4, 0.92],
                   [0.3, 0.3, 0.9], [-0.3, 0.3, 0.9], [0.3, -0.3, 0.9]])  # the first six are the default object's


def sphere_normals(height: int = 48, width: int = 56, radius: float = 14.0) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals [H, W, 3] of a centred sphere (x right, y up, z toward the camera) and its mask [H, W]."""
    rows, cols = np.mgrid[0:height, 0:width].astype(np.float64)
    x = (cols - (width - 1) / 2) / radius
    y = -(rows - (height - 1) / 2) / radius
    r2 = x**2 + y**2
    mask = r2 < 1.0
    normals = np.zeros((height, width, 3))
    normals[mask] = np.stack([x[mask], y[mask], np.sqrt(1 - r2[mask])], axis=1)
    return normals.astype(np.float32), mask


def write_sphere_object(folder: Path, *, bits: int = 8, num_images: int = 6, size: tuple[int, int] = (48, 56),
                        gt: bool = True, lights: bool = True, mask: bool = True) -> Path:
    """A Lambertian sphere in the official layout: L01.png ..., mask.png, gt_normal.png, light_directions.txt."""
    folder.mkdir(parents=True, exist_ok=True)
    normals, object_mask = sphere_normals(*size)
    dirs = LIGHTS[:num_images] / np.linalg.norm(LIGHTS[:num_images], axis=1, keepdims=True)
    top = 2**bits - 1
    for k, light in enumerate(dirs):
        shading = np.clip(normals @ light, 0, 1) * 0.8 * object_mask
        colour = np.stack([shading, 0.9 * shading, 0.8 * shading], axis=2)
        pixels = np.rint(top * colour).astype(np.uint8 if bits == 8 else np.uint16)
        cv2.imwrite(str(folder / f"L{k + 1:02d}.png"), pixels[:, :, ::-1])
    if mask:
        cv2.imwrite(str(folder / "mask.png"), np.where(object_mask, 255, 0).astype(np.uint8))
    if gt:
        write_normal_png(folder / "gt_normal.png", normals, 16, mask=object_mask)
    if lights:
        np.savetxt(folder / "light_directions.txt", dirs)
    return folder


def write_listed_object(folder: Path, names: list[str], *, size: tuple[int, int] = (24, 24)) -> Path:
    """A DiLiGenT-style object: :func:`write_sphere_object`'s images moved to ``names`` (paths relative to
    ``folder``, sub-folders allowed), listed in that order in ``filenames.txt``, with its ``mask.png``."""
    write_sphere_object(folder, num_images=len(names), size=size, gt=False, lights=False)
    for k, name in enumerate(names):
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        (folder / f"L{k + 1:02d}.png").rename(folder / name)
    (folder / "filenames.txt").write_text("".join(f"{name}\n" for name in names))
    return folder


def replace_keeping_size_and_times(path: Path, seed: int) -> None:
    """Overwrite the PNG ``path`` with other pixels of its shape and byte count, then give it back its access and
    modification times, as ``cp -p`` / ``rsync -t`` of a same-sized photo would leave it (PNG level 0: stored
    blocks, so the byte count depends only on the shape)."""
    info = path.stat()
    shape = cv2.imread(str(path), cv2.IMREAD_UNCHANGED).shape
    pixels = np.random.default_rng(seed).integers(1, 255, shape, dtype=np.uint8)
    ok, encoded = cv2.imencode(".png", pixels, [cv2.IMWRITE_PNG_COMPRESSION, 0])
    assert ok
    path.write_bytes(encoded.tobytes())
    if path.stat().st_size != info.st_size:
        raise AssertionError(f"{path}: other byte count; pass it through same_size_png before the first run")
    os.utime(path, ns=(info.st_atime_ns, info.st_mtime_ns))


def same_size_png(path: Path) -> None:
    """Rewrite the PNG ``path`` with the same pixels at PNG level 0 (its byte count then depends on its shape)."""
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert cv2.imwrite(str(path), image, [cv2.IMWRITE_PNG_COMPRESSION, 0])


def run_cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    """(exit status, stdout, stderr) of ``geoprior argv...`` run in-process; argparse exits become statuses."""
    try:
        status = main([str(a) for a in argv])
    except SystemExit as exit_:
        status = int(exit_.code or 0)
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def save_micro_checkpoint(path: Path, *, prefix: str = "module.") -> Path:
    """A micro-preset model saved like the official ``ckpt.pytmodel`` (DataParallel ``module.`` keys)."""
    with torch.random.fork_rng(devices=[]):  # seeded weights without touching the global RNG
        torch.manual_seed(0)
        model = GeoUniPS.from_preset("micro")
    torch.save({prefix + k: v for k, v in model.state_dict().items()}, path)
    return path


def render_object(size: int, rng: np.random.Generator, num_lights: int) -> dict[str, np.ndarray]:
    """A sphere with a Gaussian bump, off centre: unit normals [S, S, 3] (x right, y up, z to camera), mask,
    depth, white-albedo Lambertian images [K, S, S, 3] in [0, 1] and the light directions [K, 3]."""
    centre = (np.arange(size) + 0.5 - size / 2) / (size / 2)
    x, y = np.meshgrid(centre, -centre)  # rows go down, y goes up
    cx, cy, r = rng.uniform(-0.15, 0.15), rng.uniform(-0.15, 0.15), rng.uniform(0.6, 0.8)
    s2 = r**2 - (x - cx) ** 2 - (y - cy) ** 2
    mask = s2 > (0.3 * r) ** 2
    s = np.sqrt(np.maximum(s2, 1e-6))
    bx, by, amp, width = rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), rng.uniform(0.05, 0.15), 0.25
    bump = amp * np.exp(-((x - bx) ** 2 + (y - by) ** 2) / width**2)
    hx = -(x - cx) / s - 2 * (x - bx) / width**2 * bump
    hy = -(y - cy) / s - 2 * (y - by) / width**2 * bump
    normal = np.stack([-hx, -hy, np.ones_like(hx)], axis=-1)
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    normal = np.where(mask[..., None], normal, 0.0).astype(np.float32)
    theta = rng.uniform(0, 0.8, num_lights)
    phi = rng.uniform(0, 2 * np.pi, num_lights)
    lights = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], axis=-1)
    shading = np.clip(np.einsum("hwc,kc->khw", normal, lights), 0, None)
    colour = rng.uniform(0.5, 1.0, (num_lights, 1, 1, 3))
    images = (0.9 * shading[..., None] * colour * mask[None, ..., None]).astype(np.float32)
    depth = np.where(mask, s + bump, 0).astype(np.float32)
    return {"normal": normal, "mask": mask, "depth": depth, "images": images, "lights": lights.astype(np.float32)}


def _write_rgb16(path: Path, rgb: np.ndarray) -> None:
    assert cv2.imwrite(str(path), np.round(np.clip(rgb, 0, 1) * 65535).astype(np.uint16)[..., ::-1])


def _write_normal16(path: Path, normal: np.ndarray) -> None:
    encoded = np.where(np.any(normal != 0, axis=-1, keepdims=True), (normal + 1) / 2, 0)
    _write_rgb16(path, encoded)


def write_perp_scene(root: Path, index: int, *, size: int = 32, num_lights: int = 6, seed: int = 0) -> Path:
    """``scene_XXXXXX.data/`` in the PS-Perp layout written by the renderer."""
    obj = render_object(size, np.random.default_rng([seed, index]), num_lights)
    folder = root / f"scene_{index:06d}.data"
    folder.mkdir(parents=True)
    for k, image in enumerate(obj["images"]):
        _write_rgb16(folder / f"L{k:02d}.png", image)
    _write_normal16(folder / "gt_normal.png", obj["normal"])
    cv2.imwrite(str(folder / "mask.png"), obj["mask"].astype(np.uint8) * 255)
    np.save(folder / "depth.npy", obj["depth"])
    (folder / "scene.json").write_text(json.dumps({"seed": index, "lights": obj["lights"].tolist(),
                                                   "camera": {"type": "orthographic"}}))
    return folder


def write_perp_scenes(root: Path, count: int, *, size: int = 32, num_lights: int = 6, seed: int = 0) -> Path:
    for i in range(count):
        write_perp_scene(root, i, size=size, num_lights=num_lights, seed=seed)
    return root


@contextlib.contextmanager
def preserved_global_state() -> Iterator[None]:
    """train() seeds the global RNGs (it is an entry point); keep the test process's states and threads."""
    py, np_state, threads = random.getstate(), np.random.get_state(), torch.get_num_threads()
    with torch.random.fork_rng(devices=[]):
        yield
    random.setstate(py)
    np.random.set_state(np_state)
    torch.set_num_threads(threads)


def tiny_config(data: Path, out: Path, **overrides) -> TrainConfig:
    """A run that takes a second or two on CPU: micro preset, 32 px scenes, 64 sampled pixels."""
    base: dict = {"data": (str(data),), "out": str(out), "preset": "micro", "image_size": 32, "batch_size": 2,
                  "pixel_samples": 64, "val_pixel_samples": 512, "steps": 4, "log_every": 1, "ckpt_every": 2,
                  "val_every": 2, "val_fraction": 0.2, "num_images": (3, 4), "progress": False, "seed": 7,
                  "num_threads": 1}
    base.update(overrides)
    return TrainConfig(**base)


def start_ranks(worker: Callable[..., None], args: tuple, nprocs: int = 2) -> None:
    """Run ``worker(rank, *args)`` for each rank in its own fresh interpreter, as torchrun would, and wait.

    Spawned, not forked: a forked child inherits its parent's autograd engine, and once an earlier test in the same
    pytest worker has started the engine's threads, every backward in a forked child fails ("Unable to handle
    autograd's threading in combination with fork-based multiprocessing"). Which tests ran before depends on how
    pytest-xdist shares them out, so only a fresh interpreter makes these tests independent of the others."""
    import torch.multiprocessing as mp

    mp.start_processes(worker, args=args, nprocs=nprocs, join=True, start_method="spawn")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


SIZE, RADIUS = 40, 15.0


def sphere_in(frame: str) -> tuple[np.ndarray, np.ndarray]:
    """Normals [S, S, 3] float32 of one sphere written directly in ``frame``'s axes, and its mask.

    Pixel (i, j) sees the point ((j - c) / r, (i - c) / r) of the unit sphere in image axes (right, down); the
    normal points to the camera. OpenGL / DiLiGenT axes: x right, y up, z to the camera -> (a, -b, +h);
    OpenCV axes: x right, y down, z forward -> (a, b, -h)."""
    c = (SIZE - 1) / 2
    b, a = np.mgrid[0:SIZE, 0:SIZE].astype(np.float32)
    a, b = (a - c) / np.float32(RADIUS), (b - c) / np.float32(RADIUS)
    mask = a * a + b * b < 0.95
    h = np.sqrt(np.clip(1 - a * a - b * b, 0, None))
    n = np.stack([a, b, -h], axis=2) if frame == "opencv" else np.stack([a, -b, h], axis=2)
    return np.where(mask[:, :, None], n, np.float32(0)).astype(np.float32), mask


def decode_exr(path: Path) -> tuple[np.ndarray, dict]:
    import OpenEXR

    with OpenEXR.File(str(path), separate_channels=True) as exr:
        ch = exr.channels()
        return np.stack([np.asarray(ch[c].pixels) for c in "RGB"], axis=2), dict(exr.header())


def rotation_about_y(degrees: float) -> np.ndarray:
    a = np.radians(degrees)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def write_sfm(root: Path, *, version: list[str], intrinsic: dict, poses: int = 2, lights: int = 6) -> Path:
    """An SfMData of ``poses`` poses x ``lights`` views (a sphere capture per pose), written as AliceVision does:
    every value a string, the rotation column-major."""
    import json

    views, pose_entries = [], []
    for p in range(poses):
        folder = write_sphere_object(root / f"pose{p}", num_images=lights, gt=False, lights=False, mask=False)
        pose_id = str(1000 + p)
        for k, image in enumerate(sorted(folder.glob("L*.png"))):
            view_id = pose_id if k == 2 else str(5000 + 100 * p + k)  # the pose's own view is not the first
            views.append({"viewId": view_id, "poseId": pose_id, "intrinsicId": "77", "path": str(image),
                          "width": "56", "height": "48", "metadata": {"Exif:Make": "test"}})
        rotation = rotation_about_y(30.0 * (p + 1))
        pose_entries.append({"poseId": pose_id, "pose": {"transform": {
            "rotation": [str(float(v)) for v in rotation.flatten(order="F")], "center": ["0", "0", str(p)]},
            "locked": "0"}})
    data = {"version": version, "views": views, "intrinsics": [{"intrinsicId": "77", "width": "56", "height": "48",
                                                                 "type": "pinhole", **intrinsic}],
            "poses": pose_entries, "structure": [{"landmarkId": "1"}]}
    path = root / "cameraInit.sfm"
    path.write_text(json.dumps(data, indent=4))
    return path

"""Small analytic photometric-stereo scenes rendered with numpy (no renderer needed).

Used by the demo (``geoprior demo``) and by tests: an orthographic bumpy blob with a textured albedo,
Lambertian + Blinn-Phong shading under known directional lights, written in DiLiGenT's file layout.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

__all__ = ["BlobScene", "render_blob", "write_diligent"]


@dataclass(frozen=True)
class BlobScene:
    """images [K, H, W, 3] float32 in [0, 1], normals [H, W, 3] (x right, y up, z to camera), mask [H, W] bool,
    light_dirs [K, 3] unit, light_intensities [K, 3] (R, G, B)."""

    images: np.ndarray
    normals: np.ndarray
    mask: np.ndarray
    light_dirs: np.ndarray
    light_intensities: np.ndarray


def _height(size: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    c = (np.arange(size) + 0.5) / size * 2 - 1
    x, y = np.meshgrid(c, -c)  # y up
    radius = 0.82
    r2 = x**2 + y**2
    mask = r2 < radius**2
    z = np.sqrt(np.clip(radius**2 - r2, 0, None))
    for _ in range(7):
        cx, cy = rng.uniform(-0.5, 0.5, 2)
        s = rng.uniform(0.12, 0.3)
        z = z + rng.uniform(-0.12, 0.18) * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * s**2)) * mask
    return x, y, np.where(mask, z, 0.0), mask


def render_blob(size: int = 128, num_lights: int = 16, seed: int = 0) -> BlobScene:
    """Render the scene of ``seed``; every value is a deterministic function of (size, num_lights, seed)."""
    rng = np.random.default_rng(seed)
    x, y, z, mask = _height(size, rng)
    step = 2.0 / size
    dz_dy, dz_dx = np.gradient(z, -step, step)  # rows go down = -y
    n = np.stack([-dz_dx, -dz_dy, np.ones_like(z)], axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    interior = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    n = np.where(interior[..., None], n, 0.0)
    polar = np.radians(rng.uniform(10, 55, num_lights))
    azimuth = rng.uniform(0, 2 * np.pi, num_lights)
    dirs = np.stack([np.sin(polar) * np.cos(azimuth), np.sin(polar) * np.sin(azimuth), np.cos(polar)], axis=-1)
    intensities = rng.uniform(0.6, 1.2, (num_lights, 3))
    hue = rng.uniform(0, 1, 3)
    albedo = 0.35 + 0.3 * np.stack([np.sin(6 * x + 7 * hue[i] + 3 * np.cos(4 * y)) for i in range(3)], -1) ** 2
    view = np.array([0.0, 0.0, 1.0])
    images = []
    for light, e in zip(dirs, intensities):
        diffuse = np.clip(n @ light, 0, None)
        half = (light + view) / np.linalg.norm(light + view)
        spec = 0.35 * np.clip(n @ half, 0, None) ** 40 * (diffuse > 0)
        images.append((albedo * diffuse[..., None] + spec[..., None]) * e * interior[..., None])
    stack = np.stack(images).astype(np.float32)
    stack /= stack.max() / 0.9
    return BlobScene(stack, n.astype(np.float32), interior, dirs.astype(np.float32), intensities.astype(np.float32))


def write_diligent(scene: BlobScene, folder: str | Path) -> Path:
    """Write ``scene`` as a DiLiGenT ``pmsData/<obj>PNG`` folder (16-bit images, lights, mask, Normal_gt.png)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    names = [f"{k + 1:03d}.png" for k in range(len(scene.images))]
    for name, img in zip(names, scene.images):
        pixels = np.rint(np.clip(img, 0, 1) * 65535).astype(np.uint16)
        if not cv2.imwrite(str(folder / name), np.ascontiguousarray(pixels[..., ::-1])):
            raise OSError(f"cannot write {folder / name}")
    (folder / "filenames.txt").write_text("\n".join(names) + "\n")
    np.savetxt(folder / "light_directions.txt", scene.light_dirs, fmt="%.8f")
    np.savetxt(folder / "light_intensities.txt", scene.light_intensities, fmt="%.8f")
    cv2.imwrite(str(folder / "mask.png"), scene.mask.astype(np.uint8) * 255)
    png = np.clip(np.rint((scene.normals + 1) * 128), 0, 255).astype(np.uint8) * scene.mask[..., None].astype(np.uint8)
    cv2.imwrite(str(folder / "Normal_gt.png"), np.ascontiguousarray(png[..., ::-1]))
    return folder

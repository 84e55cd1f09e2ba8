"""Camera model: perspective (focal length on a 36 mm sensor) or orthographic, framed so the objects fill the image.

Camera frame (DiLiGenT axes): x right, y up, z toward the camera; the camera looks along -z. ``Camera.rotation``
maps world vectors into this frame. Mitsuba's own camera frame (x left, y up, z forward) never leaks out of here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

__all__ = ["SENSOR_MM", "Camera", "fov_from_focal", "frame_camera", "sample_focal", "sensor_dict"]

SENSOR_MM = 36.0


def fov_from_focal(focal_mm: float, sensor_mm: float = SENSOR_MM) -> float:
    """Horizontal field of view in degrees of a pinhole with focal length ``focal_mm`` on a ``sensor_mm`` sensor."""
    if focal_mm <= 0:
        raise ValueError(f"focal length must be positive, got {focal_mm}")
    return math.degrees(2 * math.atan(sensor_mm / (2 * focal_mm)))


def sample_focal(rng: np.random.Generator, focal_range: tuple[float, float]) -> float:
    """Focal length in mm, log-uniform over ``focal_range`` (so [20, 1000] is not dominated by telephoto)."""
    lo, hi = focal_range
    if not 0 < lo <= hi:
        raise ValueError(f"focal range must satisfy 0 < lo <= hi, got {focal_range}")
    return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))


@dataclass(frozen=True)
class Camera:
    """A camera looking from ``target + distance * direction`` at ``target`` with ``up`` roughly up.

    kind: "perspective" (``focal_mm`` on ``sensor_mm``, horizontal fov) or "orthographic" (``ortho_half_width``:
    half the image width in world units). resolution: (H, W) pixels.
    """

    kind: Literal["perspective", "orthographic"]
    resolution: tuple[int, int]
    target: tuple[float, float, float]
    distance: float
    focal_mm: float | None = None
    sensor_mm: float = SENSOR_MM
    ortho_half_width: float | None = None
    direction: tuple[float, float, float] = (0.0, 0.0, 1.0)
    up: tuple[float, float, float] = (0.0, 1.0, 0.0)

    def __post_init__(self) -> None:
        if self.kind not in ("perspective", "orthographic"):
            raise ValueError(f"camera kind must be 'perspective' or 'orthographic', got {self.kind!r}")
        if self.kind == "perspective" and self.focal_mm is None:
            raise ValueError("a perspective camera needs focal_mm")
        if self.kind == "orthographic" and self.ortho_half_width is None:
            raise ValueError("an orthographic camera needs ortho_half_width")

    @property
    def fov_deg(self) -> float | None:
        """Horizontal field of view in degrees (None for orthographic)."""
        return fov_from_focal(self.focal_mm, self.sensor_mm) if self.kind == "perspective" else None

    @property
    def origin(self) -> np.ndarray:
        """Camera centre in world coordinates [3]."""
        return np.asarray(self.target, dtype=np.float64) - self.distance * self.forward

    @property
    def forward(self) -> np.ndarray:
        """Unit viewing direction in world coordinates [3] (from the camera to the target)."""
        d = -np.asarray(self.direction, dtype=np.float64)
        return d / np.linalg.norm(d)

    @property
    def rotation(self) -> np.ndarray:
        """[3, 3] world -> camera (DiLiGenT axes); rows are the world vectors right, up, backward."""
        forward = self.forward
        right = np.cross(forward, np.asarray(self.up, dtype=np.float64))
        right /= np.linalg.norm(right)
        up = np.cross(right, forward)
        return np.stack([right, up, -forward])

    def to_camera(self, vectors: np.ndarray) -> np.ndarray:
        """Rotate world vectors [..., 3] into the camera frame (no translation)."""
        return np.asarray(vectors) @ self.rotation.T

    def points_to_camera(self, points: np.ndarray) -> np.ndarray:
        """World points [..., 3] -> camera-frame points [..., 3] (camera at the origin, looking along -z)."""
        return (np.asarray(points) - self.origin) @ self.rotation.T

    def pixel_rays(self) -> tuple[np.ndarray, np.ndarray]:
        """World-space rays through the pixel centres: origins [H, W, 3] and unit directions [H, W, 3]."""
        H, W = self.resolution
        x = (np.arange(W) + 0.5) / W * 2 - 1
        y = (1 - (np.arange(H) + 0.5) / H * 2) * H / W
        xx, yy = np.meshgrid(x, y)
        right, up, back = self.rotation
        if self.kind == "perspective":
            t = math.tan(math.radians(self.fov_deg) / 2)
            dirs = t * xx[..., None] * right + t * yy[..., None] * up - back
            dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
            return np.broadcast_to(self.origin, dirs.shape).copy(), dirs
        h = self.ortho_half_width
        origins = self.origin + h * xx[..., None] * right + h * yy[..., None] * up
        return origins, np.broadcast_to(-back, origins.shape).copy()

    def to_json(self) -> dict[str, Any]:
        """JSON description: type, focal_mm, sensor_mm, fov_deg, distance, resolution [H, W], pose."""
        return {
            "type": self.kind,
            "focal_mm": self.focal_mm,
            "sensor_mm": self.sensor_mm if self.kind == "perspective" else None,
            "fov_deg": self.fov_deg,
            "ortho_half_width": self.ortho_half_width,
            "distance": self.distance,
            "resolution": list(self.resolution),
            "origin": self.origin.tolist(),
            "target": list(self.target),
            "world_to_camera": self.rotation.tolist(),
            "axes": "x right, y up, z toward the camera (DiLiGenT); the camera looks along -z",
        }


def frame_camera(
    center: np.ndarray,
    radius: float,
    resolution: tuple[int, int],
    *,
    focal_mm: float | None,
    margin: float = 1.1,
) -> Camera:
    """Camera on the +z axis that fits the bounding sphere (``center``, ``radius``) in the frame.

    Perspective (``focal_mm`` given): distance = margin * radius / sin(fov / 2), using the narrower image axis.
    Orthographic (``focal_mm=None``): half-width = margin * radius (times W/H when the image is taller than wide).
    """
    H, W = resolution
    if focal_mm is None:
        half_width = margin * radius * max(1.0, W / H)
        return Camera("orthographic", resolution, tuple(float(c) for c in center), distance=3.0 * radius + 1.0,
                      ortho_half_width=float(half_width))
    half_fov_x = math.radians(fov_from_focal(focal_mm)) / 2
    half_fov = min(half_fov_x, math.atan(math.tan(half_fov_x) * H / W))
    distance = margin * radius / math.sin(half_fov)
    return Camera("perspective", resolution, tuple(float(c) for c in center), distance=float(distance),
                  focal_mm=float(focal_mm))


def sensor_dict(camera: Camera, *, spp: int, sampler: str = "independent", seed: int = 0,
                pixel_centre: bool = False) -> dict[str, Any]:
    """Mitsuba sensor dict (film: linear RGB ``hdrfilm``). ``pixel_centre=True`` traces one ray through each
    pixel centre (stratified, no jitter, box filter): used for the normal/depth/mask pass."""
    import mitsuba as mi  # lazy

    H, W = camera.resolution
    to_world = mi.ScalarTransform4f().look_at(
        origin=[float(v) for v in camera.origin], target=[float(v) for v in camera.target],
        up=[float(v) for v in camera.up])
    film: dict[str, Any] = {"type": "hdrfilm", "width": int(W), "height": int(H), "pixel_format": "rgb"}
    if pixel_centre:
        film["rfilter"] = {"type": "box"}
        sampler_dict = {"type": "stratified", "sample_count": 1, "jitter": False, "seed": int(seed)}
    else:
        film["rfilter"] = {"type": "gaussian"}
        sampler_dict = {"type": sampler, "sample_count": int(spp), "seed": int(seed)}
    near = 1e-3 * camera.distance if camera.kind == "perspective" else 1e-3
    sensor: dict[str, Any] = {"type": camera.kind, "near_clip": float(near),
                              "far_clip": float(camera.distance * 10 + 10), "film": film, "sampler": sampler_dict}
    if camera.kind == "perspective":
        sensor["fov"] = float(camera.fov_deg)
        sensor["fov_axis"] = "x"
        sensor["to_world"] = to_world
    else:
        h = float(camera.ortho_half_width)
        sensor["to_world"] = to_world @ mi.ScalarTransform4f().scale([h, h, 1.0])
    return sensor

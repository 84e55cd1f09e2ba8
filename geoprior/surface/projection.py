"""Cameras for surface integration: orthographic (pixel units) and perspective pinhole (intrinsics in pixels).

Pixel (row i, column j) has its centre at image coordinates (u, v) = (j, i) (OpenCV convention: u right, v down,
origin at the centre of the top-left pixel). Points and normals are in geoprior's camera frame (x right, y up,
z toward the camera; see :mod:`geoprior.frames`). Intrinsics are bounded (:data:`FOCAL_RANGE_PX`,
:func:`check_focal`), so that a focal of 1e40 is refused with a message, not met later as an overflow.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["FOCAL_RANGE_PX", "Camera", "OrthographicCamera", "PerspectiveCamera", "check_focal", "read_intrinsics"]

#: The focal lengths a perspective camera may have, in pixels: under 1 px no lens sees the image, and beyond
#: 1e7 px the view is orthographic to float precision (leave the focal out for that); the principal point lies
#: within the same bound of the origin.
FOCAL_RANGE_PX = (1.0, 1e7)


def check_focal(value: float, *, source: str = "--focal") -> float:
    """``value`` as a float if it is a focal length in :data:`FOCAL_RANGE_PX`, else ValueError naming ``source``
    (the option or file it came from). ``predict --focal``, ``integrate --focal`` and every intrinsics matrix
    (:class:`PerspectiveCamera`) go through it."""
    low, high = FOCAL_RANGE_PX
    try:
        focal = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{source}: a focal length must be a number of pixels, got {value!r}") from None
    if not (np.isfinite(focal) and low <= focal <= high):
        raise ValueError(f"{source}: a focal length must be between {low:g} and {high:g} pixels, got {value!r} "
                         "(leave it out for an orthographic camera)")
    return focal


@dataclass(frozen=True)
class OrthographicCamera:
    """Orthographic view along -z; one pixel is one unit, heights are in pixels (toward the camera)."""

    @property
    def kind(self) -> str:
        return "orthographic"

    def to_json(self) -> dict:
        return {"type": "orthographic", "units": "pixels"}


@dataclass(frozen=True)
class PerspectiveCamera:
    """Pinhole camera: focal lengths ``fx``, ``fy`` and principal point ``cx``, ``cy``, all in pixels."""

    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        values = (self.fx, self.fy, self.cx, self.cy)
        if not all(np.isfinite(v) for v in values):
            raise ValueError(f"camera intrinsics must be finite, got fx, fy, cx, cy = {values}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"focal lengths must be positive pixels, got fx={self.fx}, fy={self.fy}")
        check_focal(self.fx, source="fx")
        check_focal(self.fy, source="fy")
        if max(abs(self.cx), abs(self.cy)) > FOCAL_RANGE_PX[1]:
            raise ValueError(f"the principal point must lie within {FOCAL_RANGE_PX[1]:g} pixels of the image, got "
                             f"cx={self.cx}, cy={self.cy}")

    @property
    def kind(self) -> str:
        return "perspective"

    @classmethod
    def from_focal(cls, focal_px: float, shape: tuple[int, int]) -> PerspectiveCamera:
        """Square pixels, focal length ``focal_px``, principal point at the centre of an image of ``shape`` (H, W)."""
        H, W = shape[:2]
        return cls(float(focal_px), float(focal_px), (W - 1) / 2, (H - 1) / 2)

    @classmethod
    def from_matrix(cls, K: np.ndarray, *, source: str = "intrinsics") -> PerspectiveCamera:
        """From a 3 x 3 intrinsics matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] (skew must be 0)."""
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"{source}: intrinsics must be a 3 x 3 matrix, got shape {K.shape}")
        if not np.isfinite(K).all():
            raise ValueError(f"{source}: intrinsics hold NaN/Inf")
        if abs(np.linalg.det(K)) < 1e-12 or K[2, 2] == 0:
            raise ValueError(f"{source}: intrinsics matrix is singular (det = {np.linalg.det(K):.3g})")
        K = K / K[2, 2]
        if np.abs(K[2, :2]).max() > 1e-9 or abs(K[1, 0]) > 1e-9:
            raise ValueError(f"{source}: not a pinhole intrinsics matrix (expected [[fx, 0, cx], [0, fy, cy], "
                             f"[0, 0, 1]]), got {K.tolist()}")
        if abs(K[0, 1]) > 1e-9 * abs(K[0, 0]):
            raise ValueError(f"{source}: skewed intrinsics (K[0, 1] = {K[0, 1]}) are not supported")
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise ValueError(f"{source}: focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
        try:
            return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
        except ValueError as err:
            raise ValueError(f"{source}: {err}") from None

    @property
    def matrix(self) -> np.ndarray:
        """[3, 3] intrinsics matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def rays(self, shape: tuple[int, int]) -> np.ndarray:
        """Viewing rays [H, W, 3] through the pixel centres, in the OpenCV frame, scaled so that ray_z = 1."""
        H, W = shape
        u = (np.arange(W, dtype=np.float64) - self.cx) / self.fx
        v = (np.arange(H, dtype=np.float64) - self.cy) / self.fy
        rays = np.ones((H, W, 3))
        rays[:, :, 0] = u[None, :]
        rays[:, :, 1] = v[:, None]
        return rays

    def to_json(self) -> dict:
        return {"type": "perspective", "fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
                "units": "pixels"}


Camera = OrthographicCamera | PerspectiveCamera


def read_intrinsics(path: str | os.PathLike[str]) -> PerspectiveCamera:
    """Read a 3 x 3 intrinsics matrix from a text file (9 numbers; spaces, commas, brackets or newlines between).

    Raises FileNotFoundError or ValueError naming the file for a missing, malformed or singular matrix.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such intrinsics file")
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a text file (expected 9 numbers of a 3 x 3 intrinsics matrix)") from None
    tokens = [t for t in re.split(r"[\s,;\[\]()]+", text) if t]
    try:
        values = [float(t) for t in tokens]
    except ValueError:
        bad = next(t for t in tokens if not _is_float(t))
        raise ValueError(f"{path}: not a number: {bad!r} (expected 9 numbers of a 3 x 3 intrinsics matrix)") from None
    if len(values) != 9:
        raise ValueError(f"{path}: expected 9 numbers (a 3 x 3 intrinsics matrix), found {len(values)}")
    return PerspectiveCamera.from_matrix(np.reshape(values, (3, 3)), source=str(path))


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True

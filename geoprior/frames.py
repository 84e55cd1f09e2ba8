"""Camera-frame conventions for normals and points, and the one converter between them.

geoprior's frame is DiLiGenT's: x right, y up, z toward the camera (the camera looks along -z). It is also
OpenGL's camera frame. OpenCV's (and COLMAP's) camera frame is x right, y down, z forward (away from the camera),
so a vector there is ``(x, -y, -z)`` here. Both frames are related by a rotation (diag(1, -1, -1)), so the same
converter serves unit normals, 3-D points and any other camera-frame vectors.
"""

from __future__ import annotations

import sys
from typing import TYPE_CHECKING, Literal, TypeVar

import numpy as np

if TYPE_CHECKING:
    import torch

__all__ = ["FRAMES", "Frame", "convert_frame", "convert_normals", "opencv_to_diligent"]

Vectors = TypeVar("Vectors", np.ndarray, "torch.Tensor")

Frame = Literal["diligent", "opengl", "opencv"]

#: Rotation taking a vector of each frame into geoprior's (DiLiGenT) frame (diagonal, so its own inverse).
FRAMES: dict[str, tuple[float, float, float]] = {
    "diligent": (1.0, 1.0, 1.0),
    "opengl": (1.0, 1.0, 1.0),
    "opencv": (1.0, -1.0, -1.0),
}


def _signs(name: str) -> np.ndarray:
    if name not in FRAMES:
        raise ValueError(f"unknown camera frame {name!r}; known: {', '.join(FRAMES)}")
    return np.asarray(FRAMES[name])


def convert_frame(vectors: Vectors, src: Frame, dst: Frame = "diligent") -> Vectors:
    """Camera-frame vectors [..., 3] (normals or points) from frame ``src`` to frame ``dst``.

    numpy arrays or torch tensors (kept on their device). Keeps the input's float dtype (integers become
    float32); zeros and NaNs stay as they are. torch is only touched when given a tensor (numpy callers such as
    :mod:`geoprior.io` stay torch-free).
    """
    torch = sys.modules.get("torch")
    if torch is not None and isinstance(vectors, torch.Tensor):
        if vectors.shape[-1:] != (3,):
            raise ValueError(f"expected vectors [..., 3], got shape {tuple(vectors.shape)}")
        dtype = vectors.dtype if vectors.is_floating_point() else torch.float32
        signs = torch.tensor(_signs(src) * _signs(dst), dtype=dtype, device=vectors.device)
        return vectors.to(dtype) * signs
    vectors = np.asarray(vectors)
    if vectors.shape[-1:] != (3,):
        raise ValueError(f"expected vectors [..., 3], got shape {vectors.shape}")
    dtype = vectors.dtype if np.issubdtype(vectors.dtype, np.floating) else np.float32
    signs = (_signs(src) * _signs(dst)).astype(dtype)
    return vectors.astype(dtype, copy=False) * signs


def convert_normals(normals: Vectors, src: Frame, dst: Frame = "diligent") -> Vectors:
    """Normal map [H, W, 3] (or any [..., 3]) from frame ``src`` to ``dst``; see :func:`convert_frame`."""
    return convert_frame(normals, src, dst)


def opencv_to_diligent(vectors: Vectors) -> Vectors:
    """[..., 3] vectors in the OpenCV camera frame (MoGe, VGGT) -> the DiLiGenT frame: (x, y, z) -> (x, -y, -z).

    Its own inverse; a camera-facing OpenCV normal (n_z < 0) gets n_z > 0.
    """
    return convert_frame(vectors, "opencv", "diligent")

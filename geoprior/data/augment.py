"""Training augmentations of the UniPS family, numpy in, numpy out; every random draw takes a ``np.random.Generator``.

Frames: image arrays are row-major (rows go down, columns go right); normal and view vectors are x right, y up,
z toward the camera (DiLiGenT convention). A spatial flip or transpose therefore also changes the vectors' axes:

* ``flip_x`` (mirror left-right, columns reversed): n_x -> -n_x
* ``flip_y`` (mirror up-down, rows reversed): n_y -> -n_y
* ``transpose`` (rows <-> columns): (n_x, n_y) -> (-n_y, -n_x), since the column axis (+x) becomes the row axis (-y)

The transpose is applied first, then the flips, to pixels and vectors alike.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from geoprior.data.transforms import max_normalise

__all__ = [
    "Dihedral", "Normalisation", "choose_images", "normalise_intensity", "pick_normalisation", "random_channel_order",
]

Normalisation = Literal["max", "mean", "random"]


@dataclass(frozen=True)
class Dihedral:
    """One of the 8 flips/transposes of a square image, with the matching change of the normal axes."""

    transpose: bool = False
    flip_x: bool = False
    flip_y: bool = False

    @classmethod
    def random(cls, rng: np.random.Generator) -> Dihedral:
        """Uniform over the 8 elements (three fair coin flips, in the order transpose, flip_x, flip_y)."""
        t, fx, fy = (bool(b) for b in rng.integers(0, 2, size=3))
        return cls(t, fx, fy)

    @property
    def is_identity(self) -> bool:
        return not (self.transpose or self.flip_x or self.flip_y)

    def apply_spatial(self, array: np.ndarray, axes: tuple[int, int] = (0, 1)) -> np.ndarray:
        """Rearrange pixels only. ``axes`` = (row axis, column axis), e.g. (1, 2) for [K, H, W, 3]."""
        rows, cols = axes
        if self.transpose:
            array = np.swapaxes(array, rows, cols)
        if self.flip_x:
            array = np.flip(array, axis=cols)
        if self.flip_y:
            array = np.flip(array, axis=rows)
        return np.ascontiguousarray(array)

    def apply_vectors(self, vectors: np.ndarray) -> np.ndarray:
        """Change the axes of vectors [..., 3] (x right, y up, z toward the camera); pixels are not moved."""
        v = np.array(vectors, dtype=np.float32, copy=True)
        if self.transpose:
            v[..., [0, 1]] = -v[..., [1, 0]]
        if self.flip_x:
            v[..., 0] = -v[..., 0]
        if self.flip_y:
            v[..., 1] = -v[..., 1]
        return v

    def apply_normals(self, normals: np.ndarray) -> np.ndarray:
        """A vector field [H, W, 3] (normals, view directions): pixels moved and axes changed."""
        return self.apply_vectors(self.apply_spatial(normals, (0, 1)))


def choose_images(num_available: int, num_images: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of ``num_images`` images out of ``num_available``, in random order.

    Without replacement when enough images exist; otherwise every image once plus random repeats.
    """
    if num_available < 1 or num_images < 1:
        raise ValueError(f"need at least one image to choose from and to choose, got {num_available}, {num_images}")
    if num_images <= num_available:
        return rng.choice(num_available, size=num_images, replace=False)
    extra = rng.integers(0, num_available, size=num_images - num_available)
    return rng.permutation(np.concatenate([np.arange(num_available), extra]))


def normalise_intensity(images: np.ndarray, mask: np.ndarray, mode: Literal["max", "mean"] = "max") -> np.ndarray:
    """Per-image scaling by a statistic of the per-pixel RGB mean over the mask, applied to every pixel.

    ``"max"``: the official inference rule (:func:`geoprior.data.transforms.max_normalise`); ``"mean"``: divide by the
    mean instead (PS-Wild's training loader). images [K, H, W, 3] float32, mask [H, W] bool -> [K, H, W, 3].
    """
    if mode == "max":
        return max_normalise(images, mask)
    if mode != "mean":
        raise ValueError(f"unknown normalisation {mode!r}; expected 'max' or 'mean'")
    mask = np.asarray(mask, dtype=bool)
    if not mask.any():
        raise ValueError("mask is empty: nothing to normalise over")
    channel_mean = np.mean(images[:, mask, :], axis=2)  # [K, P]
    scale = np.mean(channel_mean, axis=1) + np.float32(1.0e-6)
    return (images / scale.reshape(-1, 1, 1, 1)).astype(np.float32, copy=False)


def pick_normalisation(mode: Normalisation, rng: np.random.Generator) -> Literal["max", "mean"]:
    """``"random"`` -> "max" or "mean" with equal odds; a fixed mode passes through (no draw)."""
    if mode == "random":
        return "max" if rng.integers(0, 2) == 0 else "mean"
    if mode not in ("max", "mean"):
        raise ValueError(f"unknown normalisation {mode!r}; expected 'max', 'mean' or 'random'")
    return mode


def random_channel_order(rng: np.random.Generator, choices: Sequence[int] = (0, 1, 2)) -> np.ndarray:
    """A random permutation of the RGB channels (the official colour-swap augmentation)."""
    return rng.permutation(np.asarray(choices))

"""The official GeoUniPS/SDM-UniPS preprocessing as pure numpy functions, each with its inverse where one exists.

Pipeline (spec geounips.md 6.2-6.3): mask bounding box with margin -> crop -> cubic resize to a square h x h ->
divide by the bit depth -> per-image max normalisation; predictions go back with :func:`uncrop_normals`.
A roi is ``(r_s, r_e, c_s, c_e)`` in original pixels, end indices exclusive. For an in-memory stack (what
:class:`geoprior.predict.Predictor` takes): :func:`check_stack`, :func:`select_images`, :func:`prepare_images` and
its inverse :func:`uncrop_prediction`.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

__all__ = [
    "PreparedImages",
    "Rectangular",
    "Roi",
    "check_mask",
    "check_stack",
    "crop_and_resize",
    "full_roi",
    "mask_bounding_crop",
    "max_normalise",
    "prepare_images",
    "select_images",
    "split_alpha",
    "uncrop_normals",
    "uncrop_prediction",
    "working_size",
]

_logger = logging.getLogger(__name__)

Roi = tuple[int, int, int, int]
#: What :func:`prepare_images` does with a non-square region.
Rectangular = Literal["auto", "pad", "squash"]

_FLOAT_TYPES = (np.float16, np.float32, np.float64)


def mask_bounding_crop(mask: np.ndarray, margin: int = 8) -> Roi | None:
    """Official square-ish bounding box of a mask [H, W] -> roi ``(r_s, r_e, c_s, c_e)``, or None (no crop).

    With rowmin..rowmax / colmin..colmax the extent of the non-zero pixels, row = rowmax - rowmin and
    col = colmax - colmin: no crop unless rowmin - margin > 0, rowmax + margin <= H, colmin - margin > 0 and
    colmax + margin <= W (so an object within ``margin`` of the top/left edge disables cropping). The shorter
    side is then widened by e = int(0.5 |row - col|) on each side, clamped to the image; the longer side gets
    just the margin. Quirks kept: the box ends at rowmax + margin (exclusive), one pixel short of symmetric, and
    the crop can be non-square near a border.
    """
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"mask must be [H, W], got {mask.shape}")
    rows, cols = np.nonzero(mask)
    if rows.size == 0:
        raise ValueError("mask is empty: no bounding box")
    H, W = mask.shape
    rowmin, rowmax = int(rows.min()), int(rows.max())
    colmin, colmax = int(cols.min()), int(cols.max())
    if rowmin - margin <= 0 or rowmax + margin > H or colmin - margin <= 0 or colmax + margin > W:
        return None
    row, col = rowmax - rowmin, colmax - colmin
    extra = int(0.5 * abs(row - col))
    if row > col:
        return (rowmin - margin, rowmax + margin,
                max(colmin - extra - margin, 0), min(colmax + extra + margin, W))
    return (max(rowmin - extra - margin, 0), min(rowmax + extra + margin, H),
            colmin - margin, colmax + margin)


def working_size(crop_h: int, crop_w: int, max_res: int = 512, tile_size: int = 512, *,
                 scalable: bool = False) -> int:
    """The square working size h for a crop of crop_h x crop_w pixels (the one rule; spec geounips.md 6.2).

    Official rule with tile = ``tile_size`` (512 there): floor(max(crop_h, crop_w) / tile) * tile, capped at
    ``max_res``, raised to at least tile (so h >= tile even when ``max_res`` < tile). In scalable mode h is also
    floored to a multiple of tile (the official code asserts it instead).
    """
    if tile_size < 1 or max_res < 1:
        raise ValueError(f"tile_size and max_res must be positive, got {tile_size} and {max_res}")
    size = min((max(crop_h, crop_w) // tile_size) * tile_size, max_res)
    if scalable:
        size = (size // tile_size) * tile_size
    return max(size, tile_size)


def full_roi(height: int, width: int) -> Roi:
    return (0, height, 0, width)


def crop_and_resize(
    images: np.ndarray | Sequence[np.ndarray], mask: np.ndarray | None, roi: Roi | None, size: int
) -> tuple[np.ndarray, np.ndarray]:
    """Crop to ``roi`` (None: whole image) and resize to size x size with cv2.INTER_CUBIC, as the official loader.

    images: [K, H, W, 3] (or a sequence of [H, W, 3]) uint8/uint16, resized in that type and then divided by
    255/65535; float32 images are resized and not scaled. mask: [H, W] bool or None (all ones), resized as float
    with INTER_CUBIC and thresholded > 0.5.
    Returns (images [K, size, size, 3] float32, mask [size, size] bool). The aspect ratio is not preserved.
    """
    if len(images) == 0:
        raise ValueError("no images to crop")
    H, W = images[0].shape[:2]
    r_s, r_e, c_s, c_e = roi if roi is not None else full_roi(H, W)
    out = np.empty((len(images), size, size, 3), np.float32)
    for k, image in enumerate(images):
        if image.shape[:2] != (H, W) or image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"image {k} is {image.shape}, expected {(H, W, 3)} like image 0")
        crop = np.ascontiguousarray(image[r_s:r_e, c_s:c_e])
        resized = cv2.resize(crop, dsize=(size, size), interpolation=cv2.INTER_CUBIC)
        if resized.dtype == np.uint8:
            out[k] = np.float32(resized) / np.float32(255.0)
        elif resized.dtype == np.uint16:
            out[k] = np.float32(resized) / np.float32(65535.0)
        else:
            out[k] = resized
    mask_f = np.ones((H, W), np.float32) if mask is None else np.asarray(mask, dtype=np.float32)
    if mask_f.shape != (H, W):
        raise ValueError(f"mask is {mask_f.shape}, images are {(H, W)}")
    mask_crop = np.ascontiguousarray(mask_f[r_s:r_e, c_s:c_e])
    mask_out = cv2.resize(mask_crop, dsize=(size, size), interpolation=cv2.INTER_CUBIC) > 0.5
    return out, mask_out


def max_normalise(images: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Official per-image scaling: I_k / (max over mask pixels of the RGB mean of I_k + 1e-6), applied to ALL
    pixels. images [K, h, w, 3] float32, mask [h, w] bool -> [K, h, w, 3] float32 (a new array)."""
    mask = np.asarray(mask, dtype=bool)
    if images.ndim != 4 or images.shape[1:3] != mask.shape:
        raise ValueError(f"images {images.shape} and mask {mask.shape} do not match ([K, h, w, 3] and [h, w])")
    if not mask.any():
        raise ValueError("mask is empty: nothing to normalise over")
    images = images.astype(np.float32, copy=False)
    channel_mean = np.mean(images[:, mask, :], axis=2)  # [K, P], float32 as the official loader
    scale = np.max(channel_mean, axis=1) + np.float32(1.0e-6)  # [K]
    return images / scale.reshape(-1, 1, 1, 1)


def uncrop_normals(normals: np.ndarray, roi: Roi | None, full_hw: tuple[int, int]) -> np.ndarray:
    """Inverse of the crop/resize for a prediction: normals [h, w, 3] -> [H0, W0, 3] float32.

    Resizes to the roi size with cv2.INTER_CUBIC, keeps pixels with |1 - |n|| < 0.5, renormalises them
    (n / (|n| + 1e-12)), zeroes the rest and pastes into zeros at the roi (None: the whole image).
    """
    H0, W0 = full_hw
    r_s, r_e, c_s, c_e = roi if roi is not None else full_roi(H0, W0)
    if not (0 <= r_s < r_e <= H0 and 0 <= c_s < c_e <= W0):
        raise ValueError(f"roi {roi} does not fit an image of size {(H0, W0)}")
    normals = np.asarray(normals, dtype=np.float32)
    if normals.ndim != 3 or normals.shape[2] != 3:
        raise ValueError(f"normals must be [h, w, 3], got {normals.shape}")
    resized = cv2.resize(normals, dsize=(c_e - c_s, r_e - r_s), interpolation=cv2.INTER_CUBIC)
    norm = np.sqrt(np.sum(resized * resized, axis=2, keepdims=True))
    valid = np.abs(1 - norm) < 0.5
    out = np.zeros((H0, W0, 3), np.float32)
    out[r_s:r_e, c_s:c_e] = resized / (norm + 1.0e-12) * valid
    return out


# ----------------------------------------------------------------------------------------------- in-memory stacks


def select_images(num_images: int, max_images: int | None, seed: int = 0) -> np.ndarray:
    """Indices of the images to use, [K] int64.

    ``max_images`` None: all images in their given order. Otherwise the official draw
    ``RandomState(seed).permutation(num_images)[:max_images]`` (random subset *and* order; the first index becomes
    the reference frame), so the same seed reproduces ``np.random.seed(seed)`` before the official loader.
    """
    if num_images < 1:
        raise ValueError(f"need at least one image, got {num_images}")
    if max_images is None:
        return np.arange(num_images, dtype=np.int64)
    if isinstance(max_images, bool) or int(max_images) != max_images or max_images < 1:
        raise ValueError(f"max_images must be a positive integer or None, got {max_images!r}")
    order = np.random.RandomState(seed).permutation(num_images)[: int(max_images)]
    return order.astype(np.int64)


def split_alpha(image: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray | None]:
    if image.ndim == 2:
        return np.repeat(image[:, :, None], 3, axis=2), None
    if image.ndim != 3 or image.shape[2] not in (1, 3, 4):
        raise ValueError(f"image {k}: expected [H, W, 3] (or [H, W, 4] with alpha), got shape {image.shape}")
    if image.shape[2] == 1:
        return np.repeat(image, 3, axis=2), None
    if image.shape[2] == 4:
        return image[:, :, :3], image[:, :, 3] > 0
    return image, None


def check_stack(images: np.ndarray | Sequence[np.ndarray]) -> tuple[list[np.ndarray], np.ndarray | None]:
    """Validate N images -> (list of [H, W, 3] arrays in uint8/uint16/float32, AND of their alphas or None)."""
    if isinstance(images, np.ndarray) and images.ndim in (2, 3) and not (images.ndim == 3 and images.shape[2] > 4):
        raise ValueError(f"images must be N x H x W x 3 (a stack or a list), got one array of shape {images.shape}")
    stack = list(images)
    if not stack:
        raise ValueError("no images: need at least one N x H x W x 3 image")
    out: list[np.ndarray] = []
    alpha: np.ndarray | None = None
    first_dtype = np.asarray(stack[0]).dtype
    for k, raw in enumerate(stack):
        image = np.asarray(raw)
        if image.dtype != first_dtype:
            raise ValueError(f"mixed bit depths: image {k} is {image.dtype}, image 0 is {first_dtype}")
        if image.dtype not in (np.uint8, np.uint16) and image.dtype not in _FLOAT_TYPES:
            raise TypeError(f"image {k}: unsupported pixel type {image.dtype} (expected uint8, uint16 or float)")
        rgb, a = split_alpha(image, k)
        if out and rgb.shape[:2] != out[0].shape[:2]:
            raise ValueError(f"images of different sizes: image {k} is {rgb.shape[:2]}, image 0 is {out[0].shape[:2]}")
        if rgb.dtype in _FLOAT_TYPES:
            rgb = rgb.astype(np.float32, copy=False)
            if not np.isfinite(rgb).all():
                raise ValueError(f"image {k} holds {int((~np.isfinite(rgb)).sum())} NaN/Inf values")
        if a is not None:
            alpha = a if alpha is None else alpha & a
        out.append(np.ascontiguousarray(rgb))
    black = [k for k, im in enumerate(out) if not im.any()]
    if black:
        raise ValueError(f"all-black images (every pixel 0): {black}")
    return out, alpha


def check_mask(mask: np.ndarray | None, alpha: np.ndarray | None, size: tuple[int, int]) -> np.ndarray | None:
    if mask is None:
        if alpha is not None and not alpha.any():
            raise ValueError("the images' alpha channels leave no pixel (the alpha mask is all zero)")
        return alpha
    mask = np.asarray(mask)
    if mask.ndim == 3:
        mask = mask[:, :, 0]
    if mask.shape != size:
        raise ValueError(f"mask is {mask.shape}, images are {size}")
    if mask.dtype in _FLOAT_TYPES and not np.isfinite(mask).all():
        raise ValueError("mask holds NaN/Inf values")
    mask = mask > 0
    if not mask.any():
        raise ValueError("mask is all zero: no pixel to reconstruct")
    if alpha is not None and (alpha != mask).any():
        _logger.warning("the explicit mask= and the images' alpha channel disagree on %d of %d pixels; using mask= "
                        "(the alpha channel is ignored)", int((alpha != mask).sum()), mask.size)
    return mask


@dataclass
class PreparedImages:
    """The network's view of one object (everything numpy).

    images: [K, h, h, 3] float32, cropped, resized and max-normalised (not masked). mask: [h, h] bool.
    indices: [K] int64 into the caller's list, in stack order (index 0 is the reference frame).
    roi: (r_s, r_e, c_s, c_e) in original pixels, end exclusive. pad: (top, bottom, left, right) zero padding
    that made the roi square before resizing (all 0 when the roi was squashed). full_hw: (H, W).
    input_mask: the caller's mask [H, W] bool (or the alpha mask), None if there was none.
    seed: the seed that drew ``indices`` (when ``max_images`` is set; with None every image is used in order).
    """

    images: np.ndarray
    mask: np.ndarray
    indices: np.ndarray
    roi: Roi
    pad: tuple[int, int, int, int]
    full_hw: tuple[int, int]
    input_mask: np.ndarray | None
    seed: int
    max_images: int | None

    @property
    def working_size(self) -> int:
        """The working size h (:func:`working_size`)."""
        return int(self.images.shape[1])


def prepare_images(
    images: np.ndarray | Sequence[np.ndarray],
    mask: np.ndarray | None = None,
    *,
    max_images: int | None = None,
    seed: int = 0,
    margin: int = 8,
    max_res: int = 512,
    tile_size: int = 512,
    scalable: bool = False,
    rectangular: Rectangular = "auto",
) -> PreparedImages:
    """Official preprocessing of an in-memory stack (see the module docstring).

    images: N x [H, W, 3] (or [H, W, 4]: alpha > 0 gives the mask when ``mask`` is None), uint8 / uint16 (resized in
    that type, then divided by 255 / 65535) or float (as is, linear). mask: [H, W] (> 0 is object) or None.
    ``rectangular``: what to do with a non-square region: "squash" resizes it to h x h (official), "pad" pads it
    with zeros (outside the mask) to a square first, "auto" pads only when there is no mask (with a mask the
    official crop is kept bit-exact, including its squash of border crops).
    """
    if rectangular not in ("auto", "pad", "squash"):
        raise ValueError(f"rectangular must be 'auto', 'pad' or 'squash', got {rectangular!r}")
    stack, alpha = check_stack(images)
    H, W = stack[0].shape[:2]
    full_mask = check_mask(mask, alpha, (H, W))
    indices = select_images(len(stack), max_images, seed)
    chosen = [stack[i] for i in indices]

    roi = mask_bounding_crop(full_mask, margin) if full_mask is not None else None
    roi = roi if roi is not None else (0, H, 0, W)
    r_s, r_e, c_s, c_e = roi
    crop_h, crop_w = r_e - r_s, c_e - c_s
    pad_square = crop_h != crop_w and (rectangular == "pad" or (rectangular == "auto" and full_mask is None))
    pad = (0, 0, 0, 0)
    if pad_square:
        side = max(crop_h, crop_w)
        top, left = (side - crop_h) // 2, (side - crop_w) // 2
        pad = (top, side - crop_h - top, left, side - crop_w - left)
        widths = ((pad[0], pad[1]), (pad[2], pad[3]), (0, 0))
        chosen = [np.pad(im[r_s:r_e, c_s:c_e], widths) for im in chosen]
        crop_mask = np.ones((crop_h, crop_w), bool) if full_mask is None else full_mask[r_s:r_e, c_s:c_e]
        small_mask_src: np.ndarray | None = np.pad(crop_mask, widths[:2])
        size = working_size(side, side, max_res, tile_size, scalable=scalable)
        small, small_mask = crop_and_resize(chosen, small_mask_src, None, size)
    else:
        size = working_size(crop_h, crop_w, max_res, tile_size, scalable=scalable)
        small, small_mask = crop_and_resize(chosen, full_mask, roi, size)
    if not small_mask.any():
        raise ValueError(f"the mask vanishes at the working resolution {size} (object too small?)")
    small = max_normalise(small, small_mask)
    _logger.debug("prepared %d of %d images, roi %s, pad %s, working size %d", len(indices), len(stack), roi, pad, size)
    return PreparedImages(small, small_mask, indices, roi, pad, (H, W), full_mask, int(seed), max_images)


def uncrop_prediction(normals: np.ndarray, prepared: PreparedImages) -> tuple[np.ndarray, np.ndarray]:
    """Working-grid normals [h, h, 3] -> full-frame (normals [H, W, 3] float32, valid [H, W] bool)."""
    r_s, r_e, c_s, c_e = prepared.roi
    top, bottom, left, right = prepared.pad
    if any(prepared.pad):
        side_h, side_w = r_e - r_s + top + bottom, c_e - c_s + left + right
        square = uncrop_normals(normals, None, (side_h, side_w))
        full = np.zeros((*prepared.full_hw, 3), np.float32)
        full[r_s:r_e, c_s:c_e] = square[top : side_h - bottom, left : side_w - right]
    else:
        full = uncrop_normals(normals, prepared.roi, prepared.full_hw)
    valid = np.any(full != 0, axis=2)
    if prepared.input_mask is not None:
        valid &= prepared.input_mask
        full[~valid] = 0
    return full, valid

"""Image and normal-map I/O.

Readers return RGB arrays ``[H, W, 3]``. Integer files (8/16-bit PNG, JPG, TIFF) are read with OpenCV; OpenEXR
files go through the optional ``OpenEXR`` package (this OpenCV build has no EXR codec); Radiance ``.hdr`` files
use OpenCV's own codec. Every failure raises ``FileNotFoundError`` or ``ValueError`` naming the file.

Writers go through :func:`geoprior.io.atomic.atomic_write`: a unique temporary file in the destination folder,
fsync-ed and published whole (mode from the umask), never replacing an existing file unless ``overwrite=True``.

Normal maps use the UniPS-family convention: x right, y up, z toward the camera; files store RGB = (n_x, n_y, n_z)
encoded as ``max * (1 + n) / 2`` with 0 (black) where there is no normal.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Literal, NamedTuple

import cv2
import numpy as np

from geoprior.io.atomic import atomic_write

__all__ = [
    "IMAGE_EXTENSIONS",
    "RGB2GRAY_WEIGHTS",
    "ImageData",
    "MaskData",
    "decode_normal_map",
    "encode_normal_map",
    "read_image",
    "read_image_native",
    "read_mask",
    "read_mask_with_source",
    "read_normal_map",
    "write_error_map",
    "write_mask",
    "write_normal_exr",
    "write_normal_npy",
    "write_normal_png",
    "write_tiled_preview",
]

#: MATLAB ``rgb2gray`` weights: first row of the inverse NTSC YIQ matrix (0.298936, 0.587043, 0.114021).
RGB2GRAY_WEIGHTS: np.ndarray = np.linalg.inv(
    np.array([[1.0, 0.956, 0.621], [1.0, -0.272, -0.647], [1.0, -1.106, 1.703]])
)[0]

_logger = logging.getLogger(__name__)

PathLike = str | os.PathLike[str]

#: File suffixes (lower case) treated as images by the folder readers.
IMAGE_EXTENSIONS: tuple[str, ...] = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".exr", ".hdr")

_INT_BITS = {np.dtype(np.uint8): 8, np.dtype(np.uint16): 16}


class ImageData(NamedTuple):
    """One decoded image.

    pixels: [H, W, 3] RGB; uint8/uint16 from :func:`read_image_native`, float32 from :func:`read_image`.
    bit_depth: 8 or 16 for integer files, 32 for float (EXR/HDR/float TIFF) files.
    alpha: [H, W] bool (alpha > 0) if the file has an alpha channel, else None.
    """

    pixels: np.ndarray
    bit_depth: int
    alpha: np.ndarray | None


# ----------------------------------------------------------------------------------------------------- readers


def _check_file(path: Path) -> None:
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    if not path.is_file():
        raise ValueError(f"{path}: not a regular file")


def _import_openexr(path: Path):
    try:
        import OpenEXR  # optional dependency, imported lazily
    except ImportError as err:
        raise ImportError(f"{path}: reading/writing EXR needs the OpenEXR package: pip install OpenEXR") from err
    return OpenEXR


def _read_exr(path: Path) -> np.ndarray:
    """EXR -> float32 [H, W, C] with C in {1, 3, 4} (RGB[A] order)."""
    openexr = _import_openexr(path)
    try:
        with openexr.File(str(path), separate_channels=True) as exr_file:
            channels = {name: np.asarray(ch.pixels, dtype=np.float32) for name, ch in exr_file.channels().items()}
    except Exception as err:  # the binding raises plain RuntimeError/Exception on corrupt files
        raise ValueError(f"{path}: unreadable or corrupt EXR ({err})") from err
    names = [c for c in ("R", "G", "B") if c in channels]
    if len(names) == 3:
        planes = [channels[c] for c in ("R", "G", "B")] + ([channels["A"]] if "A" in channels else [])
    elif "Y" in channels:
        planes = [channels["Y"]] + ([channels["A"]] if "A" in channels else [])
    elif len(channels) == 1:
        planes = list(channels.values())
    else:
        raise ValueError(f"{path}: EXR channels {sorted(channels)} are not R,G,B[,A] or Y[,A]")
    return np.stack(planes, axis=-1)


def _to_rgb(raw: np.ndarray, path: Path, *, bgr: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """[H, W] or [H, W, C] -> ([H, W, 3] RGB, [H, W] bool alpha or None)."""
    if raw.ndim == 2:
        raw = raw[:, :, None]
    if raw.ndim != 3 or raw.shape[2] not in (1, 2, 3, 4):
        raise ValueError(f"{path}: unsupported image shape {raw.shape}")
    num_channels = raw.shape[2]
    alpha = raw[:, :, -1] > 0 if num_channels in (2, 4) else None
    if num_channels <= 2:
        rgb = np.repeat(raw[:, :, :1], 3, axis=2)
    else:
        rgb = raw[:, :, 2::-1] if bgr else raw[:, :, :3]
    return np.ascontiguousarray(rgb), alpha


def read_image_native(path: PathLike, *, allow_black: bool = False) -> ImageData:
    """Read an image in its stored type: pixels [H, W, 3] RGB uint8, uint16 or float32 (float files unscaled).

    Grayscale files are repeated to 3 channels; an alpha channel becomes ``alpha`` (alpha > 0).
    Raises FileNotFoundError if missing, ValueError if unreadable/corrupt, of an unsupported type, holding
    NaN/Inf, or all black (unless ``allow_black``).
    """
    path = Path(path)
    _check_file(path)
    if path.suffix.lower() == ".exr":
        raw, bgr = _read_exr(path), False
    else:
        raw, bgr = cv2.imread(str(path), cv2.IMREAD_UNCHANGED), True
        if raw is None:
            raise ValueError(f"{path}: unreadable or corrupt image (OpenCV could not decode it)")
    if raw.dtype in _INT_BITS:
        bit_depth = _INT_BITS[raw.dtype]
    elif raw.dtype in (np.float32, np.float16, np.float64):
        raw = raw.astype(np.float32, copy=False)
        bit_depth = 32
    else:
        raise ValueError(f"{path}: unsupported pixel type {raw.dtype} (expected uint8, uint16 or float)")
    pixels, alpha = _to_rgb(raw, path, bgr=bgr)
    if bit_depth == 32 and not np.isfinite(pixels).all():
        raise ValueError(f"{path}: float image holds {int((~np.isfinite(pixels)).sum())} NaN/Inf values")
    if not allow_black and not pixels.any():
        raise ValueError(f"{path}: image is all black (every pixel is 0)")
    return ImageData(pixels, bit_depth, alpha)


def read_image(path: PathLike, *, allow_black: bool = False) -> ImageData:
    """Read an image as float32 [H, W, 3] RGB: integer files divided by 255 or 65535 (so in [0, 1]); float
    files (EXR, HDR, float TIFF) as stored, linear and unclipped. Errors as :func:`read_image_native`.
    """
    native = read_image_native(path, allow_black=allow_black)
    pixels = native.pixels.astype(np.float32)
    if native.bit_depth != 32:
        pixels /= np.float32(2**native.bit_depth - 1)
    return ImageData(pixels, native.bit_depth, native.alpha)


class MaskData(NamedTuple):
    """A decoded mask file: ``mask`` [H, W] bool and ``source``, the rule that made it (for logs and reports)."""

    mask: np.ndarray
    source: str


def read_mask_with_source(path: PathLike) -> MaskData:
    """Read a mask file as bool [H, W] and say which rule made it.

    Grey files: value > 0. Colour files: **any** channel > 0 (a red-on-black or colour-coded mask keeps every
    region; the official loader keeps only the first channel OpenCV decodes, blue, so a warning gives both counts
    when the two differ). A varying alpha channel is the mask itself (alpha > 0); a uniform alpha (an opaque PNG)
    is ignored. Raises ValueError for an unreadable or empty mask.
    """
    path = Path(path)
    _check_file(path)
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise ValueError(f"{path}: unreadable or corrupt mask image")
    if raw.ndim == 2 or raw.shape[2] == 1:
        mask, source = raw.reshape(raw.shape[:2]) > 0, "grey value > 0"
    else:
        colour = raw[:, :, :3] if raw.shape[2] >= 3 else raw[:, :, :1]
        alpha = raw[:, :, -1] if raw.shape[2] in (2, 4) else None
        if alpha is not None and alpha.min() != alpha.max():
            mask, source = alpha > 0, "alpha channel > 0"
        else:
            mask = np.any(colour > 0, axis=2)
            same = bool((colour == colour[:, :, :1]).all())
            source = "grey value > 0 (equal colour channels)" if same else "any colour channel > 0"
            if alpha is not None:
                source += "; uniform alpha ignored"
            first = colour[:, :, 0] > 0
            if not same and (first != mask).any():
                _logger.warning("%s: colour mask read as any channel > 0 (%d pixels); the official loader reads "
                                "the first (blue) channel only (%d pixels)", path, int(mask.sum()), int(first.sum()))
    if not mask.any():
        raise ValueError(f"{path}: mask is empty (no non-zero pixel; read as {source})")
    _logger.debug("%s: mask from %s", path, source)
    return MaskData(mask, source)


def read_mask(path: PathLike) -> np.ndarray:
    """Read a mask file as bool [H, W]; the rule is :func:`read_mask_with_source`'s."""
    return read_mask_with_source(path).mask


def decode_normal_map(
    raw: np.ndarray, bit_depth: int, encoding: Literal["unit", "diligent"] = "unit"
) -> np.ndarray:
    """Integer normal-map pixels [H, W, 3] (RGB = n_x, n_y, n_z) -> float32 unit normals [H, W, 3], 0 where invalid.

    ``"unit"``: n = 2 v / max - 1 (official UniPS/GeoUniPS decode, float32 arithmetic as the official loader).
    ``"diligent"``: n = v / 128 - 1 (DiLiGenT's ``Normal_gt.png`` holds ``uint8(round((n + 1) * 128))``).
    Pixels whose decoded length is off unit length by 0.5 or more (e.g. the black background) become 0.
    """
    if bit_depth not in (8, 16):
        raise ValueError(f"normal maps must be 8- or 16-bit integer images, got bit depth {bit_depth}")
    if encoding == "unit":
        normals = 2 * (np.float32(raw) / np.float32(2**bit_depth - 1)) - 1
    elif encoding == "diligent":
        if bit_depth != 8:
            raise ValueError("the 'diligent' normal encoding is 8-bit only")
        normals = np.float32(raw) / np.float32(128.0) - 1
    else:
        raise ValueError(f"unknown normal encoding {encoding!r}; expected 'unit' or 'diligent'")
    norm = np.sqrt(np.sum(normals * normals, axis=2, keepdims=True))
    valid = np.abs(1 - norm) < 0.5
    with np.errstate(invalid="ignore", divide="ignore"):
        normals = np.where(valid, normals / norm, np.float32(0.0))
    return normals.astype(np.float32, copy=False)


def read_normal_map(path: PathLike, encoding: Literal["unit", "diligent"] = "unit") -> np.ndarray:
    """Read a normal-map PNG/TIFF (8/16-bit) as float32 [H, W, 3]; see :func:`decode_normal_map`.
    Float files (EXR, float TIFF) are returned as stored."""
    image = read_image_native(path)
    if image.bit_depth == 32:
        return image.pixels
    return decode_normal_map(image.pixels, image.bit_depth, encoding)


# ----------------------------------------------------------------------------------------------------- writers


def _cv2_write(image_bgr: np.ndarray, target: PathLike) -> Callable[[Path], None]:
    def write(tmp: Path) -> None:
        try:
            written = cv2.imwrite(str(tmp), image_bgr)
        except cv2.error as err:
            raise ValueError(f"{target}: OpenCV could not encode the image ({err})") from err
        if not written:
            raise ValueError(f"{target}: OpenCV could not encode the image")

    return write


def _normals_and_mask(normals: np.ndarray, mask: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    normals = np.asarray(normals, dtype=np.float32)
    if normals.ndim != 3 or normals.shape[2] != 3:
        raise ValueError(f"normals must be [H, W, 3], got {normals.shape}")
    finite = np.isfinite(normals).all(axis=2)
    normals = np.where(finite[:, :, None], normals, np.float32(0.0))
    if mask is None:
        mask = np.any(normals != 0, axis=2)
    else:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != normals.shape[:2]:
            raise ValueError(f"mask shape {mask.shape} does not match normals {normals.shape[:2]}")
    return normals, mask & finite


def encode_normal_map(normals: np.ndarray, mask: np.ndarray | None = None, *, bits: int = 8) -> np.ndarray:
    """Unit normals [H, W, 3] -> uint8/uint16 RGB [H, W, 3] = round(max * (1 + n) / 2), 0 outside ``mask``.

    ``mask`` [H, W] bool defaults to the pixels with a non-zero normal.
    """
    if bits not in (8, 16):
        raise ValueError(f"bits must be 8 or 16, got {bits}")
    normals, mask = _normals_and_mask(normals, mask)
    top = 2**bits - 1
    encoded = np.clip(np.rint(top * (1 + normals) / 2), 0, top).astype(np.uint8 if bits == 8 else np.uint16)
    encoded[~mask] = 0
    return encoded


def write_normal_png(
    path: PathLike, normals: np.ndarray, bits: int = 8, *, mask: np.ndarray | None = None, overwrite: bool = False
) -> Path:
    """Write normals [H, W, 3] as an 8- or 16-bit PNG (file RGB = n_x, n_y, n_z; see :func:`encode_normal_map`)."""
    encoded = encode_normal_map(normals, mask, bits=bits)
    return atomic_write(path, _cv2_write(np.ascontiguousarray(encoded[:, :, ::-1]), path), overwrite=overwrite)


def write_normal_exr(
    path: PathLike, normals: np.ndarray, *, mask: np.ndarray | None = None, overwrite: bool = False
) -> Path:
    """Write normals [H, W, 3] as a float32 EXR with channels R, G, B = n_x, n_y, n_z (0 outside ``mask``).
    Needs the OpenEXR package."""
    openexr = _import_openexr(Path(path))
    normals, mask = _normals_and_mask(normals, mask)
    normals = np.where(mask[:, :, None], normals, np.float32(0.0))
    channels = {name: np.ascontiguousarray(normals[:, :, i]) for i, name in enumerate("RGB")}
    header = {"compression": openexr.ZIP_COMPRESSION, "type": openexr.scanlineimage}

    def write(tmp: Path) -> None:
        with openexr.File(header, channels) as exr_file:
            exr_file.write(str(tmp))

    return atomic_write(path, write, overwrite=overwrite)


def write_normal_npy(
    path: PathLike, normals: np.ndarray, *, mask: np.ndarray | None = None, overwrite: bool = False
) -> Path:
    """Write normals as a float32 ``.npy`` array [H, W, 3] (0 outside ``mask``)."""
    normals, mask = _normals_and_mask(normals, mask)
    normals = np.where(mask[:, :, None], normals, np.float32(0.0))

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as handle:  # a file object, so numpy does not append ".npy" to the temp name
            np.save(handle, normals)

    return atomic_write(path, write, overwrite=overwrite)


def write_mask(path: PathLike, mask: np.ndarray, *, overwrite: bool = False) -> Path:
    """Write a bool mask [H, W] as an 8-bit grey PNG (255 inside, 0 outside), readable by :func:`read_mask`."""
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"mask must be [H, W], got {mask.shape}")
    return atomic_write(path, _cv2_write(np.where(mask, 255, 0).astype(np.uint8), path), overwrite=overwrite)


def write_error_map(
    path: PathLike,
    err_deg: np.ndarray,
    vmax: float = 30.0,
    *,
    mask: np.ndarray | None = None,
    colormap: int = cv2.COLORMAP_JET,
    overwrite: bool = False,
) -> Path:
    """Write an angular-error map [H, W] (degrees) as a colour PNG: 0 deg -> low end, >= ``vmax`` -> high end of
    the OpenCV ``colormap``; black outside ``mask`` (default: finite pixels). Usual ``vmax``: 30 or 90."""
    err = np.asarray(err_deg, dtype=np.float64)
    if err.ndim != 2:
        raise ValueError(f"err_deg must be [H, W], got {err.shape}")
    if not vmax > 0:
        raise ValueError(f"vmax must be positive, got {vmax}")
    valid = np.isfinite(err)
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != err.shape:
            raise ValueError(f"mask shape {mask.shape} does not match err_deg {err.shape}")
        valid &= mask
    levels = np.rint(255 * np.clip(np.where(valid, err, 0) / vmax, 0, 1)).astype(np.uint8)
    colour = cv2.applyColorMap(levels, colormap)
    colour[~valid] = 0
    return atomic_write(path, _cv2_write(colour, path), overwrite=overwrite)


def write_tiled_preview(
    path: PathLike, images: np.ndarray | Sequence[np.ndarray], *, cols: int | None = None, overwrite: bool = False
) -> Path:
    """Tile images [K, H, W, 3] (float in [0, 1], clipped; or uint8) into one 8-bit RGB PNG, row-major,
    ``cols`` per row (default ceil(sqrt(K))); empty cells are black."""
    stack = np.stack([np.asarray(im) for im in images]) if not isinstance(images, np.ndarray) else images
    if stack.ndim != 4 or stack.shape[3] != 3 or stack.shape[0] == 0:
        raise ValueError(f"images must be [K, H, W, 3] with K >= 1, got {stack.shape}")
    if stack.dtype != np.uint8:
        stack = np.rint(255 * np.clip(np.nan_to_num(stack.astype(np.float32)), 0, 1)).astype(np.uint8)
    num, height, width, _ = stack.shape
    cols = cols or math.ceil(math.sqrt(num))
    rows = math.ceil(num / cols)
    tiled = np.zeros((rows * height, cols * width, 3), np.uint8)
    for k in range(num):
        r, c = divmod(k, cols)
        tiled[r * height : (r + 1) * height, c * width : (c + 1) * width] = stack[k]
    return atomic_write(path, _cv2_write(np.ascontiguousarray(tiled[:, :, ::-1]), path), overwrite=overwrite)

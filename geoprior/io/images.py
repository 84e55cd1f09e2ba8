"""Image I/O: reading and writing image files, masks, albedo, error maps and previews.

Readers return RGB arrays ``[H, W, 3]``. Integer files (8/16-bit PNG, JPG, TIFF) are read with OpenCV; OpenEXR
files go through the optional ``OpenEXR`` package (this OpenCV build has no EXR codec); Radiance ``.hdr`` files
use OpenCV's own codec. Every failure raises ``FileNotFoundError`` or ``ValueError`` naming the file.

Writers go through :func:`geoprior.io.atomic.atomic_write`: a unique temporary file in the destination folder,
fsync-ed and published whole (mode from the umask), never replacing an existing file unless ``overwrite=True``.

Normal maps use the UniPS-family convention: files store RGB = (n_x, n_y, n_z) encoded as ``max * (1 + n) / 2``.
In memory normals are in geoprior's frame (x right, y up, z toward the camera); the writers take the ``frame`` a
file is written in (:mod:`geoprior.frames`) and record it in the EXR header (attribute ``normal_frame``), and
:func:`read_normals` converts back. Backgrounds: the encoded zero vector in PNGs (128 / 32768, what the Meshroom
photometric-stereo nodes write; ``background="black"`` writes 0), 0 in float files; the mask goes beside them.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np

from geoprior._moved import moved_names
from geoprior.io.atomic import atomic_write

__all__ = [
    "IMAGE_EXTENSIONS",
    "RGB2GRAY_WEIGHTS",
    "ImageData",
    "MaskData",
    "cv2_writer",
    "check_file",
    "import_openexr",
    "is_image_file",
    "read_image",
    "read_native_with_header",
    "read_image_native",
    "read_mask",
    "read_mask_with_source",
    "write_albedo",
    "write_error_map",
    "write_exr",
    "write_mask",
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
    channels: how many channels the file stores (1 grey ... 4 RGBA); layout: which ones were read, in words.
    """

    pixels: np.ndarray
    bit_depth: int
    alpha: np.ndarray | None
    channels: int = 3
    layout: str = ""


# ----------------------------------------------------------------------------------------------------- readers


def is_image_file(path: Path) -> bool:
    """True for a visible regular file with an image suffix (:data:`IMAGE_EXTENSIONS`): what the readers take."""
    return path.is_file() and path.suffix.lower() in IMAGE_EXTENSIONS and not path.name.startswith(".")


def check_file(path: Path) -> None:
    """FileNotFoundError / ValueError naming ``path`` unless it is a readable file."""
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    if not path.is_file():
        raise ValueError(f"{path}: not a regular file")


def import_openexr(path: Path):
    """The OpenEXR module (core dependency, imported when an EXR is read or written); ImportError naming ``path``."""
    try:
        import OpenEXR  # optional dependency, imported lazily
    except ImportError as err:
        raise ImportError(f"{path}: reading/writing EXR needs the OpenEXR package: pip install OpenEXR") from err
    return OpenEXR


#: EXR channel triples read as a colour or vector image, in order of preference; a layer prefix ("N.X") is allowed.
_EXR_TRIPLES = (("R", "G", "B"), ("X", "Y", "Z"))
#: EXR header attribute holding the camera frame of a normal map (written by :func:`write_normal_exr`).
EXR_FRAME_ATTRIBUTE = "normal_frame"


def _exr_triple(channels: dict[str, np.ndarray]) -> tuple[list[str], str] | None:
    """The names of three channels forming R,G,B or X,Y,Z (optionally under one layer prefix), or None."""
    for triple in _EXR_TRIPLES:
        if all(c in channels for c in triple):
            return list(triple), ""
    for triple in _EXR_TRIPLES:
        prefixes = {name[: -len(triple[0])] for name in channels if name.endswith("." + triple[0])}
        for prefix in sorted(prefixes):
            if all(prefix + c in channels for c in triple):
                return [prefix + c for c in triple], prefix
    return None


def _read_exr(path: Path) -> tuple[np.ndarray, str, dict]:
    """EXR -> (float32 [H, W, C] with C in {1, 2, 3, 4} (RGB[A] / XYZ order), which channels were read, header)."""
    openexr = import_openexr(path)
    try:
        with openexr.File(str(path), separate_channels=True) as exr_file:
            channels = {name: np.asarray(ch.pixels, dtype=np.float32) for name, ch in exr_file.channels().items()}
            header = dict(exr_file.header())
    except Exception as err:  # the binding raises plain RuntimeError/Exception on corrupt files
        raise ValueError(f"{path}: unreadable or corrupt EXR ({err})") from err
    triple = _exr_triple(channels)
    if triple is not None:
        names, prefix = triple
        if prefix + "A" in channels:
            names.append(prefix + "A")
    elif "Y" in channels:
        names = ["Y"] + (["A"] if "A" in channels else [])
    elif len(channels) == 1:
        names = list(channels)
    else:
        raise ValueError(f"{path}: EXR channels {sorted(channels)} are not R,G,B[,A], X,Y,Z or Y[,A]")
    layout = f"EXR channels {', '.join(names)}"
    return np.stack([channels[c] for c in names], axis=-1), layout, header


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


def read_image_native(path: PathLike, *, allow_black: bool = False, allow_nonfinite: bool = False) -> ImageData:
    """Read an image in its stored type: pixels [H, W, 3] RGB uint8, uint16 or float32 (float files unscaled).

    Grayscale files are repeated to 3 channels; an alpha channel becomes ``alpha`` (alpha > 0). EXR files: channels
    R, G, B or X, Y, Z (optionally under one layer prefix), else Y.
    Raises FileNotFoundError if missing, ValueError if unreadable/corrupt, of an unsupported type, holding
    NaN/Inf (unless ``allow_nonfinite``), or all black (unless ``allow_black``).
    """
    return read_native_with_header(Path(path), allow_black=allow_black, allow_nonfinite=allow_nonfinite)[0]


def read_native_with_header(path: Path, *, allow_black: bool, allow_nonfinite: bool) -> tuple[ImageData, dict]:
    """:func:`read_image_native` and the EXR header (empty for other files)."""
    check_file(path)
    header: dict = {}
    if path.suffix.lower() == ".exr":
        raw, layout, header = _read_exr(path)
        bgr = False
    else:
        raw, bgr = cv2.imread(str(path), cv2.IMREAD_UNCHANGED), True
        if raw is None:
            raise ValueError(f"{path}: unreadable or corrupt image (OpenCV could not decode it)")
        count = 1 if raw.ndim == 2 else raw.shape[2]
        layout = {1: "1 channel (grey)", 2: "grey + alpha", 3: "R, G, B", 4: "R, G, B, A"}.get(count, f"{count} ch")
    if raw.dtype in _INT_BITS:
        bit_depth = _INT_BITS[raw.dtype]
    elif raw.dtype in (np.float32, np.float16, np.float64):
        raw = raw.astype(np.float32, copy=False)
        bit_depth = 32
    else:
        raise ValueError(f"{path}: unsupported pixel type {raw.dtype} (expected uint8, uint16 or float)")
    channels = 1 if raw.ndim == 2 else raw.shape[2]
    pixels, alpha = _to_rgb(raw, path, bgr=bgr)
    if bit_depth == 32 and not allow_nonfinite and not np.isfinite(pixels).all():
        raise ValueError(f"{path}: float image holds {int((~np.isfinite(pixels)).sum())} NaN/Inf values")
    if not allow_black and not np.nan_to_num(pixels).any():
        raise ValueError(f"{path}: image is all black (every pixel is 0)")
    return ImageData(pixels, bit_depth, alpha, channels, layout), header


def read_image(path: PathLike, *, allow_black: bool = False) -> ImageData:
    """Read an image as float32 [H, W, 3] RGB: integer files divided by 255 or 65535 (so in [0, 1]); float
    files (EXR, HDR, float TIFF) as stored, linear and unclipped. Errors as :func:`read_image_native`.
    """
    native = read_image_native(path, allow_black=allow_black)
    pixels = native.pixels.astype(np.float32)
    if native.bit_depth != 32:
        pixels /= np.float32(2**native.bit_depth - 1)
    return native._replace(pixels=pixels)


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
    check_file(path)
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


# ----------------------------------------------------------------------------------------------------- writers


def cv2_writer(image_bgr: np.ndarray, target: PathLike) -> Callable[[Path], None]:
    """A writer for :func:`~geoprior.io.atomic.atomic_write`: ``cv2.imwrite`` of ``image_bgr`` (BGR, as OpenCV
    takes it) to the temporary path (its suffix picks the format); failures name ``target``."""
    def write(tmp: Path) -> None:
        try:
            written = cv2.imwrite(str(tmp), image_bgr)
        except cv2.error as err:
            raise ValueError(f"{target}: OpenCV could not encode the image ({err})") from err
        if not written:
            raise ValueError(f"{target}: OpenCV could not encode the image")

    return write


def write_exr(path: PathLike, channels: dict[str, np.ndarray], *, attributes: dict[str, str] | None = None,
              overwrite: bool = False) -> Path:
    """Write float32 planes [H, W] named by ``channels`` as a ZIP-compressed scanline EXR (extra string header
    ``attributes``), atomically. Needs the OpenEXR package."""
    openexr = import_openexr(Path(path))
    planes = {name: np.ascontiguousarray(plane, dtype=np.float32) for name, plane in channels.items()}
    header = {"compression": openexr.ZIP_COMPRESSION, "type": openexr.scanlineimage, **(attributes or {})}

    def write(tmp: Path) -> None:
        with openexr.File(header, planes) as exr_file:
            exr_file.write(str(tmp))

    return atomic_write(path, write, overwrite=overwrite)


def write_mask(path: PathLike, mask: np.ndarray, *, overwrite: bool = False) -> Path:
    """Write a bool mask [H, W] as an 8-bit grey PNG (255 inside, 0 outside), readable by :func:`read_mask`."""
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"mask must be [H, W], got {mask.shape}")
    return atomic_write(path, cv2_writer(np.where(mask, 255, 0).astype(np.uint8), path), overwrite=overwrite)


def write_albedo(
    path: PathLike, albedo: np.ndarray, mask: np.ndarray | None = None, *, bits: int = 8, overwrite: bool = False
) -> Path:
    """Write a linear albedo [H, W, 3] (or [H, W]) float map by suffix, 0 outside ``mask`` [H, W] bool.

    ``.png``: 8- or 16-bit (``bits``), round(max * clip(albedo, 0, 1)), linear (no sRGB curve); ``.exr``: float32
    R, G, B as given (linear, unclipped; needs OpenEXR). NaN/Inf count as background.
    """
    albedo = np.asarray(albedo, dtype=np.float32)
    if albedo.ndim == 2:
        albedo = np.repeat(albedo[:, :, None], 3, axis=2)
    if albedo.ndim != 3 or albedo.shape[2] != 3:
        raise ValueError(f"albedo must be [H, W, 3] or [H, W], got {albedo.shape}")
    keep = np.isfinite(albedo).all(axis=2)
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != albedo.shape[:2]:
            raise ValueError(f"mask shape {mask.shape} does not match albedo {albedo.shape[:2]}")
        keep &= mask
    albedo = np.where(keep[:, :, None], albedo, np.float32(0.0))
    suffix = Path(path).suffix.lower()
    if suffix == ".exr":
        return write_exr(path, {name: albedo[:, :, i] for i, name in enumerate("RGB")}, overwrite=overwrite)
    if suffix != ".png":
        raise ValueError(f"{path}: albedo files must end in .png or .exr")
    if bits not in (8, 16):
        raise ValueError(f"bits must be 8 or 16, got {bits}")
    top = 2**bits - 1
    levels = np.rint(top * np.clip(albedo, 0, 1)).astype(np.uint8 if bits == 8 else np.uint16)
    return atomic_write(path, cv2_writer(np.ascontiguousarray(levels[:, :, ::-1]), path), overwrite=overwrite)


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
    return atomic_write(path, cv2_writer(colour, path), overwrite=overwrite)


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
    return atomic_write(path, cv2_writer(np.ascontiguousarray(tiled[:, :, ::-1]), path), overwrite=overwrite)


#: The normal-map codec and its readers and writers moved to :mod:`geoprior.io.normal_maps` (deprecated here).
__getattr__ = moved_names(__name__)

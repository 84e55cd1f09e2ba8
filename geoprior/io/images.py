"""Image and normal-map I/O.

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

import json
import logging
import math
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Literal, NamedTuple

import cv2
import numpy as np

from geoprior.frames import FRAMES, Frame, convert_normals
from geoprior.io.atomic import atomic_write

__all__ = [
    "IMAGE_EXTENSIONS",
    "RGB2GRAY_WEIGHTS",
    "ImageData",
    "MaskData",
    "NormalMap",
    "cv2_writer",
    "decode_normal_map",
    "encode_normal_map",
    "read_image",
    "read_image_native",
    "read_mask",
    "read_mask_with_source",
    "read_normal_map",
    "read_normals",
    "write_albedo",
    "write_error_map",
    "write_exr",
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
    channels: how many channels the file stores (1 grey ... 4 RGBA); layout: which ones were read, in words.
    """

    pixels: np.ndarray
    bit_depth: int
    alpha: np.ndarray | None
    channels: int = 3
    layout: str = ""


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
    openexr = _import_openexr(path)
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
    return _read_native(Path(path), allow_black=allow_black, allow_nonfinite=allow_nonfinite)[0]


def _read_native(path: Path, *, allow_black: bool, allow_nonfinite: bool) -> tuple[ImageData, dict]:
    """:func:`read_image_native` and the EXR header (empty for other files)."""
    _check_file(path)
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


class NormalMap(NamedTuple):
    """A normal map read by :func:`read_normals`.

    normals: [H, W, 3] float32 in geoprior's frame (x right, y up, z toward the camera); 0 (or NaN/Inf, as stored)
    where the file holds no normal. frame: the file's frame; frame_source: where that came from; layout: what was
    read (file type, channels, encoding), for logs.
    """

    normals: np.ndarray
    frame: str
    frame_source: str
    layout: str


#: Normal files geoprior writes whose frame is recorded in a result.json / surface.json beside them.
_SIDECARS = ("result.json", "surface.json")
NormalEncoding = Literal["offset", "signed", "diligent"]


def _sidecar_frame(path: Path) -> tuple[str, str] | None:
    """(frame, source) from a result.json / surface.json beside ``path`` that lists it among its outputs."""
    for name in _SIDECARS:
        try:
            record = json.loads((path.parent / name).read_text())
        except (OSError, ValueError):
            continue
        if isinstance(record, dict) and isinstance(record.get("frame"), str) and path.name in record.get("outputs", []):
            return record["frame"], f"{path.parent / name}"
    return None


def _load_npy(path: Path) -> np.ndarray:
    _check_file(path)
    try:
        normals = np.load(path, allow_pickle=False)
    except Exception as err:  # numpy raises ValueError / OSError / EOFError on broken files
        raise ValueError(f"{path}: unreadable .npy file ({err})") from None
    if normals.ndim != 3 or normals.shape[2] != 3 or not np.issubdtype(normals.dtype, np.floating):
        raise ValueError(f"{path}: expected a float array [H, W, 3], got {normals.dtype} {normals.shape}")
    return normals.astype(np.float32, copy=False)


def _warn_if_offset(normals: np.ndarray, valid: np.ndarray, path: Path) -> None:
    """Warn when float normals look stored as (n + 1) / 2: every component in [0, 1] and 2 v - 1 of unit length."""
    values = normals[valid].astype(np.float64)
    if len(values) < 3 or values.min() < 0 or values.max() > 1:
        return
    as_is = np.median(np.abs(np.linalg.norm(values, axis=1) - 1))
    shifted = np.median(np.abs(np.linalg.norm(2 * values - 1, axis=1) - 1))
    # DiLiGenT's real GT maps (cat, reading, harvest, ball): stored as n, min component -1 (never checked further);
    # stored as (n + 1) / 2, as_is 0.18-0.20 and shifted < 1e-6: the bounds below sit far from both.
    if shifted < 0.02 and as_is > 0.05:
        _logger.warning(
            "%s: these float normals look stored as (n + 1) / 2 (every component in [0, 1], and 2 v - 1 has unit "
            "length, median off by %.3g); they are read as n itself and renormalised, which tilts every normal. "
            "Pass encoding='offset' (CLI: --encoding offset) to read them as (n + 1) / 2, or store n itself",
            path, shifted)


def read_normals(
    path: PathLike,
    *,
    frame: Frame | None = None,
    default_frame: Frame = "diligent",
    encoding: NormalEncoding | None = None,
    mask: np.ndarray | None = None,
) -> NormalMap:
    """Read a normal map (8/16-bit PNG/TIFF, EXR, float32 ``.npy``) into geoprior's frame -> :class:`NormalMap`.

    encoding: "offset" (the file holds (n + 1) / 2, scaled to the integer maximum: the default for PNG/TIFF),
    "signed" (the file holds n: the default for float files), "diligent" (8-bit ``v / 128 - 1``).
    frame: the file's frame. A frame recorded with the file (the EXR header's ``normal_frame``, or the
    result.json / surface.json beside a file geoprior wrote) is used when ``frame`` is None and must agree with
    it otherwise; without either, ``default_frame``. EXR channels R, G, B or X, Y, Z are the vector's components.
    mask [H, W] bool: non-finite values outside it are background (0). One-channel images are refused; float
    normals that look stored as (n + 1) / 2 give a warning saying how to read them.
    """
    path = Path(path)
    if frame is not None and frame not in FRAMES:
        raise ValueError(f"unknown camera frame {frame!r}; known: {', '.join(FRAMES)}")
    header: dict = {}
    if path.suffix.lower() == ".npy":
        normals, is_float, layout = _load_npy(path), True, "float .npy [H, W, 3]"
    else:
        image, header = _read_native(path, allow_black=True, allow_nonfinite=True)
        if image.channels < 3:
            raise ValueError(f"{path}: a normal map needs three channels (x, y, z); this file has {image.layout} "
                             "(a depth map or a mask?)")
        normals, is_float, layout = image.pixels, image.bit_depth == 32, image.layout
        if not is_float:
            if encoding == "signed":
                raise ValueError(f"{path}: encoding 'signed' is for float files; integer files hold (n + 1) / 2")
            normals = decode_normal_map(normals, image.bit_depth, "diligent" if encoding == "diligent" else "unit")
            layout += f", {image.bit_depth}-bit, " + ("v / 128 - 1" if encoding == "diligent" else "(n + 1) / 2")
    if is_float:
        if encoding == "diligent":
            raise ValueError(f"{path}: encoding 'diligent' is for 8-bit files")
        finite = np.isfinite(normals).all(axis=2)
        if mask is not None and np.shape(mask) != normals.shape[:2]:
            mask = None  # a mask of another size is refused by the caller, naming both files
        if mask is not None:
            mask = np.asarray(mask, dtype=bool)
            normals = np.where((finite | mask)[:, :, None], normals, np.float32(0.0))  # background outside
        if encoding == "offset":
            normals = np.where(np.any(normals != 0, axis=2, keepdims=True), 2 * normals - 1, normals)
            layout += ", (n + 1) / 2"
        else:
            _warn_if_offset(normals, finite & np.any(normals != 0, axis=2) & (True if mask is None else mask), path)
            layout += ", n as stored"
    recorded = header.get(EXR_FRAME_ATTRIBUTE)
    found = (str(recorded.decode() if isinstance(recorded, bytes) else recorded), f"{path} (EXR header)") \
        if recorded is not None else _sidecar_frame(path)
    if found is not None and found[0] not in FRAMES:
        raise ValueError(f"{found[1]}: unknown camera frame {found[0]!r}")
    if found is not None and frame is not None and found[0] != frame:
        raise ValueError(f"{path}: the file is in the {found[0]!r} frame (recorded in {found[1]}), not {frame!r}")
    used, source = found if found is not None else (frame or default_frame, "given" if frame else "default")
    _logger.info("%s: read %s, %s frame (%s)", path, layout, used, source)
    return NormalMap(convert_normals(np.asarray(normals, np.float32), used, "diligent"), used, source, layout)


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


Background = Literal["zero", "black"]


def encode_normal_map(normals: np.ndarray, mask: np.ndarray | None = None, *, bits: int = 8,
                      background: Background = "black") -> np.ndarray:
    """Unit normals [H, W, 3] -> uint8/uint16 RGB [H, W, 3] = round(max * (1 + n) / 2).

    Outside ``mask`` ([H, W] bool, default: the pixels with a non-zero normal): 0 (``background="black"``) or the
    encoded zero vector round(max / 2) = 128 / 32768 (``"zero"``). Both decode to "no normal".
    """
    if bits not in (8, 16):
        raise ValueError(f"bits must be 8 or 16, got {bits}")
    if background not in ("zero", "black"):
        raise ValueError(f"background must be 'zero' or 'black', got {background!r}")
    normals, mask = _normals_and_mask(normals, mask)
    top = 2**bits - 1
    encoded = np.clip(np.rint(top * (1 + normals) / 2), 0, top).astype(np.uint8 if bits == 8 else np.uint16)
    encoded[~mask] = np.rint(top / 2) if background == "zero" else 0
    return encoded


def write_normal_png(
    path: PathLike, normals: np.ndarray, bits: int = 8, *, mask: np.ndarray | None = None, frame: Frame = "diligent",
    background: Background = "zero", overwrite: bool = False
) -> Path:
    """Write normals [H, W, 3] (geoprior's frame) as an 8- or 16-bit PNG in ``frame`` (file RGB = n_x, n_y, n_z;
    background: the encoded zero vector, or 0 with ``background="black"``; see :func:`encode_normal_map`)."""
    encoded = encode_normal_map(convert_normals(np.asarray(normals, np.float32), "diligent", frame), mask,
                                bits=bits, background=background)
    return atomic_write(path, cv2_writer(np.ascontiguousarray(encoded[:, :, ::-1]), path), overwrite=overwrite)


def write_normal_exr(
    path: PathLike, normals: np.ndarray, *, mask: np.ndarray | None = None, frame: Frame = "diligent",
    overwrite: bool = False
) -> Path:
    """Write normals [H, W, 3] (geoprior's frame) as a float32 EXR in ``frame``: channels R, G, B = n_x, n_y, n_z,
    0 outside ``mask``, the frame in the header attribute ``normal_frame``. Needs the OpenEXR package."""
    _import_openexr(Path(path))
    normals, mask = _normals_and_mask(convert_normals(np.asarray(normals, np.float32), "diligent", frame), mask)
    normals = np.where(mask[:, :, None], normals, np.float32(0.0))
    return write_exr(path, {name: normals[:, :, i] for i, name in enumerate("RGB")},
                     attributes={EXR_FRAME_ATTRIBUTE: frame}, overwrite=overwrite)


def write_exr(path: PathLike, channels: dict[str, np.ndarray], *, attributes: dict[str, str] | None = None,
              overwrite: bool = False) -> Path:
    """Write float32 planes [H, W] named by ``channels`` as a ZIP-compressed scanline EXR (extra string header
    ``attributes``), atomically. Needs the OpenEXR package."""
    openexr = _import_openexr(Path(path))
    planes = {name: np.ascontiguousarray(plane, dtype=np.float32) for name, plane in channels.items()}
    header = {"compression": openexr.ZIP_COMPRESSION, "type": openexr.scanlineimage, **(attributes or {})}

    def write(tmp: Path) -> None:
        with openexr.File(header, planes) as exr_file:
            exr_file.write(str(tmp))

    return atomic_write(path, write, overwrite=overwrite)


def write_normal_npy(
    path: PathLike, normals: np.ndarray, *, mask: np.ndarray | None = None, frame: Frame = "diligent",
    overwrite: bool = False
) -> Path:
    """Write normals (geoprior's frame) as a float32 ``.npy`` array [H, W, 3] in ``frame`` (0 outside ``mask``)."""
    normals, mask = _normals_and_mask(convert_normals(np.asarray(normals, np.float32), "diligent", frame), mask)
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

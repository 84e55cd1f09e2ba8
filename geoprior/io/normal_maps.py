"""Normal maps: the one codec (how a file stores a normal) and every reader and writer of normal-map files.

Encodings, named once: ``offset`` (integer files, and float files on request: the file holds (n + 1) / 2 scaled to
the integer maximum, the UniPS-family convention), ``signed`` (float files hold n itself: EXR, ``.npy``, float
TIFF), ``diligent`` (DiLiGenT's 8-bit ``Normal_gt.png``: v / 128 - 1); 8- or 16-bit; EXR channels R, G, B or X, Y,
Z. In memory normals are in geoprior's frame (x right, y up, z toward the camera); the writers take the ``frame`` a
file is written in (:mod:`geoprior.frames`) and record it (EXR header attribute ``normal_frame``; a result.json /
surface.json beside a PNG), and :func:`read_normals` converts back. Backgrounds: the encoded zero vector in PNGs
(128 / 32768; ``background="black"`` writes 0), 0 in float files; the mask goes beside them. Image files
themselves are read and written by :mod:`geoprior.io.images`.
"""

from __future__ import annotations

import json
import logging
import warnings
from pathlib import Path
from typing import Literal, NamedTuple

import numpy as np

from geoprior.frames import FRAMES, Frame, convert_normals
from geoprior.io.atomic import atomic_write
from geoprior.io.images import (
    EXR_FRAME_ATTRIBUTE,
    PathLike,
    check_file,
    cv2_writer,
    import_openexr,
    read_image_native,
    read_native_with_header,
    write_exr,
)

__all__ = ["NormalEncoding", "NormalMap", "decode_normal_map", "decode_vectors", "encode_normal_map",
           "read_normal_file", "read_normal_map", "read_normals", "read_vector_file", "write_normal_exr",
           "write_normal_npy", "write_normal_png"]

_logger = logging.getLogger(__name__)


def decode_vectors(raw: np.ndarray, bit_depth: int, encoding: Literal["offset", "diligent"] = "offset") -> np.ndarray:
    """Integer map pixels [H, W, 3] -> float32 vectors [H, W, 3], not normalised: ``"offset"`` n = 2 v / max - 1
    (the UniPS-family (n + 1) / 2 storage; float32 arithmetic as the official loader), ``"diligent"`` n = v / 128 - 1
    (DiLiGenT's ``Normal_gt.png`` holds ``uint8(round((n + 1) * 128))``, 8-bit only)."""
    if bit_depth not in (8, 16):
        raise ValueError(f"normal maps must be 8- or 16-bit integer images, got bit depth {bit_depth}")
    if encoding == "offset":
        return 2 * (np.float32(raw) / np.float32(2**bit_depth - 1)) - 1
    if encoding == "diligent":
        if bit_depth != 8:
            raise ValueError("the 'diligent' normal encoding is 8-bit only")
        return np.float32(raw) / np.float32(128.0) - 1
    raise ValueError(f"unknown normal encoding {encoding!r}; expected 'offset' or 'diligent'")


def decode_normal_map(
    raw: np.ndarray, bit_depth: int, encoding: Literal["offset", "diligent", "unit"] = "offset"
) -> np.ndarray:
    """Integer normal-map pixels [H, W, 3] (RGB = n_x, n_y, n_z) -> float32 unit normals [H, W, 3], 0 where invalid:
    :func:`decode_vectors`, then pixels whose length is off unit length by 0.5 or more (e.g. the black background)
    become 0. ``"unit"`` is the old name of ``"offset"`` (deprecated)."""
    if encoding == "unit":
        warnings.warn("decode_normal_map(encoding='unit') is now encoding='offset'; 'unit' is removed in geoprior "
                      "0.3.0 (CHANGELOG.md)", FutureWarning, stacklevel=2)
        encoding = "offset"
    normals = decode_vectors(raw, bit_depth, encoding)
    norm = np.sqrt(np.sum(normals * normals, axis=2, keepdims=True))
    valid = np.abs(1 - norm) < 0.5
    with np.errstate(invalid="ignore", divide="ignore"):
        normals = np.where(valid, normals / norm, np.float32(0.0))
    return normals.astype(np.float32, copy=False)


def read_vector_file(path: PathLike, encoding: Literal["offset", "diligent"] = "offset") -> np.ndarray:
    """A vector-map file -> float32 [H, W, 3], not normalised: integer files through :func:`decode_vectors`, float
    files as stored (the training scenes' view and normal maps)."""
    image = read_image_native(path, allow_black=True)
    if image.bit_depth == 32:
        return image.pixels.astype(np.float32)
    return decode_vectors(image.pixels, image.bit_depth, encoding).astype(np.float32)


def read_normal_file(path: PathLike, size: tuple[int, int] | None = None,
                     encoding: Literal["offset", "diligent"] = "offset") -> np.ndarray:
    """A normal-map file -> float32 [H, W, 3]: integer files through :func:`decode_normal_map` (unit, 0 where
    invalid), float files as stored; ``size`` (H, W): the size it must have (ValueError naming the file)."""
    image = read_image_native(path, allow_black=True)
    if size is not None and image.pixels.shape[:2] != tuple(size):
        raise ValueError(f"{path}: normal map size {image.pixels.shape[:2]} differs from the images' {tuple(size)}")
    if image.bit_depth == 32:
        return image.pixels
    return decode_normal_map(image.pixels, image.bit_depth, encoding)


def read_normal_map(path: PathLike, encoding: Literal["unit", "diligent"] = "unit") -> np.ndarray:
    """Deprecated (removed in 0.3.0): :func:`read_normal_file`, or :func:`read_normals` for a file in a frame."""
    warnings.warn("read_normal_map is deprecated: use geoprior.io.normal_maps.read_normal_file (or read_normals); it "
                  "is removed in geoprior 0.3.0 (CHANGELOG.md)", FutureWarning, stacklevel=2)
    return read_normal_file(path, encoding="offset" if encoding == "unit" else encoding)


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
    check_file(path)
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
        image, header = read_native_with_header(path, allow_black=True, allow_nonfinite=True)
        if image.channels < 3:
            raise ValueError(f"{path}: a normal map needs three channels (x, y, z); this file has {image.layout} "
                             "(a depth map or a mask?)")
        normals, is_float, layout = image.pixels, image.bit_depth == 32, image.layout
        if not is_float:
            if encoding == "signed":
                raise ValueError(f"{path}: encoding 'signed' is for float files; integer files hold (n + 1) / 2")
            normals = decode_normal_map(normals, image.bit_depth, "diligent" if encoding == "diligent" else "offset")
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
    import_openexr(Path(path))
    normals, mask = _normals_and_mask(convert_normals(np.asarray(normals, np.float32), "diligent", frame), mask)
    normals = np.where(mask[:, :, None], normals, np.float32(0.0))
    return write_exr(path, {name: normals[:, :, i] for i, name in enumerate("RGB")},
                     attributes={EXR_FRAME_ATTRIBUTE: frame}, overwrite=overwrite)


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

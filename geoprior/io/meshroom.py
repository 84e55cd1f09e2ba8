"""The files of Meshroom's two photometric-stereo writers, so geoprior can stand in either node of a graph.

Two writers, named for the node they match (file names ``<view>_...``; with ``--sfm`` the view is the pose id):

- ``meshroom-plugin``: the meshroomHub nodes (github.com/meshroomHub/mrSDMUniPS, ``meshroom/SDM-UniPS/SDM-UniPS.py``:
  outputs ``<POSE_ID>_normals.exr``, ``<POSE_ID>_albedo.png``, ``moveResultsToMeshroomOutput``): camera-frame
  normals, OpenGL axes by default; ``_normals.png`` is 16-bit ``trunc(65535 * (n + 1) / 2)`` (background the
  truncated zero vector, 32767), ``_normals.exr`` float32, ``_albedo.png`` 16-bit linear.
- ``alicevision``: AliceVision's PhotometricStereo node (github.com/alicevision/AliceVision,
  ``src/aliceVision/photometricStereo/photometricDataIO.cpp``, ``writePSResults`` and ``convertNormalMap2png``):
  ``_normals.exr`` float32 in AliceVision's camera frame (OpenCV axes: x right, y down, z forward), ``_normals.png``
  8-bit false colour R = floor(255 (n_x + 1) / 2), G = -floor(255 (n_y + 1) / 2), B = -floor(255 n_z), each stored
  in an unsigned byte (so modulo 256, as the C++ conversion wraps on the machines it runs on), black where there
  is no normal; ``_albedo.exr`` float32 and ``_albedo.png``.

Both write ``_mask.png`` and, as both nodes do for ``normalMaps.sfm``, ``_normals_w.exr``: the normals in the
world frame of the SfMData pose (``R^T n`` in OpenCV axes, R the pose's world -> camera rotation), or the camera
frame when no pose is known (AliceVision writes it then too).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from geoprior.frames import convert_normals
from geoprior.io.atomic import atomic_write
from geoprior.io.images import cv2_writer, write_albedo, write_exr, write_mask
from geoprior.io.normal_maps import write_normal_exr

__all__ = ["MESHROOM_WRITERS", "alicevision_png", "plugin_png16", "world_normals", "write_meshroom_files"]

#: Layout name -> the SfMData files it writes beside the images: file name -> the suffix its views point to.
MESHROOM_WRITERS: dict[str, dict[str, str]] = {
    "meshroom-plugin": {"normalMaps.sfm": "_normals_w.exr", "albedoMaps.sfm": "_albedo.png"},
    "alicevision": {"normalMaps.sfm": "_normals_w.exr", "albedoMaps.sfm": "_albedo.exr",
                    "normalMapsPNG.sfm": "_normals_w.png"},
}


def _unit_and_mask(normals: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    mask = np.asarray(mask, bool) & np.isfinite(normals).all(-1) & (np.abs(normals).sum(-1) > 0)
    return np.where(mask[..., None], normals, 0).astype(np.float64), mask


def plugin_png16(normals: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """meshroomHub's PNG16: normals [H, W, 3] in the file's frame -> uint16 RGB trunc(65535 (n + 1) / 2), the
    truncated zero vector (32767) outside ``mask``."""
    n, mask = _unit_and_mask(normals, mask)
    return np.clip(np.trunc(65535 * (n + 1) / 2), 0, 65535).astype(np.uint16)


def alicevision_png(normals_opencv: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """AliceVision's false-colour PNG (``convertNormalMap2png``): normals [H, W, 3] in its camera frame (OpenCV
    axes) -> uint8 RGB, modulo 256 as its unsigned bytes store them; 0 where there is no normal."""
    n, mask = _unit_and_mask(normals_opencv, mask)
    rgb = np.stack([np.floor(255 * (n[..., 0] + 1) / 2), -np.floor(255 * (n[..., 1] + 1) / 2),
                    -np.floor(255 * n[..., 2])], axis=-1)
    rgb = np.mod(rgb.astype(np.int64), 256).astype(np.uint8)
    rgb[~mask] = 0
    return rgb


def world_normals(normals: np.ndarray, rotation: np.ndarray | None) -> np.ndarray:
    """Normals [H, W, 3] in geoprior's frame -> the SfMData world frame: ``R^T n`` with n in OpenCV camera axes
    (``rotation`` R: world -> camera); without a pose, the OpenCV camera frame itself."""
    cv = convert_normals(np.asarray(normals, np.float32), "diligent", "opencv")
    return cv if rotation is None else (cv @ np.asarray(rotation, np.float64)).astype(np.float32)


def _png(path: Path, rgb: np.ndarray) -> Path:
    return atomic_write(path, cv2_writer(np.ascontiguousarray(rgb[:, :, ::-1]), path))


def write_meshroom_files(folder: Path, view: str, normals: np.ndarray, mask: np.ndarray, *, writer: str,
                         frame: str, albedo: np.ndarray | None = None, rotation: np.ndarray | None = None,
                         exr: bool = True) -> list[Path]:
    """Write one view's files of ``writer`` (a key of :data:`MESHROOM_WRITERS`) into ``folder`` -> their paths.

    normals [H, W, 3] in geoprior's frame; mask [H, W] bool; albedo [H, W, 3] linear or None; frame: the camera
    frame of the plugin's files (alicevision's are always OpenCV); rotation: the pose's world -> camera [3, 3]."""
    mask = np.asarray(mask, bool)
    stem = folder / view
    written = []
    if writer == "meshroom-plugin":
        in_frame = convert_normals(np.asarray(normals, np.float32), "diligent", frame)
        written.append(_png(Path(f"{stem}_normals.png"), plugin_png16(in_frame, mask)))
        if exr:
            written.append(write_normal_exr(f"{stem}_normals.exr", normals, mask=mask, frame=frame))
    elif writer == "alicevision":
        written.append(write_normal_exr(f"{stem}_normals.exr", normals, mask=mask, frame="opencv"))
        cv = convert_normals(np.asarray(normals, np.float32), "diligent", "opencv")
        written.append(_png(Path(f"{stem}_normals.png"), alicevision_png(cv, mask)))
    else:
        raise ValueError(f"unknown Meshroom writer {writer!r}; known: {', '.join(MESHROOM_WRITERS)}")
    world = np.where(mask[..., None], world_normals(normals, rotation), np.float32(0))
    if exr:
        written.append(write_exr(f"{stem}_normals_w.exr", {c: world[..., i] for i, c in enumerate("RGB")}))
    if writer == "alicevision":
        written.append(_png(Path(f"{stem}_normals_w.png"), alicevision_png(world, mask)))
    written.append(write_mask(Path(f"{stem}_mask.png"), mask))
    if albedo is not None:
        written.append(write_albedo(Path(f"{stem}_albedo.png"), albedo, mask, bits=16))
        if writer == "alicevision":
            written.append(write_albedo(Path(f"{stem}_albedo.exr"), albedo, mask))
    return written

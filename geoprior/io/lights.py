"""Writing recovered lights: ``lights.json`` (direction, intensity and ambient per image) and RTI's ``.lp`` file.

Both take light vectors [K, 3] (direction x intensity, NaN for an image without a light) in geoprior's frame
(DiLiGenT: x right, y up, z toward the camera) and write them in the frame asked for (:mod:`geoprior.frames`).
Intensities are relative: one common factor, the mean over the images with a light = 1. The ``.lp`` file is
RTI's light-position list (RTIBuilder, Relight): the count N on the first line, then ``filename x y z`` per
image (unit directions); images without a light are left out of it (N counts the lines written).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from geoprior.frames import Frame, convert_frame
from geoprior.io.atomic import atomic_write_text
from geoprior.io.images import PathLike

__all__ = ["lights_record", "write_lights_json", "write_lp"]


def _check(lights: np.ndarray, names: Sequence[str]) -> np.ndarray:
    lights = np.asarray(lights, dtype=np.float64)
    if lights.ndim != 2 or lights.shape[1] != 3 or len(lights) != len(names):
        raise ValueError(f"lights must be [K, 3] with one name per row, got {lights.shape} for {len(names)} names")
    return lights


def lights_record(lights: np.ndarray, names: Sequence[str], *, frame: Frame = "diligent",
                  ambient: np.ndarray | None = None) -> dict[str, Any]:
    """The content of ``lights.json`` for light vectors [K, 3] (geoprior's frame) of the images ``names`` [K]:
    {"frame", "intensity_scale": "relative ...", "images": [{"file", "direction" [3] unit (None without a
    light), "intensity", "ambient"}]}; ``ambient`` [K] in the same units as the intensities (None: not fitted)."""
    lights = _check(lights, names)
    found = np.isfinite(lights).all(axis=1) & (np.linalg.norm(np.nan_to_num(lights), axis=1) > 0)
    norms = np.linalg.norm(np.where(found[:, None], lights, 0.0), axis=1)
    scale = float(norms[found].mean()) if found.any() else 1.0
    directions = convert_frame(np.where(found[:, None], lights / np.maximum(norms, 1e-12)[:, None], 0.0),
                               "diligent", frame)
    rows = []
    for k, name in enumerate(names):
        rows.append({"file": str(name),
                     "direction": [float(v) for v in directions[k]] if found[k] else None,
                     "intensity": float(norms[k] / scale) if found[k] else None,
                     "ambient": float(ambient[k] / scale) if ambient is not None and np.isfinite(ambient[k])
                     else None})
    return {"frame": frame, "intensity_scale": "relative: the mean intensity over the images with a light is 1",
            "images": rows}


def write_lights_json(path: PathLike, lights: np.ndarray, names: Sequence[str], *, frame: Frame = "diligent",
                      ambient: np.ndarray | None = None, overwrite: bool = False) -> Path:
    """Write :func:`lights_record` to ``path`` atomically; returns the path."""
    record = lights_record(lights, names, frame=frame, ambient=ambient)
    return atomic_write_text(path, json.dumps(record, indent=2) + "\n", overwrite=overwrite)


def write_lp(path: PathLike, lights: np.ndarray, names: Sequence[str], *, frame: Frame = "diligent",
             overwrite: bool = False) -> Path:
    """Write RTI's ``.lp`` list to ``path`` atomically: N, then ``filename x y z`` (unit direction in ``frame``)
    for each of the N images with a light; returns the path."""
    lights = _check(lights, names)
    found = np.isfinite(lights).all(axis=1) & (np.linalg.norm(np.nan_to_num(lights), axis=1) > 0)
    directions = convert_frame(lights[found] / np.linalg.norm(lights[found], axis=1, keepdims=True), "diligent",
                               frame)
    chosen = [str(name) for name, ok in zip(names, found) if ok]
    if any(any(c.isspace() for c in name) for name in chosen):
        raise ValueError("an .lp file separates fields by spaces: image names must not contain white space")
    lines = [str(len(chosen))] + [f"{name} {x:.6f} {y:.6f} {z:.6f}" for name, (x, y, z) in zip(chosen, directions)]
    return atomic_write_text(path, "\n".join(lines) + "\n", overwrite=overwrite)

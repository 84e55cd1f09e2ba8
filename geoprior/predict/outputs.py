"""One predicted object on disk: its layout's files, error maps, preview, lights and result.json, committed as ours.

``geoprior predict`` builds each result in a staging folder next to ``OUT/<object>/`` with
:func:`write_object_files`, adds its surface when asked, and publishes it with :func:`commit_result`: result.json (the
manifest: every file the result wrote) first, then the folder swapped in atomically with a user's own files carried
over, then a shared layout's files moved into their folders (:mod:`geoprior.io.ownership`). ``result`` is the
:class:`~geoprior.eval.runner.ObjectResult` of one run (normals, mask, indices, error maps, the shading stage).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from geoprior.io.atomic import atomic_write_text, commit_folder
from geoprior.io.images import write_error_map, write_tiled_preview
from geoprior.io.layouts import layout_frame, write_layout
from geoprior.io.lights import write_lights_json, write_lp
from geoprior.io.objects import PSObject
from geoprior.io.ownership import PENDING, RESULT_FILE, carry_foreign, check_shared_targets, publish_pending
from geoprior.shading import THRESHOLDS

__all__ = ["ObjectFiles", "commit_result", "preview_stack", "shading_record", "surface_summary",
           "write_object_files"]

#: Longest side of the tiled preview of the images used.
PREVIEW_SIDE = 256


@dataclass(frozen=True)
class ObjectFiles:
    """How one object's files are written: ``layout`` and ``frame`` (:func:`~geoprior.io.layouts.layout_frame`),
    extra normal ``formats``, ``intrinsics`` [3, 3] for bini's K.txt, ``rotation`` [3, 3] (an SfMData pose's world ->
    camera) for the Meshroom layouts' world normals, and ``shared``: whether the layout's files go to folders every
    object shares (rnb-neus2's, or the flat output of ``--sfm``) rather than the object's own."""

    layout: str = "ours"
    frame: str | None = None
    formats: tuple[str, ...] = ()
    intrinsics: np.ndarray | None = None
    rotation: np.ndarray | None = None
    shared: bool = False


def preview_stack(obj: PSObject, indices: np.ndarray) -> np.ndarray:
    """The chosen images [k, h, w, 3], scaled to [0, 1] by their common maximum and shrunk to at most 256 px."""
    images = obj.images[indices]
    peak = float(images.max()) or 1.0
    H, W = images.shape[1:3]
    scale = min(1.0, PREVIEW_SIDE / max(H, W))
    size = (max(1, round(W * scale)), max(1, round(H * scale)))
    return np.stack([cv2.resize(im / peak, size, interpolation=cv2.INTER_AREA) for im in images])


def shading_record(mode: str | None, stage: Any) -> dict[str, Any]:
    """What the shading stage did, in result.json: its mode, whether its normals were kept, the outcome ("applied",
    "detail": the network's frame with the shading's detail, or "network"), why (the statistic that decided), the
    statistics it read and the bounds of its rule."""
    if stage is None:
        return {"mode": mode or "off", "applied": False, "outcome": "network", "reason": "shading off"}
    return {"mode": mode, "applied": bool(stage.applied), "outcome": stage.outcome, "reason": stage.reason,
            "statistics": stage.statistics,
            "thresholds": dict(getattr(stage, "thresholds", THRESHOLDS)), "albedo": stage.albedo is not None}


def surface_summary(record: dict[str, Any] | None) -> dict[str, Any] | None:
    """The surface part of result.json: what ran, or the error that failed it (None without a surface)."""
    if record is None:
        return None
    if "error" in record:
        return {"error": record["error"]}
    return {k: record[k] for k in ("method", "scheme", "iterations", "energy", "time_s")}


def write_object_files(folder: Path, view: str, obj: PSObject, result: Any, files: ObjectFiles) -> list[str]:
    """Write one result's files into the staging ``folder`` -> their paths relative to the final object folder
    (``../normal/000.png`` for a shared layout's). ``view``: the name of its files in the layout."""
    stage = result.refinement
    albedo = stage.albedo if stage is not None else None  # None unless the stage applied
    frame = layout_frame(files.layout, files.frame)
    pending = folder / PENDING
    if files.shared:  # wait in .pending until result.json, which records them, is in place
        pending.mkdir(exist_ok=True)
    written = [f"../{Path(p).relative_to(pending).as_posix()}" if Path(p).is_absolute() else p
               for p in write_layout(folder, view, result.normals, result.mask, layout=files.layout,
                                     frame=files.frame, formats=files.formats, albedo=albedo,
                                     root=pending if files.shared else None, intrinsics=files.intrinsics,
                                     rotation=files.rotation)]
    if result.error is not None:
        written.append(write_error_map(folder / "error.png", result.error, 90.0, mask=result.eval_mask).name)
        written.append(write_error_map(folder / "error30.png", result.error, 30.0, mask=result.eval_mask).name)
    written.append(write_tiled_preview(folder / "inputs.png", preview_stack(obj, result.indices)).name)
    if stage is not None and stage.applied and getattr(stage, "lights", None) is not None:  # in the output's frame
        names = [obj.files[i].name for i in result.indices] if obj.files else [str(i) for i in result.indices]
        ambient = np.asarray(stage.statistics.get("ambient", np.zeros(len(names))), dtype=np.float64)
        written.append(write_lights_json(folder / "lights.json", stage.lights, names, frame=frame,
                                         ambient=ambient).name)
        written.append(write_lp(folder / "lights.lp", stage.lights, names, frame=frame).name)
    return written


def commit_result(folder: Path, dest: Path, record: dict[str, Any], owned: set[str] | None) -> None:
    """Publish the staging ``folder`` as ``dest``: result.json (``record``, whose ``outputs`` lists every file) written
    into it, a shared layout's targets checked to be absent or ours, a user's files in ``dest`` carried over, the
    folder swapped in atomically, then the shared files moved out of ``.pending``. ``owned``: what the earlier
    result in ``dest`` recorded (None: no earlier result)."""
    atomic_write_text(folder / RESULT_FILE, json.dumps(record, indent=2) + "\n")
    check_shared_targets(dest, record["outputs"], owned)
    if owned is not None:
        carry_foreign(dest, folder, owned)  # a user's own files in OUT/<object>/ stay, byte for byte
    commit_folder(folder, dest, overwrite=owned is not None)
    publish_pending(dest)

"""AliceVision's SfMData JSON (``.sfm``): the poses and views of a Meshroom graph, in and out.

Read as AliceVision's own reader does (``src/aliceVision/sfmDataIO/jsonIO.cpp`` and ``jsonIO.hpp``,
github.com/alicevision/AliceVision): every value may be a string; ``views`` hold ``viewId``, ``poseId``,
``intrinsicId``, ``path``, ``width``, ``height``; ``intrinsics`` hold the focal length as ``pxFocalLength`` (file
version < 1.2.0: one number; < 1.2.2: [fx, fy]) or ``focalLength`` in mm with ``sensorWidth`` (default 36) and
``pixelRatio`` (before 1.2.5 it held fx / fy, from 1.2.5 on fy / fx), and ``principalPoint`` (from 1.2.1 relative
to the image centre, before that to the top-left corner); ``poses`` hold ``pose.transform.rotation`` (9 numbers,
Eigen's column-major order: ``saveMatrix`` writes ``matrix(i)``) and ``center``: a camera sees world point X at
R (X - C), camera axes x right, y down, z forward (OpenCV's).

A photometric-stereo capture is one pose seen under many lights: the views sharing a ``poseId`` are one object,
and the view whose id is the pose id stands for it in the outputs (as the PhotometricStereo node and the
meshroomHub nodes do). :func:`write_view_sfm` writes the SfMData that lists one view per pose with its path set to
an output image, keeping intrinsics and poses (the nodes' ``VIEWS | INTRINSICS | EXTRINSICS``).
"""

from __future__ import annotations

import copy
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from geoprior.io.atomic import atomic_write_text

__all__ = ["SfmPose", "read_sfm", "sfm_version", "write_view_sfm"]


@dataclass(frozen=True)
class SfmPose:
    """One pose of an SfMData file: the images taken from it, under one light each.

    view_ids / images: in the file's view order. representative: the view whose id is the pose id (else the first).
    intrinsics: [3, 3] pixel matrix of the representative view's camera, or None. rotation: [3, 3] world -> camera
    (camera axes x right, y down, z forward), center: [3] in the world, or None when the pose is unknown.
    """

    pose_id: str
    view_ids: tuple[str, ...]
    images: tuple[Path, ...]
    representative: str
    intrinsics: np.ndarray | None
    rotation: np.ndarray | None
    center: np.ndarray | None


def sfm_version(data: dict[str, Any]) -> tuple[int, int, int]:
    """The file version (major, minor, revision); (1, 0, 0) when absent, as the oldest files have none."""
    raw = data.get("version", [1, 0, 0])
    try:
        major, minor, revision = (int(float(v)) for v in raw)
    except (TypeError, ValueError):
        raise ValueError(f"SfMData version must be three numbers, got {raw!r}") from None
    return major, minor, revision


def _number(tree: dict[str, Any], key: str, where: str, default: float | None = None) -> float:
    if key not in tree:
        if default is None:
            raise ValueError(f"{where}: no {key!r}")
        return default
    try:
        return float(tree[key])
    except (TypeError, ValueError):
        raise ValueError(f"{where}: {key!r} is not a number: {tree[key]!r}") from None


def _numbers(tree: dict[str, Any], key: str, count: int, where: str) -> np.ndarray:
    values = tree.get(key)
    if not isinstance(values, list) or len(values) != count:
        raise ValueError(f"{where}: {key!r} must be a list of {count} numbers, got {values!r}")
    try:
        return np.array([float(v) for v in values], np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: {key!r} holds a value that is not a number: {values!r}") from None


def _intrinsic_matrix(tree: dict[str, Any], version: tuple[int, int, int], where: str) -> np.ndarray:
    """[3, 3] pixel K of one intrinsic, by AliceVision's own version rules."""
    width, height = _number(tree, "width", where), _number(tree, "height", where)
    if version < (1, 2, 0):
        fx = fy = _number(tree, "pxFocalLength", where)
    elif version < (1, 2, 2):
        fx, fy = _numbers(tree, "pxFocalLength", 2, where)
    else:
        fx = _number(tree, "focalLength", where) / _number(tree, "sensorWidth", where, 36.0) * width
        ratio = _number(tree, "pixelRatio", where, 1.0)
        focal_ratio = ratio if version < (1, 2, 5) else 1.0 / ratio  # the field changed meaning at 1.2.5
        fy = fx / focal_ratio
    cx, cy = _numbers(tree, "principalPoint", 2, where)
    if version >= (1, 2, 1):  # relative to the image centre
        cx, cy = cx + width / 2, cy + height / 2
    if not (fx > 0 and fy > 0):
        raise ValueError(f"{where}: focal length must be positive, got fx={fx}, fy={fy}")
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def read_sfm(path: str | os.PathLike[str]) -> tuple[list[SfmPose], dict[str, Any]]:
    """The poses of an SfMData JSON file (in order of first appearance) and the parsed file (for
    :func:`write_view_sfm`). Relative image paths are taken from the file's folder. Raises ValueError naming the
    file for anything AliceVision's reader would not take, and for a view whose image does not exist."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: cannot read the SfMData file ({err})") from None
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not an SfMData JSON file ({err})") from None
    if not isinstance(data, dict) or not isinstance(data.get("views"), list) or not data["views"]:
        raise ValueError(f"{path}: an SfMData file needs a non-empty 'views' list")
    version = sfm_version(data)
    intrinsics = {}
    for k, tree in enumerate(data.get("intrinsics") or []):
        where = f"{path}: intrinsics[{k}]"
        if not isinstance(tree, dict) or "intrinsicId" not in tree:
            raise ValueError(f"{where}: no 'intrinsicId'")
        intrinsics[str(tree["intrinsicId"])] = _intrinsic_matrix(tree, version, where)
    poses = {}
    for k, tree in enumerate(data.get("poses") or []):
        where = f"{path}: poses[{k}]"
        transform = (tree.get("pose") or {}).get("transform") if isinstance(tree, dict) else None
        if not isinstance(transform, dict) or "poseId" not in tree:
            raise ValueError(f"{where}: needs 'poseId' and 'pose.transform'")
        rotation = _numbers(transform, "rotation", 9, where).reshape(3, 3, order="F")  # Eigen: column-major
        if not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-5):
            raise ValueError(f"{where}: 'rotation' is not a rotation matrix")
        poses[str(tree["poseId"])] = (rotation, _numbers(transform, "center", 3, where))
    groups: dict[str, list[tuple[str, Path, str | None]]] = {}
    for k, view in enumerate(data["views"]):
        where = f"{path}: views[{k}]"
        if not isinstance(view, dict) or "viewId" not in view or "path" not in view:
            raise ValueError(f"{where}: needs 'viewId' and 'path'")
        pose_id = str(view.get("poseId", view["viewId"]))
        image = Path(view["path"])
        image = image if image.is_absolute() else path.parent / image
        if not image.is_file():
            raise ValueError(f"{where}: image {image} does not exist")
        intrinsic = str(view["intrinsicId"]) if "intrinsicId" in view else None
        if intrinsic is not None and intrinsic not in intrinsics:
            raise ValueError(f"{where}: intrinsicId {intrinsic} is not in 'intrinsics'")
        groups.setdefault(pose_id, []).append((str(view["viewId"]), image, intrinsic))
    found = []
    for pose_id, views in groups.items():
        ids = tuple(v for v, _, _ in views)
        representative = pose_id if pose_id in ids else ids[0]
        intrinsic = next(i for v, _, i in views if v == representative)
        rotation, center = poses.get(pose_id, (None, None))
        found.append(SfmPose(pose_id, ids, tuple(p for _, p, _ in views), representative,
                             intrinsics.get(intrinsic) if intrinsic else None, rotation, center))
    return found, data


def write_view_sfm(data: dict[str, Any], path: str | os.PathLike[str], images: dict[str, str | os.PathLike[str]],
                   poses: Sequence[SfmPose]) -> Path:
    """Write ``data`` (a parsed SfMData) as ``path`` with one view per pose of ``poses`` (its representative), whose
    image path is ``images[pose_id]``; intrinsics and poses kept, structure left out. Atomic."""
    keep = {pose.representative: pose.pose_id for pose in poses if pose.pose_id in images}
    out = {key: copy.deepcopy(value) for key, value in data.items() if key not in ("structure", "controlPoints")}
    views = []
    for view in data["views"]:
        pose_id = keep.get(str(view["viewId"]))
        if pose_id is not None and str(view.get("poseId", view["viewId"])) == pose_id:
            views.append({**copy.deepcopy(view), "path": str(images[pose_id])})
    out["views"] = views
    return atomic_write_text(path, json.dumps(out, indent=4) + "\n", overwrite=True)

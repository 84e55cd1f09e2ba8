"""A surface's files as one set: what ``geoprior integrate`` and ``predict --surface`` write, and publishing them.

OUT/depth.npy, depth.exr, depth.png, K.txt (perspective), mesh.ply (and mesh.obj on request), preview.png and
surface.json (what ran, the frame, the depth PNG's encoding). Depth is along the optical axis whatever the frame;
mesh vertices and normals are in the frame asked for.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from geoprior.io.atomic import atomic_write_text, publish_file
from geoprior.surface.integrate import Surface
from geoprior.surface.writers import (
    depth_png_levels,
    write_depth_exr,
    write_depth_npy,
    write_depth_png,
    write_intrinsics,
    write_mesh_obj,
    write_mesh_ply,
    write_preview,
)

__all__ = ["OPTIONAL_FILES", "SURFACE_FILES", "publish_surface", "write_surface_outputs"]

SURFACE_FILES = ("depth.npy", "depth.exr", "depth.png", "mesh.ply", "preview.png", "surface.json")

#: Files written only with some options (--obj; a perspective camera).
OPTIONAL_FILES = ("mesh.obj", "K.txt")


def write_surface_outputs(folder: Path, surface: Surface, colors: np.ndarray | None = None, *, obj: bool = False,
                          extra: dict[str, Any] | None = None, frame: str = "diligent") -> list[str]:
    """Write the surface files into ``folder`` (normally a temporary one); returns their names.

    Mesh vertices and normals are written in camera frame ``frame``; depth is the same in every frame; a
    perspective camera's matrix goes to K.txt."""
    mesh = surface.mesh(colors)
    write_depth_npy(folder / "depth.npy", surface)
    write_depth_exr(folder / "depth.exr", surface)
    write_depth_png(folder / "depth.png", surface)
    names = list(SURFACE_FILES[:3])
    if surface.camera.kind == "perspective":
        names.append(write_intrinsics(folder / "K.txt", surface.camera).name)
    write_mesh_ply(folder / "mesh.ply", mesh.in_frame(frame))
    names.append("mesh.ply")
    if obj:
        write_mesh_obj(folder / "mesh.obj", mesh.in_frame(frame))
        names.append("mesh.obj")
    write_preview(folder / "preview.png", mesh)
    names += ["preview.png", "surface.json"]
    _, lo, hi = depth_png_levels(surface)
    record = {**surface.to_json(), **(extra or {}),
              "frame": frame,
              "mesh": {"vertices": len(mesh.vertices), "faces": len(mesh.faces), "colors": mesh.colors is not None,
                       "frame": frame},
              "depth_png": {"encoding": "0 outside the mask, else 1 + 65534 * (nearness - lo) / (hi - lo)",
                            "nearness": "height" if surface.camera.kind == "orthographic" else "-depth",
                            "lo": lo, "hi": hi},
              "outputs": names}
    atomic_write_text(folder / "surface.json", json.dumps(record, indent=2, allow_nan=False) + "\n")
    return names


def publish_surface(tmp: Path, out: Path, names: list[str], overwrite: bool) -> None:
    """Move the finished files from ``tmp`` (inside ``out``) into ``out``, file by file; with ``overwrite``, files
    an earlier surface.json listed that this run did not write (mesh.obj, K.txt) are removed, nothing else."""
    try:
        earlier = json.loads((out / "surface.json").read_text()).get("outputs", [])
    except (OSError, ValueError, AttributeError):
        earlier = []
    for name in names:
        publish_file(tmp / name, out / name, overwrite)
    for name in set(earlier) & set(OPTIONAL_FILES) - set(names):
        (out / name).unlink(missing_ok=True)

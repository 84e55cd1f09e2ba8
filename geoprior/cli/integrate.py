"""``geoprior integrate``: a normal map -> depth, mesh and preview (its surface options: :mod:`geoprior.cli.common`).

The files written are :mod:`geoprior.surface.outputs`'s. Depth is along the optical axis whatever the frame; mesh
vertices and normals are in ``--frame`` (with ``opencv``, a perspective mesh's vertices are exactly K's pinhole
back-projection of depth.npy).
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
from pathlib import Path

from geoprior.errors import UsageError
from geoprior.frames import FRAMES
from geoprior.io.images import read_image, read_mask
from geoprior.io.normal_maps import read_normals
from geoprior.io.ownership import overlap
from geoprior.surface.outputs import SURFACE_FILES, publish_surface, write_surface_outputs
from geoprior.surface.projection import check_focal

from .common import add_surface_options, camera_from_args, integrate_with_progress

__all__ = ["register"]


def _check_output(out: Path, inputs: list[Path], names: list[str], overwrite: bool) -> None:
    """Refuse, before anything runs or is written, an output folder that is a file, contains an input, or holds
    files of ours (without --overwrite)."""
    if out.exists() and not out.is_dir():
        raise UsageError(f"{out}: output path exists and is not a folder")
    for path in inputs:
        if overlap(out, path.parent) in ("is", "contains"):  # compared by identity: links and case hide nothing
            raise UsageError(f"{out}: the output folder contains the input {path}; write the surface to another folder "
                             "(-o), so that no input is replaced")
    existing = [name for name in names if (out / name).exists()]
    if existing and not overwrite:
        raise UsageError(f"{out}: holds {', '.join(existing)} already; pass --overwrite to replace these files "
                         "(other files in the folder are left alone)")


def _cmd_integrate(args: argparse.Namespace) -> int:
    if args.focal is not None:
        try:
            check_focal(args.focal)  # before anything is read or written
        except ValueError as err:
            raise UsageError(str(err)) from None
    out = Path(args.output)
    inputs = [Path(p) for p in (args.normals, args.mask, args.colors, args.intrinsics) if p]
    perspective = bool(args.intrinsics) or args.focal is not None
    planned = list(SURFACE_FILES) + (["mesh.obj"] if args.obj else []) + (["K.txt"] if perspective else [])
    _check_output(out, inputs, planned, args.overwrite)
    mask = read_mask(args.mask) if args.mask else None
    normal_map = read_normals(args.normals, frame=args.input_frame, default_frame=args.frame, mask=mask,
                              encoding=args.encoding)
    colors = read_image(args.colors, allow_black=True).pixels if args.colors else None
    camera = camera_from_args(args, normal_map.normals.shape[:2])
    try:
        surface = integrate_with_progress(normal_map.normals, mask, camera, args, source=str(args.normals),
                                          mask_source=str(args.mask) if args.mask else "mask",
                                          back_facing="clamp" if args.clamp_back_facing else "error")
    except ValueError as err:
        if "face away" not in str(err):
            raise
        raise ValueError(f"{err}. The input was read in the {normal_map.frame} frame ({normal_map.frame_source}); "
                         "pass --input-frame if it is in another") from None
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out, prefix=".geoprior-integrate-"))
    try:
        extra = {"normals": str(args.normals), "input_frame": normal_map.frame, "input_read": normal_map.layout,
                 "mask": str(args.mask) if args.mask else None, "colors": str(args.colors) if args.colors else None}
        names = write_surface_outputs(tmp, surface, colors, obj=args.obj, extra=extra, frame=args.frame)
        publish_surface(tmp, out, names, args.overwrite)
    except BaseException:
        if created:
            shutil.rmtree(tmp, ignore_errors=True)
            if not any(out.iterdir()):
                os.rmdir(out)
        raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"{args.normals}: read {normal_map.layout}, {normal_map.frame} frame ({normal_map.frame_source})")
    print(f"{args.normals}: {surface.method}, {surface.iterations} iteration(s), energy {surface.energy:.4g}, "
          f"{surface.time_s:.2f} s, {surface.num_components} component(s), mesh in the {args.frame} frame -> {out}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``geoprior integrate``."""
    p = subparsers.add_parser("integrate", help="normal map -> depth map, mesh and preview")
    p.add_argument("normals", help="normal map: 8/16-bit PNG ((n + 1) / 2 in RGB = x, y, z), EXR (R,G,B or X,Y,Z) "
                                   "or .npy")
    p.add_argument("-o", "--output", required=True,
                   help="output folder (depth.*, K.txt, mesh.ply, preview.png, surface.json); it must not contain "
                        "the input")
    p.add_argument("--mask", help="mask image (non-zero = object); default: pixels with a finite non-zero normal "
                                  "(non-finite values outside the mask are background)")
    p.add_argument("--frame", choices=tuple(FRAMES), default="diligent",
                   help="camera frame of the mesh written, and of the input when it records none (default diligent "
                        "= opengl: x right, y up, z toward the camera; opencv: x right, y down, z forward)")
    p.add_argument("--input-frame", choices=tuple(FRAMES), default=None,
                   help="camera frame of the input normals (default: the one recorded in the file's EXR header or "
                        "result.json, else --frame)")
    p.add_argument("--encoding", choices=("offset", "signed", "diligent"), default=None,
                   help="what the file holds: offset = (n + 1) / 2 (default for PNG), signed = n (default for EXR "
                        "and .npy), diligent = 8-bit v / 128 - 1")
    p.add_argument("--colors", help="image whose pixels colour the mesh's vertices (e.g. albedo.png or a photo)")
    add_surface_options(p)
    p.add_argument("--clamp-back-facing", action="store_true",
                   help="tilt normals that face away from the camera to grazing instead of refusing them")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the files this command writes in an existing output folder (nothing else)")
    p.set_defaults(func=_cmd_integrate)

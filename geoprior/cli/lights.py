"""``geoprior lights``: light directions from a mirror sphere in each image, written as an RTI ``.lp`` file.

The math is :mod:`geoprior.shading.chrome_ball`; the ``.lp`` layout is the one relight's ``src/lp.cpp`` reads (N,
then ``filename x y z``, x right, y up, z toward the camera; see :mod:`geoprior.io.lights`), so ``predict --lights``
and RTI tools read the file back.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np

from geoprior.errors import UsageError
from geoprior.io.images import read_mask
from geoprior.io.lights import write_lp
from geoprior.io.objects import read_object
from geoprior.shading.chrome_ball import chrome_ball_lights

__all__ = ["register"]


def _cmd_lights(args: argparse.Namespace) -> int:
    folder, output = Path(args.folder), Path(args.output)
    if output.exists() and not args.overwrite:
        raise UsageError(f"{output}: exists; pass --overwrite to replace it")
    mask = read_mask(args.sphere)
    obj = read_object(folder)
    sphere_file = os.path.realpath(args.sphere)
    keep = [k for k, f in enumerate(obj.files) if os.path.realpath(f) != sphere_file]  # the mask is no image
    if not keep:
        raise UsageError(f"{folder}: no images besides the sphere mask")
    if mask.shape != obj.size:
        raise UsageError(f"--sphere {args.sphere}: mask is {mask.shape[1]} x {mask.shape[0]} px, the images of "
                         f"{folder} are {obj.size[1]} x {obj.size[0]}")
    names = [Path(os.path.relpath(obj.files[k], folder)).as_posix() for k in keep]
    directions, highlights = chrome_ball_lights(obj.images[keep], mask, names=names)
    try:
        write_lp(output, np.asarray(directions), names, overwrite=args.overwrite)  # one writer of .lp files
    except ValueError as err:
        raise UsageError(f"{output}: {err}") from None
    for name, found in zip(names, highlights):
        elevation = np.degrees(np.arcsin(np.clip(found.direction[2], -1.0, 1.0)))
        print(f"{name}: light ({found.direction[0]:+.4f}, {found.direction[1]:+.4f}, {found.direction[2]:+.4f}), "
              f"elevation {elevation:.1f} deg, highlight {found.pixels} px at ({found.centroid[0]:.2f}, "
              f"{found.centroid[1]:.2f})")
    print(f"{len(names)} lights -> {output}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``geoprior lights``."""
    p = subparsers.add_parser("lights", help="light directions from a mirror (chrome) sphere, written as an .lp file")
    p.add_argument("folder", help="the images (an object folder: filenames.txt order, else sorted by name)")
    p.add_argument("--sphere", required=True, metavar="MASK.png",
                   help="mask of the mirror sphere (white inside), the size of the images: its centre and radius")
    p.add_argument("-o", "--output", required=True, help="the .lp file to write (N, then 'filename x y z')")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    p.set_defaults(func=_cmd_lights)

"""``geoprior render``: generate a synthetic photometric-stereo training set (see :mod:`geoprior.render.writer`).

Mitsuba is imported only when a render runs, so ``geoprior --help`` never needs it.
"""

from __future__ import annotations

import argparse
import logging
import time
from pathlib import Path

from geoprior._moved import moved_names
from geoprior.extras import require
from geoprior.io.ownership import refuse_overlap

__all__ = ["register"]

_logger = logging.getLogger(__name__)

FOCAL_PRESETS = ("20,70", "20,1000")


def _focal_range(text: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in text.split(","))
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"focal range must be 'lo,hi' in mm (e.g. 20,70), got {text!r}") from err
    if not 0 < lo <= hi:
        raise argparse.ArgumentTypeError(f"focal range needs 0 < lo <= hi, got {text!r}")
    return lo, hi


def _lighting(text: str) -> tuple[str, ...]:
    from geoprior.render.lights import check_lighting_modes

    modes = tuple(m.strip() for m in text.split(",") if m.strip())
    try:
        check_lighting_modes(modes)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from err
    return modes


def _shard(text: str) -> tuple[int, int]:
    from geoprior.render.writer import parse_shard

    try:
        return parse_shard(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from err


def register(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``render`` sub-command to ``subparsers``."""
    parser = subparsers.add_parser(
        "render", help="render synthetic PS scenes with Mitsuba 3",
        description="Render scenes scene_{index:06d}.data/ (L*.png, gt_normal.png, mask.png, depth.npy, scene.json)."
                    " Scene i depends only on (--seed, i); --shard i/n renders indices i, i+n, ...; complete scenes"
                    " are skipped.")
    parser.add_argument("out", metavar="OUT", type=Path, help="output root folder")
    parser.add_argument("--scenes", type=int, required=True, help="total number of scenes (all shards)")
    parser.add_argument("--size", type=int, default=512, help="image side in pixels (default 512)")
    parser.add_argument("--seed", type=int, default=0, help="global seed (default 0)")
    parser.add_argument("--shard", type=_shard, default=(0, 1), help="this job's share, 'i/n' (default 0/1)")
    parser.add_argument("--images", type=int, default=10, help="images per scene (default 10)")
    parser.add_argument("--spp", type=int, default=64, help="samples per pixel (default 64)")
    parser.add_argument("--max-depth", type=int, default=5, help="path length; 2 = direct light only (default 5)")
    parser.add_argument("--focal-range", type=_focal_range, default=(20.0, 70.0),
                        help=f"focal length range in mm on a 36 mm sensor, e.g. {' or '.join(FOCAL_PRESETS)}")
    parser.add_argument("--orthographic", action="store_true", help="orthographic cameras (PS-Mix style)")
    parser.add_argument("--meshes", type=Path, default=None, help="folder of OBJ/PLY meshes to mix in")
    parser.add_argument("--hdris", type=Path, default=None, help="folder of EXR/HDR environment maps")
    parser.add_argument("--variant", default="auto",
                        help="mitsuba variant, or 'auto' (probe cuda/llvm, fall back to scalar_rgb)")
    parser.add_argument("--sensor", action="store_true",
                        help="camera-like images: shot/read noise, 8- or 16-bit PNGs, soft mask edges (per scene)")
    parser.add_argument("--exr", action="store_true", help="also write normal.exr (float32)")
    parser.add_argument("--lighting", type=_lighting, default=None,
                        help="per-image lighting modes to draw from, comma-separated, out of directional, point, "
                             "environment, mixed (default: all four); directional,point looks like a dark-room "
                             "capture")
    parser.add_argument("--max-objects", type=int, default=None,
                        help="at most this many objects per scene (default 3)")
    parser.add_argument("--capture", action="store_true",
                        help="scenes like a dark-room capture (DiLiGenT): one object, one distant light per image "
                             "within 50 degrees of the view axis, intensities varying 0.35-2.4, dark exposure; not "
                             "with --lighting or --max-objects")
    parser.set_defaults(func=_cmd_render)
    return parser


def _cmd_render(args: argparse.Namespace) -> int:
    """Render the scenes described by parsed ``args``; returns the exit code."""
    from geoprior.render.lights import list_hdri_files
    from geoprior.render.scene import RenderConfig
    from geoprior.render.shapes import list_mesh_files
    from geoprior.render.writer import render_dataset

    require("mitsuba", "geoprior render")  # before any folder is made
    refuse_overlap(args.out, [p for p in (args.meshes, args.hdris) if p is not None])
    if args.scenes < 0:
        raise SystemExit(f"--scenes must be >= 0, got {args.scenes}")
    if args.capture and (args.lighting or args.max_objects is not None):
        raise SystemExit("--capture fixes the lighting (one directional light per image) and the objects (one): "
                         "leave out --lighting and --max-objects")
    config = RenderConfig(
        size=args.size, num_images=args.images, spp=args.spp, focal_range=args.focal_range,
        orthographic=args.orthographic, max_depth=args.max_depth, sensor=args.sensor,
        capture=args.capture, **({"lighting": args.lighting} if args.lighting else {}),
        **({"max_objects": args.max_objects} if args.max_objects is not None else {}),
        meshes=tuple(list_mesh_files(args.meshes)) if args.meshes else (),
        hdris=tuple(list_hdri_files(args.hdris)) if args.hdris else (),
    )
    start = time.perf_counter()
    counts = {"rendered": 0, "skipped": 0}
    for record in render_dataset(args.out, config, num_scenes=args.scenes, seed=args.seed, shard=args.shard,
                                 variant=args.variant, exr=args.exr):
        counts[record.status] += 1
        _logger.info("%s %s (%.1f s)", record.status, record.path.name, record.seconds)
    minutes = (time.perf_counter() - start) / 60
    rate = counts["rendered"] / minutes if minutes > 0 and counts["rendered"] else 0.0
    _logger.info("done: %d rendered, %d skipped, %.2f scenes/min", counts["rendered"], counts["skipped"], rate)
    return 0


#: The old public name of the handler (deprecated: geoprior._moved).
__getattr__ = moved_names(__name__)

"""Bilateral integration on DiLiGenT's ground-truth normal maps, scored as Cao et al. (ECCV 2022) score it.

    python benchmarks/surface_diligent.py [--data ../shared/real_dev/diligent_depth] [--objects cat,reading,harvest]
                                          [--schemes paper,geoprior,sharp] [--reader float64|geoprior]

Perspective (the folder's K.txt), k = 2, tol 1e-4, max_iter 150; the score is the mean absolute depth error in mm
over the mask after scaling the estimate by the median of ground truth / estimate. Prints one row per object and
scheme: MADE, the authors' figure, re-weighting iterations, CG steps, wall and CPU time of ``integrate``.
``--reader float64`` decodes ``normal_map.png`` (16-bit, (n + 1) / 2) in float64 as the authors do;
``geoprior`` uses :func:`geoprior.io.images.read_normals` (float32, renormalised), as ``geoprior integrate``
does. Not a test.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from geoprior.io.images import read_image_native, read_mask
from geoprior.io.normal_maps import read_normals
from geoprior.surface import PerspectiveCamera, integrate, read_intrinsics

#: Cao et al.'s code, k = 2, perspective (mm), as given in ../shared/real_dev/README.md.
AUTHORS_MADE = {"cat": 0.07, "reading": 0.26, "harvest": 1.84}

DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared" / "real_dev" / "diligent_depth"


def load_object(folder: Path, reader: str = "float64"
                ) -> tuple[np.ndarray, np.ndarray, PerspectiveCamera, np.ndarray]:
    """(normals [H, W, 3] float64, x right, y up, z toward the camera; mask [H, W] bool; camera; depth_gt [H, W]
    mm) of one ``diligent_depth`` object folder."""
    if reader == "float64":
        image = read_image_native(folder / "normal_map.png")
        normals = image.pixels.astype(np.float64) / (2**image.bit_depth - 1) * 2 - 1
    else:
        normals = read_normals(folder / "normal_map.png").normals.astype(np.float64)
    mask = read_mask(folder / "mask.png")
    depth_gt = np.load(folder / "depth_gt.npz")["depth_gt"].astype(np.float64)
    return normals, mask, read_intrinsics(folder / "K.txt"), depth_gt


def made(depth: np.ndarray, depth_gt: np.ndarray, mask: np.ndarray) -> float:
    """Mean absolute depth error [mm] over ``mask`` after scaling ``depth`` by median(depth_gt / depth)."""
    estimate, truth = depth[mask].astype(np.float64), depth_gt[mask]
    return float(np.mean(np.abs(np.median(truth / estimate) * estimate - truth)))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--objects", default="cat,reading,harvest")
    parser.add_argument("--schemes", default="paper,geoprior")
    parser.add_argument("--reader", choices=("float64", "geoprior"), default="float64")
    args = parser.parse_args(argv)
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from surface import print_header  # benchmarks/surface.py

    print_header()
    print("| object | scheme | MADE (mm) | authors (mm) | iterations | CG steps | time (s) | CPU (s) |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    totals: dict[str, list[float]] = {}
    for name in args.objects.split(","):
        normals, mask, camera, depth_gt = load_object(args.data / name, args.reader)
        for scheme in args.schemes.split(","):
            wall, cpu = time.perf_counter(), time.process_time()
            surface = integrate(normals, mask, camera, "bini", k=2.0, scheme=scheme,  # type: ignore[arg-type]
                                back_facing="clamp")
            wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
            error = made(surface.depth, depth_gt, mask)
            total = totals.setdefault(scheme, [0.0, 0.0, 0.0])
            total[0] += error
            total[1] += wall
            total[2] += cpu
            print(f"| {name} | {scheme} | {error:.4f} | {AUTHORS_MADE.get(name, float('nan')):.2f} | "
                  f"{surface.iterations} | {surface.solver_iterations} | {wall:.1f} | {cpu:.1f} |", flush=True)
    count = len(args.objects.split(","))
    for scheme, (error, wall, cpu) in totals.items():
        print(f"| **mean / total** | {scheme} | {error / count:.4f} | | | | {wall:.1f} | {cpu:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

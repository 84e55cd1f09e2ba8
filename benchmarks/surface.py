"""Surface-integration speed and memory: a fully masked normal map (the surface of revolution) per method and size.

    python benchmarks/surface.py [--sizes 128,256,512] [--methods fft,poisson,bini] [--k 2] [--solver auto]

Prints the machine, then one row per surface, size and method: masked pixels, wall time (best of --repeats, after
one warm-up call that pays the imports; untraced), iterations, solver, peak traced memory (a separate tracemalloc
run: numpy/scipy allocations, not pyamg's C++ ones) and bytes per masked pixel, and the height error against the
analytic surface (best offset; best scale for the perspective sphere). Surfaces: ``revolution`` (smooth, full
rectangle), ``box`` (plane_with_box, a depth step), ``hemisphere`` and ``sphere`` (perspective, f = 600 px).
Not a test.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import sys
import time
import tracemalloc

import numpy as np

from geoprior.surface import integrate
from geoprior.surface.analytic import hemisphere, perspective_sphere, plane_with_box, revolution


def _sphere(size: int):
    """The perspective test sphere of tests/test_surface.py: f = 600 px, the ball spans 0.52 of the image."""
    return perspective_sphere(size, focal=600.0, radius=0.8 * size / 96, centre=(0.2, -0.15, 10.0))


SURFACES = {"revolution": revolution, "box": plane_with_box, "hemisphere": hemisphere, "sphere": _sphere}


def print_header() -> None:
    """The command, date and machine (with its load) above a benchmark's table."""
    print(f"command : {' '.join([os.path.basename(sys.executable), *sys.argv])}")
    print(f"date    : {datetime.date.today().isoformat()}")
    print(f"machine : {platform.machine()} {platform.processor() or ''}, {os.cpu_count()} CPU(s), "
          f"load {os.getloadavg()[0]:.1f}")
    print()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="128,256,512")
    parser.add_argument("--methods", default="fft,poisson,bini")
    parser.add_argument("--k", type=float, default=2.0)
    parser.add_argument("--solver", default="auto")
    parser.add_argument("--scheme", default="geoprior", choices=("geoprior", "paper", "sharp"),
                        help="bilateral scheme")
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--surfaces", default="revolution", help="comma list of: " + ", ".join(SURFACES))
    args = parser.parse_args(argv)
    print_header()
    print("| surface | size | method | masked px | time (s) | iterations | solver | peak MiB | bytes/px "
          "| RMSE % range |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    warmed = set()
    for name in args.surfaces.split(","):
        for size in (int(s) for s in args.sizes.split(",")):
            truth = SURFACES[name](size)
            for method in args.methods.split(","):
                def run():
                    return integrate(truth.normals, truth.mask, truth.camera, method, k=args.k, solver=args.solver,
                                     scheme=args.scheme)

                if method not in warmed:  # imports and first-call costs, once per method
                    integrate(truth.normals[:32, :32], truth.mask[:32, :32], truth.camera, method, k=args.k)
                    warmed.add(method)
                best = float("inf")
                for _ in range(args.repeats):
                    start = time.perf_counter()
                    surface = run()
                    best = min(best, time.perf_counter() - start)
                tracemalloc.start()
                run()
                peak = tracemalloc.get_traced_memory()[1]
                tracemalloc.stop()
                d, t = surface.depth[truth.mask].astype(np.float64), truth.depth[truth.mask]
                e = (d @ t) / (d @ d) * d - t if truth.camera.kind == "perspective" else d - t - np.mean(d - t)
                rmse = float(np.sqrt(np.mean(e**2)) / truth.depth_range * 100)
                pixels = int(truth.mask.sum())
                label = f"{method} ({args.scheme})" if method == "bini" else method
                print(f"| {name} | {size}² | {label} | {pixels} | {best:.3f} | {surface.iterations} | "
                      f"{surface.solver or '-'} | {peak / 2**20:.0f} | {peak / pixels:.0f} | {rmse:.3f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

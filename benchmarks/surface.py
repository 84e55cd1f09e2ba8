"""Surface-integration speed and memory: a fully masked normal map (the surface of revolution) per method and size.

    python benchmarks/surface.py [--sizes 128,256,512] [--methods fft,poisson,bini] [--k 2] [--solver auto]

Prints the machine, then one row per surface, size and method: masked pixels, wall time (best of --repeats, after
one warm-up call that pays the imports; untraced), iterations, solver, peak traced memory (a separate tracemalloc
run: numpy/scipy allocations, not pyamg's C++ ones) and bytes per masked pixel, and the height error against the
analytic surface. Surfaces: ``revolution`` (smooth, full rectangle) and ``box`` (plane_with_box, a depth step).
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
from geoprior.surface.analytic import plane_with_box, revolution

SURFACES = {"revolution": revolution, "box": plane_with_box}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="128,256,512")
    parser.add_argument("--methods", default="fft,poisson,bini")
    parser.add_argument("--k", type=float, default=2.0)
    parser.add_argument("--solver", default="auto")
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--surfaces", default="revolution", help="comma list of: " + ", ".join(SURFACES))
    args = parser.parse_args(argv)
    print(f"command : {' '.join([os.path.basename(sys.executable), *sys.argv])}")
    print(f"date    : {datetime.date.today().isoformat()}")
    print(f"machine : {platform.machine()} {platform.processor() or ''}, {os.cpu_count()} CPU(s), "
          f"load {os.getloadavg()[0]:.1f}")
    print()
    print("| surface | size | method | masked px | time (s) | iterations | solver | peak MiB | bytes/px "
          "| RMSE % range |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    warmed = set()
    for name in args.surfaces.split(","):
        for size in (int(s) for s in args.sizes.split(",")):
            truth = SURFACES[name](size)
            for method in args.methods.split(","):
                def run():
                    return integrate(truth.normals, truth.mask, truth.camera, method, k=args.k, solver=args.solver)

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
                e = surface.depth[truth.mask] - truth.depth[truth.mask]
                rmse = float(np.sqrt(np.mean((e - e.mean()) ** 2)) / truth.depth_range * 100)
                pixels = int(truth.mask.sum())
                print(f"| {name} | {size}² | {method} | {pixels} | {best:.3f} | {surface.iterations} | "
                      f"{surface.solver or '-'} | {peak / 2**20:.0f} | {peak / pixels:.0f} | {rmse:.3f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

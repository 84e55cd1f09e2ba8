"""Scene-generator throughput: scenes per minute at 128² and 512² (full scenes: geometry pass + K images).

    python benchmarks/render.py [--scenes 3,1] [--images 10] [--spp 64] [--variant auto]

Prints the machine, the Mitsuba variant and one row per size. Not a test.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import sys
import tempfile
import time

from geoprior.render import RenderConfig, choose_variant, render_dataset


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="128,512", help="image sides, comma-separated (default 128,512)")
    parser.add_argument("--scenes", default="3,1", help="scenes per size, comma-separated (default 3,1)")
    parser.add_argument("--images", type=int, default=10)
    parser.add_argument("--spp", type=int, default=64)
    parser.add_argument("--max-depth", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--variant", default="auto")
    args = parser.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",")]
    counts = [int(s) for s in args.scenes.split(",")]
    if len(counts) != len(sizes):
        parser.error(f"{len(sizes)} sizes but {len(counts)} scene counts")

    variant = choose_variant(args.variant)
    import mitsuba as mi

    print(f"command : {' '.join([os.path.basename(sys.executable), *sys.argv])}")
    print(f"date    : {datetime.date.today().isoformat()}")
    print(f"machine : {platform.processor() or platform.machine()}, {os.cpu_count()} CPU threads, "
          f"{platform.system()} {platform.release()}")
    print(f"mitsuba : {mi.__version__}, variant {variant}; {args.images} images/scene, {args.spp} spp, "
          f"max_depth {args.max_depth}")
    print(f"{'size':>6} {'scenes':>7} {'s/scene':>9} {'scenes/min':>11}")
    for size, num in zip(sizes, counts):
        config = RenderConfig(size=size, num_images=args.images, spp=args.spp, max_depth=args.max_depth)
        with tempfile.TemporaryDirectory() as out:
            start = time.perf_counter()
            records = list(render_dataset(out, config, num_scenes=num, seed=args.seed, variant=variant))
            elapsed = time.perf_counter() - start
        print(f"{size:>5}² {len(records):>7} {elapsed / len(records):>9.2f} {60 * len(records) / elapsed:>11.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

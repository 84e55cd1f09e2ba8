"""Full-resolution prediction of a small model trained on 64² tiles: a 512×512 object, two ways.

The issue-12 target: a 512×512 object gets 512×512 normals within ~30 s on the 2-core CPU. The model is a
``demo``-preset GeoUniPS (the shipped demo weights, or ``--checkpoint``, or ``--random``; the cost does not depend
on the weights, the error column does) run by :class:`geoprior.predict.Predictor` at ``max_res=512, tile_size=64``
on the analytic blob of ``geoprior demo`` rendered at 512², in two modes:

* ``one tile`` (the shipped sidecar's): the encoder once, the decoder at every pixel of the working grid, its
  pixel chunks (``--pixel-samples``, the sidecar's 1024 by default) spread over the workers;
* ``scalable``: 64² polyphase tiles, each a network run over the whole field of view, in chunks of 10000
  (one per tile).

Each is timed with one worker (torch on ``--threads``) and with ``--threads`` workers of one intra-op thread each
(the Predictor's default on a CPU). With 6 images or more, a row ``+ shading`` follows each run: the same normals
refined with the images' shading (:func:`geoprior.shading.refine.refine_with_shading`, at full resolution); its time
column is the refinement alone.

    python benchmarks/demo_fullres.py [--k 1,16] [--threads 2] [--checkpoint PATH]

Not a test: pytest never collects this folder.
"""
from __future__ import annotations

import argparse
import time
from importlib.resources import files

import torch

from geoprior.eval.metrics import mean_angular_error
from geoprior.models import GeoUniPS
from geoprior.predict import Predictor
from geoprior.render.blob import render_blob
from geoprior.shading.refine import MIN_REFINE_IMAGES, refine_with_shading


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--k", default="1,16")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--tile", type=int, default=64)
    parser.add_argument("--pixel-samples", type=int, default=None, help="one-tile chunk (default: the sidecar's)")
    parser.add_argument("--modes", default="one tile,scalable")
    parser.add_argument("--checkpoint", default=None, help="demo-preset weights (default: the shipped demo model)")
    parser.add_argument("--random", action="store_true", help="random weights instead")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    checkpoint = args.checkpoint or files("geoprior.weights").joinpath("demo.safetensors")
    model = GeoUniPS.from_preset("demo") if args.random else GeoUniPS.from_pretrained(checkpoint, "demo")
    scene = render_blob(size=args.size, num_lights=16, seed=0)
    modes = {"one tile": dict(scalable=False, pixel_samples=args.pixel_samples),
             "scalable": dict(scalable=True, pixel_samples=10000)}
    print("| K | mode | working size | tiles | pixel chunk | output | workers | time (s) | MAE (deg) |\n"
          "|---|---|---|---|---|---|---|---|---|")
    for k in (int(v) for v in args.k.split(",")):
        for mode in args.modes.split(","):
            for workers in dict.fromkeys((1, args.threads)):
                predictor = Predictor(model, max_res=args.size, tile_size=args.tile, tile_workers=workers,
                                      **modes[mode])
                start = time.perf_counter()
                pred = predictor.predict(list(scene.images), scene.mask, max_images=k)
                elapsed = time.perf_counter() - start
                mae = mean_angular_error(pred.normals, scene.normals, scene.mask)
                print(f"| {k} | {mode} | {pred.working_size} | {pred.tiles} | {predictor.pixel_samples} | "
                      f"{pred.normals.shape[0]}×{pred.normals.shape[1]} | {workers} | {elapsed:.1f} | {mae:.2f} |",
                      flush=True)
                if k >= MIN_REFINE_IMAGES:
                    start = time.perf_counter()
                    refined = refine_with_shading(scene.images[pred.indices], scene.mask & pred.mask, pred.normals)
                    elapsed = time.perf_counter() - start
                    mae = mean_angular_error(refined.normals, scene.normals, scene.mask)
                    print(f"| {k} | + shading | {args.size} | - | - | {args.size}×{args.size} | - | {elapsed:.1f} | "
                          f"{mae:.2f} |", flush=True)


if __name__ == "__main__":
    main()

"""Full-resolution prediction of a small model trained on 64² tiles: a 512×512 object through the scalable mode.

The issue-12 target: a 512×512 object gets 512×512 normals within ~30 s on the 2-core CPU. The model is a
``demo``-preset GeoUniPS (the shipped demo weights, or ``--checkpoint``, or ``--random``; the cost does not depend
on the weights, the error column does), run by
:class:`geoprior.predict.Predictor` with ``max_res=512, tile_size=64, scalable=True`` (8 × 8 polyphase tiles, each a
64² network run over the whole field of view), on the analytic blob of ``geoprior demo`` rendered at 512².
Each K is timed with the tiles run one after another (``tile_workers=1``, torch on ``--threads``) and in parallel
(``tile_workers`` = ``--threads``, one intra-op thread each: the Predictor's default on a CPU).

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
from geoprior.synthetic import render_blob


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--k", default="1,16")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--size", type=int, default=512)
    parser.add_argument("--tile", type=int, default=64)
    parser.add_argument("--checkpoint", default=None, help="demo-preset weights (default: the shipped demo model)")
    parser.add_argument("--random", action="store_true", help="random weights instead")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    checkpoint = args.checkpoint or files("geoprior.weights").joinpath("demo.safetensors")
    model = GeoUniPS.from_preset("demo") if args.random else GeoUniPS.from_pretrained(checkpoint, "demo")
    scene = render_blob(size=args.size, num_lights=16, seed=0)
    print("| K | working size | tiles | output | tile workers | time (s) | MAE (deg) |\n|---|---|---|---|---|---|---|")
    for k in (int(v) for v in args.k.split(",")):
        for workers in dict.fromkeys((1, args.threads)):
            predictor = Predictor(model, max_res=args.size, tile_size=args.tile, scalable=True, tile_workers=workers)
            start = time.perf_counter()
            pred = predictor.predict(list(scene.images), scene.mask, max_images=k)
            elapsed = time.perf_counter() - start
            mae = mean_angular_error(pred.normals, scene.normals, scene.mask)
            print(f"| {k} | {pred.working_size} | {pred.tiles} | {pred.normals.shape[0]}×{pred.normals.shape[1]} | "
                  f"{workers} | {elapsed:.1f} | {mae:.2f} |", flush=True)


if __name__ == "__main__":
    main()

"""How much of a model's error is one global distortion of the shape? Flattening, measured per scene.

For each scene (held-out folders, and the analytic blob of ``geoprior demo``), at K images, with the shipped demo
model (or ``--checkpoint``) run as its sidecar says: the mean angular error (degrees, mask AND valid GT); the mean
z component (toward the camera) of the predicted and of the GT normals, whose gap is the flattening; and, for the
3 x 3 map A that best takes the GT normals to the predicted ones (least squares, per scene), the error of the GT
mapped by A against the GT (the part of the error that one global distortion explains) and against the prediction
(what is left: the local part). Means over the scenes of each source.

    python benchmarks/normal_bias.py FOLDER [FOLDER ...] [--k 16] [--blob-seeds 0,1,2] [--checkpoint PATH]

Not a test: pytest never collects this folder.
"""
from __future__ import annotations

import argparse
from importlib.resources import files

import numpy as np
import torch

from geoprior.eval.metrics import angular_error_map, gt_valid_mask
from geoprior.eval.runner import find_objects, native_images
from geoprior.io.objects import read_object
from geoprior.models import GeoUniPS
from geoprior.predict import Predictor
from geoprior.render.blob import render_blob


def _mean_angle(a: np.ndarray, b: np.ndarray) -> float:
    """a, b [P, 3] (any length) -> mean angle between rows, degrees."""
    return float(angular_error_map(a[:, None], b[:, None]).mean())


def decompose(pred: np.ndarray, gt: np.ndarray) -> tuple[float, float, float, float, float]:
    """pred, gt [P, 3] unit -> (error, mean z predicted, mean z GT, global part, local part)."""
    best_map = np.linalg.lstsq(gt, pred, rcond=None)[0]  # gt @ A ~ pred
    mapped = gt @ best_map
    return (_mean_angle(pred, gt), float(pred[:, 2].mean()), float(gt[:, 2].mean()), _mean_angle(mapped, gt),
            _mean_angle(mapped, pred))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("folders", nargs="*")
    parser.add_argument("--k", type=int, default=16)
    parser.add_argument("--blob-seeds", default="0,1,2")
    parser.add_argument("--blob-size", type=int, default=128)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--checkpoint", default=None, help="demo-preset weights (default: the shipped demo model)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    model = GeoUniPS.from_pretrained(args.checkpoint or files("geoprior.weights").joinpath("demo.safetensors"))
    predictor = Predictor(model)
    sources: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
    for folder in args.folders:
        for path in find_objects(folder):
            obj = read_object(path)
            pred = predictor.predict(native_images(obj), obj.mask, max_images=args.k)
            valid = obj.mask & gt_valid_mask(obj.normal_gt)
            sources.setdefault(folder, []).append((pred.normals, obj.normal_gt, valid))
    for seed in (int(s) for s in args.blob_seeds.split(",") if s):
        scene = render_blob(size=args.blob_size, num_lights=16, seed=seed)
        pred = predictor.predict(list(scene.images), scene.mask, max_images=args.k)
        sources.setdefault(f"blob {args.blob_size}²", []).append((pred.normals, scene.normals,
                                                                  scene.mask & gt_valid_mask(scene.normals)))
    print(f"| source (K = {args.k}) | scenes | MAE (deg) | mean z, predicted | mean z, GT | global part (deg) | "
          "local part (deg) |\n|---|---|---|---|---|---|---|")
    for name, scenes in sources.items():
        rows = np.array([decompose(p[m & (np.abs(p).sum(-1) > 0)].astype(np.float64),
                                   g[m & (np.abs(p).sum(-1) > 0)].astype(np.float64)) for p, g, m in scenes])
        mean = rows.mean(axis=0)
        print(f"| {name} | {len(rows)} | {mean[0]:.2f} | {mean[1]:.3f} | {mean[2]:.3f} | {mean[3]:.2f} | "
              f"{mean[4]:.2f} |", flush=True)


if __name__ == "__main__":
    main()

"""Does the network use the shading? Its normals on real captures from the photographs and from shading-free stand-ins.

For DiLiGenT ball, cat and reading (``../shared/real_dev``; 16 images drawn as ``geoprior predict --max-images 16
--seed 0`` draws them, the network alone, MAE over ``mask.png``), three inputs: the photographs; **flat** images
(each image replaced inside the mask by its mean colour: the outline is all that is left); and **one image x16**
(the first photograph 16 times: shading, but no change of light). A network that reads its normals from the shading
loses much on the flat images; a silhouette prior loses little.

    python benchmarks/shading_use.py [--checkpoint PATH ...] [--threads 2]

Not a test: pytest never collects this folder.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from geoprior.data.transforms import select_images
from geoprior.eval import mean_angular_error
from geoprior.io.objects import read_object
from geoprior.models.pretrained import load_model
from geoprior.predict import Predictor

DATA = Path(__file__).resolve().parents[1] / "../shared/real_dev/diligent_crop"
OBJECTS = ("ballPNG", "catPNG", "readingPNG")


def stand_ins(images: np.ndarray, mask: np.ndarray) -> dict[str, np.ndarray]:
    """images [K, H, W, 3], mask [H, W] -> {"photographs", "flat", "one image x16"}, each [K, H, W, 3]."""
    means = images[:, mask].mean(axis=1)  # [K, 3]
    flat = np.where(mask[None, ..., None], means[:, None, None, :], 0.0).astype(images.dtype)
    return {"photographs": images, "flat": flat, "one image x16": np.repeat(images[:1], len(images), axis=0)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", action="append", default=None,
                        help="weights to score (repeat; default: the shipped demo model)")
    parser.add_argument("--data", type=Path, default=DATA)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print("| weights | object | photographs (°) | flat (°) | one image x16 (°) | flat − photographs |")
    print("|---|---|---:|---:|---:|---:|")
    for checkpoint in args.checkpoint or [None]:
        predictor = Predictor(load_model(checkpoint)[0])
        label = Path(checkpoint).parent.parent.name if checkpoint else "shipped"
        for name in OBJECTS:
            obj = read_object(args.data / name)
            chosen = obj.images[select_images(obj.num_images, 16, 0)]
            scores = {}
            for what, images in stand_ins(chosen, obj.mask).items():
                normals = predictor.predict(images, obj.mask, seed=0).normals
                scores[what] = mean_angular_error(normals, obj.normal_gt, obj.mask)
            print(f"| {label} | {name} | {scores['photographs']:.2f} | {scores['flat']:.2f} | "
                  f"{scores['one image x16']:.2f} | {scores['flat'] - scores['photographs']:+.2f} |", flush=True)


if __name__ == "__main__":
    main()

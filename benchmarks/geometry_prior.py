"""How good is a pretrained geometry prior on its own? Normals of a geometry-task run on held-out scenes.

For each folder and K: the mean angular error (degrees, mask AND valid GT) of the normals the pretrainer itself
predicts (``GeometryPretrainer``: backbone, projector and the task's head; the K per-image predictions averaged),
on a seeded K-subset of each scene, at the training resolution. The last column is the floor of any
prediction made on a G x G grid: the GT normals area-averaged to G x G and bilinearly upsampled back.

    python benchmarks/geometry_prior.py RUN_DIR FOLDER [FOLDER ...] [--k 1,4,16] [--grid 8] [--max-scenes N]

Not a test: pytest never collects this folder.
"""
from __future__ import annotations

import argparse

import numpy as np
import torch
import torch.nn.functional as F

from geoprior.checkpoint import read_state_dict
from geoprior.data import SceneDataset, SceneKey, find_scenes
from geoprior.eval.metrics import mean_angular_error
from geoprior.train.geometry_task import GeometryPretrainer, set_normal_error


def _error(normal: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor) -> float:
    """normal, gt [3, S, S], mask [1, S, S] -> mean angular error (degrees) over the mask."""
    return float(mean_angular_error(normal.permute(1, 2, 0).numpy(), gt.permute(1, 2, 0).numpy(),
                                    mask[0].numpy() > 0, protocol="mask"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", help="a geometry-task run folder (its model.safetensors)")
    parser.add_argument("folders", nargs="+")
    parser.add_argument("--preset", default="demo")
    parser.add_argument("--k", default="1,4,16")
    parser.add_argument("--grid", type=int, default=8, help="token grid of the floor column (112 / 14 = 8)")
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--max-scenes", type=int, default=None, help="the first N scenes of each folder")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    model = GeometryPretrainer(args.preset)
    model.load_state_dict(read_state_dict(f"{args.run}/model.safetensors"), strict=True)
    model.eval()
    ks = [int(k) for k in args.k.split(",")]
    print(f"| folder | {' | '.join(f'K = {k}' for k in ks)} | {args.grid}² floor |")
    print("|---|" + "---:|" * (len(ks) + 1))
    for folder in args.folders:
        data = SceneDataset(find_scenes(folder)[: args.max_scenes], image_size=args.size, num_images=None,
                            augment=False, normalisation="max")
        row = []
        for k in ks:
            row.append(np.mean([set_normal_error(model, data[SceneKey(i, 1000 + i, k)]) for i in range(len(data))]))
        floor = []
        for i in range(len(data)):
            sample = data[SceneKey(i, 0, 1)]
            coarse = F.adaptive_avg_pool2d(sample["normal"][None], args.grid)
            up = F.normalize(F.interpolate(coarse, size=args.size, mode="bilinear", align_corners=False), dim=1)[0]
            floor.append(_error(up, sample["normal"], sample["mask"]))
        print(f"| {folder} | {' | '.join(f'{v:.2f}' for v in row)} | {np.mean(floor):.2f} |", flush=True)


if __name__ == "__main__":
    main()

"""Pictures of the default pipeline on real captures, one model per column pair, for ``docs/demo_model.md``.

For each capture: one input image (brightened), the ground truth where there is one, then for every model its
network's normals (``shading="off"``, "net") and the default pipeline's (``shading="auto"``, "default"), K = 16
(8 on the LINO-UniPS captures, which have 8), image draw seed 0. Normals coloured as (n + 1) / 2, MAE in each label.

    python benchmarks/field_figure.py --model "shipped=" --model "field=RUN/candidate/demo.safetensors" \
        --out docs/field_real_dev.jpg

``NAME=`` with no path is the shipped model. Not a test: pytest never collects this folder.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np
import torch

from geoprior.eval.runner import run_object
from geoprior.io.objects import read_object
from geoprior.models.pretrained import load_model
from geoprior.predict import Predictor

SHARED = Path(__file__).resolve().parents[1] / "../shared/real_dev"
CAPTURES = ("diligent_crop/ballPNG", "diligent_crop/catPNG", "diligent_crop/readingPNG", "lino_real/basket",
            "lino_real/key")
TILE = 192


def _tile(rgb: np.ndarray, label: str) -> np.ndarray:
    """rgb [H, W, 3] float in [0, 1] -> [TILE + 18, TILE, 3] uint8 BGR with ``label`` above."""
    h, w = rgb.shape[:2]
    scale = TILE / max(h, w)
    small = cv2.resize(np.clip(rgb, 0, 1).astype(np.float32), (max(1, round(w * scale)), max(1, round(h * scale))),
                       interpolation=cv2.INTER_AREA)
    canvas = np.full((TILE + 18, TILE, 3), 255, np.uint8)
    y, x = 18 + (TILE - small.shape[0]) // 2, (TILE - small.shape[1]) // 2
    canvas[y:y + small.shape[0], x:x + small.shape[1]] = (small[..., ::-1] * 255).round().astype(np.uint8)
    cv2.putText(canvas, label, (3, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    return canvas


def _colour(normals: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """normals [H, W, 3] -> (n + 1) / 2, white outside ``mask`` [H, W]."""
    return np.where(mask[..., None], (normals + 1) / 2, 1.0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", action="append", required=True, help="NAME=PATH (empty PATH: the shipped model)")
    parser.add_argument("--data", type=Path, default=SHARED)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    models = []
    for spec in args.model:
        name, _, path = spec.partition("=")
        models.append((name, Predictor(load_model(path or None)[0])))
    rows = []
    for capture in CAPTURES:
        obj = read_object(args.data / capture)
        k = min(16, obj.num_images)
        mask = obj.mask if obj.mask is not None else np.ones(obj.images.shape[1:3], bool)
        first = obj.images[0].astype(np.float64)
        tiles = [_tile(first / max(np.percentile(first, 99.5), 1e-6), f"{Path(capture).name}, 1 of {k}")]
        if obj.normal_gt is not None:
            tiles.append(_tile(_colour(obj.normal_gt, mask), "ground truth"))
        for name, predictor in models:
            for mode in ("off", "auto"):
                result = run_object(obj, "geounips", predictor=predictor, k=k, seed=0, shading=mode)
                score = f" {result.mae:.1f} deg" if result.mae is not None and np.isfinite(result.mae) else ""
                what = "net" if mode == "off" else "default"
                tiles.append(_tile(_colour(result.normals, result.mask), f"{name}, {what}{score}"))
                print(f"{capture} {name} {mode}: {score.strip() or 'no GT'}", flush=True)
        rows.append(np.concatenate(tiles, axis=1))
    width = max(r.shape[1] for r in rows)
    grid = np.concatenate([np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in rows])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), grid)
    print("wrote", args.out)


if __name__ == "__main__":
    main()

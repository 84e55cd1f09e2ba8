"""The default pipeline on real captures under an added uniform ambient light: DiLiGenT ball, cat and reading.

Light adds up, so a photograph under "this light plus a uniform ambient" is made exactly from the real ones:
each image gets alpha x the object's albedo (calibrated least squares over all of its images, per channel),
scaled so that the albedo's mean over the mask is the mean image's; the sum is clipped at the stack's clipping
level (1.0, the same exposure) and stored as 16-bit. alpha = 0 is the captures as they are. The calibration
builds the captures and checks the recovered lights; the pipeline never reads it (the objects it sees have no
light files).

Per object, alpha and seed (images drawn as ``geoprior predict --max-images 16 --seed S`` draws them): the
network alone, the default (network + the uncalibrated stage, ``shading="auto"``), whether the stage was
applied, the rank it chose, the ambient share it found against the one added (over the mask, mean over
the images), and, where it was applied, the recovered lights against the calibration (mean angle after the
frame, and the intensities' mean relative error after one common scale, over the images the stage used).

    python benchmarks/ambient_real.py [--data ../shared/real_dev/diligent_crop] [--alphas 0,1,3] [--seeds 0,1,2]
        [--cache /tmp/ambient/net] [--json out.json] [--threads 1]

The network's normals are cached per (object, alpha, seed) in ``--cache`` (the network does not change with the
stage), so a rerun after a change to the stage costs only the stage. Not a test: pytest never collects this
folder.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch

from geoprior.eval import mean_angular_error
from geoprior.eval.runner import native_images
from geoprior.eval.woodham import RGB2GRAY_WEIGHTS
from geoprior.io.objects import PSObject, read_object
from geoprior.models.pretrained import load_model
from geoprior.predict import Predictor
from geoprior.shading import uncalibrated_ps

OBJECTS = ("ballPNG", "catPNG", "readingPNG")


def calibrated_albedo(obj: PSObject) -> np.ndarray:
    """Per-channel albedo [H, W, 3] by calibrated least squares over all images (each channel divided by its
    light intensity; values at the clipping level or in the darkest 2 % left out per pixel)."""
    mask = obj.mask
    values = obj.images[:, mask].astype(np.float64)  # [K, P, 3]
    values = values / obj.light_intensities[:, None, :]
    dirs = obj.light_dirs.astype(np.float64)  # [K, 3]
    albedo = np.zeros((int(mask.sum()), 3))
    for c in range(3):
        v = values[..., c]  # [K, P]
        ok = (obj.images[:, mask, c] < 0.998) & (v > 0.02 * np.percentile(v, 99, axis=1, keepdims=True))
        w = ok.astype(np.float64)
        gram = np.einsum("kp,ki,kj->pij", w, dirs, dirs) + 1e-9 * np.eye(3)
        rhs = np.einsum("kp,kp,ki->pi", w, v, dirs)
        albedo[:, c] = np.linalg.norm(np.linalg.solve(gram, rhs[..., None])[..., 0], axis=1)
    out = np.zeros(obj.images.shape[1:])
    out[mask] = albedo
    return out


def with_ambient(obj: PSObject, albedo: np.ndarray, alpha: float) -> PSObject:
    """``obj`` with alpha x albedo (scaled to the mean image's brightness over the mask) added to every image,
    clipped at 1.0 and quantised to 16 bits; the light files dropped (the pipeline's input)."""
    mask = obj.mask
    mean_image = obj.images.mean(axis=0)
    scale = float((mean_image[mask] @ RGB2GRAY_WEIGHTS).mean() / max((albedo[mask] @ RGB2GRAY_WEIGHTS).mean(), 1e-12))
    images = np.clip(obj.images + alpha * scale * albedo[None].astype(np.float32), 0.0, 1.0)
    images = (np.rint(images * 65535.0) / 65535.0).astype(np.float32)
    return dataclasses.replace(obj, images=images, bit_depth=16, light_dirs=None, light_intensities=None,
                               meta=dict(obj.meta))


def light_errors(lights: np.ndarray, dirs: np.ndarray, intensities: np.ndarray) -> tuple[float, float]:
    """(mean angle in degrees between recovered and calibrated directions, mean relative intensity error after
    the least-squares common scale) over the finite rows of ``lights`` [K, 3]; ``intensities`` [K] grey."""
    ok = np.isfinite(lights).all(axis=1)
    if not ok.any():
        return float("nan"), float("nan")
    norms = np.linalg.norm(lights[ok], axis=1)
    cosine = np.sum(lights[ok] / norms[:, None] * dirs[ok], axis=1)
    angle = float(np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))).mean())
    truth = intensities[ok]
    scale = float(norms @ truth / max(norms @ norms, 1e-12))
    return angle, float(np.mean(np.abs(scale * norms - truth) / truth))


def _network(predictor: Predictor, obj: PSObject, seed: int, cache: Path | None, key: str) -> dict[str, np.ndarray]:
    file = cache / f"{key}.npz" if cache is not None else None
    if file is not None and file.is_file():
        with np.load(file) as data:
            return dict(data)
    prediction = predictor.predict(native_images(obj), obj.mask, seed=seed, max_images=16)
    out = {"normals": prediction.normals, "mask": prediction.mask, "indices": np.asarray(prediction.indices)}
    if file is not None:
        file.parent.mkdir(parents=True, exist_ok=True)
        np.savez(file.with_suffix(".tmp.npz"), **out)
        file.with_suffix(".tmp.npz").replace(file)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path,
                        default=Path(__file__).resolve().parents[1] / "../shared/real_dev/diligent_crop")
    parser.add_argument("--alphas", default="0,1,3")
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--objects", default=",".join(OBJECTS))
    parser.add_argument("--cache", type=Path, default=None, help="folder for the network's normals (reused)")
    parser.add_argument("--json", type=Path, default=None, help="also write every row as JSON")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--checkpoint", default=None, help="weights (default: the shipped demo model)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    predictor = Predictor(load_model(args.checkpoint)[0])
    alphas = [float(a) for a in args.alphas.split(",")]
    seeds = [int(s) for s in args.seeds.split(",")]
    rows = []
    print("| object | alpha | seed | network (°) | default (°) | applied | rank | ambient share found / true "
          "| light dir. error (°) | intensity error | stage s |")
    print("|---|---:|---:|---:|---:|---|---:|---:|---:|---:|---:|")
    for name in args.objects.split(","):
        base = read_object(args.data / name)
        albedo = calibrated_albedo(base)
        grey_intensity = base.light_intensities @ RGB2GRAY_WEIGHTS
        for alpha in alphas:
            obj = with_ambient(base, albedo, alpha)
            added = (obj.images - with_ambient(base, albedo, 0.0).images)[:, base.mask] @ RGB2GRAY_WEIGHTS  # [K, P]
            for seed in seeds:
                net = _network(predictor, obj, seed, args.cache, f"{name}_a{alpha:g}_s{seed}")
                indices = net["indices"]
                start = time.perf_counter()
                stage = uncalibrated_ps(obj.images[indices], net["mask"], net["normals"], mode="auto")
                elapsed = time.perf_counter() - start
                off = mean_angular_error(net["normals"], obj.normal_gt, obj.mask, protocol="mask")
                auto = mean_angular_error(stage.normals, obj.normal_gt, obj.mask, protocol="mask")
                direction, strength = light_errors(stage.lights, base.light_dirs[indices], grey_intensity[indices])
                rank = stage.statistics.get("rank", 3)
                total = obj.images[indices][:, base.mask] @ RGB2GRAY_WEIGHTS
                true_share = float(np.mean(added[indices].sum(axis=1) / total.sum(axis=1)))
                found = stage.statistics.get("ambient_share")
                found_share = float(np.mean(found)) if found is not None else float("nan")
                rows.append({"object": name, "alpha": alpha, "seed": seed, "network": off, "default": auto,
                             "applied": stage.applied, "reason": stage.reason, "rank": rank,
                             "ambient_share": found_share, "ambient_share_true": true_share,
                             "light_direction_deg": direction, "light_intensity_error": strength,
                             "stage_s": elapsed,
                             "statistics": {k: v for k, v in stage.statistics.items()
                                            if isinstance(v, (int, float, str, bool, type(None)))}})
                print(f"| {name} | {alpha:g} | {seed} | {off:.2f} | {auto:.2f} | {'yes' if stage.applied else 'no'} "
                      f"| {rank} | {found_share:.2f} / {true_share:.2f} | {direction:.1f} | {strength:.3f} "
                      f"| {elapsed:.1f} |", flush=True)
                print(f"<!-- {stage.statistics.get('rank_reason')}; {stage.reason} -->", flush=True)
    print("\n| alpha | seed | network mean (°) | default mean (°) | applied |")
    print("|---:|---:|---:|---:|---:|")
    for alpha in alphas:
        for seed in [*seeds, None]:
            sel = [r for r in rows if r["alpha"] == alpha and (seed is None or r["seed"] == seed)]
            if sel:
                print(f"| {alpha:g} | {'all' if seed is None else seed} | {np.mean([r['network'] for r in sel]):.2f} "
                      f"| {np.mean([r['default'] for r in sel]):.2f} | {sum(r['applied'] for r in sel)}/{len(sel)} |")
    print("\n| alpha | runs applied | light direction error, mean (°) | intensity error, mean |")
    print("|---:|---:|---:|---:|")
    for alpha in alphas:
        sel = [r for r in rows if r["alpha"] == alpha and r["applied"]]
        if sel:
            print(f"| {alpha:g} | {len(sel)} | {np.mean([r['light_direction_deg'] for r in sel]):.2f} "
                  f"| {np.mean([r['light_intensity_error'] for r in sel]):.3f} |")
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()

"""Calibrated lights in the default pipeline: DiLiGenT ball, cat and reading (``../shared/real_dev``), K = 16.

Per object and seed: plain least squares (``run_object(obj, "woodham")``, DiLiGenT's directions and intensities)
and the default pipeline given the same lights (``predict --lights object``: the network, then the calibrated stage,
``run_object(obj, "geounips", lights="object")``), on the 16 images ``geoprior predict --max-images 16 --seed S``
draws; MAE over ``mask.png`` against the ground truth. The issue's bar: the calibrated mean at most 0.8 x least
squares'. Prints one markdown table per seed, the machine and the date.

    python benchmarks/lights_calibrated.py [--data ../shared/real_dev/diligent_crop] [--seeds 0] [--threads 2]

Not a test: pytest never collects this folder.
"""
from __future__ import annotations

import argparse
import datetime
import platform
import time
from pathlib import Path

import numpy as np
import torch

from geoprior.eval.runner import run_object
from geoprior.io.objects import read_object
from geoprior.models.pretrained import load_model
from geoprior.predict import Predictor

OBJECTS = ("ballPNG", "catPNG", "readingPNG")


def _cpu() -> str:
    try:
        names = [line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                 if line.startswith("model name")]
    except OSError:
        names = []
    return f"{names[0] if names else platform.processor()}, {torch.get_num_threads()} torch thread(s)"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "real_dev" /
                        "diligent_crop")
    parser.add_argument("--seeds", default="0")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--checkpoint", default=None, help="weights (default: the shipped demo model)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    model, _ = load_model(args.checkpoint)
    predictor = Predictor(model)
    print(f"{_cpu()}; {datetime.date.today().isoformat()}")
    for seed in (int(s) for s in args.seeds.split(",")):
        print(f"\nseed {seed}, K = 16\n")
        print("| object | least squares (°) | network (°) | network + calibrated stage (°) | ratio | stage | "
              "time (s) |")
        print("|---|---:|---:|---:|---:|---|---:|")
        rows = []
        for name in OBJECTS:
            obj = read_object(args.data / name)
            plain = run_object(obj, "woodham", k=16, seed=seed).mae
            start = time.perf_counter()
            result = run_object(obj, "geounips", predictor=predictor, k=16, seed=seed, lights="object")
            elapsed = time.perf_counter() - start
            network = run_object(obj, "geounips", predictor=predictor, k=16, seed=seed, shading="off").mae
            stage = result.refinement
            fitted = stage.statistics.get("fitted_fraction", 0.0)
            what = f"applied, {fitted:.3f} fitted" if stage.applied else "kept the network"
            rows.append((plain, network, result.mae))
            print(f"| {name.removesuffix('PNG')} | {plain:.2f} | {network:.2f} | {result.mae:.2f} | "
                  f"{result.mae / plain:.2f} | {what} | {elapsed:.1f} |")
        plain, network, calibrated = np.mean(rows, axis=0)
        print(f"| **mean** | {plain:.2f} | {network:.2f} | **{calibrated:.2f}** | **{calibrated / plain:.2f}** | | |")


if __name__ == "__main__":
    main()

"""The default pipeline on real captures: DiLiGenT ball, cat and reading (``../shared/real_dev``), K = 1, 4, 16.

Rows per object and K: the network alone (``shading="off"``), the default pipeline (network + the uncalibrated
stage, ``shading="auto"``; the stage needs 6 images, so below that it is the network), and calibrated least
squares (Woodham, given DiLiGenT's light directions and intensities, which the pipeline never reads). Images are
drawn as ``geoprior predict --max-images K --seed S`` draws them (one table per seed); MAE over ``mask.png``
against ``Normal_gt.png``. Also one timing row: the demo blob at 512², K = 16, network + stage (the issue's bound
is 40 s). With ``--renders DIR ...`` (folders of ``geoprior render`` scenes), one row per folder instead: the
network, the default (auto; how many scenes it applied the stage on, and how many it kept the shading's detail
on), the stage forced on, and the worst scene of auto against the network (K = 16).

    python benchmarks/real_dev.py [--data ../shared/real_dev/diligent_crop] [--ks 1,4,16] [--seeds 0] [--threads 2]
    python benchmarks/real_dev.py --renders DIR [DIR ...]
    python benchmarks/real_dev.py --checkpoint RUN/demo.safetensors   # another model (sidecar RUN/demo.json)
    python benchmarks/real_dev.py --json figures.json                   # the tables' figures, for a script

Not a test: pytest never collects this folder.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from geoprior.eval import mean_angular_error
from geoprior.eval.metrics import gt_valid_mask
from geoprior.eval.runner import run_object
from geoprior.io.objects import read_object
from geoprior.models.pretrained import load_model
from geoprior.predict import Predictor
from geoprior.render.blob import render_blob, write_diligent

OBJECTS = ("ballPNG", "catPNG", "readingPNG")


def _blob_timing(predictor: Predictor, folder: Path) -> tuple[float, float, float, bool]:
    """(network s, network + stage s, MAE, applied) on the 512² blob at K = 16."""
    obj = read_object(write_diligent(render_blob(size=512, num_lights=16, seed=0), folder))
    start = time.perf_counter()
    result = run_object(obj, "geounips", predictor=predictor, shading="auto")
    total = time.perf_counter() - start
    network = result.prediction.time_s if result.prediction is not None else float("nan")
    return network, total, float(result.mae), bool(result.refinement and result.refinement.applied)


def _table(predictor: Predictor, data: Path, ks: list[int], seed: int) -> dict[str, dict[str, list[float]]]:
    """Print the table of one image draw (``seed``): network, network + stage (auto), calibrated least squares.
    Returns {object or "mean": {"K=k": [network, auto, least squares]}} (NaN where least squares cannot run)."""
    print(f"\nseed {seed}\n")
    print("| object | K | network (°) | network + stage, auto (°) | stage applied | calibrated LS (°) |")
    print("|---|---:|---:|---:|---|---:|")
    sums: dict[int, np.ndarray] = {k: np.zeros(3) for k in ks}
    figures: dict[str, dict[str, list[float]]] = {}
    for name in OBJECTS:
        obj = read_object(data / name)
        for k in ks:
            net = run_object(obj, "geounips", predictor=predictor, k=k, seed=seed, shading="off")
            start = time.perf_counter()
            auto = run_object(obj, "geounips", predictor=predictor, k=k, seed=seed, shading="auto")
            ls = run_object(obj, "woodham", k=k, seed=seed).mae if k >= 3 else float("nan")
            refinement = auto.refinement
            applied = "yes" if refinement is not None and refinement.applied else \
                "detail" if refinement is not None and "detail" in refinement.statistics else "no"
            print(f"| {name} | {k} | {net.mae:.2f} | {auto.mae:.2f} | {applied} | "
                  f"{'n/a' if np.isnan(ls) else f'{ls:.2f}'} |", flush=True)
            if refinement is not None:
                scale = refinement.statistics.get("depth_scale_from", "-")
                print(f"<!-- {name} K={k}: {refinement.reason}; depth scale {refinement.depth_scale:.2f} from {scale}; "
                      f"{time.perf_counter() - start:.1f} s -->", flush=True)
            sums[k] += [net.mae, auto.mae, ls]
            figures.setdefault(name, {})[f"K={k}"] = [float(net.mae), float(auto.mae), float(ls)]
    for k in ks:
        mean = sums[k] / len(OBJECTS)
        ls = "n/a" if np.isnan(mean[2]) else f"{mean[2]:.2f}"
        print(f"| **mean** | {k} | {mean[0]:.2f} | {mean[1]:.2f} | | {ls} |")
        figures.setdefault("mean", {})[f"K={k}"] = [float(v) for v in mean]
    return figures


def _render_rows(predictor: Predictor, folders: list[Path]) -> None:
    """One row per folder of rendered scenes (K = 16, seed 0; MAE over the mask where the GT is valid): network,
    auto, "on", worst scene auto - network."""
    print("| scenes | count | network (°) | default (auto) (°) | applied | detail | `\"on\"` (°) "
          "| worst scene, auto − network |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for folder in folders:
        rows = []
        for scene in sorted(folder.glob("scene_*.data")):
            obj = read_object(scene)
            scored = obj.mask & gt_valid_mask(obj.normal_gt)  # the object, where the GT is valid
            off, auto, on = (run_object(obj, "geounips", predictor=predictor, k=16, seed=0, shading=mode)
                             for mode in ("off", "auto", "on"))
            rows.append(tuple(mean_angular_error(r.normals, obj.normal_gt, scored) for r in (off, auto, on))
                        + (bool(auto.refinement and auto.refinement.applied),
                           bool(auto.refinement and "detail" in auto.refinement.statistics)))
        r = np.array(rows, dtype=np.float64)
        print(f"| {folder.name} | {len(r)} | {r[:, 0].mean():.2f} | {r[:, 1].mean():.2f} | {int(r[:, 3].sum())} | "
              f"{int(r[:, 4].sum())} | {r[:, 2].mean():.2f} | {np.max(r[:, 1] - r[:, 0]):+.2f} |", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path,
                        default=Path(__file__).resolve().parents[1] / "../shared/real_dev/diligent_crop")
    parser.add_argument("--ks", default="1,4,16")
    parser.add_argument("--seeds", default="0", help="image draws, comma-separated: one table each")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--checkpoint", default=None,
                        help="weights to score (default: the shipped demo model); a sidecar NAME.json beside them sets "
                             "the inference settings")
    parser.add_argument("--no-timing", action="store_true", help="skip the 512² blob timing row")
    parser.add_argument("--renders", type=Path, nargs="+", help="folders of rendered scenes: their rows only")
    parser.add_argument("--json", type=Path, default=None,
                        help="also write the tables' figures: {seed: {object or mean: {K=k: [network, auto, LS]}}}")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    model, _ = load_model(args.checkpoint)
    predictor = Predictor(model)
    if args.renders:
        _render_rows(predictor, args.renders)
        return
    ks = [int(k) for k in args.ks.split(",")]
    tables = {seed: _table(predictor, args.data, ks, int(seed)) for seed in args.seeds.split(",")}
    if args.json is not None:
        args.json.write_text(json.dumps(tables, indent=1) + "\n")  # NaN (no least squares below 3 images) as NaN
    if not args.no_timing:
        import tempfile
        with tempfile.TemporaryDirectory() as tmp:
            network, total, mae, applied = _blob_timing(predictor, Path(tmp) / "blobPNG")
        print(f"\n512² blob, K = 16: network {network:.1f} s, network + stage {total:.1f} s "
              f"(stage applied: {applied}), MAE {mae:.2f}°")


if __name__ == "__main__":
    main()

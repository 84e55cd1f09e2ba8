"""``geoprior demo``: the main job on an embedded default, with nothing downloaded.

Renders an analytic scene (:mod:`geoprior.render.blob`: a textured, glossy blob under 16 known lights),
writes it as a DiLiGenT object, recovers normals with Woodham's calibrated least squares and with
GeoUniPS (the shipped demo weights, or ``--checkpoint``), with all 16 images and with a single one (where
only a prior can help: least squares needs three lights), then refines GeoUniPS's K = 16 normals with the
images' shading (:mod:`geoprior.shading.refine`, still with no light information), and writes normal maps, error maps,
one picture (``summary.png``: a row for K = 16, a row for K = 1) plus ``results.json``.

``--real``: the same pipeline on a real hand-held capture shipped with the package instead (:mod:`geoprior.captures`,
LINO-UniPS's basket, MIT): the network alone, the default and the stage forced on; no ground truth.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from geoprior.captures import BASKET_ATTRIBUTION, basket_folder
from geoprior.eval import angular_error_map, mean_angular_error
from geoprior.eval.runner import run_object
from geoprior.io import read_object, write_error_map, write_tiled_preview
from geoprior.io.atomic import atomic_write, atomic_write_text
from geoprior.io.normal_maps import write_normal_png
from geoprior.models.pretrained import default_checkpoint, load_model, read_sidecar
from geoprior.predict import Predictor, select_images
from geoprior.render.blob import render_blob, write_diligent
from geoprior.shading import uncalibrated_ps
from geoprior.shading.refine import MIN_REFINE_IMAGES, refine_with_shading

__all__ = ["DEMO_KS", "REAL_PANELS", "describe_checkpoint", "register", "run_demo", "run_real_demo"]

#: Images per run shown by the demo: all 16, and a single one.
DEMO_KS = (16, 1)


def _imwrite(path: Path, image_bgr: np.ndarray) -> None:
    if not cv2.imwrite(str(path), image_bgr):
        raise OSError(f"{path}: OpenCV could not write the image")


def _panel(image_bgr: np.ndarray, label: str, size: int) -> np.ndarray:
    tile = cv2.resize(image_bgr, (size, size), interpolation=cv2.INTER_NEAREST)
    bar = np.full((22, size, 3), 255, np.uint8)
    cv2.putText(bar, label, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([bar, tile], axis=0)


def _normal_bgr(n: np.ndarray, mask: np.ndarray) -> np.ndarray:
    rgb = np.rint(255 * (1 + n) / 2).clip(0, 255).astype(np.uint8) * mask[..., None]
    return np.ascontiguousarray(rgb[..., ::-1])


def _blank(label: str, size: int) -> np.ndarray:
    tile = np.full((size, size, 3), 255, np.uint8)
    cv2.putText(tile, "n/a", (size // 2 - 16, size // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    return _panel(tile, label, size)


def describe_checkpoint(checkpoint: Path, settings: Mapping[str, Any] | None = None) -> str:
    """One line on what a checkpoint is: the ``"what"`` it says about itself (``settings``, as
    ``GeoUniPS.from_pretrained`` read them into ``pretrained_settings``; None: read now, its header over its sidecar),
    else its path."""
    what = (read_sidecar(checkpoint) if settings is None else settings).get("what")
    return str(what) if what else f"GeoUniPS weights from {checkpoint}"


def _error_bgr(err: np.ndarray, mask: np.ndarray, vmax: float = 30.0) -> np.ndarray:
    levels = np.rint(255 * np.clip(np.nan_to_num(err) / vmax, 0, 1)).astype(np.uint8)
    colour = cv2.applyColorMap(levels, cv2.COLORMAP_JET)
    colour[~mask] = 0
    return colour


def run_demo(out: Path, *, checkpoint: Path | None = None, size: int = 128, seed: int = 0,
             overwrite: bool = False, device: str = "cpu") -> dict:
    """Run the demo into ``out``; returns the results dict (also written to ``out/results.json``)."""

    out = Path(out)
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise FileExistsError(f"{out} is not empty; pass --overwrite to replace its demo files")
    out.mkdir(parents=True, exist_ok=True)
    scene = render_blob(size=size, num_lights=16, seed=seed)
    obj = read_object(write_diligent(scene, out / "scene" / "blobPNG"))
    write_tiled_preview(out / "inputs.png", obj.images, overwrite=True)
    write_normal_png(out / "normal_gt.png", scene.normals, mask=scene.mask, overwrite=True)
    results: dict = {"scene": {"size": size, "lights": 16, "seed": seed}, "ks": list(DEMO_KS), "methods": {}}
    gt_panel = _panel(_normal_bgr(scene.normals, scene.mask), "ground truth", 192)
    methods: list[tuple[str, Predictor | None]] = [("woodham", None)]
    labels = {"woodham": "Woodham (calib.)", "geounips": "GeoUniPS (uncalib.)", "geounips+shading": "GeoUniPS+shading"}
    ckpt = checkpoint or default_checkpoint()
    if ckpt is not None:
        model, _ = load_model(ckpt)
        model.to(device)
        unsaid = "inference" not in model.pretrained_settings  # then run at the scene's own size
        methods.append(("geounips", Predictor(model, max_res=size if unsaid else None,
                                              tile_size=size if unsaid else None)))
        methods.append(("geounips+shading", None))  # refines the GeoUniPS run just before it
    else:
        print("no GeoUniPS weights found (no --checkpoint, no shipped demo model): running Woodham only",
              file=sys.stderr)
    rows = []
    for k in DEMO_KS:  # K = 16 (all images) first: its files keep the plain names
        first = int(select_images(obj.num_images, None if k == 16 else k, seed)[0])  # the run's first image
        row = [_panel(cv2.cvtColor((np.clip(obj.images[first], 0, 1) * 255).astype(np.uint8), cv2.COLOR_RGB2BGR),
                      f"input 1 of K={k}", 192), gt_panel]
        network = None  # the GeoUniPS run of this K, which "geounips+shading" refines
        for name, predictor in methods:
            label = labels[name]
            entry = results["methods"].setdefault(name, {"calibrated": name == "woodham", "by_k": {}})
            needs = 3 if name == "woodham" else MIN_REFINE_IMAGES if name == "geounips+shading" else 1
            if k < needs:  # least squares needs three lights, the shading fit six images
                entry["by_k"][f"K={k}"] = None
                row += [_blank(f"{label} K={k}", 192), _blank(f"needs {needs}+ images", 192)]
                continue
            if name == "geounips+shading":
                assert network is not None, "geounips+shading follows geounips in the method list"
                start = time.perf_counter()
                # the same call as run_object(..., refine_shading=True), on the network run already made
                refined = refine_with_shading(obj.images[network.indices], network.mask, network.normals)
                normals, elapsed = refined.normals, network.time_s + time.perf_counter() - start
                entry["by_k"][f"K={k}"] = {"applied": refined.applied, "depth_scale": refined.depth_scale}
            else:
                result = run_object(obj, name, predictor=predictor, k=None if k == 16 else k, seed=seed,
                                    shading="off")  # the network alone; "geounips+shading" adds the stage
                normals, elapsed = result.normals, result.time_s
                network = result if name == "geounips" else network
            err = angular_error_map(normals, scene.normals, scene.mask)
            mae = float(mean_angular_error(normals, scene.normals, scene.mask))
            suffix = "" if k == 16 else f"_k{k}"
            stem = name.replace("+", "_")
            write_normal_png(out / f"{stem}{suffix}_normal.png", normals, mask=scene.mask, overwrite=True)
            write_error_map(out / f"{stem}{suffix}_error30.png", err, 30.0, mask=scene.mask, overwrite=True)
            entry["by_k"].setdefault(f"K={k}", {}).update(mae_deg=mae, time_s=float(elapsed))
            if k == 16:
                entry.update(mae_deg=mae, time_s=float(elapsed))
            row += [_panel(_normal_bgr(normals, scene.mask), f"{label} K={k}", 192),
                    _panel(_error_bgr(err, scene.mask), f"error {mae:.1f} deg (0-30)", 192)]
        rows.append(np.concatenate(row, axis=1))
    if ckpt is not None:
        results["checkpoint"] = str(ckpt)
        results["model"] = describe_checkpoint(Path(ckpt), model.pretrained_settings)
    summary = np.concatenate(rows, axis=0)
    atomic_write(out / "summary.png", lambda tmp: _imwrite(tmp, summary), overwrite=True)
    atomic_write_text(out / "results.json", json.dumps(results, indent=2), overwrite=True)
    return results


#: The real demo's panels after the input: name (its ``<name>_normal.png``), label on the picture.
REAL_PANELS = (("network", "GeoUniPS alone"), ("default", "default (auto)"), ("shading_on", "--shading on"))


def run_real_demo(out: Path, *, checkpoint: Path | None = None, overwrite: bool = False, device: str = "cpu",
                  panel: int = 256) -> dict[str, Any]:
    """The default pipeline on the shipped real capture (:mod:`geoprior.captures`: a basket under a hand-held light
    in a lit room, no calibration, no mask, no ground truth) into ``out``: the network alone, the default (the
    stage on auto) and the stage forced on, as normal maps and ``summary.png``; what the stage decided and why in
    ``results.json`` (also returned)."""
    out = Path(out)
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise FileExistsError(f"{out} is not empty; pass --overwrite to replace its demo files")
    ckpt = checkpoint or default_checkpoint()
    if ckpt is None:
        raise FileNotFoundError("demo --real needs GeoUniPS weights: no --checkpoint and no shipped demo model")
    obj = read_object(basket_folder())
    model, _ = load_model(ckpt)
    network = run_object(obj, "geounips", predictor=Predictor(model.to(device)), shading="off")
    images = obj.images[network.indices]
    stages = {"default": uncalibrated_ps(images, network.mask, network.normals),
              "shading_on": uncalibrated_ps(images, network.mask, network.normals, mode="on")}
    out.mkdir(parents=True, exist_ok=True)
    write_tiled_preview(out / "inputs.png", images, overwrite=True)
    normals = {"network": network.normals, **{name: stage.normals for name, stage in stages.items()}}
    first = (np.clip(images[0], 0, 1) * 255).astype(np.uint8)
    row = [_panel(cv2.cvtColor(first, cv2.COLOR_RGB2BGR), f"input 1 of {len(images)}", panel)]
    for name, label in REAL_PANELS:
        write_normal_png(out / f"{name}_normal.png", normals[name], mask=network.mask, overwrite=True)
        row.append(_panel(_normal_bgr(normals[name], network.mask), label, panel))
    summary = np.concatenate(row, axis=1)
    atomic_write(out / "summary.png", lambda tmp: _imwrite(tmp, summary), overwrite=True)
    default = stages["default"]
    scalars = {k: v for k, v in default.statistics.items() if isinstance(v, (int, float, str, bool, type(None)))}
    results = {"capture": BASKET_ATTRIBUTION, "images": len(images), "size": list(obj.size), "checkpoint": str(ckpt),
               "model": describe_checkpoint(Path(ckpt), model.pretrained_settings),
               "network_time_s": float(network.time_s),
               "default": {"outcome": default.outcome, "reason": default.reason,
                           "detail": default.statistics.get("detail"), "statistics": scalars}}
    atomic_write_text(out / "results.json", json.dumps(results, indent=2), overwrite=True)
    return results


def _cmd_demo(args: argparse.Namespace) -> int:
    try:
        if args.real:
            results = run_real_demo(Path(args.out), checkpoint=args.checkpoint, overwrite=args.overwrite,
                                    device=args.device)
        else:
            results = run_demo(Path(args.out), checkpoint=args.checkpoint, size=args.size, seed=args.seed,
                               overwrite=args.overwrite, device=args.device)
    except (FileExistsError, FileNotFoundError, ValueError) as err:
        print(f"geoprior demo: error: {err}", file=sys.stderr)
        return 1
    if args.real:
        print(f"demo model: {results['model']}\n{results['capture']}\n"
              f"default: {results['default']['outcome']} ({results['default']['reason']})\n"
              f"wrote {args.out}/summary.png (input, GeoUniPS alone, the default, --shading on) and results.json")
        return 0
    if "model" in results:
        print(f"demo model: {results['model']}")
    ks = results["ks"]
    print("\n| method | " + " | ".join(f"MAE K={k} (deg)" for k in ks) + " | time K=16 (s) |")
    print("|---|" + "---|" * (len(ks) + 1))
    for name, r in results["methods"].items():
        cells = [f"{c['mae_deg']:.2f}" if c else "n/a (too few images)" for c in (r["by_k"][f"K={k}"] for k in ks)]
        print(f"| {name}{' (calibrated)' if r['calibrated'] else ''} | " + " | ".join(cells)
              + f" | {r['time_s']:.2f} |")
    print(f"\nwrote {args.out}/summary.png (rows K=16 and K=1: input, ground truth, normal and error maps) "
          "and results.json")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``demo`` to the ``geoprior`` command line."""
    p = subparsers.add_parser("demo", help="render a scene, run Woodham and GeoUniPS, write pictures",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("-o", "--out", default="geoprior_demo", help="output folder (default: geoprior_demo)")
    p.add_argument("--checkpoint", type=Path, default=None, help="GeoUniPS weights (default: the shipped demo model)")
    p.add_argument("--size", type=int, default=128, help="scene size in pixels (default 128)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu")
    p.add_argument("--overwrite", action="store_true")
    p.add_argument("--real", action="store_true",
                   help="run on the shipped real capture instead (a basket under a hand-held light in a lit room; "
                        "LINO-UniPS's, MIT): the network alone, the default and --shading on, no ground truth")
    p.set_defaults(func=_cmd_demo)

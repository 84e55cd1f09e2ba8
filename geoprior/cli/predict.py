"""``geoprior predict``: normal maps (and optionally surfaces) for an object folder or a folder of objects.

Each object is written to OUTPUT/<object>/ atomically, with result.json recording its identity (settings and input,
:mod:`geoprior.io.identity`); a rerun keeps a complete result of the same identity unless ``--overwrite``. Under
``torchrun`` rank r takes objects r, r + N, ... and rank 0 prints the summary.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from geoprior.distributed import gather_all, shard, teardown
from geoprior.errors import UsageError
from geoprior.eval.runner import find_objects, run_object
from geoprior.io.atomic import atomic_write_text, commit_folder, staging_folder
from geoprior.io.identity import file_identity, finished_record, object_identity
from geoprior.io.images import read_image, write_error_map, write_tiled_preview
from geoprior.io.layouts import LAYOUTS, layout_frame, write_layout
from geoprior.io.lights import write_lights_json, write_lp
from geoprior.io.objects import PSObject, read_object
from geoprior.predict import Predictor
from geoprior.shading import MIN_IMAGES, THRESHOLDS
from geoprior.surface.outputs import OPTIONAL_FILES, SURFACE_FILES, write_surface_outputs

from .common import (
    failure_summary,
    make_predictor,
    model_options,
    positive_int,
    prepare_output,
    progress,
    shading_mode_of,
    shading_option,
    start_processes,
)
from .integrate import add_surface_options, camera_from_args, integrate_with_progress

__all__ = ["FORMATS", "register"]

_logger = logging.getLogger("geoprior.cli")

FORMATS = ("png16", "exr", "npy")


_PREVIEW_SIDE = 256


def _format_list(text: str) -> list[str]:
    formats = [f.strip().lower() for f in text.split(",") if f.strip()]
    bad = [f for f in formats if f not in FORMATS + ("png",)]
    if bad:
        raise argparse.ArgumentTypeError(f"unknown format(s) {bad}; choose from {', '.join(FORMATS)}")
    return [f for f in formats if f != "png"]  # normal.png is always written


def _preview_stack(obj: PSObject, indices: np.ndarray) -> np.ndarray:
    """Chosen images, scaled to [0, 1] by their common maximum and shrunk to at most 256 px."""
    images = obj.images[indices]
    peak = float(images.max()) or 1.0
    H, W = images.shape[1:3]
    scale = min(1.0, _PREVIEW_SIDE / max(H, W))
    size = (max(1, round(W * scale)), max(1, round(H * scale)))
    return np.stack([cv2.resize(im / peak, size, interpolation=cv2.INTER_AREA) for im in images])


def _object_name(folder: Path) -> str:
    """Output folder name of an object: its folder name without the official ``.data`` suffix."""
    return folder.name.removesuffix(".data") or folder.name


def _predict_settings(args: argparse.Namespace, predictor: Predictor, source: dict[str, Any]) -> dict[str, Any]:
    """What every result of this run depends on, stored in result.json; :func:`object_identity` adds the input."""
    return {"seed": args.seed, "max_images": args.max_images, "protocol": args.protocol,
            "max_res": predictor.max_res, "tile_size": predictor.tile_size, "dtype": args.dtype,
            "scalable": predictor.scalable, "pixel_samples": predictor.pixel_samples, "formats": sorted(args.format),
            "precision": predictor.precision.name, "surface": _surface_settings(args),
            "frame": layout_frame(args.layout, args.frame), "layout": args.layout,
            "shading": shading_mode_of(args), **source,
            **({"ambient": file_identity(args.ambient)} if args.ambient is not None else {})}


def _surface_settings(args: argparse.Namespace) -> dict[str, Any] | None:
    """The ``predict --surface`` options a result depends on (None without ``--surface``); the camera by the
    contents of the intrinsics file (read once by :func:`_check_surface_options`), not its name."""
    if not getattr(args, "surface", False):
        return None
    settings = {key: getattr(args, key) for key in ("surface_method", "scheme", "k", "max_iter", "tol", "obj")}
    matrix = getattr(args, "intrinsics_matrix", None)
    settings["camera"] = ({"intrinsics": matrix} if matrix is not None else {"focal": args.focal}
                          if args.focal is not None else "orthographic")
    return settings


def _check_surface_options(args: argparse.Namespace) -> None:
    """``predict --surface``: check every surface option, the intrinsics file and scipy before any object runs
    (and keep the intrinsics matrix for the settings)."""
    args.intrinsics_matrix = None
    if not args.surface:
        return
    try:
        import scipy.sparse  # noqa: F401
    except ImportError:
        raise UsageError("--surface needs scipy: pip install 'geoprior[surface]'") from None
    if args.max_iter < 1:
        raise UsageError(f"--max-iter must be >= 1, got {args.max_iter}")
    if not (args.tol > 0 and np.isfinite(args.tol)):
        raise UsageError(f"--tol must be a positive number, got {args.tol}")
    if not (args.k > 0 and np.isfinite(args.k)):
        raise UsageError(f"--k must be a positive number, got {args.k}")
    if args.focal is not None and not (np.isfinite(args.focal) and args.focal > 0):
        raise UsageError(f"--focal must be a positive number of pixels, got {args.focal}")
    if args.intrinsics:
        from geoprior.surface.projection import read_intrinsics

        try:
            args.intrinsics_matrix = read_intrinsics(args.intrinsics).matrix.tolist()
        except (OSError, ValueError) as err:
            raise UsageError(f"--intrinsics {args.intrinsics}: {err}") from None


def _check_unique_names(objects: Sequence[Path]) -> None:
    """Each object writes OUT/<name>/: two inputs with one name (``ball/`` and ``ball.data/``) are an error."""
    by_name: dict[str, list[Path]] = {}
    for folder in objects:
        by_name.setdefault(_object_name(folder), []).append(folder)
    clashes = {name: folders for name, folders in by_name.items() if len(folders) > 1}
    if clashes:
        listed = "; ".join(f"{name}: {', '.join(str(f) for f in folders)}" for name, folders in clashes.items())
        raise UsageError(f"objects that would write the same output folder: {listed}; rename one of them")


def _write_object(folder: Path, out: Path, args: argparse.Namespace, predictor: Predictor,
                  source: dict[str, Any]) -> tuple[dict[str, Any], bool]:
    """Predict one object and write OUT/<object>/ atomically -> (the result.json content, reused).

    Without ``--overwrite`` a complete earlier result of the same settings is reused (``reused`` True) and
    an incomplete one of ours is redone, so a killed job picks up where it stopped."""
    name = _object_name(folder)
    dest = out / name
    settings = object_identity(_predict_settings(args, predictor, source), folder)
    replace = args.overwrite
    if dest.exists() and not args.overwrite:
        done = finished_record(dest, settings)
        if done is not None:
            return done, True
        replace = True  # ours, with a file missing: redo it
    obj = read_object(folder)
    ambient = read_image(args.ambient, allow_black=True).pixels if args.ambient is not None else None  # light off
    result = run_object(obj, "geounips", predictor=predictor, k=args.max_images, seed=args.seed,
                        protocol=args.protocol, shading=shading_mode_of(args), ambient_photo=ambient)
    stage = result.refinement
    albedo = stage.albedo if stage is not None else None  # None unless the stage applied
    with staging_folder(dest) as tmp:
        written = write_layout(tmp, name, result.normals, result.mask, layout=args.layout, frame=args.frame,
                               formats=args.format, albedo=albedo, root=out,
                               overwrite=replace)
        if result.error is not None:
            written.append(write_error_map(tmp / "error.png", result.error, 90.0, mask=result.eval_mask).name)
            written.append(write_error_map(tmp / "error30.png", result.error, 30.0, mask=result.eval_mask).name)
        written.append(write_tiled_preview(tmp / "inputs.png", _preview_stack(obj, result.indices)).name)
        if stage is not None and stage.applied:  # the stage's lights, in the output's frame
            names = [obj.files[i].name for i in result.indices] if obj.files else [str(i) for i in result.indices]
            ambient = np.asarray(stage.statistics.get("ambient", np.zeros(len(names))), dtype=np.float64)
            written.append(write_lights_json(tmp / "lights.json", stage.lights, names, frame=settings["frame"],
                                             ambient=ambient).name)
            written.append(write_lp(tmp / "lights.lp", stage.lights, names, frame=settings["frame"]).name)
        surface_record = _write_surface(tmp, obj, result, args) if args.surface else None
        if surface_record is not None and "error" not in surface_record:
            written += surface_record["outputs"]
        prediction = result.prediction
        record = {
            "object": name,
            "input": settings["input"]["path"],
            "mae_deg": result.mae,
            "protocol": result.protocol,
            "time_s": round(result.time_s, 4),
            "seed": args.seed,
            "max_images": args.max_images,
            "num_images": len(result.indices),
            "images": [obj.files[i].name for i in result.indices] if obj.files else result.indices.tolist(),
            "indices": result.indices.tolist(),
            "mask_source": obj.meta.get("mask_source"),
            "roi": list(prediction.roi) if prediction else None,
            "working_size": prediction.working_size if prediction else None,
            "tiles": prediction.tiles if prediction else None,
            "scalable": predictor.scalable,
            "pixel_samples": predictor.pixel_samples,
            **source,
            "frame": settings["frame"],
            "layout": args.layout,
            "settings": settings,
            "shading": _shading_record(result.shading, stage),
            "surface": _surface_summary(surface_record),
            "outputs": written + ["result.json"],
        }
        atomic_write_text(tmp / "result.json", json.dumps(record, indent=2) + "\n")
        commit_folder(tmp, dest, overwrite=replace)
    return record, False


def _shading_record(mode: str | None, stage: Any) -> dict[str, Any]:
    """What the uncalibrated stage did, in result.json: its mode, whether its normals were kept, why (the
    statistic that decided), the statistics it read and the bounds of the auto rule."""
    if stage is None:
        return {"mode": mode or "off", "applied": False, "reason": "shading off"}
    return {"mode": mode, "applied": bool(stage.applied), "reason": stage.reason, "statistics": stage.statistics,
            "thresholds": dict(THRESHOLDS), "albedo": stage.albedo is not None}


def _write_surface(folder: Path, obj: PSObject, result: Any, args: argparse.Namespace) -> dict[str, Any]:
    """``predict --surface``: integrate the predicted normals into ``folder`` (coloured by the mean image).

    A surface that fails (a solve that does not converge, a degenerate mask) fails only the surface part: its
    files are removed from ``folder`` and ``{"error": ...}`` is returned, so the normals are still written."""
    try:
        camera = camera_from_args(args, result.normals.shape[:2])
        surface = integrate_with_progress(result.normals, result.mask, camera, args,
                                          source=f"{folder.name} normals",
                                          back_facing="clamp")  # network normals: tilt the few back-facing ones
        mean = obj.images[result.indices].mean(axis=0)
        colors = mean / (float(mean.max()) or 1.0)
        names = write_surface_outputs(folder, surface, colors, obj=args.obj, extra={"scheme": args.scheme},
                                      frame=layout_frame(args.layout, args.frame))
    except (ValueError, ArithmeticError, MemoryError) as err:
        for name in (*SURFACE_FILES, *OPTIONAL_FILES):
            (folder / name).unlink(missing_ok=True)
        _logger.debug("surface failed", exc_info=True)
        return {"error": f"{type(err).__name__}: {err}"}
    return {**surface.to_json(), "scheme": args.scheme, "outputs": names}


def _surface_summary(record: dict[str, Any] | None) -> dict[str, Any] | None:
    """The surface part of result.json: what ran, or the error that failed it (None without ``--surface``)."""
    if record is None:
        return None
    if "error" in record:
        return {"error": record["error"]}
    return {k: record[k] for k in ("method", "scheme", "iterations", "energy", "time_s")}


def _cmd_predict(args: argparse.Namespace) -> int:
    if shading_mode_of(args) == "on" and args.max_images is not None and args.max_images < MIN_IMAGES:
        raise UsageError(f"--shading on / --refine-shading needs at least {MIN_IMAGES} images, got --max-images "
                         f"{args.max_images}")
    layout_frame(args.layout, args.frame)  # a frame the layout's tool cannot read is refused before anything runs
    objects = find_objects(args.input)
    _check_unique_names(objects)
    _check_surface_options(args)
    out = prepare_output(Path(args.output))
    if "exr" in args.format:
        try:
            import OpenEXR  # noqa: F401
        except ImportError:
            raise UsageError("--format exr needs the OpenEXR package: pip install OpenEXR") from None
    proc = start_processes(args)
    try:
        predictor, source = make_predictor(args, proc.device)
        mine = shard(objects, proc)  # this rank's objects; each result goes to its own folder, atomically
        results: list[tuple[int, tuple[dict[str, Any] | None, bool, str | None]]] = []
        for index, folder in progress(mine, len(mine), "predict", proc):
            try:
                record, reused = _write_object(folder, out, args, predictor, source)
            except Exception as err:  # noqa: BLE001 -- one object's failure must not stop the others
                _logger.debug("%s failed", folder, exc_info=True)
                where = "" if str(folder) in str(err) else f"{folder}: "
                print(f"geoprior predict: error: {where}{err}", file=sys.stderr)
                results.append((index, (None, False, f"{where}{err}")))
                continue
            mae = record["mae_deg"]
            mae_text = f"MAE {mae:.2f} deg" if mae is not None else "no GT"
            what = "complete already, kept" if reused else f"{record['num_images']} images, {record['time_s']:.1f} s"
            print(f"{record['object']}: {mae_text}, {what} -> {out / record['object']}")
            surface_error = (record.get("surface") or {}).get("error")
            if surface_error:  # the normals are written; only the surface part failed
                print(f"geoprior predict: error: {folder}: surface: {surface_error}", file=sys.stderr)
            results.append((index, (record, reused, f"surface: {surface_error}" if surface_error else None)))
        gathered = gather_all(results, len(objects), proc)
    finally:
        teardown(proc)
    failures = [(objects[i].name, reason) for i, (_, _, reason) in enumerate(gathered) if reason is not None]
    if proc.is_main:
        reused = sum(entry[1] for entry in gathered)
        if reused:
            print(f"{reused} of {len(objects)} object(s) had complete results in {out} and were kept "
                  "(--overwrite redoes them)")
        maes = [r["mae_deg"] for r, _, _ in gathered if r is not None and r["mae_deg"] is not None]
        if maes:
            print(f"mean MAE over {len(maes)} object(s): {sum(maes) / len(maes):.2f} deg")
        if failures:
            failure_summary("predict", failures, len(objects), "object")
    return 1 if failures else 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``predict`` to the ``geoprior`` command line."""
    p = subparsers.add_parser("predict", help="normal maps for an object folder or a folder of objects")
    p.add_argument("input", help="object folder (images, optional mask.png / GT), or a folder of them")
    p.add_argument("-o", "--output", required=True, help="output folder; results go to OUTPUT/<object>/")
    model_options(p, multi_seed=False)
    p.add_argument("--max-images", type=positive_int, default=None,
                   help="use a seeded random subset of this many images (default: all, in file order)")
    p.add_argument("--format", type=_format_list, default=[],
                   help=f"extra normal-map formats, comma-separated: {','.join(FORMATS)}")
    p.add_argument("--overwrite", action="store_true",
                   help="redo and replace existing OUTPUT/<object>/ folders (default: keep complete ones of the "
                        "same settings, so a rerun resumes)")
    shading_option(p)
    p.add_argument("--refine-shading", action="store_true",
                   help="the same as --shading on (kept for older scripts)")
    p.add_argument("--ambient", type=Path, default=None, metavar="FILE",
                   help="a photograph of the scene with the moving light off (same camera and exposure): subtracted "
                        "from every image before the shading stage; recorded in result.json")
    p.add_argument("--frame", choices=("diligent", "opengl", "opencv"), default=None,
                   help="camera frame of the normals and meshes written (default: the layout's; diligent = opengl: "
                        "x right, y up, z toward the camera; opencv: x right, y down, z forward)")
    p.add_argument("--layout", choices=tuple(LAYOUTS), default="ours",
                   help="file names and encodings: ours (default), meshroom (<object>_normals.png 16-bit, ...), "
                        "rnb-neus2 (OUTPUT/normal|mask|albedo/<object>.png); see README 'Outputs'")
    p.add_argument("--surface", action="store_true",
                   help="also integrate each normal map: depth.npy/.exr/.png, mesh.ply, preview.png, surface.json")
    add_surface_options(p, method_flag="--surface-method")
    p.set_defaults(func=_cmd_predict)

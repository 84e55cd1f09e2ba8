"""The ``geoprior`` command line (the only argparse in the package): predict, eval, convert, info, weights.

``render`` and ``train`` are plugins: when ``geoprior.render.cli`` / ``geoprior.train.cli`` exist, their
``register(subparsers)`` adds the sub-command (a parser with ``set_defaults(func=...)``); otherwise they are absent.
Every command returns an exit status; user errors print ``geoprior <command>: error: ...`` and return 1.

``predict`` and ``eval`` run as one process or as several under ``torchrun`` (or any launcher that sets RANK,
WORLD_SIZE, LOCAL_RANK, MASTER_ADDR/PORT): rank r takes objects r, r + N, ... on its own device (``cuda:LOCAL_RANK``
or the CPU), writes them as a single process would, and every rank gathers the per-object records (gloo) so rank 0
prints and writes the same summary, table and JSON as one process. A rerun keeps complete results of the same
settings (``predict``: OUT/<object>/result.json; ``eval``: ``--records DIR``) unless ``--overwrite``.
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import sys
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import asdict
from datetime import timedelta
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from geoprior.checkpoint import CheckpointError, read_state_dict, save_safetensors
from geoprior.errors import UsageError
from geoprior.distributed import Process, gather_all, setup_process, shard, teardown
from geoprior.eval.metrics import format_error_table
from geoprior.hub import KNOWN_WEIGHTS, cached_path, resolve_weights
from geoprior.eval.runner import (
    ObjectRecord,
    find_objects,
    iter_dataset,
    k_label,
    records_to_json,
    records_to_table,
    run_object,
    shading_mode,
)
from geoprior.io.atomic import atomic_write_text, commit_folder, staging_folder
from geoprior.io.datasets import PSObject, input_fingerprint, read_object
from geoprior.io.images import write_error_map, write_tiled_preview
from geoprior.io.layouts import LAYOUTS, layout_frame, write_layout
from geoprior.models import GeoUniPS, infer_preset, list_presets, match_presets
from geoprior.models.pretrained import closest_preset, problem_summary, read_geounips_state_dict
from geoprior.precision import PRECISIONS
from geoprior.predict import Predictor
from geoprior.shading import MIN_IMAGES, THRESHOLDS

__all__ = ["build_parser", "default_checkpoint", "load_model", "main"]

_logger = logging.getLogger("geoprior.cli")

FORMATS = ("png16", "exr", "npy")
_DTYPES = {"float32": torch.float32, "float16": torch.float16, "bfloat16": torch.bfloat16, "float64": torch.float64}
_PREVIEW_SIDE = 256
#: Collective timeout under torchrun: ranks meet once, after all their objects, so a rank may wait for hours.
_GATHER_TIMEOUT = timedelta(days=7)


#: A user error: printed without a traceback, exit status 1 (the library's :class:`~geoprior.errors.UsageError`).
CLIError = UsageError


# ----------------------------------------------------------------------------------------------- argument types


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer (>= 1), got {value}")
    return value


def _int_list(text: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not values:
        raise argparse.ArgumentTypeError(f"expected at least one integer (e.g. 0,1,2), got {text!r}")
    return values


def _k_list(text: str) -> list[int | None]:
    """"1,4,16,all" -> [1, 4, 16, None]."""
    out: list[int | None] = []
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        if part.lower() == "all":
            out.append(None)
            continue
        out.append(_positive_int(part))
    if not out:
        raise argparse.ArgumentTypeError("expected K values like 1,4,16,all")
    return out


def _format_list(text: str) -> list[str]:
    formats = [f.strip().lower() for f in text.split(",") if f.strip()]
    bad = [f for f in formats if f not in FORMATS + ("png",)]
    if bad:
        raise argparse.ArgumentTypeError(f"unknown format(s) {bad}; choose from {', '.join(FORMATS)}")
    return [f for f in formats if f != "png"]  # normal.png is always written


# ----------------------------------------------------------------------------------------------- model loading


DEMO_WEIGHTS = Path(__file__).resolve().parent / "weights" / "demo.safetensors"


def default_checkpoint() -> Path | None:
    """The checkpoint used when ``--checkpoint`` is not given: the small demo model shipped in the package
    (``geoprior/weights/demo.safetensors``; trained on our synthetic scenes, see docs/demo_model.md), if present."""
    return DEMO_WEIGHTS if DEMO_WEIGHTS.is_file() else None


def _resolve_device(device: str) -> torch.device:
    if device == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda")
        mps = getattr(torch.backends, "mps", None)
        return torch.device("mps" if mps is not None and mps.is_available() else "cpu")
    try:
        resolved = torch.device(device)
    except RuntimeError as err:
        raise CLIError(f"--device {device!r}: {err}") from None
    if resolved.type == "cuda" and not torch.cuda.is_available():
        raise CLIError(f"--device {device}: CUDA is not available on this machine")
    if resolved.type == "mps" and not (getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()):
        raise CLIError(f"--device {device}: Apple MPS is not available on this machine")
    return resolved


def load_model(checkpoint: str | Path | None, preset: str | None = None, *, random_weights: bool = False,
               seed: int = 0) -> tuple[GeoUniPS, dict[str, Any]]:
    """The model for predict/eval and a description of where its weights came from.

    ``checkpoint`` (or :func:`default_checkpoint`) is loaded strictly; ``preset`` None: the preset is inferred
    from the checkpoint's keys and shapes. Without a checkpoint, fresh random weights (seeded, without touching
    the global RNG) only if ``random_weights``; otherwise a :class:`CLIError` says what to pass.
    """
    if preset is not None and preset not in list_presets():
        raise CLIError(f"unknown preset {preset!r}; known: {', '.join(list_presets())}")
    if checkpoint is not None and random_weights:
        raise CLIError("--random-weights and --checkpoint exclude each other")
    path = resolve_weights(checkpoint) if checkpoint is not None else (None if random_weights else default_checkpoint())
    if path is not None:
        model = GeoUniPS.from_pretrained(path, config=preset or "auto")
        _logger.info("loaded %s as preset %s", path, model.preset)
        return model, {"checkpoint": str(path), "preset": model.preset, "random_weights": False}
    if not random_weights:
        raise CLIError("no checkpoint: pass --checkpoint PATH (official ckpt.pytmodel or a .safetensors from "
                       "'geoprior convert'), or --random-weights --preset NAME for a smoke test")
    name = preset or "paper"
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = GeoUniPS.from_preset(name)
    message = (f"WARNING: using RANDOM weights (preset {name!r}); the normals are meaningless. "
               "Pass --checkpoint for real results.")
    _logger.info(message)
    print("!" * 80 + "\n" + message + "\n" + "!" * 80, file=sys.stderr)
    return model.eval(), {"checkpoint": None, "preset": name, "random_weights": True}


def _make_predictor(args: argparse.Namespace, device: torch.device) -> tuple[Predictor, dict[str, Any]]:
    model, source = load_model(args.checkpoint, args.preset, random_weights=args.random_weights, seed=args.seed[0]
                               if isinstance(args.seed, list) else args.seed)
    model = model.to(device=device, dtype=_DTYPES[args.dtype])
    predictor = Predictor(model, precision=args.precision, max_res=args.max_res, tile_size=args.tile_size,
                          scalable=args.scalable, pixel_samples=args.pixel_samples)
    return predictor, source


# ----------------------------------------------------------------------------------------------- output folders


def _prepare_output(out: Path) -> Path:
    """Create ``out`` if needed and check that files can be created in it."""
    if out.exists() and not out.is_dir():
        raise CLIError(f"{out}: output path exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = Path(tempfile.mkdtemp(dir=out, prefix=".geoprior-write-test-"))
        probe.rmdir()
    except OSError as err:
        raise CLIError(f"{out}: output folder is not writable ({err.strerror or err})") from None
    return out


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
    """What every result of this run depends on, stored in result.json; :func:`_object_identity` adds the input."""
    return {"seed": args.seed, "max_images": args.max_images, "protocol": args.protocol,
            "max_res": predictor.max_res, "tile_size": predictor.tile_size, "dtype": args.dtype,
            "scalable": predictor.scalable, "pixel_samples": predictor.pixel_samples, "formats": sorted(args.format),
            "precision": predictor.precision.name, "surface": _surface_settings(args),
            "frame": layout_frame(args.layout, args.frame), "layout": args.layout,
            "shading": _shading_mode(args), **source}


def _shading_mode(args: argparse.Namespace) -> str:
    """The uncalibrated stage's mode from ``--shading`` / ``--refine-shading`` (:func:`shading_mode`)."""
    return shading_mode(getattr(args, "method", "geounips"), args.shading, getattr(args, "refine_shading", False))


def _object_identity(settings: dict[str, Any], folder: Path) -> dict[str, Any]:
    """``settings`` plus the identity of the input folder (resolved path and a fingerprint of its files)."""
    return {**settings, "input": input_fingerprint(folder)}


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


_ABSENT = "<absent>"


def setting_differences(saved: dict[str, Any], current: dict[str, Any]) -> list[str]:
    """Every key whose value differs between two settings records, compared both ways (a key present in only
    one of them differs too), as ``"key: old -> new"``."""
    keys = sorted(set(saved) | set(current))
    return [f"{key}: {saved.get(key, _ABSENT)!r} -> {current.get(key, _ABSENT)!r}" for key in keys
            if saved.get(key, _ABSENT) != current.get(key, _ABSENT)]


def _check_surface_options(args: argparse.Namespace) -> None:
    """``predict --surface``: check every surface option, the intrinsics file and scipy before any object runs
    (and keep the intrinsics matrix for the settings)."""
    args.intrinsics_matrix = None
    if not args.surface:
        return
    try:
        import scipy.sparse  # noqa: F401
    except ImportError:
        raise CLIError("--surface needs scipy: pip install 'geoprior[surface]'") from None
    if args.max_iter < 1:
        raise CLIError(f"--max-iter must be >= 1, got {args.max_iter}")
    if not (args.tol > 0 and np.isfinite(args.tol)):
        raise CLIError(f"--tol must be a positive number, got {args.tol}")
    if not (args.k > 0 and np.isfinite(args.k)):
        raise CLIError(f"--k must be a positive number, got {args.k}")
    if args.focal is not None and not (np.isfinite(args.focal) and args.focal > 0):
        raise CLIError(f"--focal must be a positive number of pixels, got {args.focal}")
    if args.intrinsics:
        from geoprior.surface.camera import read_intrinsics

        try:
            args.intrinsics_matrix = read_intrinsics(args.intrinsics).matrix.tolist()
        except (OSError, ValueError) as err:
            raise CLIError(f"--intrinsics {args.intrinsics}: {err}") from None


def _check_unique_names(objects: Sequence[Path]) -> None:
    """Each object writes OUT/<name>/: two inputs with one name (``ball/`` and ``ball.data/``) are an error."""
    by_name: dict[str, list[Path]] = {}
    for folder in objects:
        by_name.setdefault(_object_name(folder), []).append(folder)
    clashes = {name: folders for name, folders in by_name.items() if len(folders) > 1}
    if clashes:
        listed = "; ".join(f"{name}: {', '.join(str(f) for f in folders)}" for name, folders in clashes.items())
        raise CLIError(f"objects that would write the same output folder: {listed}; rename one of them")


def _finished_record(dest: Path, settings: dict[str, Any]) -> dict[str, Any] | None:
    """The result.json of a complete earlier result in ``dest`` made with ``settings``; None if it is incomplete
    (then it is redone). Raises FileExistsError for a folder that is not ours or holds other settings' result."""
    try:
        record = json.loads((dest / "result.json").read_text())
    except (OSError, ValueError):
        raise FileExistsError(f"{dest}: exists but holds no readable result.json; pass --overwrite to replace "
                              "it") from None
    if not isinstance(record, dict) or not isinstance(record.get("outputs"), list):
        raise FileExistsError(f"{dest}/result.json: not a geoprior result; pass --overwrite to replace it")
    saved = record.get("settings")
    if not isinstance(saved, dict):
        raise FileExistsError(f"{dest}: exists from a run that recorded no settings (an older geoprior); pass "
                              "--overwrite to replace it")
    changed = setting_differences(saved, settings)
    if changed:
        more = f"; and {len(changed) - 4} more" if len(changed) > 4 else ""
        raise FileExistsError(f"{dest}: exists from a run with other settings or another input "
                              f"({'; '.join(changed[:4])}{more}); pass --overwrite to replace it")
    if not all((dest / name).is_file() for name in record["outputs"]):
        return None
    return record


def _write_object(folder: Path, out: Path, args: argparse.Namespace, predictor: Predictor,
                  source: dict[str, Any]) -> tuple[dict[str, Any], bool]:
    """Predict one object and write OUT/<object>/ atomically -> (the result.json content, reused).

    Without ``--overwrite`` a complete earlier result of the same settings is reused (``reused`` True) and
    an incomplete one of ours is redone, so a killed job picks up where it stopped."""
    name = _object_name(folder)
    dest = out / name
    settings = _object_identity(_predict_settings(args, predictor, source), folder)
    replace = args.overwrite
    if dest.exists() and not args.overwrite:
        done = _finished_record(dest, settings)
        if done is not None:
            return done, True
        replace = True  # ours, with a file missing: redo it
    obj = read_object(folder)
    result = run_object(obj, "geounips", predictor=predictor, k=args.max_images, seed=args.seed,
                        protocol=args.protocol, shading=_shading_mode(args))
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
    from geoprior.surface.cli import SURFACE_FILES, camera_from_args, integrate_with_progress, write_surface_outputs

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
        for name in (*SURFACE_FILES, "mesh.obj", "K.txt"):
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


def _progress(iterable, total: int, desc: str, proc: Process):
    if not proc.is_main:  # one bar per job: rank 0 shows its share
        return iterable
    try:
        from tqdm import tqdm
    except ImportError:  # tqdm is a dependency, but progress bars are never essential
        return iterable
    return tqdm(iterable, total=total, desc=desc, unit="run", disable=None, file=sys.stderr, leave=False)


# ----------------------------------------------------------------------------------------------- commands


def _failure_summary(command: str, failures: Sequence[tuple[str, str]], total: int, unit: str) -> None:
    """Print which objects failed and why; the last line alone still names the first reason."""
    if len(failures) > 1:
        print(f"geoprior {command}: failed {unit}(s):", file=sys.stderr)
        for name, reason in failures:
            print(f"  {name}: {reason}", file=sys.stderr)
    names = ", ".join(dict.fromkeys(name for name, _ in failures))
    first_name, first_reason = failures[0]
    print(f"geoprior {command}: {len(failures)} of {total} {unit}(s) failed: {names} "
          f"(first: {first_name}: {first_reason})", file=sys.stderr)


def _start_processes(args: argparse.Namespace) -> Process:
    """This process of a torchrun job (or the only one): its device, and a gloo group when WORLD_SIZE > 1
    (ranks only exchange small records, so no GPU collectives are needed)."""
    try:
        return setup_process(_resolve_device(args.device), backend="gloo", timeout=_GATHER_TIMEOUT)
    except RuntimeError as err:
        raise CLIError(str(err)) from None


def _cmd_predict(args: argparse.Namespace) -> int:
    if _shading_mode(args) == "on" and args.max_images is not None and args.max_images < MIN_IMAGES:
        raise CLIError(f"--shading on / --refine-shading needs at least {MIN_IMAGES} images, got --max-images "
                       f"{args.max_images}")
    layout_frame(args.layout, args.frame)  # a frame the layout's tool cannot read is refused before anything runs
    objects = find_objects(args.input)
    _check_unique_names(objects)
    _check_surface_options(args)
    out = _prepare_output(Path(args.output))
    if "exr" in args.format:
        try:
            import OpenEXR  # noqa: F401
        except ImportError:
            raise CLIError("--format exr needs the OpenEXR package: pip install OpenEXR") from None
    proc = _start_processes(args)
    try:
        predictor, source = _make_predictor(args, proc.device)
        mine = shard(objects, proc)  # this rank's objects; each result goes to its own folder, atomically
        results: list[tuple[int, tuple[dict[str, Any] | None, bool, str | None]]] = []
        for index, folder in _progress(mine, len(mine), "predict", proc):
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
            _failure_summary("predict", failures, len(objects), "object")
    return 1 if failures else 0


def _write_text_atomic(path: Path, text: str, overwrite: bool) -> None:
    try:
        atomic_write_text(path, text, overwrite=overwrite)
    except (FileExistsError, FileNotFoundError) as err:
        raise CLIError(str(err)) from None


def _eval_settings(args: argparse.Namespace, predictor: Predictor | None, source: dict[str, Any]) -> dict[str, Any]:
    """What an object's eval records depend on, stored with them in ``--records``."""
    settings: dict[str, Any] = {"method": args.method, "k": args.k, "seeds": args.seed, "protocol": args.protocol,
                                "shading": _shading_mode(args)}
    if predictor is not None:
        settings.update(max_res=predictor.max_res, tile_size=predictor.tile_size, dtype=args.dtype,
                        precision=predictor.precision.name, scalable=predictor.scalable,
                        pixel_samples=predictor.pixel_samples, **source)
    if args.method in _PRIOR_METHODS:
        settings.update({key: getattr(args, key) for key in ("vggt", "vggt_config", "moge", "moge_sizes", "focal",
                                                             "prior_resolution")})
    return settings


def _saved_runs(path: Path, settings: dict[str, Any]) -> list[ObjectRecord] | None:
    """An object's records from ``--records`` if complete and of these settings (the input's identity
    included, compared both ways); None if absent or unreadable."""
    try:
        saved = json.loads(path.read_text())
        runs = [ObjectRecord(**run) for run in saved["runs"]]
    except FileNotFoundError:
        return None
    except (OSError, ValueError, KeyError, TypeError):
        _logger.warning("%s: unreadable; the object is evaluated again", path)
        return None
    recorded = saved.get("settings")
    changed = setting_differences(recorded if isinstance(recorded, dict) else {}, settings)
    if changed:
        raise FileExistsError(f"{path}: records of a run with other settings or another input "
                              f"({'; '.join(changed[:4])}); pass --overwrite to replace them, or another --records "
                              "folder")
    return runs


def _eval_object(folder: Path, args: argparse.Namespace, predictor: Predictor | None, prior: Any,
                 settings: dict[str, Any], records: Path | None) -> tuple[list[ObjectRecord], bool]:
    """(records of one object's runs, reused from ``--records``); complete records are saved there atomically."""
    path = records / f"{folder.name}.json" if records is not None else None
    try:
        settings = _object_identity(settings, folder)
        if path is not None and not args.overwrite:
            runs = _saved_runs(path, settings)
            if runs is not None:
                return runs, True
        runs = list(iter_dataset([folder], args.method, predictor=predictor, ks=args.k, seeds=args.seed,
                                 protocol=args.protocol, prior=prior, shading=_shading_mode(args)))
    except Exception as err:  # noqa: BLE001 -- one object's failure must not stop the others (or other ranks)
        _logger.debug("%s failed", folder, exc_info=True)
        runs = [ObjectRecord(folder.name, args.method, k, seed, error=f"{type(err).__name__}: {err}")
                for k in args.k for seed in args.seed]
    for run in runs:
        if run.error:
            print(f"geoprior eval: error: {run.name} ({k_label(run.k)}, seed {run.seed}): {run.error}",
                  file=sys.stderr)
    if path is not None and all(run.ok for run in runs):
        try:
            _write_text_atomic(path, json.dumps({"settings": settings, "runs": [asdict(r) for r in runs]},
                                                indent=2) + "\n", overwrite=True)
        except OSError as err:  # the runs are done; only a rerun would have to redo them
            _logger.warning("%s: could not keep the records (%s)", path, err)
    return runs, False


_PRIOR_METHODS = ("vggt-depth", "moge-normal")


def _make_prior(args: argparse.Namespace, device: torch.device):
    """The geometry prior alone (``vggt-depth``: VGGT's depth + camera heads; ``moge-normal``: MoGe's heads)."""
    from geoprior.eval.priors import PriorBaseline

    if args.method == "vggt-depth":
        from geoprior.baselines.vggt_depth import VGGT_1B, VGGT_DEPTH_TINY, VGGTDepth

        if not args.vggt:
            raise CLIError("--method vggt-depth needs --vggt VGGT_MODEL.pt (VGGT-1B: aggregator + depth/camera heads)")
        config = VGGT_DEPTH_TINY if args.vggt_config == "tiny" else VGGT_1B
        model = VGGTDepth.from_vggt(args.vggt, config)
    else:
        from geoprior.baselines.moge import load_moge

        if not args.moge:
            raise CLIError("--method moge-normal needs --moge MOGE_MODEL.pt (MoGe-1 or MoGe-2 {'model_config', 'model'})")
        sizes = None
        if args.moge_sizes:
            dim, depth, heads = (int(v) for v in args.moge_sizes.split(","))
            sizes = {"embed_dim": dim, "depth": depth, "num_heads": heads}
        model = load_moge(args.moge, backbone_sizes=sizes)
    if args.prior_resolution % 14:
        raise CLIError(f"--prior-resolution must be a multiple of 14, got {args.prior_resolution}")
    return PriorBaseline(model.to(device), focal=args.focal, resolution=args.prior_resolution)


def _cmd_eval(args: argparse.Namespace) -> int:
    _shading_mode(args)  # a --shading that does not fit --method fails before any work
    objects = find_objects(args.dataset)
    for target in (args.json, args.csv):
        if target is None:
            continue
        if Path(target).exists() and not args.overwrite:
            raise CLIError(f"{target}: exists; pass --overwrite to replace it")
        if Path(target).is_dir():
            raise CLIError(f"{target}: is a folder; give a file name")
        parent = Path(target).parent
        if not parent.is_dir():
            raise CLIError(f"{target}: the folder {parent} does not exist (nothing was evaluated)")
    records_dir = _prepare_output(Path(args.records)) if args.records else None
    proc = _start_processes(args)
    try:
        predictor, source = _make_predictor(args, proc.device) if args.method == "geounips" else (None, {})
        prior = _make_prior(args, proc.device) if args.method in _PRIOR_METHODS else None
        settings = _eval_settings(args, predictor, source)
        mine = shard(objects, proc)
        done = [(index, _eval_object(folder, args, predictor, prior, settings, records_dir))
                for index, folder in _progress(mine, len(mine), f"eval {args.method}", proc)]
        gathered = gather_all(done, len(objects), proc)
    finally:
        teardown(proc)
    records = [record for runs, _ in gathered for record in runs]
    failures = [(f"{r.name} ({k_label(r.k)}, seed {r.seed})", r.error) for r in records if r.error]
    if not proc.is_main:
        return 1 if failures else 0
    table = records_to_table(records)
    reused = sum(flag for _, flag in gathered)
    if reused:
        print(f"{reused} of {len(objects)} object(s) had complete records in {records_dir} and were kept "
              "(--overwrite redoes them)", file=sys.stderr)
    print(f"{args.method} — mean angular error (deg), seeds {','.join(map(str, args.seed))}")
    print(format_error_table(table, fmt=args.table), end="")
    if args.csv:
        _write_text_atomic(Path(args.csv), format_error_table(table, fmt="csv"), args.overwrite)
    if args.json:
        summary = records_to_json(records, args.method)
        _write_text_atomic(Path(args.json), json.dumps(summary, indent=2, allow_nan=False) + "\n", args.overwrite)
    if failures:
        _failure_summary("eval", failures, len(records), "run")
    return 1 if failures else 0


def _cmd_convert(args: argparse.Namespace) -> int:
    src, dst = resolve_weights(args.checkpoint), Path(args.output)
    if dst.suffix != ".safetensors":
        raise CLIError(f"{dst}: the output name must end in .safetensors")
    if dst.exists() and not args.overwrite:
        raise CLIError(f"{dst}: exists; pass --overwrite to replace it")
    if not dst.parent.is_dir():
        raise CLIError(f"{dst.parent}: output folder does not exist")
    sd = read_geounips_state_dict(src)
    preset = infer_preset(sd, preset=args.preset, source=str(src))
    save_safetensors(sd, dst)
    print(f"{src} -> {dst}: {len(sd)} tensors, preset {preset}")
    return 0


def _cmd_info(args: argparse.Namespace) -> int:
    path = resolve_weights(args.checkpoint)
    raw = read_state_dict(path)
    count = sum(v.numel() for v in raw.values())
    dtypes = sorted({str(v.dtype).removeprefix("torch.") for v in raw.values()})
    print(f"checkpoint: {path}")
    print(f"tensors: {len(raw)}, parameters: {count:,} ({', '.join(dtypes)})")
    prefixed = sum(k.startswith("module.") for k in raw)
    if prefixed:
        print(f"format: official GeoUniPS (DataParallel 'module.' prefix on {prefixed} keys)")
    sd = read_geounips_state_dict(path)
    matches, problems = match_presets(sd)
    if matches:
        print(f"matches preset(s): {', '.join(matches)}")
        return 0
    name = closest_preset(problems)
    print(f"matches no preset; closest is {problem_summary(name, problems[name])}")
    return 1


def _cmd_weights(args: argparse.Namespace) -> int:
    rows = []
    for w in KNOWN_WEIGHTS:
        if w.repo_id is None:
            where, cached = "not on the Hub", "-"
        else:
            where = f"{w.repo_id} {w.filename}"
            found = cached_path(w.repo_id, w.filename)
            cached = f"yes: {found}" if found else "no"
        rows.append({"name": w.name, "source": where, "what": w.description, "loader": w.loader, "size": w.size,
                     "licence": w.licence, "licence_source": w.licence_source, "sha256": w.sha256,
                     "url": w.url, "cached": cached})
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    head = ("name", "source", "size", "licence", "cached")
    print("| " + " | ".join(head) + " |\n|" + "---|" * len(head))
    for r in rows:
        print("| " + " | ".join(str(r[h]) for h in head) + " |")
    print()
    for r in rows:
        print(f"{r['name']}: {r['what']}; load with {r['loader']}. Licence read from: {r['licence_source']}."
              + (f" Download: {r['url']}." if r["url"] else "")
              + ("" if r["sha256"] else " SHA-256 not recorded."))
    return 0


# ----------------------------------------------------------------------------------------------- parser


def _model_options(parser: argparse.ArgumentParser, *, multi_seed: bool) -> None:
    group = parser.add_argument_group("model")
    group.add_argument("--checkpoint", help="official ckpt.pytmodel, a .safetensors from 'geoprior convert', a folder, "
                       "or a Hub name ('geounips', 'org/name[@rev]', 'hf://org/name/file'; see 'geoprior weights')")
    group.add_argument("--preset", help=f"model preset ({', '.join(list_presets())}); default: from the checkpoint")
    group.add_argument("--random-weights", action="store_true",
                       help="no checkpoint: fresh random weights of --preset (smoke tests only; meaningless normals)")
    group.add_argument("--device", default="auto", help="cpu, cuda, cuda:1, mps, ... (default: cuda, else mps, else cpu)")
    group.add_argument("--dtype", choices=sorted(_DTYPES), default="float32",
                       help="cast the whole model to this dtype (float32 keeps --precision in charge)")
    group.add_argument("--precision", choices=("auto",) + PRECISIONS, default="auto",
                       help="bf16 autocast policy: mixed = encoder branches in bf16, bf16 = also the decoder's "
                            "attention; auto (default) = mixed on bf16-capable GPUs/CPUs, fp32 elsewhere")
    group.add_argument("--max-res", type=_positive_int, default=None,
                       help="cap of the working resolution (default 512, or the checkpoint's own setting)")
    group.add_argument("--tile-size", type=_positive_int, default=None,
                       help="working-size step and scalable tile (default: official 512, or the checkpoint's own)")
    group.add_argument("--pixel-samples", type=_positive_int, default=None,
                       help="decoder chunk size (default: official 10000, or the checkpoint's own)")
    group.add_argument("--scalable", action=argparse.BooleanOptionalAction, default=None,
                       help="polyphase tiles: network memory independent of size (default: the model's sidecar)")
    group.add_argument("--protocol", choices=("auto", "mask", "gt_valid"), default="auto",
                       help="MAE pixels: mask.png ('mask'), non-zero GT ('gt_valid'); auto: mask if present")
    if multi_seed:
        group.add_argument("--seed", type=_int_list, default=[0], help="comma-separated seeds (default 0)")
    else:
        group.add_argument("--seed", type=int, default=0, help="image subset and decoder seed (default 0)")


def _shading_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--shading", choices=("auto", "on", "off"), default=None,
                        help="uncalibrated photometric stereo on the network's normals, with no light information "
                             "(6+ images): auto (default) keeps its normals where the fit says the images support "
                             "it (one distant light per image), on always, off never; result.json says what ran "
                             "and why; albedo.png is written when it applied (see docs/demo_model.md)")


def _register_plugins(subparsers: argparse._SubParsersAction) -> None:
    for name, module_name in (("render", "geoprior.render.cli"), ("train", "geoprior.train.cli"),
                              ("demo", "geoprior.demo"), ("integrate", "geoprior.surface.cli"),
                              ("report", "geoprior.report")):
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as err:
            if err.name in (module_name, module_name.rsplit(".", 1)[0]):
                continue  # the plugin is not there (yet)
            _logger.warning("'%s' is unavailable: importing %s failed (%s)", name, module_name, err)
            continue
        except Exception as err:  # noqa: BLE001 -- a broken plugin must not take predict/eval down with it
            _logger.warning("'%s' is unavailable: importing %s failed (%s: %s)", name, module_name,
                            type(err).__name__, err)
            continue
        try:
            module.register(subparsers)
        except Exception as err:  # noqa: BLE001 -- same: report and carry on without the plugin
            _logger.warning("'%s' is unavailable: %s.register failed (%s: %s)", name, module_name,
                            type(err).__name__, err)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="geoprior", description="GeoUniPS photometric stereo with a VGGT prior.")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-v info, -vv debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    p = sub.add_parser("predict", help="normal maps for an object folder or a folder of objects")
    p.add_argument("input", help="object folder (images, optional mask.png / GT), or a folder of them")
    p.add_argument("-o", "--output", required=True, help="output folder; results go to OUTPUT/<object>/")
    _model_options(p, multi_seed=False)
    p.add_argument("--max-images", type=_positive_int, default=None,
                   help="use a seeded random subset of this many images (default: all, in file order)")
    p.add_argument("--format", type=_format_list, default=[],
                   help=f"extra normal-map formats, comma-separated: {','.join(FORMATS)}")
    p.add_argument("--overwrite", action="store_true",
                   help="redo and replace existing OUTPUT/<object>/ folders (default: keep complete ones of the "
                        "same settings, so a rerun resumes)")
    _shading_option(p)
    p.add_argument("--refine-shading", action="store_true",
                   help="the same as --shading on (kept for older scripts)")
    p.add_argument("--frame", choices=("diligent", "opengl", "opencv"), default=None,
                   help="camera frame of the normals and meshes written (default: the layout's; diligent = opengl: "
                        "x right, y up, z toward the camera; opencv: x right, y down, z forward)")
    p.add_argument("--layout", choices=tuple(LAYOUTS), default="ours",
                   help="file names and encodings: ours (default), meshroom (<object>_normals.png 16-bit, ...), "
                        "rnb-neus2 (OUTPUT/normal|mask|albedo/<object>.png); see README 'Outputs'")
    p.add_argument("--surface", action="store_true",
                   help="also integrate each normal map: depth.npy/.exr/.png, mesh.ply, preview.png, surface.json")
    from geoprior.surface.cli import add_surface_options

    add_surface_options(p, method_flag="--surface-method")
    p.set_defaults(func=_cmd_predict)

    e = sub.add_parser("eval", help="per-object MAE table over a dataset")
    e.add_argument("dataset", help="folder of object folders (or one object)")
    e.add_argument("--method", choices=("geounips", "woodham", "vggt-depth", "moge-normal"), required=True,
                   help="vggt-depth / moge-normal: the geometry prior alone (VGGT's depth -> normals; MoGe's heads)")
    _model_options(e, multi_seed=True)
    prior = e.add_argument_group("geometry priors alone (vggt-depth, moge-normal)")
    prior.add_argument("--vggt", help="VGGT model.pt holding aggregator.*, depth_head.*, camera_head.*")
    prior.add_argument("--vggt-config", choices=("1b", "tiny"), default="1b",
                       help="VGGT sizes: 1b (VGGT-1B) or tiny (the vggt_depth_tiny test fixture)")
    prior.add_argument("--focal", type=float, default=None,
                       help="vggt-depth: focal length in pixels of the original images (default: VGGT's own FoV)")
    prior.add_argument("--moge", help="MoGe model.pt ({'model_config', 'model'}; MoGe-1 or MoGe-2)")
    prior.add_argument("--moge-sizes", help="DIM,DEPTH,HEADS of a non-standard MoGe ViT (test files)")
    prior.add_argument("--prior-resolution", type=_positive_int, default=518,
                       help="square input of the prior, a multiple of 14 (default 518, what both were trained at)")
    _shading_option(e)
    e.add_argument("--k", type=_k_list, default=[None], help="image counts, e.g. 1,4,16,all (default all)")
    e.add_argument("--table", choices=("markdown", "csv"), default="markdown", help="printed table format")
    e.add_argument("--json", help="write the summary as JSON")
    e.add_argument("--csv", help="write the table as CSV")
    e.add_argument("--records", metavar="DIR",
                   help="keep each object's runs here as DIR/<object>.json; a rerun keeps complete ones (resumable)")
    e.add_argument("--overwrite", action="store_true",
                   help="replace existing --json / --csv files and recompute the records kept in --records")
    e.set_defaults(func=_cmd_eval)

    c = sub.add_parser("convert", help="official checkpoint -> .safetensors (checked against the presets)")
    c.add_argument("checkpoint")
    c.add_argument("output", help="OUT.safetensors")
    c.add_argument("--preset", help="check against this preset only")
    c.add_argument("--overwrite", action="store_true")
    c.set_defaults(func=_cmd_convert)

    i = sub.add_parser("info", help="which preset a checkpoint matches, parameter count, key problems")
    i.add_argument("checkpoint")
    i.set_defaults(func=_cmd_info)

    w = sub.add_parser("weights", help="known weights: what, where, size, licence, whether cached")
    w.add_argument("--json", action="store_true", help="print the list as JSON")
    w.set_defaults(func=_cmd_weights)

    _register_plugins(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``geoprior`` console script and ``python -m geoprior``; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING if args.verbose == 0 else logging.INFO if args.verbose == 1 else logging.DEBUG
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    func: Callable[[argparse.Namespace], int] = args.func
    try:
        return int(func(args) or 0)
    except KeyboardInterrupt:
        print(f"geoprior {args.command}: interrupted", file=sys.stderr)
        return 130
    except (CLIError, CheckpointError, OSError, ValueError, TypeError) as err:
        _logger.debug("failed", exc_info=True)
        print(f"geoprior {args.command}: error: {err}", file=sys.stderr)
        return 1

"""``geoprior predict``: normal maps (and optionally surfaces) for an object folder or a folder of objects.

Each object is written to OUTPUT/<object>/ atomically, with result.json recording its identity (settings and input,
:mod:`geoprior.io.identity`); a rerun keeps a complete result of the same identity unless ``--overwrite``. Under
``torchrun`` rank r takes objects r, r + N, ... and rank 0 prints the summary.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from geoprior.distributed import gather_all, shard, teardown
from geoprior.errors import UsageError
from geoprior.eval.capture import check_object
from geoprior.eval.runner import find_objects, run_object
from geoprior.io.atomic import atomic_write, staging_folder
from geoprior.io.identity import file_identity, finished_record, object_identity
from geoprior.io.images import read_image
from geoprior.io.layouts import LAYOUTS, layout_frame
from geoprior.io.meshroom import MESHROOM_WRITERS
from geoprior.io.objects import PSObject, files_fingerprint, read_image_files, read_object
from geoprior.io.ownership import (
    PENDING,
    check_object_names,
    overlap,
    owned_outputs,
    refuse_overlap,
)
from geoprior.io.sfm import SfmPose, read_sfm, write_view_sfm
from geoprior.predict import Predictor, select_images
from geoprior.predict.outputs import ObjectFiles, commit_result, shading_record, surface_summary, write_object_files
from geoprior.shading import MIN_IMAGES
from geoprior.surface.outputs import OPTIONAL_FILES, SURFACE_FILES, write_surface_outputs

from .ambient_photo import ambient_file, check_ambient_files
from .common import (
    add_surface_options,
    camera_from_args,
    failure_summary,
    integrate_with_progress,
    lights_of,
    lights_option,
    lights_setting,
    make_predictor,
    model_options,
    positive_int,
    prepare_output,
    progress,
    shading_mode_of,
    shading_option,
    start_processes,
)

__all__ = ["FORMATS", "register"]

_logger = logging.getLogger("geoprior.cli")

FORMATS = ("png16", "exr", "npy")

#: Layouts that write a Meshroom node's files (and so take --sfm).
MESHROOM_LAYOUTS = ("meshroom-plugin", "alicevision", "meshroom")




def _format_list(text: str) -> list[str]:
    formats = [f.strip().lower() for f in text.split(",") if f.strip()]
    bad = [f for f in formats if f not in FORMATS + ("png",)]
    if bad:
        raise argparse.ArgumentTypeError(f"unknown format(s) {bad}; choose from {', '.join(FORMATS)}")
    return [f for f in formats if f != "png"]  # normal.png is always written


def _object_name(folder: Path | SfmPose) -> str:
    """Output folder name of an object: its folder name without the official ``.data`` suffix (the name of the
    folder itself, however it is spelt: ``.``, ``obj/sub/..``, ``obj/``); an SfMData pose's id."""
    if isinstance(folder, SfmPose):
        return folder.pose_id
    name = Path(os.path.abspath(folder)).name
    return name.removesuffix(".data") or name


def _predict_settings(args: argparse.Namespace, predictor: Predictor, source: dict[str, Any]) -> dict[str, Any]:
    """What every result of this run depends on, stored in result.json; :func:`object_identity` adds the input."""
    return {"seed": args.seed, "max_images": args.max_images, "protocol": args.protocol,
            "max_res": predictor.max_res, "tile_size": predictor.tile_size, "dtype": args.dtype,
            "scalable": predictor.scalable, "pixel_samples": predictor.pixel_samples, "formats": sorted(args.format),
            "precision": predictor.precision.name, "surface": _surface_settings(args),
            "frame": layout_frame(args.layout, args.frame), "layout": args.layout,
            "shading": shading_mode_of(args), **lights_setting(args.light_set), **source}


def _surface_settings(args: argparse.Namespace) -> dict[str, Any] | None:
    """The ``predict --surface`` options a result depends on (None without ``--surface``); the camera by the
    contents of the intrinsics file (read once by :func:`_check_surface_options`), not its name."""
    if not getattr(args, "surface", False):
        return None
    settings = {key: getattr(args, key) for key in ("surface_method", "scheme", "k", "max_iter", "tol", "obj")}
    settings["camera"] = _camera_setting(args)
    return settings


def _camera_setting(args: argparse.Namespace) -> dict[str, Any] | str:
    """The camera of --intrinsics (by its matrix) / --focal, as a result records it."""
    matrix = getattr(args, "intrinsics_matrix", None)
    return ({"intrinsics": matrix} if matrix is not None else {"focal": args.focal}
            if args.focal is not None else "orthographic")


def _check_surface_options(args: argparse.Namespace) -> None:
    """``predict --surface``: check every surface option, the intrinsics file and scipy before any object runs
    (and keep the intrinsics matrix for the settings)."""
    args.intrinsics_matrix = None
    if args.focal is not None:
        from geoprior.surface.projection import check_focal

        try:
            check_focal(args.focal)
        except ValueError as err:
            raise UsageError(str(err)) from None
    if args.intrinsics:  # read once: the surfaces and the bini layout's K.txt use it
        from geoprior.surface.projection import read_intrinsics

        try:
            args.intrinsics_matrix = read_intrinsics(args.intrinsics).matrix.tolist()
        except (OSError, ValueError) as err:
            raise UsageError(f"--intrinsics {args.intrinsics}: {err}") from None
    if not args.surface:
        return
    if args.max_iter < 1:
        raise UsageError(f"--max-iter must be >= 1, got {args.max_iter}")
    if not (args.tol > 0 and np.isfinite(args.tol)):
        raise UsageError(f"--tol must be a positive number, got {args.tol}")
    if not (args.k > 0 and np.isfinite(args.k)):
        raise UsageError(f"--k must be a positive number, got {args.k}")


def _check_unique_names(objects: Sequence[Path]) -> None:
    """Each object writes OUT/<name>/: two inputs with one name (``ball/`` and ``ball.data/``) are an error."""
    by_name: dict[str, list[Path]] = {}
    for folder in objects:
        by_name.setdefault(_object_name(folder), []).append(folder)
    clashes = {name: folders for name, folders in by_name.items() if len(folders) > 1}
    if clashes:
        listed = "; ".join(f"{name}: {', '.join(str(f) for f in folders)}" for name, folders in clashes.items())
        raise UsageError(f"objects that would write the same output folder: {listed}; rename one of them")


def _write_object(folder: Path | SfmPose, out: Path, args: argparse.Namespace, predictor: Predictor,
                  source: dict[str, Any], view: str) -> tuple[dict[str, Any], bool]:
    """Predict one object and write OUT/<object>/ atomically -> (the result.json content, reused). ``view``: the
    name of its files in a shared layout (rnb-neus2: its zero-padded index in view order).

    Without ``--overwrite`` a complete earlier result of the same settings is reused (``reused`` True) and
    an incomplete one of ours is redone, so a killed job picks up where it stopped."""
    name = _object_name(folder)
    dest = out / name
    settings = _predict_settings(args, predictor, source)
    ambient_path = ambient_file(args.ambient, folder, name) if args.ambient is not None else None
    if ambient_path is not None:  # only when given, so earlier results still resume
        settings["ambient"] = file_identity(ambient_path)
    if args.layout == "rnb-neus2":
        settings["view"] = view  # its files' names: another view order is another result
    if args.layout == "bini":
        settings["camera"] = _camera_setting(args)  # K.txt
    pose = folder if isinstance(folder, SfmPose) else None
    if pose is not None:  # the views of one SfMData pose; its files go flat into OUT, named by the pose id
        settings = {**settings, "input": files_fingerprint(pose.images, f"{args.sfm}#pose {pose.pose_id}"),
                    "world_rotation": None if pose.rotation is None else pose.rotation.tolist()}
    else:
        settings = object_identity(settings, folder)
    owned = owned_outputs(dest)  # what an earlier result here wrote; raises for a folder that is not ours
    if owned is not None and not args.overwrite:
        done = finished_record(dest, settings)
        if done is not None and not (dest / PENDING).exists():  # files still to move out: not complete
            return done, True
        # ours, with a file missing (a run stopped half-way): redo it
    dark = [ambient_path] if ambient_path is not None else []  # a dark frame beside the images is none of them
    obj = read_object(folder, exclude=dark) if pose is None else read_image_files(pose.images, pose.pose_id,
                                                                                   exclude=dark)
    capture = check_object(obj, select_images(obj.num_images, args.max_images, args.seed))  # before the network
    for finding in capture.findings:
        _logger.warning("%s: capture: %s", name, finding.line())
    ambient = read_image(ambient_path, allow_black=True).pixels if ambient_path is not None else None  # light off
    result = run_object(obj, "geounips", predictor=predictor, k=args.max_images, seed=args.seed,
                        protocol=args.protocol, shading=shading_mode_of(args), lights=args.light_set,
                        ambient_photo=ambient)
    stage = result.refinement
    files = ObjectFiles(layout=args.layout, frame=args.frame, formats=tuple(args.format),
                        intrinsics=_layout_intrinsics(args, result.normals.shape[:2]),
                        rotation=None if pose is None else pose.rotation,
                        shared=args.layout == "rnb-neus2" or pose is not None)
    with staging_folder(dest) as tmp:
        written = write_object_files(tmp, view, obj, result, files)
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
            "images": ([Path(os.path.relpath(obj.files[i], folder)).as_posix() if pose is None else str(obj.files[i])
                        for i in result.indices] if obj.files else result.indices.tolist()),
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
            "shading": shading_record(result.shading, stage),
            "capture_findings": [finding.to_json() for finding in capture.findings],
            "lights": settings.get("lights"),
            "surface": surface_summary(surface_record),
            "outputs": written + ["result.json"],
        }
        commit_result(tmp, dest, record, owned)
    return record, False


def _layout_intrinsics(args: argparse.Namespace, shape: tuple[int, int]) -> np.ndarray | None:
    """The pixel intrinsics the bini layout writes as K.txt (None: orthographic, or another layout)."""
    if args.layout != "bini" or (args.intrinsics_matrix is None and args.focal is None):
        return None
    return camera_from_args(args, shape).matrix


def view_names(objects: Sequence[Path], layout: str) -> list[str]:
    """The name of each object's files in ``layout``: its own name, or for rnb-neus2 its index in view order,
    zero-padded to one width (at least 3 digits), which RNb-NeuS2's loader builds as ``{:0{n}d}.png``."""
    if layout != "rnb-neus2":
        return [_object_name(folder) for folder in objects]
    digits = max(3, len(str(len(objects) - 1)))
    return [f"{index:0{digits}d}" for index in range(len(objects))]


def _view_order(objects: list[Path], views_file: str | None) -> list[Path]:
    """The objects in the order of ``--views`` (one object folder name per line; # comments), else as found."""
    if views_file is None:
        return objects
    try:
        lines = Path(views_file).read_text().splitlines()
    except (OSError, UnicodeDecodeError) as err:
        raise UsageError(f"--views {views_file}: cannot be read ({err})") from None
    names = [line.split("#", 1)[0].strip() for line in lines]
    names = [n for n in names if n]
    by_name = {_object_name(folder): folder for folder in objects}
    unknown = [n for n in names if n.removesuffix(".data") not in by_name]
    repeated = sorted({n for n in names if names.count(n) > 1})
    missing = sorted(set(by_name) - {n.removesuffix(".data") for n in names})
    if unknown or repeated or missing:
        parts = [f"{label}: {', '.join(items[:6])}" for label, items in
                 (("not an object here", unknown), ("listed twice", repeated), ("objects not listed", missing))
                 if items]
        raise UsageError(f"--views {views_file}: {'; '.join(parts)}")
    return [by_name[n.removesuffix(".data")] for n in names]


def _find_inputs(args: argparse.Namespace) -> tuple[list[Any], dict[str, Any] | None]:
    """The objects to predict (object folders, or with ``--sfm`` the SfMData's poses) and the parsed SfMData; an
    output among the inputs is refused here, before anything runs."""
    if (args.input is None) == (args.sfm is None):
        raise UsageError("give an input folder or --sfm FILE (one of the two)")
    if args.sfm is None:
        objects = find_objects(args.input)
        refuse_overlap(args.output, [args.input, *objects])
        return objects, None
    if args.layout not in MESHROOM_LAYOUTS:
        raise UsageError(f"--sfm writes the files of a Meshroom node: --layout {' or '.join(MESHROOM_LAYOUTS)}")
    try:
        poses, data = read_sfm(args.sfm)
    except ValueError as err:
        raise UsageError(str(err)) from None
    refuse_overlap(args.output, sorted({image.parent for pose in poses for image in pose.images}))
    return poses, data


def _check_sfm_outputs(out: Path, layout: str) -> dict[str, str]:
    """The SfMData files ``layout`` writes into OUT (name -> image suffix); one that is there already is replaced
    only when every view it lists points into OUT (an earlier run's), never a file of the user's."""
    files = MESHROOM_WRITERS["meshroom-plugin" if layout == "meshroom" else layout]
    for name in files:
        target = out / name
        if not target.exists():
            continue
        try:
            views = json.loads(target.read_text()).get("views", [])
            ours = all(overlap(Path(v["path"]).parent, out) == "is" for v in views)
        except (OSError, ValueError, AttributeError, KeyError, TypeError):
            ours = False
        if not ours:
            raise UsageError(f"{target}: exists and lists images outside {out}; it is not replaced (move it away)")
    return files


def _check_cameras(cameras: str | None, out: Path, layout: str, count: int) -> bytes | None:
    """``--cameras cameras.npz`` (rnb-neus2): its bytes, once checked to hold world_mat_i / scale_mat_i for each of
    the ``count`` views; an OUT/cameras.npz with other contents is never replaced."""
    if cameras is None:
        return None
    if layout != "rnb-neus2":
        raise UsageError("--cameras is passed through to the rnb-neus2 layout only (--layout rnb-neus2)")
    try:
        data = Path(cameras).read_bytes()
        with np.load(cameras) as npz:
            keys = set(npz.files)
    except (OSError, ValueError) as err:
        raise UsageError(f"--cameras {cameras}: not a readable .npz file ({err})") from None
    needed = {f"{kind}_mat_{i}" for kind in ("world", "scale") for i in range(count)}
    extra = {k for k in keys if k.startswith("world_mat_") and k not in needed}
    if needed - keys or extra:
        shown = sorted(needed - keys)[:4] or sorted(extra)[:4]
        raise UsageError(f"--cameras {cameras}: RNb-NeuS2 reads one world_mat_i / scale_mat_i per view and there are "
                         f"{count} views; {'missing' if needed - keys else 'more cameras than views'}: "
                         f"{', '.join(shown)}")
    target = out / "cameras.npz"
    if target.exists() and target.read_bytes() != data:
        raise UsageError(f"{target}: exists with other cameras; it is not replaced (remove it yourself)")
    return data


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


def _shading_said(shading: dict[str, Any]) -> str:
    """What the shading stage did, for the object's printed line: ", shading OUTCOME" and, unless it applied, why
    ("" with the stage off)."""
    if shading.get("mode", "off") == "off":
        return ""
    outcome = shading.get("outcome", "network")
    return f", shading {outcome}" + ("" if outcome == "applied" else f" ({shading.get('reason', '')})")


def _cmd_predict(args: argparse.Namespace) -> int:
    args.light_set = lights_of(args)  # read once, before any work
    few = args.max_images is not None and args.max_images < MIN_IMAGES and args.lights is None  # calibrated: 3
    mode = shading_mode_of(args)
    if mode in ("on", "detail") and few:
        raise UsageError(f"--shading {mode} needs at least {MIN_IMAGES} images, got --max-images "
                         f"{args.max_images}")
    layout_frame(args.layout, args.frame)  # a frame the layout's tool cannot read is refused before anything runs
    objects, sfm = _find_inputs(args)
    if sfm is None:
        _check_unique_names(objects)
        objects = _view_order(objects, args.views)
    layout = LAYOUTS[args.layout]
    check_object_names([_object_name(f) for f in objects], layout.shared_folders, layout.name_suffixes)
    if args.ambient is not None:  # every object's light-off photograph, before anything runs
        check_ambient_files(args.ambient, objects, [_object_name(f) for f in objects])
    views = view_names(objects, args.layout)
    _check_surface_options(args)
    cameras = _check_cameras(args.cameras, Path(args.output), args.layout, len(objects))
    sfm_files = _check_sfm_outputs(Path(args.output), args.layout) if sfm is not None else {}
    out = prepare_output(Path(args.output))
    proc = start_processes(args)
    try:
        predictor, source = make_predictor(args, proc.device)
        mine = shard(objects, proc)  # this rank's objects; each result goes to its own folder, atomically
        results: list[tuple[int, tuple[dict[str, Any] | None, bool, str | None]]] = []
        for index, folder in progress(mine, len(mine), "predict", proc):
            try:
                record, reused = _write_object(folder, out, args, predictor, source, views[index])
            except Exception as err:  # noqa: BLE001 -- one object's failure must not stop the others
                _logger.debug("%s failed", folder, exc_info=True)
                where = "" if str(folder) in str(err) else f"{folder}: "
                print(f"geoprior predict: error: {where}{err}", file=sys.stderr)
                results.append((index, (None, False, f"{where}{err}")))
                continue
            mae = record["mae_deg"]
            mae_text = f"MAE {mae:.2f} deg" if mae is not None else "no GT"
            what = "complete already, kept" if reused else f"{record['num_images']} images, {record['time_s']:.1f} s"
            what += "" if reused else _shading_said(record.get("shading") or {})
            print(f"{record['object']}: {mae_text}, {what} -> {out / record['object']}")
            surface_error = (record.get("surface") or {}).get("error")
            if surface_error:  # the normals are written; only the surface part failed
                print(f"geoprior predict: error: {folder}: surface: {surface_error}", file=sys.stderr)
            results.append((index, (record, reused, f"surface: {surface_error}" if surface_error else None)))
        gathered = gather_all(results, len(objects), proc)
    finally:
        teardown(proc)
    labels = [o.pose_id if isinstance(o, SfmPose) else o.name for o in objects]  # obj1.data, or a pose id
    failures = [(labels[i], reason) for i, (_, _, reason) in enumerate(gathered) if reason is not None]
    if proc.is_main and sfm is not None:  # normalMaps.sfm, albedoMaps.sfm, ...: one view per pose that succeeded
        done = {pose.pose_id for pose, (record, _, _) in zip(objects, gathered, strict=True) if record is not None}
        for name, suffix in sfm_files.items():
            images = {pid: out.resolve() / f"{pid}{suffix}" for pid in done if (out / f"{pid}{suffix}").is_file()}
            write_view_sfm(sfm, out / name, images, objects)
    if proc.is_main and cameras is not None and not (out / "cameras.npz").exists():
        atomic_write(out / "cameras.npz", lambda tmp: tmp.write_bytes(cameras))  # RNb-NeuS2's cameras, as given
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
    p.add_argument("input", nargs="?", default=None,
                   help="object folder (images, optional mask.png / GT), or a folder of them (or --sfm)")
    p.add_argument("--sfm", metavar="FILE", default=None,
                   help="AliceVision SfMData (.sfm JSON) instead of a folder: one object per pose (its views, one "
                        "light each); writes <poseId>_normals.png/.exr, _normals_w.exr (world frame), albedo and "
                        "normalMaps.sfm / albedoMaps.sfm into OUTPUT, as --layout meshroom-plugin or alicevision")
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
    lights_option(p)
    p.add_argument("--refine-shading", action="store_true",
                   help="the same as --shading on (kept for older scripts)")
    p.add_argument("--ambient", default=None, metavar="FILE",
                   help="a photograph of the scene with the moving light off (same camera and exposure): subtracted "
                        "from every image before the shading stage; recorded in result.json. One per object with "
                        "{object} (its name) or {folder} (its folder), e.g. '{folder}/dark.png'; a file the object's "
                        "reader took as an image is left out of its images")
    p.add_argument("--frame", choices=("diligent", "opengl", "opencv"), default=None,
                   help="camera frame of the normals and meshes written (default: the layout's; diligent = opengl: "
                        "x right, y up, z toward the camera; opencv: x right, y down, z forward)")
    p.add_argument("--layout", choices=tuple(LAYOUTS), default="ours",
                   help="file names and encodings: ours (default), meshroom-plugin (= meshroom) and alicevision "
                        "(the two Meshroom photometric-stereo writers: <view>_normals.png/.exr, ...), rnb-neus2 "
                        "(OUTPUT/normal|mask|albedo/000.png, ... in view order), bini (normal_map.png, mask.png, K.txt "
                        "for BiNI's script); see README 'Outputs'")
    p.add_argument("--views", metavar="FILE", default=None,
                   help="the objects' order, one object folder name per line (rnb-neus2: the camera order its "
                        "cameras.npz follows; default: sorted by name)")
    p.add_argument("--cameras", metavar="NPZ", default=None,
                   help="rnb-neus2: RNb-NeuS2's cameras.npz (world_mat_i, scale_mat_i per view), copied to "
                        "OUTPUT/cameras.npz")
    p.add_argument("--surface", action="store_true",
                   help="also integrate each normal map: depth.npy/.exr/.png, mesh.ply, preview.png, surface.json")
    add_surface_options(p, method_flag="--surface-method")
    p.set_defaults(func=_cmd_predict)

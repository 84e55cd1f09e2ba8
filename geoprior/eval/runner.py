"""Dataset loops: objects on disk -> normals and records (no printing, no progress bars; the CLI does those).

A run is one (object, method, K, seed). K = None means all images, in file order; an integer K draws the official
seeded subset (:func:`geoprior.predict.select_images`), the same for both methods, so GeoUniPS and Woodham see the
same images. MAE protocol (see :mod:`geoprior.eval.metrics`): "auto" = "mask" when the object has a mask file,
else "gt_valid" (the UniPS-family non-zero-GT average).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from geoprior.eval.metrics import angular_error_map, gt_valid_mask, mean_angular_error
from geoprior.eval.woodham import woodham
from geoprior.io.images import IMAGE_EXTENSIONS
from geoprior.io.lights import LightSet, lights_for_object
from geoprior.io.objects import PSObject, read_object
from geoprior.predict import Prediction, Predictor, select_images
from geoprior.shading import UncalibratedResult, uncalibrated_ps
from geoprior.shading.calibrated import CalibratedResult, calibrated_ps

__all__ = [
    "ObjectRecord",
    "ObjectResult",
    "evaluate_dataset",
    "evaluate_object",
    "find_objects",
    "iter_dataset",
    "k_label",
    "native_images",
    "records_to_json",
    "records_to_table",
    "run_object",
    "shading_mode",
]

_logger = logging.getLogger(__name__)

Method = Literal["geounips", "woodham", "vggt-depth", "moge-normal"]
PRIOR_METHODS = ("vggt-depth", "moge-normal")
ProtocolChoice = Literal["auto", "mask", "gt_valid"]
ShadingChoice = Literal["auto", "on", "detail", "off"]
#: Calibrated lights for a run: a file's (:func:`geoprior.io.lights.read_lights`) or each object's own ("object").
Lights = LightSet | Literal["object"] | None


# ----------------------------------------------------------------------------------------------- discovery


def _has_images(folder: Path) -> bool:
    return any(p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS and not p.name.startswith(".")
               for p in folder.iterdir())


def find_objects(root: str | Path) -> list[Path]:
    """Object folders under ``root``: ``root`` itself if it holds image files, else its sub-folders that do
    (sorted by name). Raises FileNotFoundError / ValueError (naming ``root``) if there is nothing to process.
    Sub-folders left out (no image files, or a ``root`` that is itself an object) are named in a warning."""
    root = Path(root)
    if not root.exists():
        raise FileNotFoundError(f"{root}: no such folder")
    if not root.is_dir():
        raise ValueError(f"{root}: not a folder")
    entries = [p for p in root.iterdir() if not p.name.startswith(".")]
    if not entries:
        raise ValueError(f"{root}: folder is empty")
    folders = sorted(p for p in entries if p.is_dir())
    if _has_images(root):
        nested = [p.name for p in folders if _has_images(p)]
        if nested:
            _logger.warning("%s holds image files, so it is read as one object; its sub-folder(s) with images "
                            "are not processed: %s (move the loose images away to process them)", root,
                            _listing(nested))
        return [root]
    objects = [p for p in folders if _has_images(p)]
    if not objects:
        raise ValueError(f"{root}: no images found (no image files here or in its sub-folders; "
                         f"suffixes {', '.join(IMAGE_EXTENSIONS)})")
    skipped = [p.name for p in folders if p not in objects]
    if skipped:
        _logger.warning("%s: skipped sub-folder(s) without image files: %s", root, _listing(skipped))
    return objects


def _listing(names: Sequence[str], limit: int = 8) -> str:
    more = f" ... and {len(names) - limit} more" if len(names) > limit else ""
    return ", ".join(names[:limit]) + more


def native_images(obj: PSObject) -> np.ndarray:
    """The stack back in its file type ([K, H, W, 3] uint8 / uint16, or float32 for float files), so the
    Predictor resizes in the native type as the official loader does (exact: files were divided by 2^b - 1)."""
    if obj.bit_depth == 8:
        return np.rint(obj.images * 255.0).astype(np.uint8)
    if obj.bit_depth == 16:
        return np.rint(obj.images * 65535.0).astype(np.uint16)
    return obj.images


# ----------------------------------------------------------------------------------------------- one object


@dataclass
class ObjectResult:
    """Normals of one run, full frame: normals [H, W, 3] float32, mask [H, W] bool valid pixels, indices [K]
    images used, error [H, W] float64 degrees (None without GT), eval_mask [H, W] pixels averaged (or None)."""

    normals: np.ndarray
    mask: np.ndarray
    indices: np.ndarray
    mae: float | None
    error: np.ndarray | None
    eval_mask: np.ndarray | None
    protocol: str | None
    time_s: float
    prediction: Prediction | None = None
    refinement: UncalibratedResult | CalibratedResult | None = None
    shading: str | None = None


def _protocol(obj: PSObject, protocol: ProtocolChoice) -> Literal["mask", "gt_valid"]:
    if protocol == "auto":
        return "mask" if obj.mask is not None else "gt_valid"
    if protocol not in ("mask", "gt_valid"):
        raise ValueError(f"unknown protocol {protocol!r}; expected 'auto', 'mask' or 'gt_valid'")
    return protocol


def run_object(obj: PSObject, method: Method, *, predictor: Predictor | None = None, k: int | None = None,
               seed: int = 0, protocol: ProtocolChoice = "auto", prior: Any = None,
               shading: ShadingChoice | None = None, refine_shading: bool = False,
               lights: Lights = None, ambient_photo: np.ndarray | None = None) -> ObjectResult:
    """Run ``method`` on ``obj`` with K = ``k`` images (None: all) and score it if the object has GT.
    ``prior``: the :class:`~geoprior.eval.priors.PriorBaseline` of the "vggt-depth" / "moge-normal" methods.
    ``shading`` (GeoUniPS only; None: "auto"): the uncalibrated stage on GeoUniPS's normals
    (:func:`geoprior.shading.uncalibrated_ps`), "auto" where the fit says the images support it, "on" regardless,
    "detail" the network's frame with the fit's detail regardless, "off" not at all; ``refine_shading=True``
    means "on". ``result.refinement`` says what ran and why.
    ``lights`` (GeoUniPS and Woodham): calibrated lights, matched to the object's images
    (:func:`geoprior.io.lights.lights_for_object`); with them the stage is the calibrated one
    (:func:`geoprior.shading.calibrated.calibrated_ps`) and Woodham uses them instead of the object's files.
    ``ambient_photo`` [H, W, 3] (same scale as ``obj.images``): the scene with the moving light off, subtracted
    by the stage (the network sees the images as they are)."""
    start = time.perf_counter()
    prediction = refinement = None
    shading = shading_mode(method, shading, refine_shading, calibrated=lights is not None)
    if lights is not None:
        if method not in ("geounips", "woodham"):
            raise ValueError(f"calibrated lights are used by 'geounips' (the calibrated stage) and 'woodham', not "
                             f"{method!r}")
        obj = lights_for_object(obj, lights)
        if method == "geounips" and shading == "off":
            _logger.warning("%s: lights given but shading 'off': the network's normals alone, the lights unused",
                            obj.name)
    if method == "geounips":
        if predictor is None:
            raise ValueError("method 'geounips' needs a Predictor")
        prediction = predictor.predict(native_images(obj), obj.mask, seed=seed, max_images=k)
        normals, mask, indices = prediction.normals, prediction.mask, prediction.indices
        if shading != "off" and lights is not None:
            intensities = obj.light_intensities[indices] if obj.light_intensities is not None else None
            solve = obj.mask if obj.mask is not None else mask  # the input's mask: the images decide its pixels
            refinement = calibrated_ps(obj.images[indices], solve, normals, obj.light_dirs[indices], intensities,
                                       mode=shading)
            normals, mask = refinement.normals, refinement.mask
        elif shading != "off":
            refinement = uncalibrated_ps(obj.images[indices], mask, normals, mode=shading, ambient_photo=ambient_photo)
            normals = refinement.normals
    elif method == "woodham":
        if obj.light_dirs is None:
            raise ValueError(f"{obj.name}: no light directions (light_directions.txt); Woodham needs calibrated lights")
        indices = select_images(obj.num_images, k, seed)
        intensities = obj.light_intensities[indices] if obj.light_intensities is not None else None
        normals = woodham(obj.images[indices], obj.light_dirs[indices], obj.mask, intensities).astype(np.float32)
        mask = np.any(normals != 0, axis=2)
    elif method in PRIOR_METHODS:
        if prior is None or prior.name != method:
            raise ValueError(f"method {method!r} needs its PriorBaseline (got {getattr(prior, 'name', None)!r})")
        result = prior.predict(native_images(obj), obj.mask, seed=seed, max_images=k)
        normals, mask, indices = result.normals, result.mask, result.indices
    else:
        raise ValueError(f"unknown method {method!r}; expected 'geounips', 'woodham', 'vggt-depth' or 'moge-normal'")
    elapsed = time.perf_counter() - start

    mae = error = eval_mask = used = None
    if obj.normal_gt is not None and gt_valid_mask(obj.normal_gt).any():
        used = _protocol(obj, protocol)
        eval_mask = obj.mask if used == "mask" else gt_valid_mask(obj.normal_gt)
        if obj.mask is not None and used == "gt_valid":
            eval_mask = eval_mask & obj.mask
        mae = mean_angular_error(normals, obj.normal_gt, obj.mask, protocol=used)
        error = angular_error_map(normals, obj.normal_gt, eval_mask)
    return ObjectResult(normals, mask, np.asarray(indices), mae, error, eval_mask, used, elapsed, prediction,
                        refinement, shading if method == "geounips" else None)


def shading_mode(method: str, shading: str | None, refine_shading: bool = False, *, calibrated: bool = False) -> str:
    """The stage's mode: ``refine_shading`` is "on"; None is "auto" for GeoUniPS ("off" for the others); "detail"
    with ``calibrated`` lights is refused (they fix the frame: the detail mode has nothing to keep)."""
    if shading not in (None, "auto", "on", "detail", "off"):
        raise ValueError(f"unknown shading {shading!r}; expected 'auto', 'on', 'detail' or 'off'")
    if refine_shading and shading not in (None, "on"):
        raise ValueError(f"refine_shading=True means shading='on', not {shading!r}")
    wanted = "on" if refine_shading else shading
    if method != "geounips":
        if wanted in ("auto", "on", "detail"):
            raise ValueError(f"the shading stage refines GeoUniPS normals, not {method!r}")
        return "off"
    if wanted == "detail" and calibrated:
        raise ValueError("shading 'detail' keeps the network's frame with the uncalibrated stage's detail; calibrated "
                         "lights (--lights) fix the frame: use shading 'auto' or 'on'")
    return wanted or "auto"


# ----------------------------------------------------------------------------------------------- records


@dataclass
class ObjectRecord:
    """One run, JSON-friendly. k: requested K (None = all); num_images: K actually used; images: file names
    in stack order; mae in degrees (None without GT or on failure); error: the failure message, if any."""

    name: str
    method: str
    k: int | None
    seed: int
    mae: float | None = None
    num_images: int = 0
    images: list[str] = field(default_factory=list)
    time_s: float = 0.0
    protocol: str | None = None
    error: str | None = None

    @property
    def ok(self) -> bool:
        return self.error is None


def k_label(k: int | None) -> str:
    """Column label of a K: ``"K=4"``, ``"K=all"``."""
    return f"K={'all' if k is None else k}"


def evaluate_object(obj: PSObject, method: Method, *, predictor: Predictor | None = None, k: int | None = None,
                    seed: int = 0, protocol: ProtocolChoice = "auto", prior: Any = None,
                    shading: ShadingChoice | None = None, lights: Lights = None) -> ObjectRecord:
    """:func:`run_object` reduced to a record; a failure becomes ``record.error`` instead of raising."""
    record = ObjectRecord(obj.name, method, k, seed)
    if k is not None and k > obj.num_images:
        record.error = (f"{k_label(k)} asked, but {obj.name} has {obj.num_images} images; a {k_label(k)} column "
                        f"would hold a run on all {obj.num_images} (ask for 'all' instead)")
        return record
    try:
        result = run_object(obj, method, predictor=predictor, k=k, seed=seed, protocol=protocol, prior=prior,
                            shading=shading, lights=lights)
    except Exception as err:  # per-run isolation: the loop goes on, the record says why
        _logger.debug("%s failed", obj.name, exc_info=True)
        record.error = f"{type(err).__name__}: {err}"
        return record
    record.mae, record.time_s, record.protocol = result.mae, result.time_s, result.protocol
    record.num_images = len(result.indices)
    record.images = [obj.files[i].name for i in result.indices] if obj.files else [str(i) for i in result.indices]
    return record


def iter_dataset(root: str | Path | Sequence[Path], method: Method, *, predictor: Predictor | None = None,
                 ks: Iterable[int | None] = (None,), seeds: Iterable[int] = (0,),
                 protocol: ProtocolChoice = "auto", prior: Any = None,
                 shading: ShadingChoice | None = None, lights: Lights = None) -> Iterator[ObjectRecord]:
    """Yield one record per (object, K, seed), objects from :func:`find_objects` (or the given list).
    An object that cannot be read yields failed records for all its runs."""
    objects = find_objects(root) if isinstance(root, (str, Path)) else list(root)
    ks, seeds = list(ks), list(seeds)
    for folder in objects:
        try:
            obj = read_object(folder)
        except Exception as err:  # noqa: BLE001 -- an unreadable object fails its runs, not the loop
            message = f"{type(err).__name__}: {err}"
            for k in ks:
                for seed in seeds:
                    yield ObjectRecord(folder.name, method, k, seed, error=message)
            continue
        for k in ks:
            for seed in seeds:
                yield evaluate_object(obj, method, predictor=predictor, k=k, seed=seed, protocol=protocol,
                                      prior=prior, shading=shading, lights=lights)


def evaluate_dataset(root: str | Path | Sequence[Path], method: Method, **kwargs: Any) -> list[ObjectRecord]:
    """All records of :func:`iter_dataset`."""
    return list(iter_dataset(root, method, **kwargs))


def _mean(values: list[float]) -> float | None:
    return sum(values) / len(values) if values else None


def records_to_table(records: Iterable[ObjectRecord]) -> dict[str, dict[str, float]]:
    """name -> {"K=...": MAE averaged over seeds} (failed or GT-less runs left out), for
    :func:`geoprior.eval.format_error_table`."""
    cells: dict[str, dict[str, list[float]]] = {}
    for r in records:
        row = cells.setdefault(r.name, {})
        values = row.setdefault(k_label(r.k), [])
        if r.mae is not None and math.isfinite(r.mae):
            values.append(r.mae)
    return {name: {col: m for col, v in row.items() if (m := _mean(v)) is not None} for name, row in cells.items()}


def records_to_json(records: Iterable[ObjectRecord], method: str) -> dict[str, Any]:
    """``{"method", "objects": {name: {"mae", "mae_by_k", "runs"}}, "mean_mae", "mean_mae_by_k"}``.

    ``mae`` of an object is its mean over seeds at the largest K requested ("all" counts as largest);
    ``mean_mae`` averages it over the objects that have one.
    """
    records = list(records)
    table = records_to_table(records)
    order = sorted({r.k for r in records}, key=lambda k: math.inf if k is None else k)
    main = k_label(order[-1]) if order else None
    objects: dict[str, Any] = {}
    for name, row in table.items():
        objects[name] = {"mae": row.get(main) if main else None, "mae_by_k": row,
                         "runs": [asdict(r) for r in records if r.name == name]}
    by_k = {k_label(k): _mean([row[k_label(k)] for row in table.values() if k_label(k) in row]) for k in order}
    return {"method": method, "objects": objects,
            "mean_mae": _mean([o["mae"] for o in objects.values() if o["mae"] is not None]),
            "mean_mae_by_k": by_k}

"""Table 4 in miniature: mean angular error of trained runs at several K on held-out scene folders.

``geoprior ablation --test DIR [--test DIR ...] --run LABEL=RUN_DIR [--run ...] --k 1,2,4,8,16
--out PREFIX`` writes ``PREFIX.md`` (a Markdown table: one row per run, one column per K, plus the rows of each
test folder) and ``PREFIX.json``. A run is read from ``RUN_DIR/model.safetensors`` when it has finished, else from
``RUN_DIR/checkpoints/last.pt`` (its row then says at which step), so a table can be made while runs continue.
Each scene uses the same seeded subset of K images for every run; prediction at the run's training size
(``image_size``; for shipped weights the sidecar's ``tile_size``, else its ``max_res``) as one tile, in decoder
chunks of ``HELD_OUT_PIXEL_SAMPLES`` (one chunk per 64² scene) whatever a sidecar asks for.
A scene's mask is its mask file *and* its valid GT normals, for the model's input and for the error alike, as in
training: rendered scenes may have soft (blurred) mask files whose halo lies on the background, where no GT
normal exists (scored as is, those pixels were about half the error).
``--run LABEL=woodham`` adds calibrated least squares on the same pixels and image subsets (it is given the true
lights, so every scene needs them: ``light_directions.txt``, or a render lit by one directional light per image;
it has no cell below K = 3).
"""
from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn

from geoprior.checkpoint import CheckpointError, read_state_dict
from geoprior.eval.metrics import gt_valid_mask
from geoprior.eval.runner import evaluate_object, find_objects, k_label
from geoprior.io.objects import PSObject, read_object
from geoprior.models import GeoUniPS
from geoprior.predict import Predictor

from .model_setup import load_init, load_model_state
from .settings import CHECKPOINT_FORMAT, TrainConfig
from .tasks import get_task

__all__ = ["HELD_OUT_PIXEL_SAMPLES", "WOODHAM", "evaluate_runs", "format_table", "load_run"]

#: The decoder chunk of the held-out protocol, for every run alike (the official default).
HELD_OUT_PIXEL_SAMPLES = 10000
#: The RUN_DIR that names calibrated least squares instead of a trained run.
WOODHAM = "woodham"


def load_run(run_dir: str | Path) -> tuple[nn.Module, TrainConfig, str]:
    """(model in eval mode, its TrainConfig, a note on where the weights came from) of a training run folder, or
    of a shipped ``.safetensors`` that names its ``preset`` and ``inference.max_res`` (in its header or a sidecar JSON;
    ``GeoUniPS.from_pretrained`` reads them, once)."""
    run_dir = Path(run_dir)
    if run_dir.suffix == ".safetensors":
        return _load_shipped(run_dir)
    config_path = run_dir / "config.json"
    if not config_path.is_file():
        raise FileNotFoundError(f"{run_dir}: no config.json (not a geoprior training run)")
    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    cfg = TrainConfig(**{k: v for k, v in json.loads(config_path.read_text()).items() if k in fields})
    with torch.random.fork_rng(devices=[]):  # the run's initialisation: frozen weights are not checkpointed
        torch.manual_seed(cfg.seed)
        model = get_task(cfg.task).build_model(cfg)
    if (run_dir / "model.safetensors").is_file():
        model.load_state_dict(read_state_dict(run_dir / "model.safetensors"), strict=True)
        note = "final"
    else:
        ckpt_path = run_dir / "checkpoints" / "last.pt"
        if not ckpt_path.is_file():
            raise FileNotFoundError(f"{run_dir}: neither model.safetensors nor checkpoints/last.pt")
        if cfg.init:
            load_init(model, cfg.init, projector=cfg.init_projector)  # type: ignore[arg-type]
        ckpt = torch.load(ckpt_path, map_location="cpu", weights_only=True)
        if ckpt.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"{ckpt_path}: not a geoprior training checkpoint")
        load_model_state(model, ckpt["model"], source=str(ckpt_path))
        note = f"step {ckpt['step']} of {cfg.steps}"
    return model.eval(), cfg, note


def _load_shipped(path: Path) -> tuple[nn.Module, TrainConfig, str]:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such weights file")
    model = GeoUniPS.from_pretrained(path)
    settings = model.pretrained_settings  # the file's own settings over its sidecar's, as loaded
    if "preset" not in settings:
        raise ValueError(f"{path}: names no \"preset\" in its header or a sidecar {path.with_suffix('.json').name} "
                         "(shipped weights name theirs)")
    if settings["preset"] != model.preset:
        raise CheckpointError(f"{path}: names preset {settings['preset']!r}, but its tensors are preset "
                              f"{model.preset!r}")
    inference = settings.get("inference", {})
    # The size the weights were trained at: their tile (a model trained on tiles runs on larger images in tiles
    # of that size, or as one tile with the decoder at every pixel), else their working size.
    size = int(inference.get("tile_size", inference.get("max_res", 64)))
    return model, TrainConfig(data=(str(path),), preset=model.preset, image_size=size), f"shipped {path.name}"


def _object_with_gt_mask(obj: PSObject) -> PSObject:
    """The scene with mask = mask file AND valid GT normals (the training loader's mask)."""
    if obj.normal_gt is None:
        raise ValueError(f"{obj.name}: a held-out scene needs GT normals")
    valid = gt_valid_mask(obj.normal_gt)
    return dataclasses.replace(obj, mask=valid if obj.mask is None else obj.mask & valid)


def evaluate_runs(tests: Sequence[str | Path], runs: Sequence[tuple[str, str | Path]], ks: Sequence[int], *,
                  seed: int = 0) -> dict[str, Any]:
    """{"ks", "tests", "runs": {label: {"note", "by_test": {test: {"K=k": MAE}}, "mean": {"K=k": MAE}}}}; the
    mean is over all scenes of all test folders (K above a scene's image count uses all its images)."""
    objects = {str(t): [_object_with_gt_mask(read_object(f)) for f in find_objects(t)] for t in tests}
    out: dict[str, Any] = {"ks": list(ks), "tests": {t: len(o) for t, o in objects.items()}, "runs": {}}
    for label, run_dir in runs:
        if str(run_dir) == WOODHAM:  # least squares needs three lights: no cell below K = 3
            method, predictor, run_ks = "woodham", None, [k for k in ks if k >= 3]
            note = "calibrated least squares (Woodham), given the true lights"
        else:
            try:
                model, cfg, note = load_run(run_dir)
            except FileNotFoundError as err:
                out["runs"][label] = {"note": f"not available ({err})", "by_test": {}, "mean": {}}
                continue
            size = cfg.image_size or 64
            method, run_ks = "geounips", list(ks)
            predictor = Predictor(model, max_res=size, tile_size=size, pixel_samples=HELD_OUT_PIXEL_SAMPLES)
        by_test: dict[str, dict[str, float]] = {}
        pooled: dict[str, list[float]] = {}
        for test, scenes in objects.items():
            # Table 4 compares networks: the uncalibrated stage stays off, whatever the pipeline's default
            records = [evaluate_object(obj, method, predictor=predictor, k=k, seed=seed,
                                       shading="off" if method == "geounips" else None)
                       for obj in scenes for k in run_ks]
            failed = [r for r in records if not r.ok]
            if failed:
                raise RuntimeError(f"{label}: {failed[0].name}: {failed[0].error}")
            cells: dict[str, list[float]] = {}
            for r in records:
                if r.mae is not None and math.isfinite(r.mae):
                    cells.setdefault(k_label(r.k), []).append(r.mae)
                    pooled.setdefault(k_label(r.k), []).append(r.mae)
            by_test[test] = {c: sum(v) / len(v) for c, v in cells.items()}
        out["runs"][label] = {"note": note, "by_test": by_test,
                              "mean": {c: sum(v) / len(v) for c, v in pooled.items()}}
    return out


def format_table(result: dict[str, Any]) -> str:
    """Markdown: mean row per run over all test scenes, then one row per (run, test folder)."""
    cols = [k_label(k) for k in result["ks"]]
    lines = ["| encoder | " + " | ".join(cols) + " | weights |", "|---|" + "---:|" * len(cols) + "---|"]

    def row(name: str, cells: dict[str, float], note: str) -> str:
        return f"| {name} | " + " | ".join(f"{cells[c]:.2f}" if c in cells else "" for c in cols) + f" | {note} |"

    for label, run in result["runs"].items():
        lines.append(row(f"**{label}**", run["mean"], run["note"]))
    for test in result["tests"]:
        for label, run in result["runs"].items():
            if test in run["by_test"]:
                lines.append(row(f"{label} on {Path(test).name}", run["by_test"][test], ""))
    counts = ", ".join(f"{Path(t).name}: {n}" for t, n in result["tests"].items())
    return "\n".join(lines) + f"\n\nHeld-out scenes: {counts}. Mean angular error in degrees.\n"

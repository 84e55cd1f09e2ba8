"""``geoprior eval``: the per-object MAE table of a method over a dataset, at several K and seeds.

``--records DIR`` keeps each object's runs (:mod:`geoprior.eval.saved_runs`), so a rerun of the same settings resumes;
under ``torchrun`` rank r takes objects r, r + N, ... and rank 0 prints and writes the table.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch

from geoprior.distributed import gather_all, shard, teardown
from geoprior.errors import UsageError
from geoprior.eval.metrics import format_error_table
from geoprior.eval.runner import ObjectRecord, find_objects, iter_dataset, k_label, records_to_json, records_to_table
from geoprior.eval.saved_runs import saved_runs
from geoprior.io.identity import object_identity
from geoprior.io.ownership import refuse_overlap
from geoprior.predict import Predictor

from .common import (
    failure_summary,
    k_list,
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
    write_text_atomic,
)

__all__ = ["register"]

_logger = logging.getLogger("geoprior.cli")

def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``eval`` to the ``geoprior`` command line."""
    e = subparsers.add_parser("eval", help="per-object MAE table over a dataset")
    e.add_argument("dataset", help="folder of object folders (or one object)")
    e.add_argument("--method", choices=("geounips", "woodham", "vggt-depth", "moge-normal"), required=True,
                   help="vggt-depth / moge-normal: the geometry prior alone (VGGT's depth -> normals; MoGe's heads)")
    model_options(e, multi_seed=True)
    prior = e.add_argument_group("geometry priors alone (vggt-depth, moge-normal)")
    prior.add_argument("--vggt", help="VGGT model.pt holding aggregator.*, depth_head.*, camera_head.*")
    prior.add_argument("--vggt-config", choices=("1b", "tiny"), default="1b",
                       help="VGGT sizes: 1b (VGGT-1B) or tiny (the vggt_depth_tiny test fixture)")
    prior.add_argument("--focal", type=float, default=None,
                       help="vggt-depth: focal length in pixels of the original images (default: VGGT's own FoV)")
    prior.add_argument("--moge", help="MoGe model.pt ({'model_config', 'model'}; MoGe-1 or MoGe-2)")
    prior.add_argument("--moge-sizes", help="DIM,DEPTH,HEADS of a non-standard MoGe ViT (test files)")
    prior.add_argument("--prior-resolution", type=positive_int, default=518,
                       help="square input of the prior, a multiple of 14 (default 518, what both were trained at)")
    shading_option(e)
    lights_option(e)
    e.add_argument("--k", type=k_list, default=[None], help="image counts, e.g. 1,4,16,all (default all)")
    e.add_argument("--table", choices=("markdown", "csv"), default="markdown", help="printed table format")
    e.add_argument("--json", help="write the summary as JSON")
    e.add_argument("--csv", help="write the table as CSV")
    e.add_argument("--records", metavar="DIR",
                   help="keep each object's runs here as DIR/<object>.json; a rerun keeps complete ones (resumable)")
    e.add_argument("--overwrite", action="store_true",
                   help="replace existing --json / --csv files and recompute the records kept in --records")
    e.set_defaults(func=_cmd_eval)


_PRIOR_METHODS = ("vggt-depth", "moge-normal")


def _eval_settings(args: argparse.Namespace, predictor: Predictor | None, source: dict[str, Any]) -> dict[str, Any]:
    """What an object's eval records depend on, stored with them in ``--records``."""
    settings: dict[str, Any] = {"method": args.method, "k": args.k, "seeds": args.seed, "protocol": args.protocol,
                                "shading": shading_mode_of(args), **lights_setting(args.light_set)}
    if predictor is not None:
        settings.update(max_res=predictor.max_res, tile_size=predictor.tile_size, dtype=args.dtype,
                        precision=predictor.precision.name, scalable=predictor.scalable,
                        pixel_samples=predictor.pixel_samples, **source)
    if args.method in _PRIOR_METHODS:
        settings.update({key: getattr(args, key) for key in ("vggt", "vggt_config", "moge", "moge_sizes", "focal",
                                                             "prior_resolution")})
    return settings


def _eval_object(folder: Path, args: argparse.Namespace, predictor: Predictor | None, prior: Any,
                 settings: dict[str, Any], records: Path | None) -> tuple[list[ObjectRecord], bool]:
    """(records of one object's runs, reused from ``--records``); complete records are saved there atomically."""
    path = records / f"{Path(os.path.abspath(folder)).name}.json" if records is not None else None
    try:
        settings = object_identity(settings, folder)
        if path is not None and not args.overwrite:
            runs = saved_runs(path, settings)
            if runs is not None:
                return runs, True
        runs = list(iter_dataset([folder], args.method, predictor=predictor, ks=args.k, seeds=args.seed,
                                 protocol=args.protocol, prior=prior, shading=shading_mode_of(args),
                                 lights=args.light_set))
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
            write_text_atomic(path, json.dumps({"settings": settings, "runs": [asdict(r) for r in runs]},
                                                indent=2) + "\n", overwrite=True)
        except OSError as err:  # the runs are done; only a rerun would have to redo them
            _logger.warning("%s: could not keep the records (%s)", path, err)
    return runs, False


def _make_prior(args: argparse.Namespace, device: torch.device):
    """The geometry prior alone (``vggt-depth``: VGGT's depth + camera heads; ``moge-normal``: MoGe's heads)."""
    from geoprior.eval.priors import PriorBaseline

    if args.method == "vggt-depth":
        from geoprior.baselines.vggt_depth import VGGT_1B, VGGT_DEPTH_TINY, VGGTDepth

        if not args.vggt:
            raise UsageError("--method vggt-depth needs --vggt VGGT_MODEL.pt (VGGT-1B: aggregator + depth/camera "
                             "heads)")
        config = VGGT_DEPTH_TINY if args.vggt_config == "tiny" else VGGT_1B
        model = VGGTDepth.from_vggt(args.vggt, config)
    else:
        from geoprior.baselines.moge import load_moge

        if not args.moge:
            raise UsageError("--method moge-normal needs --moge MOGE_MODEL.pt (MoGe-1 or MoGe-2 {'model_config', "
                             "'model'})")
        sizes = None
        if args.moge_sizes:
            dim, depth, heads = (int(v) for v in args.moge_sizes.split(","))
            sizes = {"embed_dim": dim, "depth": depth, "num_heads": heads}
        model = load_moge(args.moge, backbone_sizes=sizes)
    if args.prior_resolution % 14:
        raise UsageError(f"--prior-resolution must be a multiple of 14, got {args.prior_resolution}")
    return PriorBaseline(model.to(device), focal=args.focal, resolution=args.prior_resolution)


def _cmd_eval(args: argparse.Namespace) -> int:
    shading_mode_of(args)  # a --shading that does not fit --method fails before any work
    args.light_set = lights_of(args)
    if args.light_set is not None and args.method not in ("geounips", "woodham"):
        raise UsageError(f"--lights is used by --method geounips (the calibrated stage) and woodham, not {args.method}")
    objects = find_objects(args.dataset)
    for target in (args.json, args.csv):
        if target is None:
            continue
        if Path(target).exists() and not args.overwrite:
            raise UsageError(f"{target}: exists; pass --overwrite to replace it")
        if Path(target).is_dir():
            raise UsageError(f"{target}: is a folder; give a file name")
        parent = Path(target).parent
        if not parent.is_dir():
            raise UsageError(f"{target}: the folder {parent} does not exist (nothing was evaluated)")
    if args.records:
        refuse_overlap(args.records, [args.dataset, *objects], "--records folder")
    records_dir = prepare_output(Path(args.records)) if args.records else None
    proc = start_processes(args)
    try:
        predictor, source = make_predictor(args, proc.device) if args.method == "geounips" else (None, {})
        prior = _make_prior(args, proc.device) if args.method in _PRIOR_METHODS else None
        settings = _eval_settings(args, predictor, source)
        mine = shard(objects, proc)
        done = [(index, _eval_object(folder, args, predictor, prior, settings, records_dir))
                for index, folder in progress(mine, len(mine), f"eval {args.method}", proc)]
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
        write_text_atomic(Path(args.csv), format_error_table(table, fmt="csv"), args.overwrite)
    if args.json:
        summary = records_to_json(records, args.method)
        write_text_atomic(Path(args.json), json.dumps(summary, indent=2, allow_nan=False) + "\n", args.overwrite)
    if failures:
        failure_summary("eval", failures, len(records), "run")
    return 1 if failures else 0

"""``geoprior ablation``: the Table-4 evaluation of trained runs (``python -m geoprior.train.ablation``, deprecated).

Mean angular error at several K per run (a finished run, the last checkpoint of an unfinished one, shipped weights
with their sidecar, or ``woodham`` for calibrated least squares) on held-out scene folders
(:mod:`geoprior.train.table4`); writes PREFIX.md and PREFIX.json.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path

import torch

from geoprior._moved import moved_names
from geoprior.errors import UsageError
from geoprior.train.table4 import WOODHAM, evaluate_runs, format_table

__all__ = ["add_arguments", "register"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The evaluation's options."""
    parser.add_argument("--test", action="append", required=True, metavar="DIR", help="held-out scene folder")
    parser.add_argument("--run", action="append", required=True, metavar="LABEL=RUN_DIR",
                        help=f"a trained run, shipped weights (.safetensors with sidecar) or '{WOODHAM}'")
    parser.add_argument("--k", default="1,2,4,8,16", help="comma-separated K values (default 1,2,4,8,16)")
    parser.add_argument("--seed", type=int, default=0, help="image-subset seed")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--out", required=True, metavar="PREFIX", help="writes PREFIX.md and PREFIX.json")


def _runs(items: Sequence[str]) -> list[tuple[str, str]]:
    runs = []
    for item in items:
        label, sep, path = item.partition("=")
        if not sep or not label or not path:
            raise UsageError(f"--run must be LABEL=RUN_DIR, got {item!r}")
        runs.append((label, path))
    return runs


def _cmd_ablation(args: argparse.Namespace) -> int:
    """Evaluate the runs, print the table, write PREFIX.md and PREFIX.json."""
    runs = _runs(args.run)
    try:
        ks = [int(k) for k in args.k.split(",")]
    except ValueError:
        raise UsageError(f"--k must be comma-separated integers, got {args.k!r}") from None
    if args.threads:
        torch.set_num_threads(args.threads)
    result = evaluate_runs(args.test, runs, ks, seed=args.seed)
    table = format_table(result)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".md").write_text(table)
    out.with_suffix(".json").write_text(json.dumps(result, indent=2) + "\n")
    print(table)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``ablation`` to the ``geoprior`` command line."""
    p = subparsers.add_parser("ablation", help="Table-4 evaluation: mean angular error at several K per trained run",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    p.set_defaults(func=_cmd_ablation)


#: The old public name of the handler (deprecated: geoprior._moved).
__getattr__ = moved_names(__name__)

"""``geoprior report``: one self-contained HTML page over a predict or eval output (:mod:`geoprior.eval.report`)."""

from __future__ import annotations

import argparse

from geoprior.eval.report import write_report

__all__ = ["register"]


def _cmd_report(args: argparse.Namespace) -> int:
    path = write_report(args.results, args.output, overwrite=args.overwrite)
    print(f"{args.results} -> {path}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``geoprior report``."""
    p = subparsers.add_parser("report", help="one self-contained HTML page over a predict or eval output")
    p.add_argument("results", help="predict output folder, eval --json file, or eval --records folder")
    p.add_argument("-o", "--output", required=True, help="the HTML file to write (images inlined)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    p.set_defaults(func=_cmd_report)

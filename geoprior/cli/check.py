"""``geoprior check``: the capture check of an object folder or a folder of objects, before any network runs.

Each object is read as ``predict`` reads it and checked by :func:`geoprior.eval.capture.check_folder`; every
finding is printed on one line (what, which images, what to do). Exit status 1 when any object has a finding,
0 when none has; an object that cannot be read is an error (named; the others are still checked; status 1).
``--json`` prints the findings and measures as JSON; ``-o DIR`` writes DIR/<object>/check.json and the
light-coverage picture DIR/<object>/light_coverage.png.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from geoprior.eval.capture import CaptureCheck, check_folder, write_light_coverage
from geoprior.eval.runner import find_objects
from geoprior.io.atomic import atomic_write_text

from .common import prepare_output

__all__ = ["register"]


def _summary(check: CaptureCheck) -> str:
    spread = check.measures.get("light_spread_deg")
    lights = f", fitted light spread {spread:.1f} deg" if spread is not None else ""
    if check.ok:
        return f"{check.name}: {check.num_images} images{lights}: no findings"
    return f"{check.name}: {check.num_images} images{lights}: {len(check.findings)} finding(s)"


def _write(out: Path, check: CaptureCheck) -> None:
    folder = out / check.name
    folder.mkdir(parents=True, exist_ok=True)
    atomic_write_text(folder / "check.json", json.dumps(check.to_json(), indent=2) + "\n", overwrite=True)
    write_light_coverage(folder / "light_coverage.png", check, overwrite=True)


def _cmd_check(args: argparse.Namespace) -> int:
    objects = find_objects(args.input)
    out = prepare_output(Path(args.output)) if args.output else None
    checks, failed = [], 0
    for folder in objects:
        try:
            check = check_folder(folder)
        except (OSError, ValueError) as err:  # one unreadable object must not stop the others
            print(f"geoprior check: error: {folder}: {err}", file=sys.stderr)
            failed += 1
            continue
        checks.append(check)
        if out is not None:
            _write(out, check)
        if not args.json:
            print(_summary(check))
            for finding in check.findings:
                print(f"  {finding.line()}")
    if args.json:
        json.dump([c.to_json() for c in checks], sys.stdout, indent=2)
        print()
    return 1 if failed or any(not c.ok for c in checks) else 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``check`` to the ``geoprior`` command line."""
    p = subparsers.add_parser("check", help="check captures before predicting: why photos will fail (no network)",
                              description="Check each object's images: too few, lights too alike or frontal, "
                                          "over/under-exposure, motion, room light, bright unmasked background, "
                                          "mixed files, duplicates. Exit 1 when there is a finding "
                                          "(docs/capture.md says what each means and what to do).")
    p.add_argument("input", help="object folder (as for predict), or a folder of them")
    p.add_argument("--json", action="store_true", help="print the findings and measures as JSON")
    p.add_argument("-o", "--output", default=None,
                   help="also write OUTPUT/<object>/check.json and light_coverage.png")
    p.set_defaults(func=_cmd_check)

"""The ``geoprior`` command line: one module per command, each adding its parser with ``register(subparsers)``.

Commands: predict, check, eval, convert / info / weights, integrate, render, train, ablation, demo, report, lights.
Every command returns an exit status; user errors (:class:`~geoprior.errors.UsageError`, and the library's checkpoint,
file and value errors) print ``geoprior <command>: error: ...`` and return 1. This package is the only place with
argparse.

``predict`` and ``eval`` run as one process or as several under ``torchrun`` (or any launcher that sets RANK,
WORLD_SIZE, LOCAL_RANK, MASTER_ADDR/PORT): rank r takes objects r, r + N, ... on its own device (``cuda:LOCAL_RANK``
or the CPU), writes them as a single process would, and every rank gathers the per-object records (gloo) so rank 0
prints and writes the same summary, table and JSON as one process. A rerun keeps complete results of the same
settings (``predict``: OUT/<object>/result.json; ``eval``: ``--records DIR``) unless ``--overwrite``.
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable, Sequence

from geoprior._moved import moved_names
from geoprior.checkpoint import CheckpointError
from geoprior.errors import UsageError
from geoprior.extras import missing_extra

from . import ablation, check, demo, integrate, lights, predict, render, report, train, weights
from . import eval as eval_command  # the module eval.py, not the builtin

__all__ = ["CLIError", "build_parser", "main"]

#: Library functions this package used to re-export, at their old names (deprecated: geoprior._moved).
__getattr__ = moved_names(__name__)

_logger = logging.getLogger("geoprior.cli")

#: A user error: printed without a traceback, exit status 1 (the library's :class:`~geoprior.errors.UsageError`).
CLIError = UsageError

#: The command modules, in the order ``geoprior --help`` lists them.
COMMANDS = (predict, check, eval_command, weights, integrate, render, train, ablation, demo, report, lights)


def build_parser() -> argparse.ArgumentParser:
    """The ``geoprior`` parser with every command of :data:`COMMANDS`."""
    parser = argparse.ArgumentParser(prog="geoprior", description="GeoUniPS photometric stereo with a VGGT prior.")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-v info, -vv debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for command in COMMANDS:
        command.register(sub)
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
    except (UsageError, CheckpointError, OSError, ValueError, TypeError) as err:
        _logger.debug("failed", exc_info=True)
        print(f"geoprior {args.command}: error: {err}", file=sys.stderr)
        return 1
    except ImportError as err:  # an optional extra reached deep inside a command: say which extra to install
        extra = missing_extra(err)
        if extra is None:
            raise  # a core module missing is a broken install, shown as it is
        _logger.debug("failed", exc_info=True)
        print(f"geoprior {args.command}: error: {extra}", file=sys.stderr)
        return 1

"""The library's user errors: a bad argument, option or input that a command reports in one line, exit status 1.

Bottom layer: anything may raise :class:`UsageError` (``geoprior.cli`` turns it into the message and the exit
status; ``geoprior.cli.CLIError`` is the same class), and nothing here imports the rest of the package.
"""

from __future__ import annotations

__all__ = ["UsageError"]


class UsageError(Exception):
    """A user error: printed without a traceback (``geoprior <command>: error: ...``), exit status 1."""

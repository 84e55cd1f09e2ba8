"""``predict --ambient``: the photograph with the moving light off, one file or one per object.

A value with ``{object}`` (the object's name: its output folder) or ``{folder}`` (its input folder; for an SfMData
pose, the folder of its first image) names one file per object, e.g. ``--ambient '{folder}/dark.png'`` or
``--ambient 'darks/{object}.png'``; a value without either is one file for every object (any other brace is
part of the name). Every object's file is checked before anything runs, and the object's reader leaves it out of
the images (a dark frame kept beside the lit ones; :func:`geoprior.io.objects.read_object`'s ``exclude``).
"""

from __future__ import annotations

import os
import re
from collections.abc import Sequence
from pathlib import Path

from geoprior.errors import UsageError
from geoprior.io.sfm import SfmPose

__all__ = ["PLACEHOLDERS", "ambient_file", "check_ambient_files"]

#: What ``--ambient`` may name per object.
PLACEHOLDERS = ("{object}", "{folder}")


def ambient_file(pattern: str | Path, source: Path | SfmPose, name: str) -> Path:
    """The ambient photograph of the object ``source`` (its folder, or an SfMData pose) whose output name is
    ``name``: ``pattern`` with :data:`PLACEHOLDERS` filled in."""
    folder = source.images[0].parent if isinstance(source, SfmPose) else Path(source)
    values = dict(zip(PLACEHOLDERS, (name, str(folder)), strict=True))
    return Path(re.sub("|".join(map(re.escape, PLACEHOLDERS)), lambda found: values[found.group(0)], str(pattern)))


def check_ambient_files(pattern: str | Path, sources: Sequence[Path | SfmPose], names: Sequence[str]) -> None:
    """Raise UsageError, naming every missing or unreadable file, unless each object has its ambient file."""
    missing = []
    for source, name in zip(sources, names, strict=True):
        path = ambient_file(pattern, source, name)
        if not path.is_file() or not os.access(path, os.R_OK):
            missing.append(f"{name}: {path} ({'not a file' if path.exists() else 'no such file'})")
    if missing:
        more = f"; ... and {len(missing) - 8} more" if len(missing) > 8 else ""
        raise UsageError(f"--ambient {pattern}: {len(missing)} of {len(names)} object(s) have no ambient photograph: "
                         + "; ".join(missing[:8]) + more)

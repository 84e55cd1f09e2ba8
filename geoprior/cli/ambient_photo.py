"""``predict --ambient``: the photograph with the moving light off, one file or one per object.

A value with ``{object}`` (the object's name: its output folder) or ``{folder}`` (its input folder; for an SfMData
pose, the folder of its first image) names one file per object, e.g. ``--ambient '{folder}/dark.png'`` or
``--ambient 'darks/{object}.png'``; a value without either is one file for every object. Every object's file is
checked before anything runs. A file that the object's reader also took as one of its images (a dark frame kept
beside the lit ones) is taken out of the stack, with its light rows, and the log says so.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from collections.abc import Sequence
from pathlib import Path

from geoprior.errors import UsageError
from geoprior.io.objects import PSObject
from geoprior.io.sfm import SfmPose

__all__ = ["PLACEHOLDERS", "ambient_file", "check_ambient_files", "without_ambient"]

_logger = logging.getLogger("geoprior.cli")

#: What ``--ambient`` may name per object.
PLACEHOLDERS = ("{object}", "{folder}")


def ambient_file(pattern: str | Path, source: Path | SfmPose, name: str) -> Path:
    """The ambient photograph of the object ``source`` (its folder, or an SfMData pose) whose output name is
    ``name``: ``pattern`` with :data:`PLACEHOLDERS` filled in."""
    text = str(pattern)
    if not any(mark in text for mark in PLACEHOLDERS):
        return Path(text)
    folder = source.images[0].parent if isinstance(source, SfmPose) else Path(source)
    try:
        return Path(text.format(object=name, folder=folder))
    except (KeyError, IndexError, ValueError) as err:
        raise UsageError(f"--ambient {text}: {{object}} and {{folder}} are the only placeholders ({err!r})") from None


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


def without_ambient(obj: PSObject, path: Path) -> PSObject:
    """``obj`` without the image read from ``path`` (and its light rows), when its reader took that file as one of
    its images; ``obj`` itself otherwise."""
    target = os.path.realpath(path)
    keep = [k for k, file in enumerate(obj.files) if os.path.realpath(file) != target]
    if len(keep) == len(obj.files):
        return obj
    _logger.info("%s: %s is the ambient photograph: left out of the object's images (%d left)", obj.name, path,
                 len(keep))
    dirs = obj.light_dirs[keep] if obj.light_dirs is not None else None
    intensities = obj.light_intensities[keep] if obj.light_intensities is not None else None
    return dataclasses.replace(obj, images=obj.images[keep], files=[obj.files[k] for k in keep], light_dirs=dirs,
                               light_intensities=intensities)

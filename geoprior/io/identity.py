"""The identity of a result: the settings it was made with plus its input, compared both ways on a rerun.

``geoprior predict`` keeps OUT/<object>/result.json and ``geoprior eval --records`` DIR/<object>.json; a rerun
keeps a complete one only if :func:`setting_differences` finds nothing between its recorded identity and the
current one (:func:`object_identity`: the settings and :func:`~geoprior.io.objects.input_fingerprint`). Files are
known by their contents (:mod:`geoprior.io.digest`): the input's files and, in the settings, the checkpoint's.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from .objects import input_fingerprint

__all__ = ["file_identity", "finished_record", "object_identity", "setting_differences"]

_ABSENT = "<absent>"


def setting_differences(saved: dict[str, Any], current: dict[str, Any]) -> list[str]:
    """Every key whose value differs between two settings records, compared both ways (a key present in only
    one of them differs too), as ``"key: old -> new"``."""
    keys = sorted(set(saved) | set(current))
    return [f"{key}: {saved.get(key, _ABSENT)!r} -> {current.get(key, _ABSENT)!r}" for key in keys
            if saved.get(key, _ABSENT) != current.get(key, _ABSENT)]


def file_identity(path: Path) -> dict[str, str]:
    """A side input's identity (e.g. ``--ambient``'s photograph): its resolved path and the sha256 of its bytes."""
    path = Path(path)
    return {"path": str(path.resolve()), "sha256": hashlib.sha256(path.read_bytes()).hexdigest()}


def object_identity(settings: dict[str, Any], folder: Path) -> dict[str, Any]:
    """``settings`` plus the identity of the input folder (resolved path and the content hashes of its files)."""
    return {**settings, "input": input_fingerprint(folder)}


def finished_record(dest: Path, settings: dict[str, Any]) -> dict[str, Any] | None:
    """The result.json of a complete earlier result in ``dest`` made with ``settings``; None if it is incomplete
    (then it is redone). Raises FileExistsError for a folder that is not ours or holds other settings' result."""
    try:
        record = json.loads((dest / "result.json").read_text())
    except (OSError, ValueError):
        raise FileExistsError(f"{dest}: exists but holds no readable result.json; pass --overwrite to replace "
                              "it") from None
    if not isinstance(record, dict) or not isinstance(record.get("outputs"), list):
        raise FileExistsError(f"{dest}/result.json: not a geoprior result; pass --overwrite to replace it")
    saved = record.get("settings")
    if not isinstance(saved, dict):
        raise FileExistsError(f"{dest}: exists from a run that recorded no settings (an older geoprior); pass "
                              "--overwrite to replace it")
    changed = setting_differences(saved, settings)
    if changed:
        more = f"; and {len(changed) - 4} more" if len(changed) > 4 else ""
        raise FileExistsError(f"{dest}: exists from a run with other settings or another input "
                              f"({'; '.join(changed[:4])}{more}); pass --overwrite to replace it")
    if not all((dest / name).is_file() for name in record["outputs"]):
        return None
    return record


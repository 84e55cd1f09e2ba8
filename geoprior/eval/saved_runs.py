"""``geoprior eval --records``: an object's kept runs, read back only when they are of the same identity.

The identity (settings and input) and its comparison are :mod:`geoprior.io.identity`'s.
"""
from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

from geoprior.eval.runner import ObjectRecord
from geoprior.io.identity import setting_differences

__all__ = ["saved_runs"]

_logger = logging.getLogger(__name__)


def saved_runs(path: Path, settings: dict[str, Any]) -> list[ObjectRecord] | None:
    """An object's records from ``--records`` if complete and of these settings (the input's identity
    included, compared both ways); None if absent or unreadable."""
    try:
        saved = json.loads(path.read_text())
        runs = [ObjectRecord(**run) for run in saved["runs"]]
    except FileNotFoundError:
        return None
    except (OSError, ValueError, KeyError, TypeError):
        _logger.warning("%s: unreadable; the object is evaluated again", path)
        return None
    recorded = saved.get("settings")
    changed = setting_differences(recorded if isinstance(recorded, dict) else {}, settings)
    if changed:
        raise FileExistsError(f"{path}: records of a run with other settings or another input "
                              f"({'; '.join(changed[:4])}); pass --overwrite to replace them, or another --records "
                              "folder")
    return runs


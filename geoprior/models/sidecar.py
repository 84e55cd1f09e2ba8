"""What a checkpoint says about itself: its preset (inferred from keys and shapes) and its sidecar settings.

The library and the CLI share these, so ``GeoUniPS.from_pretrained(path)`` + ``Predictor(model)`` behave as
``geoprior predict --checkpoint path`` does. The sidecar is ``<checkpoint stem>.json`` next to the weights, e.g.
``{"preset": "micro", "inference": {"max_res": 64, "tile_size": 64}}`` (the shipped demo model was trained at 64²).
It is checked on load (:func:`check_sidecar`): a wrong type, range or inference key is an error naming the file and
the key, never a default or a truthy string taken for ``true``.
"""
from __future__ import annotations

import json
import logging
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from ..branches.aggregator import filter_vggt_1b
from ..checkpoint import CheckpointError, read_state_dict, safetensors_metadata, strip_prefix
from ..config import InferenceDefaults

__all__ = ["INFERENCE_KEYS", "SETTINGS_KEY", "InferenceDefaults", "Problems", "check_sidecar", "closest_preset",
           "filter_geounips_official", "problem_summary", "read_geounips_state_dict", "read_sidecar",
           "settings_metadata"]

Problems = dict[str, tuple[list[str], list[str], list[str]]]

_logger = logging.getLogger(__name__)

#: The keys of a sidecar's ``"inference"`` entry and their type: positive integers, and one boolean.
INFERENCE_KEYS: dict[str, type] = {"max_res": int, "tile_size": int, "pixel_samples": int, "scalable": bool}


def check_sidecar(data: Any, source: str) -> dict[str, Any]:
    """``data`` (a parsed sidecar) if it is a valid one, else ValueError naming ``source`` and the key.

    A JSON object; ``"preset"`` a string (preferred among the presets the keys fit); ``"inference"`` an object
    of :data:`INFERENCE_KEYS` only (``max_res``, ``tile_size``, ``pixel_samples``: integers >= 1; ``scalable``:
    true or false). Other top-level keys are notes (``"what"``, ``"recipe"``, ...) and are kept as they are."""
    if not isinstance(data, dict):
        raise ValueError(f"{source}: the checkpoint sidecar must hold a JSON object, got {type(data).__name__}")
    preset = data.get("preset")
    if preset is not None and not isinstance(preset, str):
        raise ValueError(f"{source}: \"preset\" must be a preset name (a string), got {preset!r}")
    inference = data.get("inference")
    if inference is None:
        return data
    if not isinstance(inference, dict):
        raise ValueError(f"{source}: \"inference\" must be a JSON object of {', '.join(INFERENCE_KEYS)}, got "
                         f"{inference!r}")
    for key, value in inference.items():
        kind = INFERENCE_KEYS.get(key)
        where = f"{source}: \"inference\".\"{key}\""
        if kind is None:
            raise ValueError(f"{where} is not a setting (known: {', '.join(INFERENCE_KEYS)})")
        if kind is bool and not isinstance(value, bool):
            raise ValueError(f"{where} must be true or false, got {value!r}")
        if kind is int and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
            raise ValueError(f"{where} must be a positive integer, got {value!r}")
    return data


#: The safetensors header entry holding what a weights file says about itself: the sidecar's JSON, in the file.
SETTINGS_KEY = "geoprior"


def settings_metadata(settings: Mapping[str, Any]) -> dict[str, str]:
    """The safetensors header for weights that carry their own settings (``preset``, ``inference``, ``what``):
    {SETTINGS_KEY: JSON}, checked as a sidecar is (so what is written is what :func:`read_sidecar` takes)."""
    data = check_sidecar({k: v for k, v in settings.items() if v is not None}, "settings to store in the weights")
    return {SETTINGS_KEY: json.dumps(data, sort_keys=True)} if data else {}


def read_sidecar(checkpoint: str | Path | None) -> dict[str, Any]:
    """What a checkpoint says about itself: the settings stored in its safetensors header (:data:`SETTINGS_KEY`)
    over those of the JSON sidecar ``<stem>.json`` beside it (the file wins where both speak; a copy of the file
    alone keeps them); {} when neither has any. A malformed or invalid one (:func:`check_sidecar`) raises ValueError
    naming the file."""
    if checkpoint is None:
        return {}
    data = _read_json_sidecar(Path(checkpoint).with_suffix(".json"))
    stored = safetensors_metadata(checkpoint).get(SETTINGS_KEY)
    if stored is None:
        return data
    where = f"{checkpoint} (safetensors metadata {SETTINGS_KEY!r})"
    try:
        embedded = check_sidecar(json.loads(stored), where)
    except json.JSONDecodeError as err:
        raise ValueError(f"{where}: not JSON ({err})") from None
    inference = {**data.get("inference", {}), **embedded.get("inference", {})}
    return {**data, **embedded, **({"inference": inference} if inference else {})}


def _read_json_sidecar(path: Path) -> dict[str, Any]:
    if not path.is_file():
        if os.path.lexists(path):
            raise ValueError(f"{path}: the checkpoint's sidecar is not a readable file (a folder or a broken link); "
                             "replace or remove it")
        return {}
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise ValueError(f"{path}: unreadable checkpoint sidecar ({err})") from err
    return check_sidecar(data, str(path))


def problem_summary(name: str, problem: tuple[list[str], list[str], list[str]]) -> str:
    """One line of counts for a preset's mismatch, then up to five keys of each kind."""
    missing, unexpected, mismatched = problem
    lines = [f"{name}: {len(missing)} missing, {len(unexpected)} unexpected, {len(mismatched)} mis-shaped"]
    for title, items in (("missing", missing), ("unexpected", unexpected), ("mis-shaped", mismatched)):
        if items:
            more = f" ... and {len(items) - 5} more" if len(items) > 5 else ""
            lines.append(f"    {title}: {', '.join(items[:5])}{more}")
    return "\n".join(lines)


def closest_preset(problems: Problems) -> str:
    return min(problems, key=lambda n: sum(len(p) for p in problems[n]))




def read_geounips_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """A GeoUniPS state dict (official names, ``module.`` removed) from an official ``ckpt.pytmodel`` or our
    ``.safetensors``; a VGGT-1B checkpoint is named as such (it holds only the geometry prior)."""
    sd = read_state_dict(path)
    try:
        return filter_geounips_official(sd)
    except CheckpointError as err:
        try:
            filter_vggt_1b(sd)
        except CheckpointError:
            raise CheckpointError(f"{path}: {err}") from None
        raise CheckpointError(f"{path}: this is a VGGT-1B checkpoint (geometry prior only), not a GeoUniPS "
                              "checkpoint; load it with GeometryBranch.from_vggt") from None


def filter_geounips_official(state_dict: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """Official ``ckpt.pytmodel`` (DataParallel keys) -> GeoUniPS keys. Raises on another model's file."""
    sd = strip_prefix(state_dict)
    if not any(k.startswith(("glc_upsample.", "regressor.")) for k in sd):
        raise CheckpointError("not a GeoUniPS checkpoint: no 'glc_upsample.*' / 'regressor.*' decoder keys")
    return sd


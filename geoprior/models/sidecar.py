"""What a checkpoint says about itself: its preset (inferred from keys and shapes) and its sidecar settings.

The library and the CLI share these, so ``GeoUniPS.from_pretrained(path)`` + ``Predictor(model)`` behave as
``geoprior predict --checkpoint path`` does. The sidecar is ``<checkpoint stem>.json`` next to the weights, e.g.
``{"preset": "micro", "inference": {"max_res": 64, "tile_size": 64}}`` (the shipped demo model was trained at 64²).
"""
from __future__ import annotations

import json
import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from ..branches.aggregator import filter_vggt_1b
from ..checkpoint import CheckpointError, read_state_dict, strip_prefix
from ..config import InferenceDefaults

__all__ = ["InferenceDefaults", "Problems", "closest_preset", "filter_geounips_official", "problem_summary",
           "read_geounips_state_dict", "read_sidecar"]

Problems = dict[str, tuple[list[str], list[str], list[str]]]

_logger = logging.getLogger(__name__)


def read_sidecar(checkpoint: str | Path | None) -> dict[str, Any]:
    """The JSON sidecar ``<stem>.json`` of a checkpoint, or {} when there is none. A malformed one raises
    ValueError naming the file."""
    if checkpoint is None:
        return {}
    path = Path(checkpoint).with_suffix(".json")
    if not path.is_file():
        return {}
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"{path}: unreadable checkpoint sidecar ({err})") from err
    if not isinstance(data, dict):
        raise ValueError(f"{path}: the checkpoint sidecar must hold a JSON object")
    return data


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


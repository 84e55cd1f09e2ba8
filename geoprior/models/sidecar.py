"""What a checkpoint says about itself: what kind of weights it holds, its preset (inferred from keys and shapes)
and its settings (in its safetensors header or a sidecar).

The library and the CLI share these, so ``GeoUniPS.from_pretrained(path)`` + ``Predictor(model)`` behave as
``geoprior predict --checkpoint path`` does. The sidecar is ``<checkpoint stem>.json`` next to the weights, e.g.
``{"preset": "micro", "inference": {"max_res": 64, "tile_size": 64}}`` (the shipped demo model was trained at 64²).
It is checked on load (:func:`check_sidecar`): a wrong type, range or inference key is an error naming the file and
the key, never a default or a truthy string taken for ``true``. The kind of a weights file (a whole GeoUniPS, VGGT-1B,
MoGe, a training checkpoint) is recognised in one place, :func:`identify_weights`, each kind with its key filter.
"""
from __future__ import annotations

import json
import logging
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from ..branches.aggregator import filter_vggt_1b
from ..branches.moge import filter_moge_backbone, moge_file_version
from ..checkpoint import CheckpointError, read_weights_file, safetensors_metadata, state_dict_of, strip_prefix
from ..config import InferenceDefaults

__all__ = ["CHECKPOINT_FORMAT", "INFERENCE_KEYS", "SETTINGS_KEY", "WEIGHTS_KINDS", "InferenceDefaults", "Problems",
           "WeightsKind", "check_sidecar", "closest_preset", "filter_geounips_official", "identify_weights",
           "problem_summary", "read_geounips_state_dict", "read_sidecar", "settings_metadata"]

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
    over those of the JSON sidecar ``<stem>.json`` beside it (the file wins where both speak, and a warning names
    the keys where they differ; a copy of the file alone keeps them); {} when neither has any. A malformed or
    invalid one (:func:`check_sidecar`) raises ValueError naming the file."""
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
    inference = {**(data.get("inference") or {}), **(embedded.get("inference") or {})}
    merged = {**data, **embedded, **({"inference": inference} if inference else {})}
    overruled = [key for key in sorted(set(data) & set(embedded) - {"inference"}) if data[key] != embedded[key]]
    overruled += [f"inference.{key}" for key in sorted(data.get("inference") or {})
                  if data["inference"][key] != inference[key]]
    if overruled:
        _logger.warning("%s: the sidecar %s says otherwise on %s: the weights' own header is used", checkpoint,
                        Path(checkpoint).with_suffix(".json"), ", ".join(overruled))
    return merged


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


def filter_geounips_official(state_dict: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """Official ``ckpt.pytmodel`` (DataParallel keys) -> GeoUniPS keys. Raises on another model's file."""
    sd = strip_prefix(state_dict)
    if not any(k.startswith(("glc_upsample.", "regressor.")) for k in sd):
        raise CheckpointError("not a GeoUniPS checkpoint: no 'glc_upsample.*' / 'regressor.*' decoder keys")
    return sd


# ----------------------------------------------------------------------------------- what kind of weights
#: The ``"format"`` of a geoprior training checkpoint (``checkpoints/*.pt``: model, optimiser, step).
CHECKPOINT_FORMAT = "geoprior-train/1"


@dataclass(frozen=True)
class WeightsKind:
    """A kind of weights file. ``what`` it is and ``use`` (how to load it) are for messages; ``recognise`` tests the
    file's object (:func:`~geoprior.checkpoint.read_weights_file`) for the kind's sentinel keys; ``key_filter``
    turns that object into the tensors of the module they load into."""

    name: str
    what: str
    use: str
    recognise: Callable[[Any], bool]
    key_filter: Callable[[Any], dict[str, Tensor]]


def _tensor_keys(obj: object) -> set[str]:
    """The keys of a plain tensor file's object, ``module.`` removed; empty for a dict holding more than tensors."""
    try:
        return {k.removeprefix("module.") for k in state_dict_of(obj)}
    except CheckpointError:
        return set()


def _has_prefixes(obj: object, *prefixes: str | tuple[str, ...]) -> bool:
    """Each of ``prefixes`` (a prefix, or a tuple of alternatives) starts some tensor key of ``obj``."""
    keys = _tensor_keys(obj)
    return all(any(k.startswith(prefix) for k in keys) for prefix in prefixes)


def _holds(obj: object, key: str, value: object = None) -> bool:
    """``obj`` is a dict whose ``"model"`` is a dict and whose ``key`` is there (and equals ``value``, if given)."""
    return (isinstance(obj, Mapping) and isinstance(obj.get("model"), Mapping) and key in obj
            and (value is None or obj[key] == value))


def _moge_backbone(obj: Any) -> dict[str, Tensor]:
    return filter_moge_backbone(obj["model"], moge_file_version(obj["model"]))


#: Every kind of weights file geoprior recognises, in the order they are tried (a GeoUniPS file also holds VGGT's
#: sentinel: it comes first); the last, "other", takes any file (its tensors as they are).
WEIGHTS_KINDS: tuple[WeightsKind, ...] = (
    WeightsKind("training", "a geoprior training checkpoint (model, optimiser, step)",
                "initialise from it with geoprior train --init, or load its run's model.safetensors",
                lambda obj: _holds(obj, "format", CHECKPOINT_FORMAT), lambda obj: dict(obj["model"])),
    WeightsKind("moge", "a MoGe model.pt (a DINOv2 geometry backbone)",
                "initialise a *_moge preset's geometry backbone from it with geoprior train --init",
                lambda obj: _holds(obj, "model_config"), _moge_backbone),
    # the other universal-PS networks share GeoUniPS's decoder names (glc_upsample, regressor): their encoder
    # (image_encoder.*, spec/baselines.md) tells them apart, and LINO-UniPS's pixel embedding tells it from SDM-UniPS
    WeightsKind("lino-unips", "a LINO-UniPS checkpoint", "load it into LiNo_UniPS (plain or grafted) with "
                "geoprior_adapters.lino_unips.load_lino_unips",
                lambda obj: _has_prefixes(obj, "image_encoder.", "img_embedding."), lambda obj: state_dict_of(obj)),
    WeightsKind("sdm-unips", "an SDM-UniPS checkpoint", "load it into SDM-UniPS's Net (plain or grafted) with "
                "geoprior_adapters.sdm_unips.load_sdm_unips",
                lambda obj: _has_prefixes(obj, "image_encoder.", "glc_upsample."), lambda obj: state_dict_of(obj)),
    WeightsKind("geounips", "a GeoUniPS checkpoint", "load it with GeoUniPS.from_pretrained",
                lambda obj: _has_prefixes(obj, ("glc_upsample.", "regressor."),
                                          ("photometric_extractor.", "geometric_extractor.")),
                lambda obj: filter_geounips_official(state_dict_of(obj))),
    WeightsKind("vggt-1b", "a VGGT-1B checkpoint (geometry prior only)", "load it with GeometryBranch.from_vggt",
                lambda obj: "aggregator.camera_token" in _tensor_keys(obj),
                lambda obj: filter_vggt_1b(state_dict_of(obj))),
    WeightsKind("other", "weights of another network", "load them with that network's loader",
                lambda obj: True, lambda obj: state_dict_of(obj)),
)


def identify_weights(obj: object) -> WeightsKind:
    """The kind of a weights file's object (:func:`~geoprior.checkpoint.read_weights_file`): the first of
    :data:`WEIGHTS_KINDS` that recognises it ("other" when none of geoprior's own does)."""
    return next(kind for kind in WEIGHTS_KINDS if kind.recognise(obj))


def read_geounips_state_dict(path: str | Path, *, key_filter: Callable[[Mapping[str, Tensor]], dict[str, Tensor]]
                             | None = None) -> dict[str, torch.Tensor]:
    """A GeoUniPS state dict (official names, ``module.`` removed) from an official ``ckpt.pytmodel`` or our
    ``.safetensors``, through ``key_filter`` (default :func:`filter_geounips_official`). Another kind of weights
    (:func:`identify_weights`: VGGT-1B, MoGe, a training checkpoint) is named as such, with how to load it."""
    obj = read_weights_file(path)
    kind = identify_weights(obj)
    if kind.name not in ("geounips", "other"):  # "other": the filter says what is missing
        raise CheckpointError(f"{path}: this is {kind.what}, not a GeoUniPS checkpoint; {kind.use}")
    sd = state_dict_of(obj, source=str(path))
    try:
        return (key_filter or filter_geounips_official)(sd)
    except CheckpointError as err:
        raise CheckpointError(f"{path}: {err}") from None

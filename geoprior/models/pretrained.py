"""Loading a model to predict with: the demo weights shipped in the package, a checkpoint, or seeded random weights.

:func:`load_model` is what ``geoprior predict`` / ``eval`` / ``demo`` run; it raises
:class:`~geoprior.errors.UsageError` for a bad request, which the command line prints in one line. What a
checkpoint says about itself (its preset, its sidecar) is :mod:`geoprior.models.sidecar`, re-exported here.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import torch

from ..errors import UsageError
from ..io.digest import file_digest
from ..presets import list_presets
from .geounips import GeoUniPS
from .sidecar import (
    InferenceDefaults,
    Problems,
    closest_preset,
    problem_summary,
    read_geounips_state_dict,
    read_sidecar,
)

__all__ = ["DEMO_WEIGHTS", "InferenceDefaults", "Problems", "closest_preset", "default_checkpoint", "load_model",
           "problem_summary", "read_geounips_state_dict", "read_sidecar"]

_logger = logging.getLogger(__name__)

DEMO_WEIGHTS = Path(__file__).resolve().parent.parent / "weights" / "demo.safetensors"


def default_checkpoint() -> Path | None:
    """The checkpoint used when ``--checkpoint`` is not given: the small demo model shipped in the package
    (``geoprior/weights/demo.safetensors``; trained on our synthetic scenes, see docs/demo_model.md), if present."""
    return DEMO_WEIGHTS if DEMO_WEIGHTS.is_file() else None


def load_model(checkpoint: str | Path | None, preset: str | None = None, *, random_weights: bool = False,
               seed: int = 0) -> tuple[GeoUniPS, dict[str, Any]]:
    """The model for predict/eval and a description of where its weights came from.

    ``checkpoint`` (or :func:`default_checkpoint`) is loaded strictly by :meth:`GeoUniPS.from_pretrained`;
    ``preset`` None: the preset is a known file's, the one the file names, or inferred from its keys and shapes.
    Without a checkpoint, fresh random weights (seeded, without touching the global RNG) only if
    ``random_weights``; otherwise a :class:`UsageError` says what to pass.

    The description is part of a result's identity: ``checkpoint`` (the path), ``checkpoint_digest`` (the
    content hash of the weights file, read once here, so new weights at the same path are another model),
    ``preset`` and ``random_weights``.
    """
    if preset is not None and preset not in list_presets():
        raise UsageError(f"unknown preset {preset!r}; known: {', '.join(list_presets())}")
    if checkpoint is not None and random_weights:
        raise UsageError("--random-weights and --checkpoint exclude each other")
    weights = checkpoint if checkpoint is not None else (None if random_weights else default_checkpoint())
    if weights is not None:  # a name or repo id goes to from_pretrained as it is: a known file keeps its entry
        model = GeoUniPS.from_pretrained(weights, config=preset or "auto")
        path = model.pretrained_path
        _logger.info("loaded %s as preset %s", path, model.preset)
        return model, {"checkpoint": str(path), "checkpoint_digest": file_digest(path), "preset": model.preset,
                       "random_weights": False}
    if not random_weights:
        raise UsageError("no checkpoint: pass --checkpoint PATH (official ckpt.pytmodel or a .safetensors from "
                         "'geoprior convert'), or --random-weights --preset NAME for a smoke test")
    name = preset or "paper"
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = GeoUniPS.from_preset(name)
    _logger.info("random weights of preset %s (seed %d): the normals are meaningless", name, seed)
    return model.eval(), {"checkpoint": None, "checkpoint_digest": None, "preset": name, "random_weights": True}


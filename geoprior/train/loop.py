"""Deprecated path: the training code lives in :mod:`geoprior.train` (config, model, ps, engine, run_state).

Importing this module warns; it goes in a later release.
"""
import warnings

from .config import CHECKPOINT_FORMAT, TrainConfig, TrainResult
from .engine import WarmupStepDecay, build_optimizer, build_scheduler, train
from .model import apply_freeze, build_model, load_init
from .ps import PS_TASK, TrainingStep, evaluate, gather_targets, sample_pixels

warnings.warn("geoprior.train.loop is deprecated: import from geoprior.train", DeprecationWarning, stacklevel=2)

__all__ = [
    "CHECKPOINT_FORMAT", "PS_TASK", "TrainConfig", "TrainResult", "TrainingStep", "WarmupStepDecay", "apply_freeze",
    "build_model", "build_optimizer", "build_scheduler", "evaluate", "gather_targets", "load_init",
    "sample_pixels", "train",
]

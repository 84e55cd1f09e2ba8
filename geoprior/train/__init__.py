"""Training: the paper's loss, optimiser and schedule, a seeded resumable loop (single process or DDP)."""
from .loop import (
    CHECKPOINT_FORMAT,
    TrainConfig,
    TrainingStep,
    TrainResult,
    WarmupStepDecay,
    apply_freeze,
    build_model,
    build_optimizer,
    build_scheduler,
    evaluate,
    gather_targets,
    load_init,
    sample_pixels,
    train,
)
from .losses import NORMAL_SCALES, normal_mse_loss

__all__ = [
    "CHECKPOINT_FORMAT", "NORMAL_SCALES", "TrainConfig", "TrainResult", "TrainingStep", "WarmupStepDecay",
    "apply_freeze", "build_model", "build_optimizer", "build_scheduler", "evaluate", "gather_targets", "load_init",
    "normal_mse_loss", "sample_pixels", "train",
]

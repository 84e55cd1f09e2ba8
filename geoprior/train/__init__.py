"""Training: the paper's loss, optimiser and schedule, a seeded resumable loop (single process or DDP), and its
tasks (photometric stereo; the geometry pretraining of :mod:`geoprior.train.geometry_task`)."""
from .engine import WarmupStepDecay, build_optimizer, build_scheduler, train
from .geometry_task import GEOMETRY_TASK, GeometryPretrainer  # registers the "geometry" task
from .losses import NORMAL_SCALES, normal_mse_loss
from .model_setup import apply_freeze, build_model, load_init
from .ps import TrainingStep, evaluate, gather_targets, sample_pixels  # registers the "ps" task
from .settings import CHECKPOINT_FORMAT, TrainConfig, TrainResult
from .tasks import Task, get_task, list_tasks, register_task

__all__ = [
    "CHECKPOINT_FORMAT", "NORMAL_SCALES", "TrainConfig", "TrainResult", "TrainingStep", "WarmupStepDecay",
    "apply_freeze", "build_model", "build_optimizer", "build_scheduler", "evaluate", "gather_targets", "load_init",
    "normal_mse_loss", "sample_pixels", "train", "Task", "get_task", "list_tasks", "register_task", "GEOMETRY_TASK",
    "GeometryPretrainer",
]

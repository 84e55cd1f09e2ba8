"""A training run's settings (:class:`TrainConfig`), its result, the checkpoint format, and which settings a resume
may change.

Recipe (defaults of :class:`TrainConfig`): MSE on both decoder scales, summed; AdamW (lr 1e-4, weight decay 0.05)
over the parameters that require grad (the VGGT backbone is frozen); lr x0.8 every 10 epochs after a linear warm-up
over the first epoch; 2 scenes per batch and process, 3-6 images per scene, 2048 sampled pixels per scene
(10 000 per chunk at validation).
"""
from __future__ import annotations

import dataclasses
import logging
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from geoprior.models import GeoUniPS
from geoprior.models.sidecar import CHECKPOINT_FORMAT
from geoprior.precision import PRECISIONS

__all__ = ["CHECKPOINT_FORMAT", "TrainConfig", "TrainResult", "check_resume_config"]

_logger = logging.getLogger(__name__)


@dataclass
class TrainConfig:
    """Everything a training run depends on; the defaults are the paper's recipe.

    data / val_data: dataset roots (scene folders or folders of scenes); without ``val_data`` a seeded
    ``val_fraction`` of the training scenes (at most ``max_val_scenes``) is held out. ``steps`` overrides
    ``epochs`` (an epoch = one pass over the training scenes in global batches of ``batch_size`` x processes).
    ``image_size``: square side S the scenes are resized to (None: keep each scene's own size). ``freeze``:
    extra submodules to freeze ("encoder", "geometry", "light", "light.projector", "decoder", ...).
    ``init``: weights to start from (official ``ckpt.pytmodel``, our ``.safetensors``, VGGT-1B ``model.pt`` for
    the geometry backbone, or a full checkpoint of ours). ``init_projector``: with an ``init`` written by the
    geometry task (``backbone.safetensors``), also start the geometry branch's projector from the task's
    pretrained projector (it stays trainable); by default only the backbone is taken. ``val_every``: None
    validates at each epoch end, 0 never.
    ``task``: a registered :class:`~geoprior.train.tasks.Task` ("ps": photometric stereo; "geometry": depth and
    normals, :mod:`geoprior.train.geometry_task`).
    ``num_threads`` and ``deterministic`` change process-wide torch settings (``torch.set_num_threads``,
    ``torch.use_deterministic_algorithms``), as a training entry point may.
    """

    data: tuple[str, ...] = ()
    out: str = "runs/train"
    task: str = "ps"
    preset: str = "paper"
    layout: str = "auto"
    val_data: tuple[str, ...] = ()
    val_fraction: float = 0.02
    max_val_scenes: int = 32
    image_size: int | None = None
    num_images: tuple[int, int] = (3, 6)
    val_num_images: int = 6
    batch_size: int = 2
    pixel_samples: int = 2048
    val_pixel_samples: int = 10000
    lr: float = 1.0e-4
    weight_decay: float = 0.05
    lr_decay: float = 0.8
    decay_every_epochs: float = 10.0
    warmup_epochs: float = 1.0
    epochs: int = 30
    steps: int | None = None
    seed: int = 0
    augment: bool = True
    colour_swap: bool = False
    interior_crops: float = 0.0
    normalisation: Literal["max", "mean", "random"] = "random"
    dropout: float | None = None
    init: str | None = None
    init_projector: bool = False
    freeze: tuple[str, ...] = ()
    resume: bool = False
    ckpt_every: int = 1000
    log_every: int = 10
    val_every: int | None = None
    save_frozen: bool = False
    workers: int = 0
    device: str = "auto"
    precision: Literal["fp32", "mixed", "bf16"] = "fp32"
    grad_clip: float | None = None
    deterministic: bool = False
    num_threads: int | None = None
    progress: bool = True

    def __post_init__(self) -> None:
        self.data = tuple(str(d) for d in self.data)
        self.val_data = tuple(str(d) for d in self.val_data)
        self.freeze = tuple(self.freeze)
        self.num_images = tuple(int(k) for k in self.num_images)  # type: ignore[assignment]
        checks = [
            (len(self.data) > 0, "data: at least one dataset folder is needed"),
            (len(self.num_images) == 2 and 1 <= self.num_images[0] <= self.num_images[1],
             f"num_images must be (min, max) with 1 <= min <= max, got {self.num_images}"),
            (self.batch_size >= 1, f"batch_size must be >= 1, got {self.batch_size}"),
            (self.pixel_samples >= 1, f"pixel_samples must be >= 1, got {self.pixel_samples}"),
            (self.steps is None or self.steps >= 1, f"steps must be >= 1, got {self.steps}"),
            (self.epochs >= 1, f"epochs must be >= 1, got {self.epochs}"),
            (self.ckpt_every >= 1 and self.log_every >= 1, "ckpt_every and log_every must be >= 1"),
            (self.precision in PRECISIONS, f"precision must be one of {PRECISIONS}, got {self.precision!r}"),
            (0.0 <= self.val_fraction < 1.0, f"val_fraction must be in [0, 1), got {self.val_fraction}"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(message)


@dataclass
class TrainResult:
    """What :func:`train` returns: the final step, the run folder, the trained model and the last figures."""

    step: int
    run_dir: Path
    model: GeoUniPS
    loss: float | None = None
    val_mae: float | None = None
    history: list[dict[str, Any]] = field(default_factory=list)


# Settings a resume must keep: the weights that are not checkpointed come from them (preset, init, freeze, seed).
_RESUME_FIXED = ("task", "preset", "init", "init_projector", "freeze", "seed", "dropout", "save_frozen")
# Settings that change the data stream: a resume with other values runs, but not on the same curve.
# (batch_size is checked with the number of processes: the global batch must not change, see
# run_state.load_checkpoint.)
_RESUME_DATA = ("data", "layout", "val_data", "val_fraction", "image_size", "num_images",
                "pixel_samples", "augment", "colour_swap", "interior_crops", "normalisation", "lr", "weight_decay",
                "lr_decay", "decay_every_epochs", "warmup_epochs")


def check_resume_config(saved: Mapping[str, Any], cfg: TrainConfig, path: Path) -> None:
    current = {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(cfg).items()}
    # A setting added after the checkpoint was written had its default then (e.g. checkpoints from before tasks
    # existed are PS runs, from before init_projector did not load a projector).
    defaults = {f.name: list(f.default) if isinstance(f.default, tuple) else f.default
                for f in dataclasses.fields(TrainConfig) if f.default is not dataclasses.MISSING}
    saved = {**defaults, **saved}
    fixed = [f"{k}: {saved.get(k)!r} -> {current[k]!r}" for k in _RESUME_FIXED if saved.get(k) != current[k]]
    if fixed:
        raise ValueError(f"{path}: cannot resume with different " + "; ".join(fixed))
    changed = [f"{k}: {saved.get(k)!r} -> {current[k]!r}" for k in _RESUME_DATA if saved.get(k) != current[k]]
    if changed:
        _logger.warning("resuming with changed settings (the loss curve will differ): %s", "; ".join(changed))

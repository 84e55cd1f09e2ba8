"""What a run holds between steps (:class:`RunState`) and its checkpoint: whether a run resumes, saving and
restoring model, optimiser, schedule, position and the global RNGs (python, numpy, torch) of every rank."""
from __future__ import annotations

import dataclasses
import logging
import random
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from geoprior.checkpoint import CheckpointError
from geoprior.data import SceneDataset, derive_seed
from geoprior.distributed import Process, barrier
from geoprior.io.atomic import atomic_write
from geoprior.models import GeoUniPS

from .model_setup import load_model_state, model_state
from .settings import CHECKPOINT_FORMAT, TrainConfig, check_resume_config
from .tasks import Task, get_task

__all__ = ["RunState", "decide_resume", "load_checkpoint", "save_checkpoint", "seed_all"]

_logger = logging.getLogger(__name__)


@dataclass
class RunState:
    """What a run holds between steps: its files, model, data, optimiser, schedule and position."""

    cfg: TrainConfig
    proc: Process
    model: GeoUniPS
    frozen: list[nn.Module]
    train_set: SceneDataset
    val_set: SceneDataset
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler
    steps_per_epoch: int
    total_steps: int
    step: int = 0
    log_sum: float = 0.0
    log_count: int = 0
    history: list[dict[str, Any]] = field(default_factory=list)
    last_mae: float | None = None

    @property
    def run_dir(self) -> Path:
        return Path(self.cfg.out)

    @property
    def ckpt_path(self) -> Path:
        return self.run_dir / "checkpoints" / "last.pt"

    @property
    def metrics_path(self) -> Path:
        return self.run_dir / "metrics.jsonl"

    @property
    def global_batch(self) -> int:
        return self.cfg.batch_size * self.proc.world_size

    @property
    def task(self) -> Task:
        return get_task(self.cfg.task)



def decide_resume(cfg: TrainConfig, proc: Process) -> bool:
    """Whether this run resumes ``out/checkpoints/last.pt``: decided from what every rank sees, the same on all.

    Raises FileExistsError (a checkpoint and no ``resume``) and RuntimeError when the ranks disagree on whether the
    checkpoint exists (``out`` must be on a file system every process shares).
    """
    ckpt_path = Path(cfg.out) / "checkpoints" / "last.pt"
    seen = [ckpt_path.is_file()]
    if proc.distributed:
        seen = [None] * proc.world_size  # type: ignore[list-item]
        dist.all_gather_object(seen, ckpt_path.is_file())
    if any(seen) and not all(seen):
        missing = [rank for rank, ok in enumerate(seen) if not ok]
        raise RuntimeError(f"{ckpt_path}: visible to some processes but not to rank(s) {missing}; --out must be a "
                           "folder every process shares")
    if seen[0] and not cfg.resume:
        raise FileExistsError(f"{ckpt_path} exists: pass resume=True (--resume) to continue, or use a new --out")
    if cfg.resume and not seen[0]:
        _logger.warning("%s: no checkpoint to resume from; starting a fresh run", cfg.out)
    return bool(seen[0]) and cfg.resume


def save_checkpoint(run: RunState) -> None:
    """Gather every rank's RNG state; rank 0 writes model, optimizer, scheduler, RNG states and step atomically."""
    cfg, proc = run.cfg, run.proc
    rng = [_rng_state()]
    if proc.distributed:
        gathered: list[Any] = [None] * proc.world_size
        dist.all_gather_object(gathered, rng[0])
        rng = gathered
    if proc.is_main:
        state = {
            "format": CHECKPOINT_FORMAT, "step": run.step, "world_size": proc.world_size,
            "global_batch": run.global_batch,
            "model": model_state(run.model, include_frozen=cfg.save_frozen),
            "optimizer": run.optimizer.state_dict(), "scheduler": run.scheduler.state_dict(), "rng": rng,
            "log_sum": run.log_sum, "log_count": run.log_count,
            "config": {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(cfg).items()},
        }
        run.ckpt_path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(run.ckpt_path, lambda tmp: torch.save(state, tmp), overwrite=True)
        _logger.debug("checkpoint %s (step %d)", run.ckpt_path, run.step)
    barrier(proc)


def load_checkpoint(run: RunState) -> tuple[int, float, int]:
    """Load the run's checkpoint into model, optimizer, scheduler and this rank's RNGs -> (step, log sum, count).

    The saved global batch (scenes per step over all processes) must equal this run's: the schedule (steps per
    epoch, warm-up, decay, run length) and the data order are counted in global batches, so another one would
    shift them all; that is refused with the batch size that resumes exactly. With the same global batch over
    another number of processes the data and schedule continue exactly; only the decoder-dropout streams (kept
    per rank) are re-seeded.
    """
    path, cfg, proc = run.ckpt_path, run.cfg, run.proc
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    if ckpt.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not a geoprior training checkpoint")
    check_resume_config(ckpt["config"], cfg, path)
    saved_world = int(ckpt["world_size"])
    saved_batch = int(ckpt["config"]["batch_size"])
    saved_global = int(ckpt.get("global_batch", saved_batch * saved_world))
    if saved_global != run.global_batch:
        hint = (f"batch_size={saved_global // proc.world_size} (--batch-size) on {proc.world_size} process(es)"
                if saved_global % proc.world_size == 0 else f"a number of processes that divides {saved_global}")
        raise ValueError(
            f"{path}: cannot resume exactly: the checkpoint was written with a global batch of {saved_global} scenes "
            f"({saved_world} process(es) x batch_size {saved_batch}), this run has {run.global_batch} "
            f"({proc.world_size} x {cfg.batch_size}); steps per epoch, warm-up, decay, run length and data order "
            f"would all shift. Resume with {hint}, or start a new --out")
    load_model_state(run.model, ckpt["model"], source=str(path))
    run.optimizer.load_state_dict(ckpt["optimizer"])
    run.scheduler.load_state_dict(ckpt["scheduler"])
    if saved_world == proc.world_size:
        _set_rng_state(ckpt["rng"][proc.rank])
    else:
        _logger.warning("resuming with %d processes instead of %d: same data and schedule, but the decoder-dropout "
                        "streams are re-seeded", proc.world_size, saved_world)
        seed_all(derive_seed(cfg.seed, ckpt["step"], proc.rank))
    return ckpt["step"], ckpt["log_sum"], ckpt["log_count"]


def seed_all(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _rng_state() -> dict[str, Any]:
    """The global RNG states (python, numpy, torch CPU, CUDA) in types ``torch.load(weights_only=True)`` accepts."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    state: dict[str, Any] = {"python": random.getstate(), "numpy": (kind, keys.tolist(), pos, has_gauss, cached),
                             "torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: Mapping[str, Any]) -> None:
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    kind, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((kind, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])

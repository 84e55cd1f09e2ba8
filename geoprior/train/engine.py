"""The task-agnostic training loop: seeded and resumable, in one process or several (``torchrun`` + DDP), with the
optimiser, the lr schedule, logging, validation and checkpoints on their schedules.

Determinism: ``seed`` fixes the model initialisation, the data order, K, every augmentation and the pixel samples.
Data and pixel draws are pure functions of (seed, epoch, position), so a resume only needs the step; the global
RNGs (python, numpy, torch: decoder dropout) are checkpointed per rank and restored. A run killed at any point and
restarted with ``resume=True`` therefore logs the same losses as an uninterrupted one (exactly, on CPU).

Files in ``out``: ``config.json``, ``metrics.jsonl`` (one JSON object per logged step: ``step``, ``loss``, ...),
``checkpoints/last.pt`` (written atomically every ``ckpt_every`` steps and at the end) and ``model.safetensors``
(full weights, official key names, at the end; a finished run continued to more steps renames it
``model_step{N}.safetensors`` first).
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch import Tensor, nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader
from tqdm.auto import tqdm

from geoprior.checkpoint import save_safetensors
from geoprior.data import SceneBatchSampler, collate_scenes, derive_seed
from geoprior.distributed import Process, barrier, setup_process, teardown
from geoprior.io.atomic import atomic_write_text
from geoprior.models.sidecar import settings_metadata

from .model_setup import apply_freeze, load_init
from .run_state import RunState, decide_resume, load_checkpoint, save_checkpoint, seed_all
from .settings import TrainConfig, TrainResult
from .tasks import Task, get_task

__all__ = ["WarmupStepDecay", "build_optimizer", "build_scheduler", "train"]

_logger = logging.getLogger(__name__)


def build_optimizer(model: nn.Module, cfg: TrainConfig) -> torch.optim.AdamW:
    """AdamW over the parameters that require grad (frozen ones are left out entirely)."""
    params = [p for p in model.parameters() if p.requires_grad]
    return torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)


class WarmupStepDecay:
    """lr factor at step i (0-based): min(1, (i + 1) / warmup_steps) * gamma ** (i // decay_steps)."""

    def __init__(self, warmup_steps: int, decay_steps: int, gamma: float) -> None:
        self.warmup_steps, self.decay_steps, self.gamma = int(warmup_steps), max(1, int(decay_steps)), float(gamma)

    def __call__(self, step: int) -> float:
        warm = min(1.0, (step + 1) / self.warmup_steps) if self.warmup_steps > 0 else 1.0
        return warm * self.gamma ** (step // self.decay_steps)


def build_scheduler(optimizer: torch.optim.Optimizer, cfg: TrainConfig,
                    steps_per_epoch: int) -> torch.optim.lr_scheduler.LambdaLR:
    """Per-step LambdaLR: linear warm-up over ``warmup_epochs``, x``lr_decay`` every ``decay_every_epochs``."""
    rule = WarmupStepDecay(round(cfg.warmup_epochs * steps_per_epoch),
                           round(cfg.decay_every_epochs * steps_per_epoch), cfg.lr_decay)
    return torch.optim.lr_scheduler.LambdaLR(optimizer, rule)



def train(cfg: TrainConfig) -> TrainResult:
    """Train (or resume) a run as configured; see the module docstring for the files written.

    Under ``torchrun`` (WORLD_SIZE > 1) every process calls this: the process group is started here (gloo on CPU,
    nccl on CUDA) unless the caller started it, the data are sharded by rank, gradients are averaged by DDP and
    rank 0 alone writes files and shows the progress bar.
    """
    proc = setup_process(cfg.device)
    try:
        return _train(cfg, proc)
    finally:
        teardown(proc)


def _train(cfg: TrainConfig, proc: Process) -> TrainResult:
    """Set up (or resume) the run, run its steps, write the final weights; files on rank 0 only."""
    _apply_process_settings(cfg)
    resuming = decide_resume(cfg, proc)
    run = _build_run(cfg, proc)
    if resuming:
        _resume(run)
    else:
        _start(run)
    barrier(proc)
    _logger.info("%d train / %d val scenes, %d steps/epoch, %d steps, %d trainable parameters, %d process(es)",
                 len(run.train_set), len(run.val_set), run.steps_per_epoch, run.total_steps,
                 sum(p.numel() for p in run.model.parameters() if p.requires_grad), proc.world_size)
    _run_steps(run)
    if proc.is_main:
        save_safetensors(run.model, run.run_dir / "model.safetensors",  # the preset travels with the weights
                         metadata=settings_metadata({"preset": run.cfg.preset}))
        if run.task.export is not None:
            run.task.export(run.model, run.run_dir)
    barrier(proc)
    last_loss = run.history[-1]["loss"] if run.history else None
    return TrainResult(run.step, run.run_dir, run.model, last_loss, run.last_mae, run.history)


def _apply_process_settings(cfg: TrainConfig) -> None:
    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    if cfg.deterministic:
        torch.use_deterministic_algorithms(True, warn_only=True)


def _build_run(cfg: TrainConfig, proc: Process) -> RunState:
    """Model (seeded: identical on every rank), data, optimiser and schedule for ``proc``'s share of the run."""
    task = get_task(cfg.task)
    seed_all(cfg.seed)
    model = task.build_model(cfg)
    if cfg.init:
        load_init(model, cfg.init, projector=cfg.init_projector)
    frozen = apply_freeze(model, cfg.freeze)
    model.to(proc.device)
    train_set, val_set = task.datasets(cfg)
    steps_per_epoch = SceneBatchSampler.batches_per_epoch(len(train_set), cfg.batch_size * proc.world_size)
    total_steps = cfg.steps if cfg.steps is not None else cfg.epochs * steps_per_epoch
    optimizer = build_optimizer(model, cfg)
    scheduler = build_scheduler(optimizer, cfg, steps_per_epoch)
    return RunState(cfg, proc, model, frozen, train_set, val_set, optimizer, scheduler, steps_per_epoch, total_steps)


def _start(run: RunState) -> None:
    """A fresh run: ``config.json`` and an empty ``metrics.jsonl`` (rank 0), per-rank dropout streams."""
    if run.proc.is_main:
        run.run_dir.mkdir(parents=True, exist_ok=True)
        _write_config(run)
        atomic_write_text(run.metrics_path, "", overwrite=True)
    seed_all(derive_seed(run.cfg.seed, 1, run.proc.rank))


def _resume(run: RunState) -> None:
    """Continue from the checkpoint: state, position and RNGs; ``metrics.jsonl`` cut back to the checkpoint's step;
    ``config.json`` rewritten with the settings resumed with. A finished run continued to more steps keeps its
    final weights as ``model_step{N}.safetensors``, so ``model.safetensors`` is never older than the checkpoint."""
    run.step, run.log_sum, run.log_count = load_checkpoint(run)
    if run.proc.is_main:
        _truncate_metrics(run.metrics_path, run.step)
        final = run.run_dir / "model.safetensors"
        if run.step < run.total_steps and final.is_file():
            kept = final.replace(final.with_name(f"model_step{run.step}.safetensors"))
            _logger.info("continuing a finished run to step %d: its weights of step %d are kept as %s",
                         run.total_steps, run.step, kept.name)
        _write_config(run)
        _logger.info("resumed %s at step %d", run.run_dir, run.step)


def _write_config(run: RunState) -> None:
    atomic_write_text(run.run_dir / "config.json", json.dumps(dataclasses.asdict(run.cfg), indent=2) + "\n",
                      overwrite=True)


def _truncate_metrics(path: Path, step: int) -> None:
    """Keep the records of steps <= ``step`` (a killed run may have logged past its last checkpoint)."""
    if not path.is_file():
        return
    kept = []
    for line in path.read_text().splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:  # a line cut short by the kill
            continue
        if isinstance(record, dict) and record.get("step", 0) <= step:
            kept.append(line)
    atomic_write_text(path, "".join(line + "\n" for line in kept), overwrite=True)


def _should_validate(run: RunState) -> bool:
    cfg, step = run.cfg, run.step
    if len(run.val_set) == 0:
        return False
    if cfg.val_every is None:
        return step % run.steps_per_epoch == 0 or step == run.total_steps
    return cfg.val_every > 0 and step % cfg.val_every == 0


def _epoch_loader(run: RunState) -> DataLoader:
    """The loader of this rank's batches from the run's current step to the end of its epoch."""
    cfg, proc = run.cfg, run.proc
    epoch, start = divmod(run.step, run.steps_per_epoch)
    sampler = SceneBatchSampler(len(run.train_set), cfg.batch_size, num_images=cfg.num_images, seed=cfg.seed,
                                epoch=epoch, start=start, rank=proc.rank, world_size=proc.world_size)
    return DataLoader(run.train_set, batch_sampler=sampler, num_workers=cfg.workers, collate_fn=collate_scenes,
                      pin_memory=proc.device.type == "cuda",
                      generator=torch.Generator().manual_seed(derive_seed(cfg.seed, epoch, 2)))


def _run_steps(run: RunState) -> None:
    """Optimise until ``total_steps``: log, validate and checkpoint on their schedules."""
    cfg, proc = run.cfg, run.proc
    module = run.task.step_module(run.model, run.frozen)
    net: nn.Module = module
    if proc.distributed:
        net = DistributedDataParallel(module, device_ids=[proc.device.index] if proc.device.type == "cuda" else None)
    net.train()
    bar = tqdm(total=run.total_steps, initial=run.step, desc="train", unit="step", dynamic_ncols=True,
               disable=not (proc.is_main and cfg.progress))
    started = time.perf_counter()
    with contextlib.ExitStack() as stack:
        stack.callback(bar.close)
        metrics = stack.enter_context(open(run.metrics_path, "a")) if proc.is_main else None
        while run.step < run.total_steps:
            for batch in _epoch_loader(run):
                lr = run.optimizer.param_groups[0]["lr"]
                values, names = _optimise(net, run.optimizer, run.scheduler, batch, cfg, proc.device, run.task)
                run.step += 1
                run.log_sum, run.log_count = run.log_sum + float(values[0]), run.log_count + 1
                bar.update(1)
                bar.set_postfix(loss=f"{float(values[0]):.4f}", lr=f"{lr:.2e}")
                validate = _should_validate(run)
                if run.step % cfg.log_every == 0 or run.step == run.total_steps or validate:
                    record = {"step": run.step, "epoch": round(run.step / run.steps_per_epoch, 4),
                              **_reduce_losses(values, names, run.log_sum, run.log_count, proc), "lr": lr,
                              "num_images": int(batch["images"].shape[1]),
                              "time_s": round(time.perf_counter() - started, 3)}
                    run.log_sum, run.log_count = 0.0, 0
                    if validate and proc.is_main:
                        record["val_mae"] = run.last_mae = run.task.evaluate(run.model, run.val_set, cfg, proc.device)
                        net.train()
                    barrier(proc)
                    run.history.append(record)
                    if metrics is not None:  # before the checkpoint of this step: a resume never loses a line
                        metrics.write(json.dumps(record) + "\n")
                        metrics.flush()
                if run.step % cfg.ckpt_every == 0 or run.step == run.total_steps:
                    save_checkpoint(run)
                if run.step >= run.total_steps:
                    break


def _optimise(net: nn.Module, optimizer: torch.optim.Optimizer, scheduler: torch.optim.lr_scheduler.LRScheduler,
              batch: Mapping[str, Any], cfg: TrainConfig, device: torch.device,
              task: Task) -> tuple[Tensor, list[str]]:
    """One optimiser step on a batch -> ([total, *per-part] losses on CPU, part names)."""
    loss, parts = task.losses(net, batch, cfg, device)  # precision: each task's model carries its policy
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if cfg.grad_clip:
        torch.nn.utils.clip_grad_norm_(optimizer.param_groups[0]["params"], cfg.grad_clip)
    optimizer.step()
    scheduler.step()
    return torch.stack([loss.detach(), *(p.detach() for p in parts.values())]).float().cpu(), list(parts)


def _reduce_losses(values: Tensor, names: Sequence[str], log_sum: float, log_count: int,
                   proc: Process) -> dict[str, float]:
    """This step's losses and the mean since the last record, averaged over ranks (= over the global batch)."""
    mean = torch.tensor([log_sum, float(log_count)], dtype=torch.float64)
    if proc.distributed:
        values = values.clone()
        dist.all_reduce(values)
        dist.all_reduce(mean)
        values /= proc.world_size
    return {"loss": float(values[0]), **{f"loss_{n}": float(v) for n, v in zip(names, values[1:].tolist())},
            "loss_mean": float(mean[0] / mean[1])}

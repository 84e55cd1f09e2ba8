"""Training tasks: what a task hands the shared loop (:func:`geoprior.train.train`), and a registry by name.

The loop owns everything a task shares (seeding, data order, optimiser, schedule, checkpoints, resume, DDP, the
metrics file); a :class:`Task` supplies the model, the data, the per-batch losses, the validation figure and any
extra files written at the end. ``"ps"`` (photometric stereo, the paper's recipe) is registered by
:mod:`geoprior.train.ps`, ``"geometry"`` (depth + normals from images under uncontrolled light, the pretraining
of a small geometry backbone) by :mod:`geoprior.train.geometry_task`.
"""
from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from geoprior.registry import Registry

__all__ = ["Task", "get_task", "list_tasks", "register_task"]


@dataclass(frozen=True)
class Task:
    """The parts of a training run that depend on the task (``cfg`` is a :class:`~geoprior.train.TrainConfig`).

    build_model(cfg) -> the fresh model (seeded by the loop first). datasets(cfg) -> (train set, validation set),
    both indexable by :class:`~geoprior.data.SceneKey`. step_module(model, frozen modules) -> the module the loop
    wraps in DDP (every trainable weight must take part in its forward). losses(net, batch, cfg, device) ->
    (total loss, named parts), forward included, run under the loop's autocast. evaluate(model, val_set, cfg,
    device) -> the validation figure logged as ``val_mae`` (lower is better). export(model, run_dir) -> extra
    files written by rank 0 next to ``model.safetensors`` at the end (None: none). example_step(net, cfg,
    image_size) -> None: one forward + backward of the step module on meta-device inputs of the run's largest
    shapes, for the memory estimate (None: :func:`~geoprior.train.cost.dense_example_step`). samples_pixels: the
    step decodes ``cfg.pixel_samples`` sampled pixels (the PS task), so the cost report names them.
    """

    name: str
    build_model: Callable[[Any], nn.Module]
    datasets: Callable[[Any], tuple[Any, Any]]
    step_module: Callable[[nn.Module, Sequence[nn.Module]], nn.Module]
    losses: Callable[[nn.Module, Mapping[str, Any], Any, torch.device], tuple[Tensor, dict[str, Tensor]]]
    evaluate: Callable[[nn.Module, Any, Any, torch.device], float]
    export: Callable[[nn.Module, Path], None] | None = None
    example_step: Callable[[nn.Module, Any, int], None] | None = None
    samples_pixels: bool = False


_TASKS: Registry[Task] = Registry("training task")


def register_task(task: Task) -> Task:
    """Add ``task`` under ``task.name`` (ValueError if the name is taken)."""
    return _TASKS.add(task.name, task)


def get_task(name: str) -> Task:
    """The task registered as ``name`` (ValueError naming the known ones otherwise)."""
    return _TASKS.get(name)


def list_tasks() -> list[str]:
    """The registered task names, sorted."""
    return _TASKS.names()

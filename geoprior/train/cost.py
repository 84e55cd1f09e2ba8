"""What one training step will cost, said before the first step: memory, and a working resolution far above the data's.

The memory estimate runs the real training step (forward, loss, backward) on the ``meta`` device, where tensors
have shapes but no data, and records the peak of the bytes held at once; nothing is computed or allocated.
Weights and the AdamW moments are added from the parameter counts. It covers the tensors only: the process
itself and allocator slack come on top (on CPU, measured with ``benchmarks/train_memory.py``: about 0.7 GiB for
Python, torch and geoprior, and 0.4-0.5 GiB of slack), and so do DataLoader worker processes.
"""
from __future__ import annotations

import os
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_leaves

from geoprior.data import SceneDataset, find_scenes
from geoprior.models import get_config

from .model_setup import apply_freeze
from .settings import TrainConfig
from .tasks import get_task

__all__ = ["StepMemory", "available_memory", "dense_example_step", "estimate_step_memory", "example_inputs",
           "peak_bytes", "resolution_warning", "step_cost_report", "training_image_size"]

#: Warn when the encoder works at this many times (or more) the side of the training images.
UPSAMPLING_WARN = 4.0


class _PeakTracker(TorchDispatchMode):
    """Counts the bytes of every storage an op creates until it is freed; ``peak`` is the most held at once."""

    def __init__(self) -> None:
        super().__init__()
        self.live = self.peak = 0
        self._held: set[int] = set()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):  # noqa: ANN001 -- the dispatch protocol
        out = func(*args, **(kwargs or {}))
        for value in tree_leaves(out):
            if isinstance(value, Tensor):
                storage = value.untyped_storage()
                key = id(storage)
                if key not in self._held:  # views and in-place results share a storage: count it once
                    self._held.add(key)
                    self.live += storage.nbytes()
                    self.peak = max(self.peak, self.live)
                    weakref.finalize(storage, self._free, key, storage.nbytes())
        return out

    def _free(self, key: int, nbytes: int) -> None:
        self._held.discard(key)
        self.live -= nbytes


def peak_bytes(step: Callable[[], Any]) -> int:
    """Peak bytes held at once by the tensors ``step()`` creates (inputs it makes, activations, gradients)."""
    with _PeakTracker() as tracker:
        step()
    return tracker.peak


@dataclass(frozen=True)
class StepMemory:
    """Bytes of one training step: ``weights`` (parameters and buffers), ``optimizer`` (AdamW's two moments of
    the trainable parameters) and ``activations`` (peak of inputs, activations kept for backward and gradients)."""

    weights: int
    optimizer: int
    activations: int

    @property
    def total(self) -> int:
        return self.weights + self.optimizer + self.activations

    def describe(self) -> str:
        gb = 2.0**30
        return (f"{self.total / gb:.2f} GiB (weights {self.weights / gb:.2f}, optimiser {self.optimizer / gb:.2f}, "
                f"activations and gradients {self.activations / gb:.2f})")


def example_inputs(cfg: TrainConfig, image_size: int) -> tuple[Tensor, Tensor]:
    """Meta-device (images [G, K, 3, S, S], mask [G, 1, S, S]) at the run's largest image count K."""
    G, K, S = cfg.batch_size, cfg.num_images[1], int(image_size)
    return torch.empty(G, K, 3, S, S, device="meta"), torch.ones(G, 1, S, S, device="meta")


def dense_example_step(net: torch.nn.Module, cfg: TrainConfig, image_size: int) -> None:
    """Forward + backward of a step module mapping (images, mask) to a dict of dense outputs, on meta inputs
    (:func:`example_inputs`), with a squared-output stand-in for the task's loss."""
    loss = sum(out.square().mean() for out in net(*example_inputs(cfg, image_size)).values())
    loss.backward()  # type: ignore[union-attr]


def estimate_step_memory(cfg: TrainConfig, image_size: int) -> StepMemory:
    """Memory of one step of ``cfg`` at the largest image count (``num_images[1]``), on ``image_size``² scenes.

    It runs the task's own model, step module and ``example_step`` (``cfg.task``; :func:`dense_example_step`
    when it has none). Activations are counted in float32 (under ``precision="bf16"`` autocast holds less).
    The global RNGs are left untouched."""
    task = get_task(cfg.task)
    with torch.random.fork_rng(devices=[]), torch.device("meta"):
        model = task.build_model(cfg)
    frozen = apply_freeze(model, cfg.freeze)  # type: ignore[arg-type]
    net = task.step_module(model, frozen).train()
    run_step = task.example_step or dense_example_step
    activations = peak_bytes(lambda: run_step(net, cfg, int(image_size)))
    weights = sum(t.numel() * t.element_size() for t in (*model.parameters(), *model.buffers()))
    trainable = sum(p.numel() * p.element_size() for p in model.parameters() if p.requires_grad)
    return StepMemory(weights, 2 * trainable, activations)


def available_memory(device: torch.device) -> int | None:
    """Bytes free for this process now: CUDA free memory, or the CPU's MemAvailable (Linux); None if unknown."""
    if device.type == "cuda":
        return int(torch.cuda.mem_get_info(device)[0])
    if device.type != "cpu":
        return None
    try:
        with open("/proc/meminfo") as handle:
            for line in handle:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def resolution_warning(cfg: TrainConfig, image_size: int) -> str | None:
    """A warning when the preset's encoder works at ``UPSAMPLING_WARN`` x the data's side or more (None if not):
    every image is upsampled and a step costs what it costs on scenes of the encoder's size."""
    config = get_config(cfg.preset)
    ratio = config.encoder_resolution / image_size
    if ratio < UPSAMPLING_WARN:
        return None
    return (f"the training images are {image_size}x{image_size} but preset {cfg.preset!r} encodes at "
            f"{config.encoder_resolution}x{config.encoder_resolution} (GLC {config.glc_resolution}x"
            f"{config.glc_resolution}): every image is upsampled {ratio:.1f}x and each step costs what it costs on "
            f"{config.encoder_resolution}-pixel scenes. For a small CPU run use a preset made for small images, e.g. "
            "--preset micro (112-pixel encoder), with --image-size, --num-images 3-4, --pixel-samples 512 and "
            "--threads (see docs/demo_model.md)")


def training_image_size(cfg: TrainConfig) -> int:
    """Side S of the square training images: ``cfg.image_size``, else that of the first scene (its crop)."""
    if cfg.image_size is not None:
        return int(cfg.image_size)
    first = find_scenes(cfg.data[0], cfg.layout)[:1]  # type: ignore[arg-type]
    sample = SceneDataset(first, num_images=1, augment=False, normalisation="max", seed=cfg.seed)[0]
    return int(sample["images"].shape[-1])


def step_cost_report(cfg: TrainConfig, device: torch.device) -> tuple[list[str], list[str]]:
    """(warnings, notes) to show before the first step of ``cfg`` on ``device``: a working resolution far above
    the data's, the estimated memory per step, and a warning when it exceeds the memory free on ``device``."""
    warnings: list[str] = []
    size = training_image_size(cfg)
    if (warning := resolution_warning(cfg, size)) is not None:
        warnings.append(warning)
    try:
        memory = estimate_step_memory(cfg, size)
    except Exception as err:  # noqa: BLE001 -- an estimate must never stop a run
        return warnings, [f"could not estimate the memory of a step ({type(err).__name__}: {err})"]
    samples = f", {cfg.pixel_samples} pixel samples" if get_task(cfg.task).samples_pixels else ""
    notes = [f"estimated memory per step and process ({cfg.task} task, batch {cfg.batch_size}, up to "
             f"{cfg.num_images[1]} images of {size}x{size}{samples}, preset {cfg.preset}): {memory.describe()}; "
             "the process itself adds about 1 GiB on CPU"]
    free = available_memory(device)
    if free is not None and memory.total > free:
        warnings.append(f"the estimated {memory.total / 2**30:.1f} GiB per step exceed the {free / 2**30:.1f} GiB "
                        f"free on {device}: the run may be killed; lower --batch-size, --num-images, --image-size "
                        "or --pixel-samples, or use a smaller --preset")
    return warnings, notes

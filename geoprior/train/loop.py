"""Training loop: the paper's recipe, seeded and resumable, in one process or several (``torchrun`` + DDP).

Recipe (defaults of :class:`TrainConfig`): MSE on both decoder scales, summed; AdamW (lr 1e-4, weight decay 0.05)
over the parameters that require grad (the VGGT backbone is frozen); lr x0.8 every 10 epochs after a linear warm-up
over the first epoch; 2 scenes per batch and process, 3-6 images per scene, 2048 sampled pixels per scene
(10 000 per chunk at validation).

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
import random
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.distributed as dist
from torch import Tensor, nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader
from tqdm.auto import tqdm

from geoprior.checkpoint import (
    CheckpointError,
    filter_geounips_official,
    filter_vggt_1b,
    load_strict,
    read_state_dict,
    save_safetensors,
)
from geoprior.data import (
    SceneBatchSampler,
    SceneDataset,
    SceneKey,
    collate_scenes,
    derive_seed,
    find_scenes,
    split_scenes,
)
from geoprior.decoder import masked_indices, rng_device
from geoprior.distributed import Process as _Process
from geoprior.distributed import barrier as _barrier
from geoprior.distributed import setup_process as _setup_process
from geoprior.distributed import teardown as _teardown
from geoprior.eval.metrics import mean_angular_error
from geoprior.io.atomic import atomic_write, atomic_write_text
from geoprior.models import GeoUniPS, get_config
from geoprior.precision import PRECISIONS

from .cost import example_inputs
from .losses import normal_mse_loss
from .tasks import Task, get_task, register_task

__all__ = [
    "CHECKPOINT_FORMAT", "PS_TASK", "TrainConfig", "TrainResult", "TrainingStep", "WarmupStepDecay", "apply_freeze",
    "build_model", "build_optimizer", "build_scheduler", "evaluate", "gather_targets", "load_init",
    "sample_pixels", "train",
]

_logger = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "geoprior-train/1"
_FREEZE_ALIASES: dict[str, tuple[str, ...]] = {"none": (), "encoder": ("geometry", "light")}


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
    normals, :mod:`geoprior.train.geometry`).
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


# ----------------------------------------------------------------------------------------------------- model


def build_model(cfg: TrainConfig) -> GeoUniPS:
    """Fresh GeoUniPS of ``cfg.preset`` (decoder dropout replaced by ``cfg.dropout`` when given), running at
    ``cfg.precision``."""
    config = get_config(cfg.preset)
    if cfg.dropout is not None:
        config = dataclasses.replace(config, decoder=dataclasses.replace(config.decoder, dropout=cfg.dropout))
    model = GeoUniPS(config)
    model.precision = cfg.precision
    return model


def _frozen_parameter_names(model: nn.Module) -> set[str]:
    return {name for name, p in model.named_parameters() if not p.requires_grad}


def _model_state(model: nn.Module, *, include_frozen: bool) -> dict[str, Tensor]:
    """state_dict (official names) without the frozen parameters unless ``include_frozen``."""
    state = model.state_dict()
    if include_frozen:
        return state
    frozen = {p.data_ptr() for p in model.parameters() if not p.requires_grad and p.numel()}
    return {k: v for k, v in state.items() if v.data_ptr() not in frozen or not v.numel()}


def _load_model_state(model: nn.Module, state: Mapping[str, Tensor], *, source: str) -> None:
    """Load a checkpoint's model state; only frozen parameters may be missing (they are not saved by default)."""
    result = model.load_state_dict(dict(state), strict=False)
    frozen = _frozen_parameter_names(model)
    missing = [k for k in result.missing_keys if k not in frozen]
    if missing or result.unexpected_keys:
        raise CheckpointError(f"{source}: {len(missing)} missing (e.g. {missing[:3]}), "
                              f"{len(result.unexpected_keys)} unexpected (e.g. {result.unexpected_keys[:3]}) keys")


def load_init(model: GeoUniPS, path: str | Path, *, projector: bool = False) -> None:
    """Initialise ``model`` from a weight file, strictly.

    Official ``ckpt.pytmodel`` or our ``.safetensors`` (whole model), a VGGT-1B ``model.pt`` (geometry backbone
    only), or a training checkpoint of ours that holds every tensor (``save_frozen``). ``projector``: the file is
    a geometry-task ``backbone.safetensors``; also load its pretrained projector into ``model.geometry.projector``.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"init checkpoint not found: {path}")
    if projector and path.suffix in (".pt", ".pth"):
        raise CheckpointError(f"{path}: init_projector needs a geometry-task backbone.safetensors "
                              "(geoprior train --task geometry), not a .pt file")
    if path.suffix in (".pt", ".pth"):
        obj = torch.load(path, map_location="cpu", weights_only=True)
        if isinstance(obj, Mapping) and "model_config" in obj and isinstance(obj.get("model"), Mapping):
            _init_from_moge(model, obj["model"], path)
            return
        if isinstance(obj, Mapping) and obj.get("format") == CHECKPOINT_FORMAT:
            load_strict(model, obj["model"], source=f"{path} (a checkpoint without frozen weights cannot "
                                                    "initialise a model: use the run's model.safetensors)")
            _logger.info("initialised from training checkpoint %s (step %d)", path, obj["step"])
            return
    state = read_state_dict(path)
    if "aggregator.camera_token" in state and not any(k.startswith("glc_upsample.") for k in state):
        if model.geometry is None:
            raise CheckpointError(f"{path}: VGGT weights, but preset has no geometry branch")
        load_strict(model.geometry.backbone, filter_vggt_1b(state), source=str(path))
        _logger.info("geometry backbone initialised from VGGT weights %s", path)
        if projector:
            _init_projector(model, state, path)
        return
    if projector:
        raise CheckpointError(f"{path}: init_projector needs a geometry-task backbone.safetensors "
                              "(geoprior train --task geometry), not a whole model")
    load_strict(model, filter_geounips_official(state), source=str(path))
    _logger.info("initialised from %s", path)


def _init_projector(model: GeoUniPS, state: Mapping[str, Tensor], path: Path) -> None:
    """The geometry task's pretrained projector (``geometry_task.projector.*``) into the geometry branch."""
    from .geometry import TASK_PREFIX

    prefix = f"{TASK_PREFIX}projector."
    projector_state = {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}
    if not projector_state:
        raise CheckpointError(f"{path}: no '{prefix}*' tensors (VGGT's own weights have no projector for us); "
                              "drop init_projector or use a backbone.safetensors of geoprior train --task geometry")
    load_strict(model.geometry.projector, projector_state, source=f"{path} ({prefix}*)")
    _logger.info("geometry projector initialised from %s", path)


def _init_from_moge(model: GeoUniPS, state: Mapping[str, Tensor], path: Path) -> None:
    """A MoGe ``model.pt``: its DINOv2 tensors into a MoGe geometry backbone (strict), nothing else."""
    from geoprior.branches import MoGeBackbone
    from geoprior.checkpoint import filter_moge_backbone, moge_file_version

    backbone = model.geometry.backbone if model.geometry is not None else None
    if not isinstance(backbone, MoGeBackbone):
        raise CheckpointError(f"{path}: MoGe weights, but the preset's geometry branch is not a MoGe backbone "
                              "(use a *_moge preset)")
    version = moge_file_version(state, source=str(path))
    load_strict(backbone.backbone, filter_moge_backbone(state, version), source=str(path))
    _logger.info("geometry backbone initialised from MoGe-%d weights %s", version, path)


def apply_freeze(model: GeoUniPS, names: Sequence[str]) -> list[nn.Module]:
    """Freeze submodules by name ("encoder" = both branches; "none" = nothing extra) -> the frozen modules.

    The geometry backbone is always frozen by the model itself. Raises ValueError for an unknown name or when
    nothing trainable is left.
    """
    frozen: list[nn.Module] = []
    for name in names:
        for target in _FREEZE_ALIASES.get(name, (name,)):
            try:
                module = model.get_submodule(target)
            except AttributeError:
                module = None
            if module is None:
                raise ValueError(f"cannot freeze {name!r}: {type(model).__name__} has no submodule {target!r} "
                                 "(try encoder, geometry, light, light.projector, geometry.projector, decoder)")
            module.requires_grad_(False)
            frozen.append(module)
    if not any(p.requires_grad for p in model.parameters()):
        raise ValueError(f"freeze={list(names)} leaves no trainable parameter")
    return frozen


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


# ----------------------------------------------------------------------------------------------------- step


def sample_pixels(mask: Tensor, num_pixels: int, generator: torch.Generator | None = None) -> Tensor:
    """mask [H, W] -> [num_pixels] flat indices of masked pixels (without replacement when there are enough).

    Drawn on ``generator``'s device (CPU when None), returned on the mask's device."""
    ids = masked_indices(mask)
    if len(ids) == 0:
        raise ValueError("cannot sample pixels from an empty mask")
    where = rng_device(generator)
    if len(ids) >= num_pixels:
        return ids[torch.randperm(len(ids), generator=generator, device=where)[:num_pixels].to(ids.device)]
    return ids[torch.randint(len(ids), (num_pixels,), generator=generator, device=where).to(ids.device)]


def gather_targets(normal: Tensor, pixel_ids: Tensor) -> Tensor:
    """normal [G, 3, H, W], pixel_ids [G, N] -> GT normals at those pixels [G, N, 3]."""
    flat = normal.flatten(2)  # [G, 3, HW]
    return torch.gather(flat, 2, pixel_ids[:, None, :].expand(-1, 3, -1)).permute(0, 2, 1)


class TrainingStep(nn.Module):
    """GeoUniPS plus its training forward, as one module so DistributedDataParallel sees every trainable weight.

    forward(images [G, K, 3, S, S] normalised, mask [G, 1, S, S], pixel_ids [G, N]) -> decoder dict of [G, N, 3]
    (``normal``, ``fine_raw``, and ``base``, ``base_raw`` for the dual decoder). ``frozen`` modules stay in eval.
    """

    def __init__(self, model: GeoUniPS, frozen: Sequence[nn.Module] = ()) -> None:
        super().__init__()
        self.model = model
        self._frozen = list(frozen)

    def train(self, mode: bool = True) -> TrainingStep:
        super().train(mode)
        for module in self._frozen:
            module.eval()
        return self

    def forward(self, images: Tensor, mask: Tensor, pixel_ids: Tensor) -> dict[str, Tensor]:
        glc = self.model.encode(images, mask)  # [G, K, C, g, g]; float32 under every named precision
        return self.model.decode_pixels(glc, images, pixel_ids)  # the square S×S grid is the decoder's


def _pixel_ids(batch: Mapping[str, Any], num_pixels: int) -> Tensor:
    """[G, N] pixel samples, each scene's drawn from a generator seeded by its sample seed (rank-independent)."""
    masks = batch["mask"]
    return torch.stack([
        sample_pixels(masks[g, 0], num_pixels, torch.Generator().manual_seed(derive_seed(int(seed), 3)))
        for g, seed in enumerate(batch["seed"].tolist())])


# ----------------------------------------------------------------------------------------------------- validation


def evaluate(model: GeoUniPS, dataset: SceneDataset, *, num_images: int = 6, pixel_samples: int = 10000,
             seed: int = 0, device: torch.device | str = "cpu") -> float:
    """Mean over scenes of the mean angular error (degrees, over the mask) of full-model predictions.

    Each scene uses min(num_images, its image count) images chosen by ``seed``; chunks of ``pixel_samples``.
    The global RNG states are left untouched, and the model is left in eval mode.
    """
    model.eval()
    errors = []
    with torch.random.fork_rng(devices=[]), torch.inference_mode():
        for i, scene in enumerate(dataset.scenes):
            key = SceneKey(i, derive_seed(seed, i, 4), min(num_images, len(scene.images)))
            sample = dataset[key]
            images = sample["images"][None].to(device)
            mask = sample["mask"][None].to(device)
            pred = model(images, mask, pixel_samples=pixel_samples,
                         generator=torch.Generator().manual_seed(derive_seed(seed, i, 5)))
            errors.append(mean_angular_error(pred[0].permute(1, 2, 0).float().cpu().numpy(),
                                             sample["normal"].permute(1, 2, 0).numpy(),
                                             sample["mask"][0].numpy() > 0, protocol="mask"))
    return float(np.mean(errors))


# ----------------------------------------------------------------------------------------------------- plumbing


def _seed_all(seed: int) -> None:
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


# Settings a resume must keep: the weights that are not checkpointed come from them (preset, init, freeze, seed).
_RESUME_FIXED = ("task", "preset", "init", "init_projector", "freeze", "seed", "dropout", "save_frozen")
# Settings that change the data stream: a resume with other values runs, but not on the same curve.
# (batch_size is checked with the number of processes: the global batch must not change, see _load_training_checkpoint.)
_RESUME_DATA = ("data", "layout", "val_data", "val_fraction", "image_size", "num_images",
                "pixel_samples", "augment", "colour_swap", "normalisation", "lr", "weight_decay", "lr_decay",
                "decay_every_epochs", "warmup_epochs")


def _check_resume_config(saved: Mapping[str, Any], cfg: TrainConfig, path: Path) -> None:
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


def _datasets(cfg: TrainConfig, maps: Sequence[str] = ()) -> tuple[SceneDataset, SceneDataset]:
    """(train set with augmentation, validation set without) from ``cfg.data`` / ``cfg.val_data``; ``maps``:
    extra per-pixel maps each sample carries (see :class:`~geoprior.data.SceneDataset`)."""
    layout: Any = cfg.layout
    scenes = [s for root in cfg.data for s in find_scenes(root, layout)]
    if cfg.val_data:
        val = [s for root in cfg.val_data for s in find_scenes(root, layout)][: cfg.max_val_scenes]
        train_scenes = scenes
    else:
        train_scenes, val = split_scenes(scenes, cfg.val_fraction, max_val=cfg.max_val_scenes, seed=cfg.seed)
    common: dict[str, Any] = {"image_size": cfg.image_size, "seed": cfg.seed, "maps": tuple(maps)}
    train_set = SceneDataset(train_scenes, num_images=cfg.num_images, augment=cfg.augment,
                             normalisation=cfg.normalisation, colour_swap=cfg.colour_swap, **common)
    val_set = SceneDataset(val, num_images=None, augment=False, normalisation="max", **common)
    return train_set, val_set


# ----------------------------------------------------------------------------------------------------- train


def train(cfg: TrainConfig) -> TrainResult:
    """Train (or resume) a run as configured; see the module docstring for the files written.

    Under ``torchrun`` (WORLD_SIZE > 1) every process calls this: the process group is started here (gloo on CPU,
    nccl on CUDA) unless the caller started it, the data are sharded by rank, gradients are averaged by DDP and
    rank 0 alone writes files and shows the progress bar.
    """
    proc = _setup_process(cfg.device)
    try:
        return _train(cfg, proc)
    finally:
        _teardown(proc)


@dataclass
class _Run:
    """What a run holds between steps: its files, model, data, optimiser, schedule and position."""

    cfg: TrainConfig
    proc: _Process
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


def _train(cfg: TrainConfig, proc: _Process) -> TrainResult:
    """Set up (or resume) the run, run its steps, write the final weights; files on rank 0 only."""
    _apply_process_settings(cfg)
    resuming = _decide_resume(cfg, proc)
    run = _build_run(cfg, proc)
    if resuming:
        _resume(run)
    else:
        _start(run)
    _barrier(proc)
    _logger.info("%d train / %d val scenes, %d steps/epoch, %d steps, %d trainable parameters, %d process(es)",
                 len(run.train_set), len(run.val_set), run.steps_per_epoch, run.total_steps,
                 sum(p.numel() for p in run.model.parameters() if p.requires_grad), proc.world_size)
    _run_steps(run)
    if proc.is_main:
        save_safetensors(run.model, run.run_dir / "model.safetensors")
        if run.task.export is not None:
            run.task.export(run.model, run.run_dir)
    _barrier(proc)
    last_loss = run.history[-1]["loss"] if run.history else None
    return TrainResult(run.step, run.run_dir, run.model, last_loss, run.last_mae, run.history)


def _apply_process_settings(cfg: TrainConfig) -> None:
    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    if cfg.deterministic:
        torch.use_deterministic_algorithms(True, warn_only=True)


def _decide_resume(cfg: TrainConfig, proc: _Process) -> bool:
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


def _build_run(cfg: TrainConfig, proc: _Process) -> _Run:
    """Model (seeded: identical on every rank), data, optimiser and schedule for ``proc``'s share of the run."""
    task = get_task(cfg.task)
    _seed_all(cfg.seed)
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
    return _Run(cfg, proc, model, frozen, train_set, val_set, optimizer, scheduler, steps_per_epoch, total_steps)


def _start(run: _Run) -> None:
    """A fresh run: ``config.json`` and an empty ``metrics.jsonl`` (rank 0), per-rank dropout streams."""
    if run.proc.is_main:
        run.run_dir.mkdir(parents=True, exist_ok=True)
        _write_config(run)
        atomic_write_text(run.metrics_path, "", overwrite=True)
    _seed_all(derive_seed(run.cfg.seed, 1, run.proc.rank))


def _resume(run: _Run) -> None:
    """Continue from the checkpoint: state, position and RNGs; ``metrics.jsonl`` cut back to the checkpoint's step;
    ``config.json`` rewritten with the settings resumed with. A finished run continued to more steps keeps its
    final weights as ``model_step{N}.safetensors``, so ``model.safetensors`` is never older than the checkpoint."""
    run.step, run.log_sum, run.log_count = _load_training_checkpoint(run)
    if run.proc.is_main:
        _truncate_metrics(run.metrics_path, run.step)
        final = run.run_dir / "model.safetensors"
        if run.step < run.total_steps and final.is_file():
            kept = final.replace(final.with_name(f"model_step{run.step}.safetensors"))
            _logger.info("continuing a finished run to step %d: its weights of step %d are kept as %s",
                         run.total_steps, run.step, kept.name)
        _write_config(run)
        _logger.info("resumed %s at step %d", run.run_dir, run.step)


def _write_config(run: _Run) -> None:
    atomic_write_text(run.run_dir / "config.json", json.dumps(dataclasses.asdict(run.cfg), indent=2) + "\n",
                      overwrite=True)


def _should_validate(run: _Run) -> bool:
    cfg, step = run.cfg, run.step
    if len(run.val_set) == 0:
        return False
    if cfg.val_every is None:
        return step % run.steps_per_epoch == 0 or step == run.total_steps
    return cfg.val_every > 0 and step % cfg.val_every == 0


def _epoch_loader(run: _Run) -> DataLoader:
    """The loader of this rank's batches from the run's current step to the end of its epoch."""
    cfg, proc = run.cfg, run.proc
    epoch, start = divmod(run.step, run.steps_per_epoch)
    sampler = SceneBatchSampler(len(run.train_set), cfg.batch_size, num_images=cfg.num_images, seed=cfg.seed,
                                epoch=epoch, start=start, rank=proc.rank, world_size=proc.world_size)
    return DataLoader(run.train_set, batch_sampler=sampler, num_workers=cfg.workers, collate_fn=collate_scenes,
                      pin_memory=proc.device.type == "cuda",
                      generator=torch.Generator().manual_seed(derive_seed(cfg.seed, epoch, 2)))


def _run_steps(run: _Run) -> None:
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
                    _barrier(proc)
                    run.history.append(record)
                    if metrics is not None:  # before the checkpoint of this step: a resume never loses a line
                        metrics.write(json.dumps(record) + "\n")
                        metrics.flush()
                if run.step % cfg.ckpt_every == 0 or run.step == run.total_steps:
                    _save_checkpoint(run)
                if run.step >= run.total_steps:
                    break


def _load_training_checkpoint(run: _Run) -> tuple[int, float, int]:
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
    _check_resume_config(ckpt["config"], cfg, path)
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
    _load_model_state(run.model, ckpt["model"], source=str(path))
    run.optimizer.load_state_dict(ckpt["optimizer"])
    run.scheduler.load_state_dict(ckpt["scheduler"])
    if saved_world == proc.world_size:
        _set_rng_state(ckpt["rng"][proc.rank])
    else:
        _logger.warning("resuming with %d processes instead of %d: same data and schedule, but the decoder-dropout "
                        "streams are re-seeded", proc.world_size, saved_world)
        _seed_all(derive_seed(cfg.seed, ckpt["step"], proc.rank))
    return ckpt["step"], ckpt["log_sum"], ckpt["log_count"]


def _ps_losses(net: nn.Module, batch: Mapping[str, Any], cfg: TrainConfig,
               device: torch.device) -> tuple[Tensor, dict[str, Tensor]]:
    """The PS task's losses on a batch: decoder outputs at sampled pixels vs GT normals (both scales)."""
    pixel_ids = _pixel_ids(batch, cfg.pixel_samples).to(device)
    images = batch["images"].to(device, non_blocking=True)
    mask = batch["mask"].to(device, non_blocking=True)
    target = gather_targets(batch["normal"].to(device, non_blocking=True), pixel_ids)
    outputs = net(images, mask, pixel_ids)  # precision: the model's policy (build_model)
    return normal_mse_loss(outputs, target)


def _ps_evaluate(model: nn.Module, val_set: SceneDataset, cfg: TrainConfig, device: torch.device) -> float:
    return evaluate(model, val_set, num_images=cfg.val_num_images,  # type: ignore[arg-type]
                    pixel_samples=cfg.val_pixel_samples, seed=cfg.seed, device=device)


def _ps_example_step(net: nn.Module, cfg: TrainConfig, image_size: int) -> None:
    """The memory estimate's PS step (meta device): ``pixel_samples`` decoded pixels per scene, the PS loss."""
    images, mask = example_inputs(cfg, image_size)
    pixel_ids = torch.zeros(cfg.batch_size, cfg.pixel_samples, dtype=torch.long, device="meta")
    target = torch.empty(cfg.batch_size, cfg.pixel_samples, 3, device="meta")
    outputs = net(images, mask, pixel_ids)
    normal_mse_loss(outputs, target)[0].backward()


PS_TASK: Task = register_task(Task("ps", build_model, _datasets, TrainingStep, _ps_losses, _ps_evaluate,
                                   example_step=_ps_example_step, samples_pixels=True))


def _optimise(net: nn.Module, optimizer: torch.optim.Optimizer, scheduler: torch.optim.lr_scheduler.LRScheduler,
              batch: Mapping[str, Any], cfg: TrainConfig, device: torch.device,
              task: Task = PS_TASK) -> tuple[Tensor, list[str]]:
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
                   proc: _Process) -> dict[str, float]:
    """This step's losses and the mean since the last record, averaged over ranks (= over the global batch)."""
    mean = torch.tensor([log_sum, float(log_count)], dtype=torch.float64)
    if proc.distributed:
        values = values.clone()
        dist.all_reduce(values)
        dist.all_reduce(mean)
        values /= proc.world_size
    return {"loss": float(values[0]), **{f"loss_{n}": float(v) for n, v in zip(names, values[1:].tolist())},
            "loss_mean": float(mean[0] / mean[1])}


def _save_checkpoint(run: _Run) -> None:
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
            "model": _model_state(run.model, include_frozen=cfg.save_frozen),
            "optimizer": run.optimizer.state_dict(), "scheduler": run.scheduler.state_dict(), "rng": rng,
            "log_sum": run.log_sum, "log_count": run.log_count,
            "config": {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(cfg).items()},
        }
        run.ckpt_path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(run.ckpt_path, lambda tmp: torch.save(state, tmp), overwrite=True)
        _logger.debug("checkpoint %s (step %d)", run.ckpt_path, run.step)
    _barrier(proc)

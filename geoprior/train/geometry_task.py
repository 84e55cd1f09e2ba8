"""The geometry task: pretrain a small geometry backbone on depth and normals, to freeze inside GeoUniPS later.

A :class:`GeometryPretrainer` is a ``GeometryBranch`` of a preset (trainable here) plus a small convolutional head.
From one image or a set of K images of one view (under any lighting: directional, point, environment maps, as
``geoprior render`` draws them) it predicts, per image, camera-frame unit normals and depth up to scale and shift.
The run's ``backbone.safetensors`` holds the backbone under VGGT's names (``aggregator.*``) with the task's
projector and head (``geometry_task.*``), so ``geoprior train --init RUN/backbone.safetensors`` loads it as the
frozen geometry backbone of a GeoUniPS preset of the same geometry size (the way VGGT-1B is loaded).

Losses (both averaged over the object mask, every image of the set): normals ``1 - cos(pred, gt)``; depth, an
affine-invariant L1: each frame's prediction and target are centred by their masked mean and divided by their
masked mean absolute deviation (orthographic and perspective depth alike), then compared. Validation figure: mean
angular error (degrees) of the normals, averaged over the set, on the held-out scenes.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from geoprior.branches import GeometryBranch
from geoprior.checkpoint import save_safetensors
from geoprior.config import GeoUniPSConfig
from geoprior.data import SceneDataset, SceneKey, derive_seed
from geoprior.eval.metrics import mean_angular_error
from geoprior.models import get_config
from geoprior.models.geounips import encoder_input

from .datasets import build_datasets
from .model_setup import GEOMETRY_TASK_PREFIX as TASK_PREFIX
from .ps import TrainingStep
from .settings import TrainConfig
from .tasks import Task, register_task

__all__ = ["GEOMETRY_TASK", "GeometryPretrainer", "affine_invariant_depth_loss", "backbone_state",
           "geometry_losses", "set_normal_error"]


class GeometryPretrainer(nn.Module):
    """images [B, K, 3, S, S] (normalised), mask [B, 1, S, S] -> {"normal": [B, K, 3, S, S] unit,
    "depth": [B, K, 1, S, S] (up to an affine map per frame)}.

    ``geometry``: the preset's GeometryBranch with a trainable backbone; images are masked and resized to the
    preset's ``encoder_resolution`` exactly as GeoUniPS does, the head's output is resized back to S.
    """

    def __init__(self, config: str | GeoUniPSConfig = "demo") -> None:
        super().__init__()
        self.config = get_config(config)
        if self.config.geometry is None:
            raise ValueError("the geometry task needs a preset with a geometry branch, e.g. 'demo' or 'micro'")
        self.geometry = GeometryBranch.from_config(self.config.geometry, frozen=False)
        for name, param in self.geometry.backbone.named_parameters():
            if name.endswith("mask_token"):  # DINOv2's masked-modelling token: never used here, so no gradient (DDP)
                param.requires_grad_(False)
        width = self.geometry.out_channels
        self.head = nn.Sequential(nn.Conv2d(width, width, 3, padding=1), nn.ReLU(inplace=True),
                                  nn.Conv2d(width, 4, 1))

    def forward(self, images: Tensor, mask: Tensor | None = None) -> dict[str, Tensor]:
        if images.ndim != 5 or images.shape[2] != 3:
            raise ValueError(f"images must be [B, K, 3, H, W], got {tuple(images.shape)}")
        B, K, _, H, W = images.shape
        if mask is None:
            mask = images.new_ones(B, 1, H, W)
        features = self.geometry(encoder_input(images, mask.to(images.dtype), self.config.encoder_resolution))
        out = self.head(features.flatten(0, 1))
        out = F.interpolate(out, size=(H, W), mode="bilinear", align_corners=False).unflatten(0, (B, K))
        return {"normal": F.normalize(out[:, :, 1:4], dim=2), "depth": out[:, :, :1]}


def backbone_state(model: GeometryPretrainer) -> dict[str, Tensor]:
    """VGGT-named backbone tensors (``aggregator.*``) plus the task's projector and head (``geometry_task.*``)."""
    state = {f"aggregator.{k}": v for k, v in model.geometry.backbone.state_dict().items()}
    state.update({f"{TASK_PREFIX}projector.{k}": v for k, v in model.geometry.projector.state_dict().items()})
    state.update({f"{TASK_PREFIX}head.{k}": v for k, v in model.head.state_dict().items()})
    return state


def _masked_mean(x: Tensor, mask: Tensor, count: Tensor) -> Tensor:
    return (x * mask).flatten(-3).sum(-1) / count


def affine_invariant_depth_loss(pred: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    """pred, target [..., 1, H, W], mask [..., 1, H, W] in {0, 1} -> mean over frames of the L1 distance between
    the two after centring each by its masked mean and scaling by its masked mean absolute deviation."""
    count = mask.flatten(-3).sum(-1).clamp_min(1.0)

    def standardise(d: Tensor) -> Tensor:
        centred = d - _masked_mean(d, mask, count)[..., None, None, None]
        spread = _masked_mean(centred.abs(), mask, count).clamp_min(1e-6)
        return centred / spread[..., None, None, None]

    return _masked_mean((standardise(pred) - standardise(target)).abs(), mask, count).mean()


def geometry_losses(net: nn.Module, batch: Mapping[str, Any], cfg: TrainConfig,
                    device: torch.device) -> tuple[Tensor, dict[str, Tensor]]:
    """The geometry task's losses on a batch (see the module doc): total = normal + depth."""
    images = batch["images"].to(device, non_blocking=True)
    mask = batch["mask"].to(device, non_blocking=True)
    out = net(images, mask)
    with torch.autocast(device.type, enabled=False):
        normal = out["normal"].float()
        m = mask[:, None].float()  # [B, 1, 1, S, S]: every image of a set shares the view
        gt = batch["normal"].to(device, non_blocking=True)[:, None].float()
        cos = (normal * gt).sum(2, keepdim=True)
        normal_loss = ((1.0 - cos) * m).sum() / (m.sum() * normal.shape[1]).clamp_min(1.0)
        depth = batch["depth"].to(device, non_blocking=True)[:, None].float()
        valid = torch.as_tensor(batch["depth_valid"], device=device).float()[:, None, None, None, None]
        depth_mask = m * (depth > 0) * valid
        depth_mask = depth_mask.expand(-1, normal.shape[1], -1, -1, -1)
        depth_loss = affine_invariant_depth_loss(out["depth"].float(), depth.expand_as(out["depth"]), depth_mask)
    return normal_loss + depth_loss, {"normal": normal_loss, "depth": depth_loss}


class GeometryStep(TrainingStep):
    """The module DDP wraps for the geometry task: forward(images, mask) -> the pretrainer's outputs."""

    def forward(self, images: Tensor, mask: Tensor) -> dict[str, Tensor]:  # type: ignore[override]
        return self.model(images, mask)


def _build(cfg: TrainConfig) -> GeometryPretrainer:
    return GeometryPretrainer(cfg.preset)


def set_normal_error(model: nn.Module, sample: Mapping[str, Tensor], device: torch.device | str = "cpu") -> float:
    """Mean angular error (degrees, object mask) of a pretrainer's normals for one scene sample: the K per-image
    predictions averaged. sample: images [K, 3, S, S], mask [1, S, S], normal [3, S, S] (a SceneDataset item)."""
    with torch.inference_mode():
        out = model(sample["images"][None].to(device), sample["mask"][None].to(device))
    normal = F.normalize(out["normal"][0].float().mean(0), dim=0).cpu()
    return float(mean_angular_error(normal.permute(1, 2, 0).numpy(), sample["normal"].permute(1, 2, 0).numpy(),
                                    sample["mask"][0].numpy() > 0, protocol="mask"))


def _evaluate(model: nn.Module, dataset: SceneDataset, cfg: TrainConfig, device: torch.device) -> float:
    """Mean over scenes of :func:`set_normal_error`, each on a seeded subset of ``val_num_images`` images."""
    model.eval()
    with torch.random.fork_rng(devices=[]):
        errors = [set_normal_error(model, dataset[SceneKey(i, derive_seed(cfg.seed, i, 4),
                                                           min(cfg.val_num_images, len(scene.images)))], device)
                  for i, scene in enumerate(dataset.scenes)]
    return float(np.mean(errors))


def _export(model: nn.Module, run_dir: Path) -> None:
    save_safetensors(backbone_state(model), Path(run_dir) / "backbone.safetensors")  # type: ignore[arg-type]


def _step_module(model: nn.Module, frozen: Sequence[nn.Module]) -> nn.Module:
    return GeometryStep(model, frozen)  # type: ignore[arg-type]


GEOMETRY_TASK: Task = register_task(Task(
    "geometry", _build, lambda cfg: build_datasets(cfg, maps=("depth",)), _step_module, geometry_losses, _evaluate,
    _export))

"""The photometric-stereo task ("ps"): pixel sampling, GT targets, the training step module, the loss on a batch,
validation, the memory estimate's step, and its registration."""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from geoprior.data import SceneDataset, SceneKey, derive_seed
from geoprior.decoder import masked_indices, rng_device
from geoprior.eval.metrics import mean_angular_error
from geoprior.models import GeoUniPS

from .cost import example_inputs
from .datasets import build_datasets
from .losses import normal_mse_loss
from .model_setup import build_model
from .settings import TrainConfig
from .tasks import Task, register_task

__all__ = ["PS_TASK", "TrainingStep", "evaluate", "gather_targets", "sample_pixels"]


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
        return self.model.decode_pixels(glc, images, pixel_ids)  # decoder grid: the S×S images themselves


def _pixel_ids(batch: Mapping[str, Any], num_pixels: int) -> Tensor:
    """[G, N] pixel samples, each scene's drawn from a generator seeded by its sample seed (rank-independent)."""
    masks = batch["mask"]
    return torch.stack([
        sample_pixels(masks[g, 0], num_pixels, torch.Generator().manual_seed(derive_seed(int(seed), 3)))
        for g, seed in enumerate(batch["seed"].tolist())])


def _ps_losses(net: nn.Module, batch: Mapping[str, Any], cfg: TrainConfig,
               device: torch.device) -> tuple[Tensor, dict[str, Tensor]]:
    """The PS task's losses on a batch: decoder outputs at sampled pixels vs GT normals (both scales)."""
    pixel_ids = _pixel_ids(batch, cfg.pixel_samples).to(device)
    images = batch["images"].to(device, non_blocking=True)
    mask = batch["mask"].to(device, non_blocking=True)
    target = gather_targets(batch["normal"].to(device, non_blocking=True), pixel_ids)
    outputs = net(images, mask, pixel_ids)  # precision: the model's policy (build_model)
    return normal_mse_loss(outputs, target)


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


PS_TASK: Task = register_task(Task("ps", build_model, build_datasets, TrainingStep, _ps_losses, _ps_evaluate,
                                   example_step=_ps_example_step, samples_pixels=True))

"""The train and validation scene sets of a run, from its config (shared by the tasks)."""
from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from geoprior.data import SceneDataset, find_scenes, split_scenes

from .settings import TrainConfig

__all__ = ["build_datasets"]


def build_datasets(cfg: TrainConfig, maps: Sequence[str] = ()) -> tuple[SceneDataset, SceneDataset]:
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
                             normalisation=cfg.normalisation, colour_swap=cfg.colour_swap,
                             interior_crops=cfg.interior_crops, **common)
    val_set = SceneDataset(val, num_images=None, augment=False, normalisation="max", **common)
    return train_set, val_set

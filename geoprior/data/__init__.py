"""Training data: scene-folder datasets (PS-Wild, PS-Mix, PS-Perp), seeded batching and augmentations."""
from geoprior._moved import moved_names

from .augment import Dihedral, choose_images, normalise_intensity, pick_normalisation, random_channel_order
from .scene_files import MAP_CHANNELS, SCENE_LAYOUTS, SceneFiles, derive_seed, detect_layout, find_scenes, split_scenes
from .scenes import (
    PSMixDataset,
    PSPerpDataset,
    PSWildDataset,
    SceneBatchSampler,
    SceneDataset,
    SceneKey,
    collate_scenes,
)

__all__ = [
    "SCENE_LAYOUTS", "MAP_CHANNELS", "Dihedral", "PSMixDataset", "PSPerpDataset", "PSWildDataset", "SceneBatchSampler",
    "SceneDataset", "SceneFiles", "SceneKey", "choose_images", "collate_scenes", "derive_seed", "detect_layout",
    "find_scenes", "normalise_intensity", "pick_normalisation", "random_channel_order", "split_scenes",
]

#: ``LAYOUTS``, the scene layouts' old name here (deprecated).
__getattr__ = moved_names(__name__)

"""Training data: scene-folder datasets (PS-Wild, PS-Mix, PS-Perp), seeded batching and augmentations."""
from .augment import Dihedral, choose_images, normalise_intensity, pick_normalisation, random_channel_order
from .scenes import (
    LAYOUTS,
    MAP_CHANNELS,
    PSMixDataset,
    PSPerpDataset,
    PSWildDataset,
    SceneBatchSampler,
    SceneDataset,
    SceneFiles,
    SceneKey,
    collate_scenes,
    derive_seed,
    detect_layout,
    find_scenes,
    split_scenes,
)

__all__ = [
    "LAYOUTS", "MAP_CHANNELS", "Dihedral", "PSMixDataset", "PSPerpDataset", "PSWildDataset", "SceneBatchSampler",
    "SceneDataset", "SceneFiles", "SceneKey", "choose_images", "collate_scenes", "derive_seed", "detect_layout",
    "find_scenes", "normalise_intensity", "pick_normalisation", "random_channel_order", "split_scenes",
]

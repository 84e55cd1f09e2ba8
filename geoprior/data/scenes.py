"""Synthetic training sets as torch Datasets: the scene folders of :mod:`geoprior.data.scene_files` -> one sample dict.

Normals are decoded as n = 2 v / max - 1 (x right, y up, z toward the camera). The supervised mask is the GT-valid
mask (|1 - |n|| < tolerance) and, where ``mask*.png`` exists, that file too. Readers only read: nothing in a dataset
folder is created, changed or deleted (the official PS-Wild loader deletes its BRDF maps; this one never does).

Every random choice of a sample (K images, which images, flips, normalisation, colour order) comes from one
``np.random.Generator`` seeded by the sample's key, so a sample is a pure function of ``(scene, seed, K)``: the
same in any worker process, on any rank, before and after a resume.
"""
from __future__ import annotations

import logging
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset, Sampler

from geoprior._moved import moved_names
from geoprior.io.images import read_image, read_mask
from geoprior.io.normal_maps import read_vector_file

from .augment import (
    Dihedral,
    Normalisation,
    choose_images,
    normalise_intensity,
    pick_normalisation,
    random_channel_order,
)
from .scene_files import MAP_CHANNELS, SceneFiles, derive_seed, find_scenes

__all__ = [
    "PSMixDataset",
    "PSPerpDataset",
    "PSWildDataset",
    "SceneBatchSampler",
    "SceneDataset",
    "SceneFiles",
    "SceneKey",
    "collate_scenes",
]

_logger = logging.getLogger(__name__)

# ----------------------------------------------------------------------------------------------------- reading


def _unit_where_valid(vectors: np.ndarray, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """[H, W, 3] -> (unit vectors, 0 where invalid; [H, W] bool valid = finite and |1 - |v|| < tolerance)."""
    finite = np.isfinite(vectors).all(axis=2)
    vectors = np.where(finite[..., None], vectors, np.float32(0.0))
    norm = np.linalg.norm(vectors, axis=2)
    valid = finite & (np.abs(1.0 - norm) < tolerance)
    with np.errstate(invalid="ignore", divide="ignore"):
        unit = np.where(valid[..., None], vectors / norm[..., None], np.float32(0.0))
    return unit.astype(np.float32), valid


def _read_map(name: str, path: Path) -> np.ndarray:
    """An optional map -> float32 [H, W, C] with C = MAP_CHANNELS[name]."""
    if path.suffix.lower() == ".npy":
        data = np.load(path, allow_pickle=False).astype(np.float32)
        data = data[..., None] if data.ndim == 2 else data
    elif name == "view":
        data, _ = _unit_where_valid(read_vector_file(path), 1.0)
    else:
        data = read_image(path, allow_black=True).pixels
    return np.ascontiguousarray(data[..., : MAP_CHANNELS[name]], dtype=np.float32)


def _square_box(mask: np.ndarray) -> tuple[int, int, int]:
    """(row0, col0, side): the largest square window, centred on the mask's bounding box where possible."""
    H, W = mask.shape
    side = min(H, W)
    rows, cols = np.nonzero(mask)
    centre_r = (rows.min() + rows.max() + 1) // 2 if len(rows) else H // 2
    centre_c = (cols.min() + cols.max() + 1) // 2 if len(cols) else W // 2
    r0 = int(np.clip(centre_r - side // 2, 0, H - side))
    c0 = int(np.clip(centre_c - side // 2, 0, W - side))
    return r0, c0, side


#: side of an interior crop, as a fraction of the frame's shorter side
INTERIOR_CROP_FRACTION = (0.3, 0.6)


def _interior_box(mask: np.ndarray, rng: np.random.Generator) -> tuple[int, int, int] | None:
    """(row0, col0, side) of a square window of :data:`INTERIOR_CROP_FRACTION` of the frame, centred on a random
    object pixel (moved inside the frame): mostly object, so its outline says little and the shading must tell the
    shape. None when under a quarter of the window is object."""
    H, W = mask.shape
    side = max(4, int(round(min(H, W) * rng.uniform(*INTERIOR_CROP_FRACTION))))
    rows, cols = np.nonzero(mask)
    i = int(rng.integers(len(rows)))
    r0 = int(np.clip(rows[i] - side // 2, 0, H - side))
    c0 = int(np.clip(cols[i] - side // 2, 0, W - side))
    return (r0, c0, side) if mask[r0:r0 + side, c0:c0 + side].mean() >= 0.25 else None


def _resize(array: np.ndarray, size: int, *, smooth: bool) -> np.ndarray:
    """[H, W, C] -> [size, size, C]; ``smooth``: area filter when shrinking, cubic (clipped at 0) when enlarging,
    else nearest (normals, masks, material maps: no mixed values)."""
    H = array.shape[0]
    if H == size:
        return array
    if smooth:
        interpolation = cv2.INTER_AREA if size < H else cv2.INTER_CUBIC
    else:
        interpolation = cv2.INTER_NEAREST
    out = cv2.resize(array, (size, size), interpolation=interpolation)
    out = out.reshape(size, size, -1)
    return np.maximum(out, 0) if smooth else out


class SceneKey(NamedTuple):
    """What fixes one sample: scene ``index``, the ``seed`` of its draws and ``num_images`` K (None: dataset's rule)."""

    index: int
    seed: int
    num_images: int | None = None


class SceneDataset(Dataset):
    """Scenes -> samples ``{"images" [K, 3, S, S], "mask" [1, S, S], "normal" [3, S, S], "name", "index", "seed"}``.

    images: float32, normalised per image (``normalisation``: "max", "mean" or "random" per sample), unmasked.
    mask: float32 {0, 1}, the supervised pixels. normal: float32 unit normals, 0 outside the mask. Each name in
    ``maps`` adds ``sample[name]`` [C, S, S] (zeros where the scene lacks it) and ``sample[name + "_valid"]``.
    ``image_size`` S: square side after a mask-centred square crop and resize (None: keep the scene's size).
    ``interior_crops``: the share of samples cropped instead to a window inside the object (30-60 % of the frame,
    then resized to S), where the outline says little and only the shading tells the shape.
    ``num_images``: an int K, a (min, max) range drawn per sample, or None for every image of the scene; a key
    can fix K instead. Indexing takes an int (seed derived from ``seed`` and the index) or a :class:`SceneKey`.
    """

    def __init__(self, scenes: Sequence[SceneFiles], *, image_size: int | None = None,
                 num_images: int | tuple[int, int] | None = (3, 6), augment: bool = True,
                 normalisation: Normalisation = "random", colour_swap: bool = False, maps: Sequence[str] = (),
                 interior_crops: float = 0.0, seed: int = 0) -> None:
        unknown = [m for m in maps if m not in MAP_CHANNELS]
        if unknown:
            raise ValueError(f"unknown maps {unknown}; known: {', '.join(MAP_CHANNELS)}")
        if isinstance(num_images, tuple) and not 1 <= num_images[0] <= num_images[1]:
            raise ValueError(f"num_images range must satisfy 1 <= min <= max, got {num_images}")
        if isinstance(num_images, int) and num_images < 1:
            raise ValueError(f"num_images must be >= 1, got {num_images}")
        if image_size is not None and image_size < 1:
            raise ValueError(f"image_size must be positive, got {image_size}")
        if not 0.0 <= interior_crops <= 1.0:
            raise ValueError(f"interior_crops is a share of the samples, in [0, 1]; got {interior_crops}")
        pick_normalisation(normalisation, np.random.default_rng(0))  # validates the mode
        self.scenes = list(scenes)
        self.image_size = image_size
        self.num_images = num_images
        self.augment = augment
        self.normalisation = normalisation
        self.colour_swap = colour_swap
        self.interior_crops = float(interior_crops)
        self.maps = tuple(maps)
        self.seed = seed

    def __len__(self) -> int:
        return len(self.scenes)

    def _resolve(self, key: int | SceneKey | Sequence[int]) -> SceneKey:
        if isinstance(key, (int, np.integer)):
            return SceneKey(int(key), derive_seed(self.seed, int(key)), None)
        return SceneKey(*key)

    def _draw_k(self, scene: SceneFiles, key: SceneKey, rng: np.random.Generator) -> int:
        if key.num_images is not None:
            return int(key.num_images)
        if self.num_images is None:
            return len(scene.images)
        if isinstance(self.num_images, tuple):
            return int(rng.integers(self.num_images[0], self.num_images[1] + 1))
        return int(self.num_images)

    def _read_images(self, scene: SceneFiles, chosen: np.ndarray, size: tuple[int, int],
                     rng: np.random.Generator) -> np.ndarray:
        """[K, H, W, 3] float32; an unreadable or blank file is replaced by an unused image of the scene."""
        taken = set(chosen.tolist())
        unused = [i for i in range(len(scene.images)) if i not in taken]
        spare: Iterator[int] | None = None
        stack = []
        for i in chosen.tolist():
            while True:
                try:
                    pixels = read_image(scene.images[i]).pixels
                    if pixels.shape[:2] != size:
                        raise ValueError(f"{scene.images[i]}: size {pixels.shape[:2]} differs from the normal "
                                         f"map's {size}")
                    break
                except ValueError as err:
                    spare = spare if spare is not None else iter(rng.permutation(unused).tolist())
                    i = next(spare, None)
                    if i is None:
                        raise ValueError(f"{scene.name}: not enough readable images ({err})") from err
                    _logger.warning("%s; using %s instead", err, scene.images[i].name)
            stack.append(pixels)
        return np.stack(stack).astype(np.float32, copy=False)

    def __getitem__(self, key: int | SceneKey | Sequence[int]) -> dict[str, Any]:
        key = self._resolve(key)
        scene = self.scenes[key.index]
        rng = np.random.default_rng(key.seed)
        normal, mask = _unit_where_valid(read_vector_file(scene.normal), scene.normal_tolerance)
        if scene.mask is not None:
            file_mask = read_mask(scene.mask)
            if file_mask.shape != mask.shape:
                raise ValueError(f"{scene.mask}: size {file_mask.shape} differs from {scene.normal.name}'s "
                                 f"{mask.shape}")
            mask &= file_mask
        if not mask.any():
            raise ValueError(f"{scene.name}: no valid GT normal inside the mask")
        num_images = self._draw_k(scene, key, rng)
        chosen = choose_images(len(scene.images), num_images, rng)
        images = self._read_images(scene, chosen, mask.shape, rng)
        maps = {name: _read_map(name, path) for name in self.maps if (path := scene.map_file(name)) is not None}

        r0, c0, side = _square_box(mask)
        if self.interior_crops and rng.uniform() < self.interior_crops:  # no draw without: samples as before
            r0, c0, side = _interior_box(mask, rng) or (r0, c0, side)
        crop = (slice(r0, r0 + side), slice(c0, c0 + side))
        size = self.image_size or side
        images = np.stack([_resize(im[crop], size, smooth=True) for im in images])
        normal = _resize(normal[crop], size, smooth=False)
        mask = _resize(mask[crop].astype(np.uint8)[..., None], size, smooth=False)[..., 0] > 0
        maps = {n: _resize(m[crop], size, smooth=False) for n, m in maps.items()}

        if self.augment:
            flip = Dihedral.random(rng)
            images = flip.apply_spatial(images, (1, 2))
            normal = flip.apply_normals(normal)
            mask = flip.apply_spatial(mask)
            maps = {n: flip.apply_normals(m) if n == "view" else flip.apply_spatial(m) for n, m in maps.items()}
        setting = "max" if self.normalisation == "random" and not self.augment else self.normalisation
        mode = pick_normalisation(setting, rng)
        images = normalise_intensity(images, mask, mode)
        if self.colour_swap and self.augment:
            images = images[..., random_channel_order(rng)]

        sample: dict[str, Any] = {
            "images": torch.from_numpy(np.ascontiguousarray(images.transpose(0, 3, 1, 2))),
            "mask": torch.from_numpy(mask.astype(np.float32))[None],
            "normal": torch.from_numpy(np.ascontiguousarray((normal * mask[..., None]).transpose(2, 0, 1))),
            "name": scene.name,
            "index": key.index,
            "seed": key.seed,
        }
        for name in self.maps:
            data = maps.get(name)
            sample[name + "_valid"] = data is not None
            data = np.zeros((size, size, MAP_CHANNELS[name]), np.float32) if data is None else data
            sample[name] = torch.from_numpy(np.ascontiguousarray(data.transpose(2, 0, 1)))
        return sample


class PSWildDataset(SceneDataset):
    """PS-Wild scenes (``*.data`` with ``0*`` images and ``normal.tif``) under ``root``; see :class:`SceneDataset`."""

    def __init__(self, root: str | Path, **kwargs: Any) -> None:
        super().__init__(find_scenes(root, "ps_wild"), **kwargs)


class PSMixDataset(SceneDataset):
    """PS-Mix style scenes (``normal*`` map, optional ``view*`` map) under ``root``; see :class:`SceneDataset`."""

    def __init__(self, root: str | Path, **kwargs: Any) -> None:
        super().__init__(find_scenes(root, "ps_mix"), **kwargs)


class PSPerpDataset(SceneDataset):
    """PS-Perp scenes (``L*.png``, ``gt_normal.png``, ``mask.png``, ``depth.npy``) under ``root``."""

    def __init__(self, root: str | Path, **kwargs: Any) -> None:
        super().__init__(find_scenes(root, "ps_perp"), **kwargs)


# ----------------------------------------------------------------------------------------------------- batching


class SceneBatchSampler(Sampler[list[SceneKey]]):
    """Seeded, resumable, rank-sharded batches of :class:`SceneKey`.

    An epoch is a permutation of the scenes (seeded by ``(seed, epoch)``) cut into global batches of
    ``batch_size * world_size`` scenes (the tail that does not fill one is dropped; fewer scenes than a global
    batch are repeated). Global batch b shares one K, drawn from ``num_images`` by ``(seed, epoch, b)``; rank r
    takes its ``batch_size`` consecutive scenes. ``start`` skips the first batches (resume mid-epoch).
    """

    def __init__(self, num_scenes: int, batch_size: int, *, num_images: int | tuple[int, int] | None = (3, 6),
                 seed: int = 0, epoch: int = 0, start: int = 0, rank: int = 0, world_size: int = 1) -> None:
        if num_scenes < 1 or batch_size < 1:
            raise ValueError(f"need num_scenes >= 1 and batch_size >= 1, got {num_scenes}, {batch_size}")
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} is outside world_size {world_size}")
        self.num_scenes, self.batch_size = num_scenes, batch_size
        self.num_images, self.seed, self.epoch, self.start = num_images, seed, epoch, start
        self.rank, self.world_size = rank, world_size

    @property
    def global_batch(self) -> int:
        return self.batch_size * self.world_size

    @staticmethod
    def batches_per_epoch(num_scenes: int, global_batch: int) -> int:
        return max(1, num_scenes // global_batch)

    def __len__(self) -> int:
        return max(0, self.batches_per_epoch(self.num_scenes, self.global_batch) - self.start)

    def _draw_k(self, batch: int) -> int | None:
        if self.num_images is None or isinstance(self.num_images, int):
            return self.num_images
        lo, hi = self.num_images
        return int(np.random.default_rng(derive_seed(self.seed, self.epoch, batch, 1)).integers(lo, hi + 1))

    def __iter__(self) -> Iterator[list[SceneKey]]:
        gb = self.global_batch
        order = np.random.default_rng(derive_seed(self.seed, self.epoch)).permutation(self.num_scenes)
        if len(order) < gb:
            order = np.resize(order, gb)
        for b in range(self.start, self.batches_per_epoch(self.num_scenes, gb)):
            k = self._draw_k(b)
            positions = range(b * gb + self.rank * self.batch_size, b * gb + (self.rank + 1) * self.batch_size)
            yield [SceneKey(int(order[p]), derive_seed(self.seed, self.epoch, p, 0), k) for p in positions]


def collate_scenes(samples: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Stack samples: tensors -> [B, ...], ints/bools -> tensors, strings -> lists. Mismatched sizes raise."""
    if not samples:
        raise ValueError("cannot collate an empty batch")
    batch: dict[str, Any] = {}
    for key in samples[0]:
        values = [s[key] for s in samples]
        if isinstance(values[0], Tensor):
            shapes = {tuple(v.shape) for v in values}
            if len(shapes) > 1:
                names = [s.get("name") for s in samples]
                raise ValueError(f"'{key}' differs in shape across scenes {names}: {sorted(shapes)}; "
                                 "set image_size (--image-size) so every scene is resized to one size")
            batch[key] = torch.stack(values)
        elif isinstance(values[0], (bool, int, np.integer)):
            batch[key] = torch.tensor([int(v) for v in values], dtype=torch.int64)
        else:
            batch[key] = list(values)
    return batch


#: The old names of the scene layouts (``LAYOUTS`` named the output layouts of io.layouts too; deprecated).
__getattr__ = moved_names(__name__)

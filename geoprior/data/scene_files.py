"""Training scene folders on disk: their layouts (PS-Wild, PS-Mix, PS-Perp), finding and splitting them.

Layouts (spec datasets.md §7, baselines.md §5.2), one folder per scene:

* ``ps_wild``: ``<shape>.obj_<id>.data/`` with ``0*`` images (``00000.tif`` ...), 16-bit ``normal.tif``, optional
  ``mask.png``, ``baseColor.tif``, ``roughness.tif``, ``metal.tif``, ``depth.exr``. Valid GT within 1e-3 of unit
  length (the official rule).
* ``ps_mix``: any folder holding a ``normal*`` map (16-bit, or float EXR); every other image is an observation
  except ``baseColor*``, ``roughness*``, ``metal*``, ``depth*``, ``view*`` (16-bit view-direction map, 2v - 1,
  for perspective scenes) and ``mask*``.
* ``ps_perp``: ``scene_XXXXXX.data/`` with ``L00.png`` ... (16-bit), ``gt_normal.png``, ``mask.png``,
  ``depth.npy``, ``scene.json`` (so also a valid ``*.data`` test folder).

Finding only reads: nothing in a dataset folder is created, changed or deleted. Reading a scene into a sample is
:mod:`geoprior.data.scenes`'s.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from geoprior.io.images import is_image_file

__all__ = ["MAP_CHANNELS", "SCENE_LAYOUTS", "SceneFiles", "SceneLayout", "derive_seed", "detect_layout", "find_scenes",
           "split_scenes"]

_logger = logging.getLogger(__name__)

SceneLayout = Literal["ps_wild", "ps_mix", "ps_perp"]
SCENE_LAYOUTS: tuple[str, ...] = ("ps_perp", "ps_wild", "ps_mix")  # the order "auto" tries them in

#: Optional per-pixel maps a sample can carry, and their channel counts.
MAP_CHANNELS: dict[str, int] = {"base_color": 3, "roughness": 1, "metal": 1, "depth": 1, "view": 3}

_WILD_MAPS = {"basecolor.tif": "base_color", "roughness.tif": "roughness", "metal.tif": "metal",
              "depth.exr": "depth"}
_MIX_PREFIXES = {"basecolor": "base_color", "roughness": "roughness", "metal": "metal", "depth": "depth",
                 "view": "view"}
_NOT_OBSERVATIONS = ("normal", "mask", "gt_normal", *_MIX_PREFIXES)
_TOLERANCE = {"ps_wild": 1.0e-3, "ps_mix": 0.5, "ps_perp": 0.5}


# ----------------------------------------------------------------------------------------------------- discovery


@dataclass(frozen=True)
class SceneFiles:
    """The files of one training scene; nothing is read until a sample is drawn.

    images: observation files in name order. normal: GT normal map. mask: optional mask file. maps: optional
    (map name, file) pairs, names from :data:`MAP_CHANNELS`. normal_tolerance: GT-valid threshold on |1 - |n||.
    """

    name: str
    layout: SceneLayout
    images: tuple[Path, ...]
    normal: Path
    mask: Path | None = None
    maps: tuple[tuple[str, Path], ...] = ()
    normal_tolerance: float = 0.5

    def map_file(self, name: str) -> Path | None:
        return dict(self.maps).get(name)


def _scan_ps_perp(folder: Path) -> SceneFiles | None:
    if not (folder / "gt_normal.png").is_file():
        return None
    images = sorted(p for p in folder.iterdir() if p.name.startswith("L") and is_image_file(p))
    if not images:
        return None
    maps = (("depth", folder / "depth.npy"),) if (folder / "depth.npy").is_file() else ()
    mask = folder / "mask.png"
    return SceneFiles(folder.name.removesuffix(".data"), "ps_perp", tuple(images), folder / "gt_normal.png",
                      mask if mask.is_file() else None, maps, _TOLERANCE["ps_perp"])


def _scan_ps_wild(folder: Path) -> SceneFiles | None:
    if not folder.name.endswith(".data") or not (folder / "normal.tif").is_file():
        return None
    images = sorted(p for p in folder.iterdir() if p.name.startswith("0") and is_image_file(p))
    if not images:
        return None
    maps = tuple((_WILD_MAPS[p.name.lower()], p) for p in sorted(folder.iterdir())
                 if p.name.lower() in _WILD_MAPS and p.is_file())
    mask = folder / "mask.png"
    return SceneFiles(folder.name.removesuffix(".data"), "ps_wild", tuple(images), folder / "normal.tif",
                      mask if mask.is_file() else None, maps, _TOLERANCE["ps_wild"])


def _scan_ps_mix(folder: Path) -> SceneFiles | None:
    files = sorted(p for p in folder.iterdir() if is_image_file(p) or p.suffix.lower() == ".npy")
    normals = [p for p in files if p.name.lower().startswith("normal") and is_image_file(p)]
    if not normals:
        return None
    images = [p for p in files if is_image_file(p) and not p.name.lower().startswith(_NOT_OBSERVATIONS)]
    if not images:
        return None
    maps: dict[str, Path] = {}
    for p in files:
        for prefix, name in _MIX_PREFIXES.items():
            if p.name.lower().startswith(prefix):
                maps.setdefault(name, p)
    masks = [p for p in files if p.name.lower().startswith("mask") and is_image_file(p)]
    return SceneFiles(folder.name.removesuffix(".data"), "ps_mix", tuple(images), normals[0],
                      masks[0] if masks else None, tuple(maps.items()), _TOLERANCE["ps_mix"])


_SCANNERS = {"ps_perp": _scan_ps_perp, "ps_wild": _scan_ps_wild, "ps_mix": _scan_ps_mix}


def _scan(folder: Path, layout: str) -> SceneFiles | None:
    for name in (SCENE_LAYOUTS if layout == "auto" else (layout,)):
        scene = _SCANNERS[name](folder)
        if scene is not None:
            return scene
    return None


def find_scenes(root: str | Path, layout: SceneLayout | Literal["auto"] = "auto") -> list[SceneFiles]:
    """Scenes under ``root``: the folder itself if it is a scene, else its immediate sub-folders (name order).

    ``layout="auto"`` classifies each folder (PS-Perp, then PS-Wild, then PS-Mix). Raises FileNotFoundError for a
    missing root and ValueError when no scene is found.
    """
    if layout != "auto" and layout not in _SCANNERS:
        raise ValueError(f"unknown layout {layout!r}; expected 'auto' or one of {', '.join(SCENE_LAYOUTS)}")
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such dataset folder")
    own = _scan(root, layout)
    if own is not None:
        return [own]
    folders = [d for d in sorted(root.iterdir()) if d.is_dir() and not d.name.startswith(".")]  # skip .partial/
    scenes = [s for s in (_scan(d, layout) for d in folders) if s is not None]
    if not scenes:
        raise ValueError(f"{root}: no {layout if layout != 'auto' else 'PS-Wild/PS-Mix/PS-Perp'} scene folders found")
    _logger.info("%s: %d scenes (%s)", root, len(scenes), ", ".join(sorted({s.layout for s in scenes})))
    return scenes


def detect_layout(root: str | Path) -> SceneLayout:
    """The layout of the first scene found under ``root``."""
    return find_scenes(root)[0].layout


def split_scenes(scenes: Sequence[SceneFiles], val_fraction: float, *, max_val: int | None = None,
                 seed: int = 0) -> tuple[list[SceneFiles], list[SceneFiles]]:
    """Seeded held-out split -> (train, val); ``round(val_fraction * n)`` scenes (capped at ``max_val``) go to val.

    A positive fraction holds out at least one scene when there are two or more.
    """
    n = len(scenes)
    num_val = round(val_fraction * n) if val_fraction > 0 else 0
    if val_fraction > 0 and n >= 2:
        num_val = max(num_val, 1)
    if max_val is not None:
        num_val = min(num_val, max_val)
    if num_val >= n and n:
        raise ValueError(f"a validation split of {num_val} leaves no training scene out of {n}")
    order = np.random.default_rng(derive_seed(seed, 0x5EED)).permutation(n)
    val_ids = set(order[:num_val].tolist())
    return ([s for i, s in enumerate(scenes) if i not in val_ids], [s for i, s in enumerate(scenes) if i in val_ids])


def derive_seed(*values: int) -> int:
    """A 63-bit seed from non-negative integers (``np.random.SeedSequence``), e.g. (run seed, epoch, position)."""
    state = np.random.SeedSequence([int(v) for v in values]).generate_state(1, np.uint64)[0]
    return int(state >> np.uint64(1))

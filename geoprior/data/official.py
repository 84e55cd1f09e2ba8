"""The official GeoUniPS/SDM-UniPS loader reproduced (``realdata.dataloader.load``), for comparison with its outputs.

:func:`load_official` reads one object folder as the official code does (its image list, its RNG use, its GT and
mask rules) and applies the official preprocessing of :mod:`geoprior.data.transforms`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geoprior.data.transforms import Roi, crop_and_resize, full_roi, mask_bounding_crop, max_normalise, working_size
from geoprior.io.images import PathLike, read_image_native
from geoprior.io.objects import object_mask, read_normal_gt

__all__ = ["OfficialData", "list_official_images", "load_official"]

_logger = logging.getLogger(__name__)


@dataclass
class OfficialData:
    """What the official loader produces for one object.

    images: [K, h, h, 3] float32, cropped, resized and max-normalised (not masked). mask: [h, h] bool.
    normal_gt: [H0, W0, 3] float32 unit normals at the original size (zeros if no GT file).
    roi: (r_s, r_e, c_s, c_e) (the whole image when not cropped). order: [K] indices into ``files``.
    files: the official sorted image list. full_hw: (H0, W0).
    """

    images: np.ndarray
    mask: np.ndarray
    normal_gt: np.ndarray
    roi: Roi
    order: np.ndarray
    files: list[Path]
    full_hw: tuple[int, int]

    @property
    def working_size(self) -> int:
        """The working size h."""
        return self.images.shape[1]


def list_official_images(folder: PathLike, prefix: str = "L") -> list[Path]:
    """The official image list: files matching ``{prefix}*`` whose name does not end in '.', 't' or 'x' (the
    ``L*[!.txt]`` glob), sorted. Non-image files can slip in; the loader then fails on them."""
    folder = Path(folder)
    return sorted(
        p for p in folder.iterdir()
        if p.name.startswith(prefix) and len(p.name) > len(prefix)
        and p.name[-1] not in ".tx" and not p.name.startswith(".") and p.is_file()
    )


def load_official(
    folder: PathLike,
    max_images: int | None = 4,
    seed: int | np.random.RandomState | None = None,
    *,
    margin: int = 8,
    max_res: int = 512,
    prefix: str = "L",
) -> OfficialData:
    """Reproduce the official loader (``realdata.dataloader.load``) for one object folder.

    RNG use matches ``np.random.seed(seed)`` before the official call, but on a private ``RandomState``:
    ``permutation(len(files))[:max_images]`` picks subset and order (skipped when ``max_images`` is None: all
    images, sorted), then ``rand(K)`` is drawn and discarded. Pass a RandomState to continue its stream.
    GT and mask: the names and rule :func:`geoprior.io.objects.read_ps_folder` uses too
    (:data:`~geoprior.io.objects.GT_NORMAL_FILES`, :func:`~geoprior.io.objects.object_mask`): ``normal.png``,
    ``normal.tif`` or ``gt_normal.png`` (official order, 2v/max - 1); its valid pixels form the mask unless
    ``mask.png`` exists. Without either, the mask is all ones and there is no crop. Two deliberate departures:
    ``Normal_gt.png`` is also found (last), and a colour ``mask.png`` is read as any channel > 0.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: no such object folder")
    rng = seed if isinstance(seed, np.random.RandomState) else np.random.RandomState(seed)
    files = list_official_images(folder, prefix)
    if not files:
        raise ValueError(f"{folder}: no '{prefix}*' images")
    order = rng.permutation(len(files))[:max_images] if max_images is not None else np.arange(len(files))

    natives = []
    for index in order:
        image = read_image_native(files[index])
        if natives and image.pixels.shape != natives[0].shape:
            raise ValueError(f"{files[index]}: size {image.pixels.shape[:2]} differs from the first image's "
                             f"{natives[0].shape[:2]}")
        natives.append(image.pixels)
    full_hw = natives[0].shape[:2]

    normal_gt, _ = read_normal_gt(folder, full_hw)
    mask, _ = object_mask(folder, full_hw, normal_gt)
    roi = mask_bounding_crop(mask, margin) if mask is not None else None
    roi = roi if roi is not None else full_roi(*full_hw)
    size = working_size(roi[1] - roi[0], roi[3] - roi[2], max_res)

    images, mask_small = crop_and_resize(natives, mask, roi, size)
    rng.rand(len(order))  # drawn and discarded by the official loader; keeps the RNG stream in step
    images = max_normalise(images, mask_small)
    _logger.info("%s: %d images, roi %s, working size %d", folder.name, len(order), roi, size)
    return OfficialData(
        images=images,
        mask=mask_small,
        normal_gt=normal_gt if normal_gt is not None else np.zeros((*full_hw, 3), np.float32),
        roi=roi,
        order=np.asarray(order, dtype=np.int64),
        files=files,
        full_hw=full_hw,
    )

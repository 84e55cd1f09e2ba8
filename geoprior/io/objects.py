"""Readers for photometric-stereo objects on disk (see shared spec ``datasets.md``).

Every reader returns a :class:`PSObject` and only reads: nothing is modified, moved or deleted. All images of an
object must share their size and bit depth; a mismatch raises ``ValueError`` naming the offending file. A file a
reader takes (mask, GT, lights, ``filenames.txt``) whose name is there but which is not a readable file (a folder,
a broken link) is an error naming it, never read as absent; ``filenames.txt`` entries must lie inside the object
folder. :func:`input_fingerprint` hashes the contents of every file a reader takes.

Frames: normals and light directions are x right, y up, z toward the camera (DiLiGenT convention).
"""

from __future__ import annotations

import io
import json
import logging
import os
import re
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import Any, Literal

import numpy as np
import xxhash

from geoprior.io.digest import HASH_NAME, file_digest
from geoprior.io.images import IMAGE_EXTENSIONS, PathLike, is_image_file, read_image, read_mask_with_source
from geoprior.io.normal_maps import read_normal_file

__all__ = [
    "GT_NORMAL_FILES",
    "PSObject",
    "object_mask",
    "describe_object",
    "detect_format",
    "files_fingerprint",
    "input_fingerprint",
    "read_diligent",
    "read_image_files",
    "read_image_folder",
    "read_luces",
    "read_normal_gt",
    "read_object",
    "read_ps_folder",
]

_logger = logging.getLogger(__name__)

#: Ground-truth normal maps of an object folder, in order of preference, with their encoding: the official
#: GeoUniPS/SDM-UniPS loader's names first (``normal.png``, ``normal.tif``, ``gt_normal.png``; 2v/max - 1), then
#: DiLiGenT's ``Normal_gt.png`` (v/128 - 1), a geoprior extension. Used by :func:`read_ps_folder` and
#: :func:`geoprior.data.transforms.load_official` alike.
GT_NORMAL_FILES: tuple[tuple[str, Literal["offset", "diligent"]], ...] = (
    ("normal.png", "offset"), ("normal.tif", "offset"), ("gt_normal.png", "offset"), ("Normal_gt.png", "diligent"),
)

# Files that live next to the images but are never images of the stack.
_RESERVED_NAMES = frozenset(
    name.lower()
    for name in (
        "mask.png", "gt_normal.png", "Normal_gt.png", "normal.png", "normals.png", "normal.tif",
        "tiled.png", "error.png", "baseColor.tif", "roughness.tif", "metal.tif", "depth.exr",
    )
)

# Files next to the images that some reader takes (or that are harmless): never reported as ignored.
_COMPANION_NAMES = frozenset(
    ("light_directions.txt", "light_intensities.txt", "filenames.txt", "led_params.txt", "normal_gt.mat",
     "depth.npy", "scene.json")  # the last two: what ``geoprior render`` writes beside the images
)
_MAX_LISTED = 8


@dataclass
class PSObject:
    """One photometric-stereo object.

    images: [K, H, W, 3] float32 RGB; integer files divided by 255/65535 (in [0, 1]), float files as stored.
    mask: [H, W] bool or None. normal_gt: [H, W, 3] float32 unit normals (0 where unknown) or None.
    light_dirs: [K, 3] unit vectors or None. light_intensities: [K, 3] per-channel (R, G, B) scale or None.
    files: the K image paths, in stack order. bit_depth: 8, 16 or 32 (float). meta: format-specific extras.
    """

    name: str
    images: np.ndarray
    mask: np.ndarray | None = None
    normal_gt: np.ndarray | None = None
    light_dirs: np.ndarray | None = None
    light_intensities: np.ndarray | None = None
    files: list[Path] = field(default_factory=list)
    bit_depth: int = 8
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.images.ndim != 4 or self.images.shape[3] != 3:
            raise ValueError(f"{self.name}: images must be [K, H, W, 3], got {self.images.shape}")
        K, H, W, _ = self.images.shape
        if self.files and len(self.files) != K:
            raise ValueError(f"{self.name}: {len(self.files)} files for {K} images")
        if self.mask is not None and self.mask.shape != (H, W):
            raise ValueError(f"{self.name}: mask is {self.mask.shape}, images are {(H, W)}")
        if self.normal_gt is not None and self.normal_gt.shape != (H, W, 3):
            raise ValueError(f"{self.name}: normal_gt is {self.normal_gt.shape}, images are {(H, W)}")
        for label, value in (("light_dirs", self.light_dirs), ("light_intensities", self.light_intensities)):
            if value is not None and value.shape != (K, 3):
                raise ValueError(f"{self.name}: {label} is {value.shape}, expected {(K, 3)}")

    @property
    def num_images(self) -> int:
        return self.images.shape[0]

    @property
    def size(self) -> tuple[int, int]:
        """(H, W)."""
        return self.images.shape[1], self.images.shape[2]


# ----------------------------------------------------------------------------------------------------- helpers


def _natural_key(path: Path) -> list[Any]:
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", path.name)]


def _require_dir(path: PathLike) -> Path:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such folder")
    if not path.is_dir():
        raise ValueError(f"{path}: not a folder")
    return path


def _entry_kind(path: Path) -> str:
    """What a directory entry that is not a regular file is, for an error message."""
    if path.is_dir():
        return "a folder"
    if path.is_symlink() and not path.exists():
        return f"a broken link (to {os.readlink(path)})"
    return "not a regular file"


def _companion(path: Path) -> bool:
    """Whether a reader has ``path`` to read: True for a regular file (or a link to one), False when no entry of
    that name exists. An entry of that name that is not a readable file (a folder, a broken link) raises
    ValueError naming it: reading the object as if it were absent would silently drop a mask, GT or lights."""
    if path.is_file():
        return True
    if not os.path.lexists(path):
        return False
    raise ValueError(f"{path}: is {_entry_kind(path)}, not a readable file; replace or remove it (the object "
                     "would otherwise be read without it)")


def _read_text(path: Path) -> str:
    """The text of a companion file; ValueError naming it when it is not text."""
    try:
        return path.read_text()
    except UnicodeDecodeError as err:
        raise ValueError(f"{path}: not a text file ({err.reason} at byte {err.start})") from None


def _listed_files(folder: Path, list_file: Path) -> list[Path]:
    """The images a DiLiGenT ``filenames.txt`` lists, as ``folder / entry`` in list order.

    Each entry must name a file inside ``folder``: no absolute path, no ``..``, no link that leads out (checked
    on the resolved path). Raises ValueError naming the list file, the line and the entry, FileNotFoundError
    for a listed file that is missing."""
    root = folder.resolve()
    files = []
    for number, line in enumerate(_read_text(list_file).splitlines(), start=1):
        entry = line.strip()
        if not entry:
            continue
        where = f"{list_file}, line {number}: {entry!r}"
        posix, windows = PurePosixPath(entry), PureWindowsPath(entry)
        if posix.is_absolute() or windows.is_absolute() or windows.drive or ".." in posix.parts + windows.parts:
            raise ValueError(f"{where} is not a path inside the object folder (an absolute path or '..'); list "
                             "the images by their names relative to the folder")
        file = folder / entry
        resolved = file.resolve()
        if not resolved.is_relative_to(root):
            raise ValueError(f"{where} leads outside the object folder (to {resolved}, through a link); copy the "
                             "image into the folder")
        if not file.is_file():
            what = "missing" if not os.path.lexists(file) else _entry_kind(file)
            raise FileNotFoundError(f"{file}: listed in {list_file.name} (line {number}) but {what}")
        files.append(file)
    return files


def _report_unused(folder: Path, used: Sequence[Path], is_slot: Callable[[Path], bool], rule: str) -> None:
    """Say what a reader left out of ``folder``, so nothing is skipped without a word.

    An entry named like an image of the stack (``is_slot`` and an image suffix) that is not a readable file (a
    folder such as ``L07.png/``, a broken link) raises ValueError: the stack would silently lose that image. Any
    other entry that is neither used, a known companion file (mask, GT, lights) nor hidden is logged in one
    warning with the reason (``rule`` says why an image file is not a slot, e.g. "name does not start with 'L'").
    """
    taken = {p.name for p in used}
    ignored = []
    for entry in sorted(folder.iterdir()):
        name = entry.name
        if name in taken or name.startswith(".") or name.lower() in _RESERVED_NAMES | _COMPANION_NAMES:
            continue
        image_like = entry.suffix.lower() in IMAGE_EXTENSIONS
        if image_like and is_slot(entry) and not entry.is_file():
            raise ValueError(f"{entry}: named like one of the object's images but is {_entry_kind(entry)}; rename "
                             "or remove it "
                             "(without it the image set would silently lose this image)")
        if entry.is_dir():
            ignored.append(f"{name}/ (a folder)")
        elif image_like:
            ignored.append(f"{name} ({rule})")
        else:
            ignored.append(f"{name} (not an image suffix)")
    if ignored:
        more = f"; ... and {len(ignored) - _MAX_LISTED} more" if len(ignored) > _MAX_LISTED else ""
        _logger.warning("%s: ignored %d entr%s that %s not images of the object: %s%s", folder, len(ignored),
                        "y" if len(ignored) == 1 else "ies", "is" if len(ignored) == 1 else "are",
                        "; ".join(ignored[:_MAX_LISTED]), more)


def _kept(files: Sequence[Path], exclude: Collection[PathLike]) -> list[Path]:
    """``files`` less those that are one of ``exclude`` (however spelt: compared resolved)."""
    gone = {os.path.realpath(p) for p in exclude}
    return [p for p in files if os.path.realpath(p) not in gone] if gone else list(files)


def _read_stack(files: Sequence[Path], folder: Path) -> tuple[np.ndarray, int]:
    """Read images into [K, H, W, 3] float32; every file must match the first one's size and bit depth."""
    if not files:
        raise ValueError(f"{folder}: no images found")
    first = read_image(files[0])
    H, W, _ = first.pixels.shape
    stack = np.empty((len(files), H, W, 3), np.float32)
    stack[0] = first.pixels
    for k, file in enumerate(files[1:], start=1):
        image = read_image(file)
        if image.pixels.shape != (H, W, 3):
            raise ValueError(f"{file}: size {image.pixels.shape[:2]} differs from {files[0].name}'s {(H, W)}")
        if image.bit_depth != first.bit_depth:
            raise ValueError(f"{file}: bit depth {image.bit_depth} differs from {files[0].name}'s {first.bit_depth}")
        stack[k] = image.pixels
    return stack, first.bit_depth


def _read_matrix(path: Path, num_rows: int) -> np.ndarray:
    """Whitespace/comma separated text -> float32 [num_rows, 3]."""
    text = _read_text(path).replace(",", " ")
    try:
        values = np.loadtxt(io.StringIO(text), dtype=np.float64, ndmin=2)
    except ValueError as err:
        raise ValueError(f"{path}: not a numeric table ({err})") from err
    if values.shape != (num_rows, 3):
        raise ValueError(f"{path}: shape {values.shape}, expected {(num_rows, 3)} (one row per image)")
    if not np.isfinite(values).all():
        raise ValueError(f"{path}: holds NaN/Inf")
    return values.astype(np.float32)


def _rendered_lights(path: Path, files: Sequence[Path]) -> tuple[np.ndarray, np.ndarray] | None:
    """Calibrated (directions [K, 3], intensities [K, 3]) from a ``geoprior render`` ``scene.json`` when each of
    ``files`` was lit by one directional light (intensity times colour, per channel); None otherwise (point,
    environment or mixed lighting has no single direction per image) and for a file that is not such a record
    (another tool's ``scene.json``; a warning says so when it is not JSON at all)."""
    try:
        record = json.loads(_read_text(path))
    except (json.JSONDecodeError, ValueError) as err:
        _logger.warning("%s: not JSON (%s); the object is read without its lights", path, err)
        return None
    try:
        by_file = {image["file"]: image["lights"] for image in record["images"]}
        lights = [by_file[f.name] for f in files]
        if not all(len(image) == 1 and image[0]["type"] == "directional" for image in lights):
            return None
        dirs = np.array([image[0]["direction"] for image in lights], dtype=np.float64)
        intensities = np.array([np.multiply(image[0]["intensity"], image[0]["colour"]) for image in lights],
                               dtype=np.float64)
    except (OSError, ValueError, KeyError, TypeError, IndexError) as err:
        _logger.debug("%s: no calibrated lights in it (%s)", path, err)
        return None
    if dirs.shape != (len(files), 3) or intensities.shape != (len(files), 3) or not (
            np.isfinite(dirs).all() and np.isfinite(intensities).all()):
        return None
    return dirs.astype(np.float32), intensities.astype(np.float32)


def _optional_mask(path: Path, size: tuple[int, int]) -> np.ndarray | None:
    if not _companion(path):
        return None
    mask = read_mask_with_source(path).mask
    if mask.shape != size:
        raise ValueError(f"{path}: mask size {mask.shape} differs from the images' {size}")
    return mask


def read_normal_gt(folder: PathLike, size: tuple[int, int]) -> tuple[np.ndarray | None, str | None]:
    """The first of :data:`GT_NORMAL_FILES` present in ``folder`` -> (normals [H, W, 3] float32, file name), or
    (None, None) when there is none. ``size`` (H, W): the images' size, which the map must have."""
    for name, encoding in GT_NORMAL_FILES:
        if _companion(Path(folder) / name):
            return read_normal_file(Path(folder) / name, size, encoding), name
    return None, None


def object_mask(folder: PathLike, size: tuple[int, int],
                normal_gt: np.ndarray | None) -> tuple[np.ndarray | None, str | None]:
    """The official mask rule -> (mask [H, W] bool or None, what it came from).

    ``mask.png`` when present (read by :func:`~geoprior.io.images.read_mask_with_source`); otherwise the valid
    pixels of the GT normal map (| 1 - |n| | < 0.5), as the official loader derives it; otherwise None.
    """
    path = Path(folder) / "mask.png"
    if _companion(path):
        mask, source = read_mask_with_source(path)
        if mask.shape != size:
            raise ValueError(f"{path}: mask size {mask.shape} differs from the images' {size}")
        return mask, f"mask.png ({source})"
    if normal_gt is not None:
        mask = np.abs(1 - np.linalg.norm(normal_gt, axis=2)) < 0.5
        if mask.any():
            return mask, "valid pixels of the GT normal map"
    return None, None


def _read_normal_mat(path: Path, size: tuple[int, int]) -> np.ndarray | None:
    """DiLiGenT ``Normal_gt.mat`` (variable ``Normal_gt``) -> float32 [H, W, 3]; None if scipy is missing."""
    try:
        from scipy.io import loadmat  # optional dependency
    except ImportError:
        return None
    try:
        normals = loadmat(str(path))["Normal_gt"]
    except (KeyError, ValueError, OSError, NotImplementedError) as err:
        raise ValueError(f"{path}: cannot read variable 'Normal_gt' ({err})") from err
    if normals.shape != (*size, 3):
        raise ValueError(f"{path}: Normal_gt is {normals.shape}, expected {(*size, 3)}")
    return np.nan_to_num(normals.astype(np.float32))


# ----------------------------------------------------------------------------------------------------- readers


def read_ps_folder(path: PathLike, *, prefix: str = "L", exclude: Collection[PathLike] = ()) -> PSObject:
    """Read an SDM-UniPS/GeoUniPS object folder (``X.data/``).

    Images: files named ``{prefix}*`` with a real image suffix (``IMAGE_EXTENSIONS``, any case), sorted by name
    (the official ``L*[!.txt]`` glob also took ``L07.tiff.bak`` and dropped names ending in '.', 't' or 'x').
    GT normals: the first of :data:`GT_NORMAL_FILES` present (``normal.png``, ``normal.tif``, ``gt_normal.png``:
    the official loader's order, decoded 2v/max - 1; then ``Normal_gt.png``, DiLiGenT's v/128 - 1). Mask: the
    official rule of :func:`object_mask` (``mask.png``, else the GT's valid pixels); ``meta["mask_source"]`` says
    which. Optional ``light_directions.txt`` / ``light_intensities.txt``; without them, a ``geoprior render``
    scene whose images each have one directional light gives its lights from ``scene.json``.
    """
    folder = _require_dir(path)
    files = sorted(p for p in folder.iterdir() if p.name.startswith(prefix) and is_image_file(p))
    files = [p for p in files if p.name.lower() not in _RESERVED_NAMES]
    _report_unused(folder, files, lambda p: p.name.startswith(prefix), f"name does not start with {prefix!r}")
    files = _kept(files, exclude)
    images, bit_depth = _read_stack(files, folder)
    size = images.shape[1:3]
    normal_gt, normal_file = read_normal_gt(folder, size)
    mask, mask_source = object_mask(folder, size, normal_gt)
    lights = {
        key: _read_matrix(folder / name, len(files)) if _companion(folder / name) else None
        for key, name in (("dirs", "light_directions.txt"), ("intensities", "light_intensities.txt"))
    }
    if lights["dirs"] is None and _companion(folder / "scene.json"):
        rendered = _rendered_lights(folder / "scene.json", files)
        if rendered is not None:
            lights = {"dirs": rendered[0], "intensities": lights["intensities"]
                      if lights["intensities"] is not None else rendered[1]}
    return PSObject(
        name=folder.name.removesuffix(".data"),
        images=images,
        mask=mask,
        normal_gt=normal_gt,
        light_dirs=lights["dirs"],
        light_intensities=lights["intensities"],
        files=files,
        bit_depth=bit_depth,
        meta={"normal_file": normal_file, "mask_source": mask_source},
    )


def read_diligent(path: PathLike, *, normal_source: Literal["auto", "mat", "png"] = "auto",
                  exclude: Collection[PathLike] = ()) -> PSObject:
    """Read a DiLiGenT object folder ``pmsData/<obj>PNG`` (spec datasets.md 1.1).

    Images in ``filenames.txt`` order (16-bit RGB, /65535); ``light_directions.txt`` [K, 3] as given;
    ``light_intensities.txt`` [K, 3] with columns R, G, B; ``mask.png``. GT normals from ``Normal_gt.mat`` when
    scipy is installed (``normal_source="auto"``/``"mat"``), else ``Normal_gt.png`` decoded as v/128 - 1.
    Without the light files (an uncalibrated copy) the object is read the same way, with ``light_dirs`` None.
    """
    folder = _require_dir(path)
    list_file = folder / "filenames.txt"
    if not _companion(list_file):
        raise FileNotFoundError(f"{list_file}: missing (not a DiLiGenT object folder?)")
    files = _kept(_listed_files(folder, list_file), exclude)
    images, bit_depth = _read_stack(files, folder)
    size = images.shape[1:3]
    dirs_file = folder / "light_directions.txt"
    light_dirs = _read_matrix(dirs_file, len(files)) if _companion(dirs_file) else None
    intensities_file = folder / "light_intensities.txt"
    intensities = _read_matrix(intensities_file, len(files)) if _companion(intensities_file) else None

    if normal_source not in ("auto", "mat", "png"):
        raise ValueError(f"normal_source must be 'auto', 'mat' or 'png', got {normal_source!r}")
    mat_file, png_file = folder / "Normal_gt.mat", folder / "Normal_gt.png"
    normal_gt, normal_file = None, None
    has_mat, has_png = _companion(mat_file), _companion(png_file)
    if normal_source != "png" and has_mat:
        normal_gt = _read_normal_mat(mat_file, size)
        normal_file = mat_file.name if normal_gt is not None else None
    if normal_gt is None and normal_source == "mat":
        if has_mat:
            raise ImportError(f"{mat_file}: reading it needs scipy (pip install scipy)")
        raise FileNotFoundError(f"{mat_file}: missing")
    if normal_gt is None and has_png:
        normal_gt = read_normal_file(png_file, size, "diligent")
        normal_file = png_file.name
    mask = _optional_mask(folder / "mask.png", size)
    return PSObject(
        name=folder.name.removesuffix("PNG"),
        images=images,
        mask=mask,
        normal_gt=normal_gt,
        light_dirs=light_dirs,
        light_intensities=intensities,
        files=files,
        bit_depth=bit_depth,
        meta={"normal_file": normal_file, "mask_source": "mask.png" if mask is not None else None},
    )


def _read_led_params(path: Path) -> dict[str, Any]:
    """LUCES ``led_params.txt``: header line, camera line, then one numeric line per LED (layout unverified)."""
    lines = [line.split() for line in _read_text(path).splitlines() if line.strip()]
    try:
        camera = [float(v) for v in lines[1]]
        leds = [[float(v) for v in line] for line in lines[2:]]
    except (IndexError, ValueError) as err:
        raise ValueError(f"{path}: not a LUCES led_params file ({err})") from err
    return {"camera": camera, "leds": leds}


def read_luces(path: PathLike, *, exclude: Collection[PathLike] = ()) -> PSObject:
    """Read a LUCES object folder: ``01.png … 52.png`` (16-bit), ``mask.png``, ``normals.png`` (16-bit, decoded
    2v/65535 - 1, which is already the DiLiGenT frame) and ``led_params.txt`` (raw numbers in ``meta``; near-field
    LEDs, so ``light_dirs`` stays None)."""
    folder = _require_dir(path)
    files = sorted((p for p in folder.iterdir() if is_image_file(p) and p.stem.isdigit()), key=_natural_key)
    _report_unused(folder, files, lambda p: p.stem.isdigit(), "name is not a number")
    files = _kept(files, exclude)
    images, bit_depth = _read_stack(files, folder)
    size = images.shape[1:3]
    normal_file = folder / "normals.png"
    params_file = folder / "led_params.txt"
    return PSObject(
        name=folder.name,
        images=images,
        mask=_optional_mask(folder / "mask.png", size),
        normal_gt=read_normal_file(normal_file, size, "offset") if _companion(normal_file) else None,
        files=files,
        bit_depth=bit_depth,
        meta={"led_params": _read_led_params(params_file)} if _companion(params_file) else {},
    )


def read_image_folder(path: PathLike, *, exclude: Collection[PathLike] = ()) -> PSObject:
    """Read every image file of a folder (natural sort; mask/normal/preview names excluded), an optional
    ``mask.png`` and, when present, a GT normal map of :data:`GT_NORMAL_FILES` (a file this reader knows is never
    dropped). No lights."""
    folder = _require_dir(path)
    files = sorted(
        (p for p in folder.iterdir() if is_image_file(p) and p.name.lower() not in _RESERVED_NAMES), key=_natural_key
    )
    _report_unused(folder, files, lambda p: True, "")
    files = _kept(files, exclude)
    images, bit_depth = _read_stack(files, folder)
    size = images.shape[1:3]
    normal_gt, normal_file = read_normal_gt(folder, size)
    mask, mask_source = object_mask(folder, size, normal_gt)
    return PSObject(
        name=folder.name,
        images=images,
        mask=mask,
        normal_gt=normal_gt,
        files=files,
        bit_depth=bit_depth,
        meta={"normal_file": normal_file, "mask_source": mask_source},
    )


def describe_object(obj: PSObject, kind: str) -> str:
    """One line saying which files of an object were read as what, e.g. for ``read_object``'s log."""
    parts = [f"read as {kind}: {obj.num_images} image(s)"]
    parts.append(f"mask from {obj.meta.get('mask_source') or 'none'}")
    parts.append(f"GT normals from {obj.meta.get('normal_file') or 'none'}")
    parts.append("calibrated lights" if obj.light_dirs is not None else "no lights (uncalibrated)")
    return f"{obj.name}: " + ", ".join(parts)


def input_fingerprint(path: PathLike) -> dict[str, Any]:
    """The identity of an object folder's input: its resolved path and a digest of the name, size and content
    hash (:func:`~geoprior.io.digest.file_digest`) of every file a reader may take: those at its top level (images
    and known companions; hidden files and unrelated suffixes are left out) and the images its ``filenames.txt``
    lists in sub-folders. A file replaced by another, whatever its size and times, changes it; times alone do not.
    Raises what the reader would for a ``filenames.txt`` entry outside the folder."""
    folder = Path(path).resolve()
    taken: dict[str, Path] = {}
    for entry in sorted(folder.iterdir()):
        name = entry.name
        known = name.lower() in _RESERVED_NAMES | _COMPANION_NAMES or entry.suffix.lower() in IMAGE_EXTENSIONS
        if not name.startswith(".") and known and entry.is_file():
            taken[name] = entry
    if _companion(folder / "filenames.txt"):
        taken.update((file.relative_to(folder).as_posix(), file) for file in _listed_files(folder,
                                                                                           folder / "filenames.txt"))
    return {"path": str(folder), **_files_digest(taken)}


def _files_digest(taken: dict[str, Path]) -> dict[str, Any]:
    digest = xxhash.xxh3_128()
    for name in sorted(taken):
        digest.update(f"{name}\0{taken[name].stat().st_size}\0{file_digest(taken[name])}\n".encode())
    return {"files": len(taken), "digest": f"{HASH_NAME}:{digest.hexdigest()}"}


def files_fingerprint(files: Sequence[Path], source: str) -> dict[str, Any]:
    """The identity of an object given as a list of image files (``source``: where the list came from, e.g. an
    SfMData file and pose): the list's resolved paths, in order, and a digest of their contents."""
    resolved = [Path(f).resolve() for f in files]
    return {"path": source, **_files_digest({f"{k:06d}:{f}": f for k, f in enumerate(resolved)})}


def read_image_files(files: Sequence[PathLike], name: str, *, exclude: Collection[PathLike] = ()) -> PSObject:
    """An object from an explicit list of image files (all one size and bit depth), in that order, less
    ``exclude``; no mask, GT or lights (the whole frame is the object)."""
    paths = _kept([Path(f) for f in files], exclude)
    for path in paths:
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such image file ({name})")
    images, bit_depth = _read_stack(paths, Path(name))
    return PSObject(name=name, images=images, files=paths, bit_depth=bit_depth,
                    meta={"normal_file": None, "mask_source": None})


def detect_format(path: PathLike) -> Literal["diligent", "luces", "ps_folder", "image_folder"]:
    """Guess an object folder's format from the files it holds (a DiLiGenT ``filenames.txt`` with or without
    the light files, LUCES ``led_params.txt``, official ``L*`` images or ``.data``, else a plain image folder)."""
    folder = _require_dir(path)
    if _companion(folder / "filenames.txt"):
        return "diligent"
    if _companion(folder / "led_params.txt"):
        return "luces"
    if folder.name.endswith(".data") or any(p.name.startswith("L") and is_image_file(p) for p in folder.iterdir()):
        return "ps_folder"
    return "image_folder"


def read_object(path: PathLike, *, exclude: Collection[PathLike] = ()) -> PSObject:
    """Read an object folder in whichever supported format it is (see :func:`detect_format`). ``exclude``: files
    its reader would take as images that are not (a dark frame kept beside them): left out before anything is
    read, light rows included (a light file then lists the images left)."""
    readers = {
        "diligent": read_diligent,
        "luces": read_luces,
        "ps_folder": read_ps_folder,
        "image_folder": read_image_folder,
    }
    kind = detect_format(path)
    obj = readers[kind](path, exclude=exclude)
    obj.meta["format"] = kind
    _logger.info("%s", describe_object(obj, kind))
    return obj

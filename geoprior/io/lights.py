"""Light files in and out: RTI ``.lp``, AliceVision's lights JSON, DiLiGenT's light files; matching them to images.

Every reader returns a :class:`LightSet` in geoprior's frame (x right, y up, z toward the camera: DiLiGenT's).
Where a format names the image each light belongs to (``.lp``, AliceVision's JSON keyed by name) lights are matched
to images by file name; otherwise (DiLiGenT's text files, AliceVision's list of lights) by order. An image without
a light, a light without an image and a count that differs are errors that name the file.

Sources (the readers follow these, cited at each one):

- RTI ``.lp`` (RTIBuilder, relight): ``cnr-isti-vclab/relight`` ``src/lp.cpp`` ``parseLP``: first line the count
  N, then N lines ``filename x y z`` (whitespace-separated; a direction that is not of zero length). The axes are
  x right, y up, z toward the viewer: relight computes them from its sphere so (``src/sphere.cpp``,
  ``Sphere::computeDirections``: x = (column - centre) / radius, y = -(row - centre) / radius, "inverted y", z =
  sqrt(1 - x^2 - y^2) >= 0), and AliceVision reads a ``.lp`` into its OpenCV camera frame as (x, -y, -z)
  (``alicevision/AliceVision`` ``src/aliceVision/photometricStereo/photometricDataIO.cpp``,
  ``buildLightMatFromLP``); our frame as it stands. File names are compared without their folder
  (RTIBuilder writes full paths) and without case, as AliceVision does (``boost::algorithm::iequals``).
- AliceVision's lights JSON: ``{"lights": [{"viewId" | "lightId": ..., "type": "directional", "direction":
  [x, y, z], "intensity": [r, g, b]}, ...]}`` as ``writeJSON`` writes it
  (``src/aliceVision/lightingEstimation/lightingCalibration.cpp``), in AliceVision's camera frame, OpenCV's (x
  right, y down, z forward: its sphere normals have n_z = -sqrt(1 - x^2 - y^2)), so a direction is (x, -y, -z)
  here. View ids are SfMData's, which we do not have, so a list is matched by order. The older layout ``{"lights":
  {"<name>": {"direction": ..., "intensity": ...}}}`` is matched by name: the light whose name the image's stem
  contains, without case (``photometricDataIO.cpp``, ``buildLightMatFromJSON`` over an image list).
- DiLiGenT: ``light_directions.txt`` (N rows x y z, our frame) and ``light_intensities.txt`` beside it (N rows r g
  b), in ``filenames.txt`` order.

Writing (the lights the shading stage recovers): :func:`write_lights_json` (direction, relative intensity and
ambient per image) and :func:`write_lp` (RTI's list), from light vectors [K, 3] (direction x intensity, NaN for an
image without a light) in geoprior's frame, written in the frame asked for; intensities relative (their mean over
the images with a light is 1); ``.lp`` leaves out images without a light (N counts the lines written).
"""

from __future__ import annotations

import io
import json
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from geoprior.frames import Frame, convert_frame
from geoprior.io.atomic import atomic_write_text
from geoprior.io.digest import file_digest
from geoprior.io.images import PathLike
from geoprior.io.objects import PSObject

__all__ = ["LIGHT_FORMATS", "LightSet", "lights_for_object", "lights_record", "match_lights", "read_diligent_lights",
           "read_lights", "read_lights_json", "read_lp", "write_lights_json", "write_lp"]

LightFormat = Literal["lp", "alicevision", "diligent"]
#: The formats :func:`read_lights` tells apart: by suffix (``.lp``, ``.json``), else DiLiGenT's text file.
LIGHT_FORMATS: tuple[LightFormat, ...] = ("lp", "alicevision", "diligent")


@dataclass(frozen=True)
class LightSet:
    """Calibrated lights read from ``files``: directions [N, 3] float64 unit (x right, y up, z toward the camera),
    intensities [N, 3] float64 per channel (R, G, B) or None (all 1), names: for each light, the image it belongs
    to (None: matched by order), format: which reader."""

    directions: np.ndarray
    intensities: np.ndarray | None
    names: tuple[str, ...] | None
    format: LightFormat
    files: tuple[Path, ...]

    def __len__(self) -> int:
        return len(self.directions)

    def identity(self) -> dict[str, object]:
        """What a result made with these lights depends on: the format and the content hash of each file read."""
        return {"format": self.format, "files": [{"name": f.name, "digest": file_digest(f)} for f in self.files]}


def _text(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: cannot be read as a lights file ({getattr(err, 'strerror', None) or err})") from None


def _unit_rows(directions: np.ndarray, path: Path, labels: Sequence[str]) -> np.ndarray:
    """Rows scaled to unit length; a zero, NaN or infinite row is an error naming its light."""
    norms = np.linalg.norm(directions, axis=1)
    bad = [labels[i] for i in np.flatnonzero(~np.isfinite(norms) | (norms < 1e-4))]
    if bad:
        raise ValueError(f"{path}: light direction of zero length or not finite: {', '.join(bad[:4])}")
    return directions / norms[:, None]


def read_lp(path: str | Path) -> LightSet:
    """An RTI ``.lp`` file: N, then N lines ``filename x y z`` (relight's ``src/lp.cpp`` ``parseLP``; axes in the
    module docstring). Names are kept without their folder (``/`` or ``\\``)."""
    path = Path(path)
    lines = [line.strip() for line in _text(path).splitlines()]
    lines = [line for line in lines if line]
    try:
        count = int(lines[0]) if lines else 0
    except ValueError:
        count = 0
    if count <= 0:
        raise ValueError(f"{path}: not an .lp file: its first line must be the number of lights, got "
                         f"{lines[0] if lines else 'nothing'!r}")
    if len(lines) - 1 != count:
        raise ValueError(f"{path}: says {count} lights on its first line but has {len(lines) - 1} light lines")
    names, rows = [], []
    for number, line in enumerate(lines[1:], start=2):
        tokens = line.split()
        try:
            if len(tokens) != 4:
                raise ValueError
            rows.append([float(t) for t in tokens[1:]])
        except ValueError:
            raise ValueError(f"{path}, line {number}: expected 'filename x y z', got {line!r}") from None
        names.append(tokens[0].replace("\\", "/").rsplit("/", 1)[-1])
    directions = _unit_rows(np.asarray(rows, dtype=np.float64), path, names)
    return LightSet(directions, None, tuple(names), "lp", (path,))


def _json_light(entry: object, path: Path, label: str) -> tuple[list[float], list[float] | None]:
    """(direction [3], intensity [3] or None) of one AliceVision light entry."""
    if not isinstance(entry, dict) or "direction" not in entry:
        raise ValueError(f"{path}: light {label} has no 'direction'")
    kind = entry.get("type", "directional")
    if kind != "directional":
        raise ValueError(f"{path}: light {label} is of type {kind!r}; only directional lights are read")
    try:
        direction = [float(v) for v in entry["direction"]][:3]
        intensity = entry.get("intensity")
        if intensity is not None:
            intensity = [float(v) for v in intensity] if isinstance(intensity, list) else [float(intensity)] * 3
    except (TypeError, ValueError):
        raise ValueError(f"{path}: light {label}: 'direction' / 'intensity' must be numbers") from None
    if len(direction) != 3 or (intensity is not None and len(intensity) != 3):
        raise ValueError(f"{path}: light {label}: expected a 3-vector 'direction' and 3 'intensity' values")
    return direction, intensity


def read_lights_json(path: str | Path) -> LightSet:
    """AliceVision's lights JSON (``lightingCalibration.cpp`` ``writeJSON``; the older name-keyed layout of
    ``photometricDataIO.cpp``), directions taken from its OpenCV camera frame into ours."""
    path = Path(path)
    try:
        record = json.loads(_text(path))
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: not JSON ({err})") from None
    lights = record.get("lights") if isinstance(record, dict) else None
    if isinstance(lights, list):
        labels = [str(entry.get("viewId", entry.get("lightId", i))) if isinstance(entry, dict) else str(i)
                  for i, entry in enumerate(lights)]
        entries, names = list(zip(lights, labels)), None
    elif isinstance(lights, dict):
        entries, names = [(value, key) for key, value in lights.items()], tuple(lights)
    else:
        raise ValueError(f"{path}: not an AliceVision lights file: no 'lights' list or object")
    if not entries:
        raise ValueError(f"{path}: holds no lights")
    parsed = [_json_light(entry, path, label) for entry, label in entries]
    given = [intensity is not None for _, intensity in parsed]
    if any(given) and not all(given):
        raise ValueError(f"{path}: some lights have an 'intensity' and some do not")
    directions = convert_frame(np.asarray([d for d, _ in parsed], dtype=np.float64), "opencv", "diligent")
    directions = _unit_rows(directions, path, [label for _, label in entries])
    intensities = np.asarray([i for _, i in parsed], dtype=np.float64) if all(given) else None
    return LightSet(directions, intensities, names, "alicevision", (path,))


def _matrix(path: Path) -> np.ndarray:
    try:
        values = np.loadtxt(io.StringIO(_text(path).replace(",", " ")), dtype=np.float64, ndmin=2)
    except ValueError as err:
        raise ValueError(f"{path}: not a numeric table ({err})") from None
    if values.ndim != 2 or values.shape[1] != 3 or not len(values):
        raise ValueError(f"{path}: expected one row of 3 numbers per image, got shape {values.shape}")
    if not np.isfinite(values).all():
        raise ValueError(f"{path}: holds NaN/Inf")
    return values


def read_diligent_lights(path: str | Path) -> LightSet:
    """DiLiGenT's ``light_directions.txt`` (N rows x y z, our frame), with ``light_intensities.txt`` (N rows r g
    b) when it lies beside it; matched by order (``filenames.txt``'s)."""
    path = Path(path)
    directions = _matrix(path)
    directions = _unit_rows(directions, path, [f"row {i + 1}" for i in range(len(directions))])
    beside = path.with_name("light_intensities.txt")
    intensities, files = None, (path,)
    if beside.is_file() and beside != path:
        intensities, files = _matrix(beside), (path, beside)
        if len(intensities) != len(directions):
            raise ValueError(f"{beside}: {len(intensities)} rows for the {len(directions)} lights of {path.name}")
    return LightSet(directions, intensities, None, "diligent", files)


def read_lights(path: str | Path) -> LightSet:
    """The lights file ``path``: ``.lp`` (:func:`read_lp`), ``.json`` (:func:`read_lights_json`), else DiLiGenT's
    ``light_directions.txt`` (:func:`read_diligent_lights`). FileNotFoundError / ValueError name the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such lights file" if not path.exists() else f"{path}: not a file")
    suffix = path.suffix.lower()
    if suffix == ".lp":
        return read_lp(path)
    if suffix == ".json":
        return read_lights_json(path)
    return read_diligent_lights(path)


def _match_by_name(lights: LightSet, files: Sequence[Path]) -> np.ndarray:
    """For each image, the index of its light: ``.lp`` by file name, the JSON's named lights by a name its stem
    contains (an exact stem first), without case."""
    assert lights.names is not None
    source = lights.files[0]
    keys = [n.lower() for n in lights.names]
    repeated = sorted({n for n in keys if keys.count(n) > 1})
    if repeated:
        raise ValueError(f"{source}: more than one light for {', '.join(repeated[:4])}")
    order, missing, ambiguous = [], [], []
    for file in files:
        if lights.format == "lp":
            found = [i for i, key in enumerate(keys) if key == file.name.lower()]
        else:
            stem = file.stem.lower()
            found = [i for i, key in enumerate(keys) if key == stem] or [i for i, k in enumerate(keys) if k in stem]
        if not found:
            missing.append(file.name)
        elif len(found) > 1:
            ambiguous.append(f"{file.name} ({', '.join(lights.names[i] for i in found)})")
        else:
            order.append(found[0])
    if missing or ambiguous:
        parts = ([f"no light for {', '.join(missing[:6])}"] if missing else []) + (
            [f"more than one light matches {'; '.join(ambiguous[:4])}"] if ambiguous else [])
        raise ValueError(f"{source}: {'; '.join(parts)}")
    unused = sorted(set(range(len(keys))) - set(order))
    if unused:
        raise ValueError(f"{source}: {len(unused)} light(s) match no image of the object: "
                         f"{', '.join(lights.names[i] for i in unused[:6])}")
    return np.asarray(order, dtype=np.int64)


def match_lights(lights: LightSet, files: Sequence[Path]) -> tuple[np.ndarray, np.ndarray | None]:
    """(directions [K, 3], intensities [K, 3] or None) for the K images ``files``, in their order: by name where
    the format names images, else by order (the counts must agree). ValueError names the lights file."""
    if lights.names is not None:
        index = _match_by_name(lights, files)
    else:
        if len(lights) != len(files):
            raise ValueError(f"{lights.files[0]}: {len(lights)} lights for {len(files)} images (matched by order, "
                             "so the counts must agree)")
        index = np.arange(len(files))
    intensities = lights.intensities[index] if lights.intensities is not None else None
    return lights.directions[index], intensities


def lights_for_object(obj: PSObject, lights: LightSet | Literal["object"]) -> PSObject:
    """``obj`` with its light directions and intensities taken from ``lights`` ("object": its own light files,
    which must be there). The images' order is the object's."""
    if isinstance(lights, str):
        if lights != "object":
            raise ValueError(f"lights must be a LightSet or 'object', got {lights!r}")
        if obj.light_dirs is None:
            raise ValueError(f"{obj.name}: --lights object, but the object has no light_directions.txt")
        return obj
    if not obj.files:
        raise ValueError(f"{obj.name}: the images have no file names to match the lights of {lights.files[0]} to")
    directions, intensities = match_lights(lights, obj.files)
    return replace(obj, light_dirs=directions.astype(np.float32),
                   light_intensities=None if intensities is None else intensities.astype(np.float32))


def _check(lights: np.ndarray, names: Sequence[str]) -> np.ndarray:
    lights = np.asarray(lights, dtype=np.float64)
    if lights.ndim != 2 or lights.shape[1] != 3 or len(lights) != len(names):
        raise ValueError(f"lights must be [K, 3] with one name per row, got {lights.shape} for {len(names)} names")
    return lights


def lights_record(lights: np.ndarray, names: Sequence[str], *, frame: Frame = "diligent",
                  ambient: np.ndarray | None = None) -> dict[str, Any]:
    """The content of ``lights.json`` for light vectors [K, 3] (geoprior's frame) of the images ``names`` [K]:
    {"frame", "intensity_scale": "relative ...", "images": [{"file", "direction" [3] unit (None without a
    light), "intensity", "ambient"}]}; ``ambient`` [K] in the same units as the intensities (None: not fitted)."""
    lights = _check(lights, names)
    found = np.isfinite(lights).all(axis=1) & (np.linalg.norm(np.nan_to_num(lights), axis=1) > 0)
    norms = np.linalg.norm(np.where(found[:, None], lights, 0.0), axis=1)
    scale = float(norms[found].mean()) if found.any() else 1.0
    directions = convert_frame(np.where(found[:, None], lights / np.maximum(norms, 1e-12)[:, None], 0.0),
                               "diligent", frame)
    rows = []
    for k, name in enumerate(names):
        rows.append({"file": str(name),
                     "direction": [float(v) for v in directions[k]] if found[k] else None,
                     "intensity": float(norms[k] / scale) if found[k] else None,
                     "ambient": float(ambient[k] / scale) if ambient is not None and np.isfinite(ambient[k])
                     else None})
    return {"frame": frame, "intensity_scale": "relative: the mean intensity over the images with a light is 1",
            "images": rows}


def write_lights_json(path: PathLike, lights: np.ndarray, names: Sequence[str], *, frame: Frame = "diligent",
                      ambient: np.ndarray | None = None, overwrite: bool = False) -> Path:
    """Write :func:`lights_record` to ``path`` atomically; returns the path."""
    record = lights_record(lights, names, frame=frame, ambient=ambient)
    return atomic_write_text(path, json.dumps(record, indent=2) + "\n", overwrite=overwrite)


def write_lp(path: PathLike, lights: np.ndarray, names: Sequence[str], *, frame: Frame = "diligent",
             overwrite: bool = False) -> Path:
    """Write RTI's ``.lp`` list to ``path`` atomically: N, then ``filename x y z`` (unit direction in ``frame``)
    for each of the N images with a light; returns the path."""
    lights = _check(lights, names)
    found = np.isfinite(lights).all(axis=1) & (np.linalg.norm(np.nan_to_num(lights), axis=1) > 0)
    directions = convert_frame(lights[found] / np.linalg.norm(lights[found], axis=1, keepdims=True), "diligent",
                               frame)
    chosen = [str(name) for name, ok in zip(names, found) if ok]
    if any(any(c.isspace() for c in name) for name in chosen):
        raise ValueError("an .lp file separates fields by spaces: image names must not contain white space")
    lines = [str(len(chosen))] + [f"{name} {x:.6f} {y:.6f} {z:.6f}" for name, (x, y, z) in zip(chosen, directions)]
    return atomic_write_text(path, "\n".join(lines) + "\n", overwrite=overwrite)

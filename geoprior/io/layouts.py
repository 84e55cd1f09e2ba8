"""Output layouts of a predicted normal map: which files, names, encodings, frames and backgrounds each tool reads.

- ``ours`` (default): ``normal.png`` (8-bit) [+ ``normal16.png``, ``normal.exr``, ``normal.npy`` on request],
  ``mask.png``, ``albedo.png`` [+ ``albedo.exr``] when an albedo is given; DiLiGenT frame by default.
- ``meshroom-plugin`` and ``alicevision``: the files of Meshroom's two photometric-stereo writers, the meshroomHub
  nodes and AliceVision's own node (:mod:`geoprior.io.meshroom` says which file and function each follows);
  ``meshroom`` is another name for ``meshroom-plugin`` (the nodes of meshroomHub, which it followed from the
  start; since issue 36 with their truncated PNG16 encoding, background 32767).
- ``rnb-neus2``: RNb-NeuS2's data folder (README "Data Convention" and ``tests/synthetic_scene.py`` of
  github.com/RobinBruneau/RNb-NeuS2): ``normal/<view>.png`` (16-bit ``round((n + 1) / 2 * 65535)``, RGB = x, y, z,
  0 outside the mask), ``mask/<view>.png`` (8-bit 0 / 255), optional ``albedo/<view>.png`` (16-bit), camera frame
  with OpenGL axes (the only frame it reads). One predicted object is one view; the three folders sit in the
  output root, beside the per-object folders. RNb-NeuS2's loader (``rnb_neus2/dataloaders/rnb_loader.py``) takes
  the digit count from the first file name of ``normal/`` and opens ``"{:0{n}d}.png".format(i, n=n)`` for camera
  i = 0 ... of ``cameras.npz``, so ``geoprior predict`` names view i by its index in view order (``000.png``, ...;
  :func:`geoprior.cli.predict.view_names`) and copies the user's ``cameras.npz`` beside them (``--cameras``).
- ``bini``: what the bilateral normal integration script of Cao et al. reads from one folder
  (``bilateral_normal_integration_numpy.py`` / ``_cpu.py`` of github.com/xucao-42/bilateral_normal_integration, the
  ``__main__`` block): ``normal_map.png`` (16-bit ``round((n + 1) / 2 * 65535)``, RGB = x, y, z, read back as
  ``/ 65535 * 2 - 1``), ``mask.png`` (8-bit 0 / 255, read as non-zero), ``K.txt`` (the 3 x 3 pixel intrinsics,
  ``np.loadtxt``) when the camera is known (the script runs perspective exactly when it is there); normals in its
  input frame, OpenGL axes (red = right, green = up, blue = toward the viewer), ``albedo.png`` beside them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geoprior.frames import FRAMES, Frame
from geoprior.io.atomic import atomic_write_text
from geoprior.io.images import write_albedo, write_mask
from geoprior.io.meshroom import write_meshroom_files
from geoprior.io.normal_maps import write_normal_exr, write_normal_npy, write_normal_png

__all__ = ["LAYOUTS", "Layout", "layout_frame", "write_intrinsics_matrix", "write_layout"]


@dataclass(frozen=True)
class Layout:
    """A layout: its default frame, the frames it accepts, where its convention is documented, the folders it shares
    between objects in the output root (an object of such a name is refused) and the suffixes its file names add to
    an object's name."""

    name: str
    frame: str
    frames: tuple[str, ...]
    source: str
    shared_folders: tuple[str, ...] = ()
    name_suffixes: tuple[str, ...] = ()


_MESHROOM_SUFFIXES = ("_normals.png", "_normals.exr", "_normals_w.exr", "_normals_w.png", "_mask.png", "_albedo.png",
                      "_albedo.exr")

LAYOUTS: dict[str, Layout] = {
    "ours": Layout("ours", "diligent", tuple(FRAMES), "geoprior (README, 'Outputs')"),
    "meshroom-plugin": Layout("meshroom-plugin", "opengl", ("opengl", "opencv"),
                              "meshroomHub/mrSDMUniPS meshroom/SDM-UniPS/SDM-UniPS.py node outputs",
                              name_suffixes=_MESHROOM_SUFFIXES),
    "meshroom": Layout("meshroom", "opengl", ("opengl", "opencv"), "= meshroom-plugin (meshroomHub nodes)",
                       name_suffixes=_MESHROOM_SUFFIXES),
    "alicevision": Layout("alicevision", "opencv", ("opencv",),
                          "alicevision/AliceVision src/aliceVision/photometricStereo/photometricDataIO.cpp "
                          "writePSResults", name_suffixes=_MESHROOM_SUFFIXES),
    "rnb-neus2": Layout("rnb-neus2", "opengl", ("opengl", "diligent"),
                        "RobinBruneau/RNb-NeuS2 README 'Data Convention', tests/synthetic_scene.py",
                        shared_folders=("normal", "mask", "albedo", "cameras.npz")),
    "bini": Layout("bini", "opengl", ("opengl", "diligent"),
                   "xucao-42/bilateral_normal_integration, __main__ of bilateral_normal_integration_numpy.py"),
}


def layout_frame(layout: str, frame: str | None = None) -> str:
    """The frame files of ``layout`` are written in: ``frame`` if it accepts it, else its default (``frame`` None).
    Raises ValueError for an unknown layout or a frame the layout's tool does not read."""
    if layout not in LAYOUTS:
        raise ValueError(f"unknown layout {layout!r}; known: {', '.join(LAYOUTS)}")
    spec = LAYOUTS[layout]
    if frame is None:
        return spec.frame
    if frame not in FRAMES:
        raise ValueError(f"unknown camera frame {frame!r}; known: {', '.join(FRAMES)}")
    if frame not in spec.frames:
        raise ValueError(f"layout {layout!r} is read in the {' or '.join(spec.frames)} frame, not {frame!r} "
                         f"({spec.source})")
    return frame


def write_intrinsics_matrix(path: str | Path, matrix: np.ndarray, *, overwrite: bool = False) -> Path:
    """A 3 x 3 pixel intrinsics matrix as text, three rows of three numbers (``np.loadtxt`` reads it)."""
    matrix = np.asarray(matrix, dtype=np.float64).reshape(3, 3)
    text = "\n".join(" ".join(f"{v:.17g}" for v in row) for row in matrix) + "\n"
    return atomic_write_text(path, text, overwrite=overwrite)


def write_layout(
    folder: str | Path,
    view: str,
    normals: np.ndarray,
    mask: np.ndarray,
    *,
    layout: str = "ours",
    frame: Frame | None = None,
    formats: Sequence[str] = (),
    albedo: np.ndarray | None = None,
    root: str | Path | None = None,
    overwrite: bool = False,
    intrinsics: np.ndarray | None = None,
    rotation: np.ndarray | None = None,
) -> list[str]:
    """Write one object's normals [H, W, 3] (geoprior's frame), mask [H, W] bool and optional linear albedo
    [H, W, 3] in ``layout`` (module docstring) -> the written paths, relative to ``folder``.

    folder: the object's output folder (may be a staging folder). view: the object's name. formats: extra
    normal formats of ``ours`` / ``meshroom`` ("png16", "exr", "npy"). root: where ``rnb-neus2``'s normal/, mask/
    and albedo/ go (default: ``folder``'s parent); its files are listed as ``../normal/<view>.png`` etc. when root
    is that parent; the Meshroom layouts write into root when it is given (one flat folder, as the nodes do).
    intrinsics: the camera's 3 x 3 pixel matrix, written as ``K.txt`` by ``bini``. rotation: the SfMData pose's
    world -> camera rotation [3, 3], for the Meshroom layouts' world-frame normals.
    """
    folder = Path(folder)
    used = layout_frame(layout, frame)
    written: list[Path] = []
    if layout == "ours":
        written.append(write_normal_png(folder / "normal.png", normals, 8, mask=mask, frame=used))
        if "png16" in formats:
            written.append(write_normal_png(folder / "normal16.png", normals, 16, mask=mask, frame=used))
        if "exr" in formats:
            written.append(write_normal_exr(folder / "normal.exr", normals, mask=mask, frame=used))
        if "npy" in formats:
            written.append(write_normal_npy(folder / "normal.npy", normals, mask=mask, frame=used))
        written.append(write_mask(folder / "mask.png", mask))
        if albedo is not None:
            written.append(write_albedo(folder / "albedo.png", albedo, mask))
            if "exr" in formats:
                written.append(write_albedo(folder / "albedo.exr", albedo, mask))
    elif layout == "bini":
        written.append(write_normal_png(folder / "normal_map.png", normals, 16, mask=mask, frame=used))
        written.append(write_mask(folder / "mask.png", mask))
        if intrinsics is not None:
            written.append(write_intrinsics_matrix(folder / "K.txt", intrinsics))
        if albedo is not None:
            written.append(write_albedo(folder / "albedo.png", albedo, mask))
    elif layout in ("meshroom", "meshroom-plugin", "alicevision"):
        writer = "meshroom-plugin" if layout == "meshroom" else layout
        exr = "exr" in formats or writer == "alicevision" or root is not None  # the .sfm outputs point to EXR
        written += write_meshroom_files(Path(root) if root is not None else folder, view, normals, mask,
                                        writer=writer, frame=used, albedo=albedo, rotation=rotation, exr=exr)
        if root is not None:
            return [str(p) for p in written]
    else:  # rnb-neus2
        base = Path(root) if root is not None else folder.parent
        for sub in ("normal", "mask") + (("albedo",) if albedo is not None else ()):
            (base / sub).mkdir(parents=True, exist_ok=True)
        written.append(write_normal_png(base / "normal" / f"{view}.png", normals, 16, mask=mask, frame=used,
                                        background="black", overwrite=overwrite))
        written.append(write_mask(base / "mask" / f"{view}.png", mask, overwrite=overwrite))
        if albedo is not None:
            written.append(write_albedo(base / "albedo" / f"{view}.png", albedo, mask, bits=16, overwrite=overwrite))
        if base.resolve() == folder.parent.resolve():
            return [f"../{p.parent.name}/{p.name}" for p in written]
        return [str(p) for p in written]
    return [p.name for p in written]

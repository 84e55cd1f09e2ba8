"""``geoprior integrate`` (a plugin of :mod:`geoprior.cli`) and the surface options/outputs that ``predict --surface``
shares: OUT/depth.npy, depth.exr, depth.png, mesh.ply (and mesh.obj with --obj), preview.png, surface.json."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from geoprior.io.atomic import atomic_write_text, commit_folder, staging_folder
from geoprior.io.images import read_mask, read_normal_map
from geoprior.surface.camera import Camera, OrthographicCamera, PerspectiveCamera, read_intrinsics
from geoprior.surface.integrate import METHODS, Surface, integrate
from geoprior.surface.linear import ConvergenceError
from geoprior.surface.writers import (
    depth_png_levels,
    write_depth_exr,
    write_depth_npy,
    write_depth_png,
    write_mesh_obj,
    write_mesh_ply,
    write_preview,
)

__all__ = ["add_surface_options", "camera_from_args", "integrate_with_progress", "read_normals_file", "register",
           "write_surface_outputs"]

SURFACE_FILES = ("depth.npy", "depth.exr", "depth.png", "mesh.ply", "preview.png", "surface.json")


def add_surface_options(parser: argparse.ArgumentParser, *, method_flag: str = "--method") -> None:
    """--intrinsics K.txt | --focal PX, the method, --k, --max-iter, --tol, --obj."""
    group = parser.add_argument_group("surface")
    camera = group.add_mutually_exclusive_group()
    camera.add_argument("--intrinsics", help="3 x 3 intrinsics matrix (text, pixels): perspective camera")
    camera.add_argument("--focal", type=float, help="focal length in pixels, principal point at the image centre")
    group.add_argument(method_flag, dest="surface_method", choices=METHODS, default="bini",
                       help="bini: bilateral (keeps discontinuities); poisson: masked least squares; fft: DCT "
                            "(fastest, exact on a full rectangle). Default bini")
    group.add_argument("--k", type=float, default=2.0, help="bilateral stiffness (default 2)")
    group.add_argument("--scheme", choices=("geoprior", "paper"), default="geoprior",
                       help="bilateral scheme: geoprior (default, see surface/bini.py) or paper (as published)")
    group.add_argument("--max-iter", type=int, default=150, help="bilateral iteration cap (default 150)")
    group.add_argument("--tol", type=float, default=1e-4, help="bilateral stop: relative energy change (1e-4)")
    group.add_argument("--obj", action="store_true", help="also write mesh.obj")


def camera_from_args(args: argparse.Namespace, shape: tuple[int, int]) -> Camera:
    """The camera the options describe (orthographic when neither --intrinsics nor --focal is given)."""
    if getattr(args, "intrinsics", None):
        return read_intrinsics(args.intrinsics)
    if getattr(args, "focal", None) is not None:
        if not np.isfinite(args.focal) or args.focal <= 0:
            raise ValueError(f"--focal must be a positive number of pixels, got {args.focal}")
        return PerspectiveCamera.from_focal(args.focal, shape)
    return OrthographicCamera()


def read_normals_file(path: str | Path) -> np.ndarray:
    """A normal map as geoprior writes it: 8/16-bit PNG ((n + 1) / 2 in RGB), EXR or .npy -> float [H, W, 3]."""
    path = Path(path)
    if path.suffix.lower() != ".npy":
        return read_normal_map(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        normals = np.load(path, allow_pickle=False)
    except Exception as err:  # numpy raises ValueError / OSError / EOFError on broken files
        raise ValueError(f"{path}: unreadable .npy file ({err})") from None
    if normals.ndim != 3 or normals.shape[2] != 3 or not np.issubdtype(normals.dtype, np.floating):
        raise ValueError(f"{path}: expected a float array [H, W, 3], got {normals.dtype} {normals.shape}")
    return normals


def integrate_with_progress(normals: np.ndarray, mask: np.ndarray | None, camera: Camera, args: argparse.Namespace,
                            *, source: str, mask_source: str = "mask", back_facing: str = "error") -> Surface:
    """:func:`integrate` with a progress bar on stderr for the bilateral iterations."""
    from tqdm import tqdm

    bar = tqdm(total=args.max_iter, desc=f"integrate {Path(source).name}", unit="it", disable=None,
               file=sys.stderr, leave=False) if args.surface_method == "bini" else None

    def step(iteration: int, energy: float) -> None:
        if bar is not None:
            bar.update(iteration - bar.n)
            bar.set_postfix(energy=f"{energy:.4g}")

    try:
        return integrate(normals, mask, camera, args.surface_method, k=args.k, scheme=args.scheme,
                         max_iter=args.max_iter, tol=args.tol, back_facing=back_facing,  # type: ignore[arg-type]
                         callback=step, source=source, mask_source=mask_source)
    except ConvergenceError as err:
        raise ValueError(f"{source}: {err}") from None
    finally:
        if bar is not None:
            bar.close()


def write_surface_outputs(folder: Path, surface: Surface, colors: np.ndarray | None = None, *, obj: bool = False,
                          extra: dict[str, Any] | None = None) -> list[str]:
    """Write the surface files into ``folder`` (normally a temporary one); returns their names."""
    mesh = surface.mesh(colors)
    write_depth_npy(folder / "depth.npy", surface)
    write_depth_exr(folder / "depth.exr", surface)
    write_depth_png(folder / "depth.png", surface)
    write_mesh_ply(folder / "mesh.ply", mesh)
    names = list(SURFACE_FILES[:4])
    if obj:
        write_mesh_obj(folder / "mesh.obj", mesh)
        names.append("mesh.obj")
    write_preview(folder / "preview.png", mesh)
    names += ["preview.png", "surface.json"]
    _, lo, hi = depth_png_levels(surface)
    record = {**surface.to_json(), **(extra or {}),
              "mesh": {"vertices": len(mesh.vertices), "faces": len(mesh.faces)},
              "depth_png": {"encoding": "0 outside the mask, else 1 + 65534 * (nearness - lo) / (hi - lo)",
                            "nearness": "height" if surface.camera.kind == "orthographic" else "-depth",
                            "lo": lo, "hi": hi},
              "outputs": names}
    atomic_write_text(folder / "surface.json", json.dumps(record, indent=2, allow_nan=False) + "\n")
    return names


def _cmd_integrate(args: argparse.Namespace) -> int:
    from geoprior.cli import CLIError

    try:
        import OpenEXR  # noqa: F401
    except ImportError:
        raise CLIError("writing depth.exr needs the OpenEXR package: pip install OpenEXR") from None
    out = Path(args.output)
    if out.exists() and not out.is_dir():
        raise CLIError(f"{out}: output path exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not args.overwrite:
        raise CLIError(f"{out}: exists and is not empty; pass --overwrite to replace it")
    normals = read_normals_file(args.normals)
    mask = read_mask(args.mask) if args.mask else None
    camera = camera_from_args(args, normals.shape[:2])
    surface = integrate_with_progress(normals, mask, camera, args, source=str(args.normals),
                                      mask_source=str(args.mask) if args.mask else "mask",
                                      back_facing="clamp" if args.clamp_back_facing else "error")
    out.parent.mkdir(parents=True, exist_ok=True)
    with staging_folder(out) as tmp:
        extra = {"normals": str(args.normals), "mask": str(args.mask) if args.mask else None}
        write_surface_outputs(tmp, surface, obj=args.obj, extra=extra)
        commit_folder(tmp, out, overwrite=args.overwrite)
    print(f"{args.normals}: {surface.method}, {surface.iterations} iteration(s), energy {surface.energy:.4g}, "
          f"{surface.time_s:.2f} s, {surface.num_components} component(s) -> {out}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``geoprior integrate``."""
    p = subparsers.add_parser("integrate", help="normal map -> depth map, mesh and preview")
    p.add_argument("normals", help="normal map: 8/16-bit PNG ((n + 1) / 2 in RGB = x, y, z), EXR or .npy")
    p.add_argument("-o", "--output", required=True, help="output folder (depth.*, mesh.ply, preview.png, surface.json)")
    p.add_argument("--mask", help="mask image (non-zero = object); default: pixels with a non-zero normal")
    add_surface_options(p)
    p.add_argument("--clamp-back-facing", action="store_true",
                   help="tilt normals that face away from the camera to grazing instead of refusing them")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    p.set_defaults(func=_cmd_integrate)

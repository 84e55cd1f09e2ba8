"""``integrate(normals, mask, camera, method)``: a normal map to a :class:`Surface` (depth, 3-D points, cuts).

Methods: ``"bini"`` bilateral normal integration (discontinuity-preserving), ``"poisson"`` masked least squares
(smooth), ``"fft"`` DCT Poisson (fastest; exact on a full rectangle). Depth conventions: orthographic depth is the
height toward the camera in pixels, each connected component's lowest point at 0; perspective depth is along the
optical axis, each component scaled so its median depth is the focal length in pixels (a pixel then spans about one
unit, as in the orthographic case): both are only defined up to that per-component constant / scale.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from geoprior.surface.bini import Scheme, SolveResult, solve_weighted
from geoprior.surface.grid import PixelGraph
from geoprior.surface.linear import SparseSolver
from geoprior.surface.normals import BackFacing, check_normals, gradient_field
from geoprior.surface.poisson import solve_fft
from geoprior.surface.projection import Camera, OrthographicCamera, PerspectiveCamera

__all__ = ["METHODS", "Surface", "integrate", "points_from_depth"]

_logger = logging.getLogger(__name__)

Method = Literal["bini", "poisson", "fft"]
METHODS: tuple[str, ...] = ("bini", "poisson", "fft")


@dataclass
class Surface:
    """An integrated surface.

    depth: [H, W] float32, NaN outside ``mask`` (conventions in the module docstring). points: [H, W, 3] float32
    camera-frame points (x right, y up, z toward the camera; orthographic x, y in pixels from the image centre),
    NaN outside. normals: [H, W, 3] float32 the (validated, unit) input normals, 0 outside. mask: [H, W] bool.
    cut_u: [H, W-1] bool, True where the edge between (i, j) and (i, j+1) is a detected discontinuity; cut_v:
    [H-1, W] likewise between (i, j) and (i+1, j) (bini only; the smooth methods detect none).
    iterations: weighted solves (bini; 1 otherwise); energy: final least-squares energy (pixel units), energies:
    its history; solver_iterations: conjugate-gradient steps; report: input repairs (renormalised, clamped).
    """

    depth: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    mask: np.ndarray
    cut_u: np.ndarray
    cut_v: np.ndarray
    camera: Camera
    method: str
    k: float | None
    iterations: int
    energy: float
    converged: bool
    time_s: float
    num_components: int
    solver: str = ""
    solver_iterations: int = 0
    energies: list[float] = field(default_factory=list)
    report: dict = field(default_factory=dict)

    @property
    def discontinuity(self) -> np.ndarray:
        """[H, W] bool: pixels touching a detected discontinuity."""
        out = np.zeros(self.mask.shape, bool)
        out[:, :-1] |= self.cut_u
        out[:, 1:] |= self.cut_u
        out[:-1, :] |= self.cut_v
        out[1:, :] |= self.cut_v
        return out

    def to_json(self) -> dict:
        """JSON-ready summary: method, camera, iterations, energy, time, sizes, input repairs."""
        finite = self.depth[self.mask]
        return {
            "method": self.method,
            "k": self.k,
            "camera": self.camera.to_json(),
            "iterations": self.iterations,
            "energy": self.energy,
            "converged": self.converged,
            "time_s": round(self.time_s, 4),
            "solver": self.solver,
            "solver_iterations": self.solver_iterations,
            "size": list(self.mask.shape),
            "pixels": int(self.mask.sum()),
            "components": self.num_components,
            "discontinuity_pixels": int(self.discontinuity.sum()),
            "depth_min": float(finite.min()),
            "depth_max": float(finite.max()),
            "depth": ("height toward the camera, pixels, lowest point of each component at 0"
                      if self.camera.kind == "orthographic" else
                      "depth along the optical axis, median of each component = focal length in pixels"),
            "input": dict(self.report),
        }

    # ------------------------------------------------------------------------------------------ geometry
    def normals_from_depth(self) -> np.ndarray:
        """Normals [H, W, 3] of the integrated geometry (central differences where the neighbours are inside the
        mask and not across a cut, one-sided otherwise; 0 where a pixel has no usable neighbour on an axis)."""
        from geoprior.surface.mesh import geometry_normals

        return geometry_normals(self.points, self.mask, self.cut_u, self.cut_v)

    def mesh(self, colors: np.ndarray | None = None):
        """A :class:`geoprior.surface.mesh.Mesh` (one vertex per masked pixel, no face across a cut).
        colors: [H, W, 3] float in [0, 1] (e.g. the object's mean image) or uint8, optional."""
        from geoprior.surface.mesh import build_mesh

        return build_mesh(self, colors)

    # ------------------------------------------------------------------------------------------ files
    def write_depth(self, path: str | Path, *, overwrite: bool = False) -> Path:
        """Write the depth map as .npy / .exr (float32, NaN outside) or .png (16-bit, see write_depth_png)."""
        from geoprior.surface import writers

        return writers.write_depth(path, self, overwrite=overwrite)

    def write_mesh(self, path: str | Path, colors: np.ndarray | None = None, *, overwrite: bool = False) -> Path:
        """Write the mesh as binary PLY (``.ply``) or OBJ (``.obj``), by suffix."""
        from geoprior.surface import writers

        return writers.write_mesh(path, self.mesh(colors), overwrite=overwrite)

    def write_preview(self, path: str | Path, colors: np.ndarray | None = None, *, overwrite: bool = False) -> Path:
        """Write a shaded picture of the mesh seen from a slightly rotated viewpoint (8-bit PNG)."""
        from geoprior.surface import writers

        return writers.write_preview(path, self.mesh(colors), overwrite=overwrite)


def points_from_depth(depth: np.ndarray, camera: Camera) -> np.ndarray:
    """Depth [H, W] -> camera-frame points [H, W, 3] (x right, y up, z toward the camera), NaN where depth is."""
    H, W = depth.shape
    if isinstance(camera, OrthographicCamera):
        x, y = np.meshgrid(np.arange(W) - (W - 1) / 2, (H - 1) / 2 - np.arange(H))
        return np.stack([x, y, depth], axis=2)
    rays = camera.rays((H, W))
    return depth[..., None] * rays * np.array([1.0, -1.0, -1.0])


def _finish_components(graph: PixelGraph, y: np.ndarray, camera: Camera, unit: float) -> np.ndarray:
    """y [N] -> depth [N]: per component, orthographic min 0; perspective median = unit (focal, pixels)."""
    depth = np.empty_like(y)
    order = np.argsort(graph.labels, kind="stable")
    bounds = np.searchsorted(graph.labels[order], np.arange(1, graph.num_components + 2))
    for c in range(graph.num_components):
        members = order[bounds[c] : bounds[c + 1]]
        values = y[members]
        if isinstance(camera, OrthographicCamera):
            depth[members] = values - values.min()
        else:
            depth[members] = unit * np.exp((values - np.median(values)) / unit)
    return depth


def integrate(
    normals: np.ndarray,
    mask: np.ndarray | None = None,
    camera: Camera | None = None,
    method: Method = "bini",
    *,
    k: float = 2.0,
    scheme: Scheme = "geoprior",
    max_iter: int = 150,
    tol: float = 1e-4,
    solver: str = "auto",
    back_facing: BackFacing = "error",
    callback: Callable[[int, float], None] | None = None,
    source: str = "normals",
    mask_source: str = "mask",
) -> Surface:
    """Integrate a normal map [H, W, 3] (x right, y up, z toward the camera) over ``mask`` [H, W] (default: the
    finite non-zero normals) into a :class:`Surface`.

    camera: :class:`OrthographicCamera` (default) or :class:`PerspectiveCamera`. method: "bini" (stiffness ``k``;
    ``scheme``: "geoprior" (default: Cao et al.'s iterations, then edge normals on smooth edges), "paper"
    (Cao et al. as published) or "sharp" (tuned on renders), see geoprior/surface/bini.py; stops when the
    energy's relative change is below ``tol``; :class:`ConvergenceError` after ``max_iter``),
    "poisson" (masked least squares) or "fft" (DCT on each component's bounding box). solver: sparse backend of
    bini/poisson ("auto", "direct", "amg", "cg"). back_facing: "error" or "clamp" (see :func:`check_normals`).
    callback(iteration, energy): progress of bini. source / mask_source: names used in error messages.
    """
    if method not in METHODS:
        raise ValueError(f"unknown integration method {method!r}; choose from {', '.join(METHODS)}")
    camera = OrthographicCamera() if camera is None else camera
    if not isinstance(camera, (OrthographicCamera, PerspectiveCamera)):
        raise TypeError(f"camera must be an OrthographicCamera or PerspectiveCamera, got {type(camera).__name__}")
    start = time.perf_counter()
    unit_normals, mask, report = check_normals(normals, mask, camera, source=source, mask_source=mask_source,
                                               back_facing=back_facing)
    graph = PixelGraph.from_mask(mask)
    field_ = gradient_field(unit_normals, mask, camera)
    if method == "fft":
        y, energy = solve_fft(graph, field_)
        result = SolveResult(y, 1, energy, [energy], True, None, 0, "dct")
    else:
        sparse_solver = SparseSolver(solver)  # type: ignore[arg-type]
        result = solve_weighted(graph, field_, k=k if method == "bini" else None, max_iter=max_iter, tol=tol,
                                solver=sparse_solver, callback=callback, scheme=scheme)
    if not np.isfinite(result.y).all():  # never hand out NaN inside the mask
        raise RuntimeError(f"{source}: integration produced NaN/Inf depth ({method})")
    H, W = mask.shape
    depth = np.full((H, W), np.nan)
    depth[graph.rows, graph.cols] = _finish_components(graph, result.y, camera, field_.unit)
    points = points_from_depth(depth, camera)
    if result.cut is not None and result.cut.any():
        cut_u, cut_v = graph.edge_maps(result.cut, False)
    else:
        cut_u, cut_v = np.zeros((H, max(W - 1, 0)), bool), np.zeros((max(H - 1, 0), W), bool)
    elapsed = time.perf_counter() - start
    _logger.info("%s: %s integration of %d pixels (%d components) in %.2f s, %d iterations", source, method,
                 graph.num_pixels, graph.num_components, elapsed, result.iterations)
    return Surface(
        depth=depth.astype(np.float32), points=points.astype(np.float32), normals=unit_normals.astype(np.float32),
        mask=mask, cut_u=cut_u, cut_v=cut_v, camera=camera, method=method, k=k if method == "bini" else None,
        iterations=result.iterations, energy=result.energy, converged=result.converged, time_s=elapsed,
        num_components=graph.num_components, solver=result.backend, solver_iterations=result.solver_iterations,
        energies=result.energies, report=report)

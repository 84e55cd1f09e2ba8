"""Masked least squares and bilateral normal integration (Cao et al., ECCV 2022), on one pixel graph.

Bilateral integration is written from the paper's equations. Every masked pixel p contributes, per image axis, a
*forward* residual ``facing_p (y[next] - y[p]) - b_p`` and a *backward* one ``facing_p (y[p] - y[prev]) - b_p``
(see :mod:`geoprior.surface.normals`), weighted ``w_p`` and ``1 - w_p``. It alternates

1. solve the weighted least squares for y (conjugate gradients warm-started from the last y, or sparse LU when
   small);
2. ``w_p = sigmoid(k * ((y[p] - y[prev])^2 - (y[next] - y[p])^2))``: the side that looks smoother wins,

and stops when the weighted energy changes by less than ``tol`` (relative) from the previous iteration, or from the
one before it (the weights of a few pixels can settle into flipping between two states; the last one is kept).

Smooth edges use the *edge normal*. The one-sided residuals use one pixel's tangent plane per edge, which is
first-order accurate and biased where a surface bends fast, e.g. a sphere's rim. On an edge that two pixels share
smoothly, we use one residual ``F (y[q] - y[p]) - B`` with ``F = (facing_p + facing_q) / 2`` and
``B = (b_p + b_q) / 2``, i.e. the tangent of the normal n_p + n_q. This is exact wherever the surface's section
along the edge is a circular arc (spheres, under both cameras) and second-order elsewhere.

- Least squares (the ``"poisson"`` method, ``k = None``) is this residual on every edge: one solve.
- Bilateral integration with ``refine=True`` (the default of :func:`geoprior.surface.integrate`) adds one solve
  after convergence that puts this residual back on every *smooth* edge. This step is our addition, not the
  paper's. An edge counts as smooth when the converged step agrees with the edge normal's (within
  ``SMOOTH_TOLERANCE`` pixels, or the same sign and within a factor ``SMOOTH_RATIO``). A depth step that only
  the one-sided residuals explain (an occluding contour, the foot of a wall) keeps its bilateral weights.
- ``refine=False`` is the paper's scheme as is.

A pixel with a neighbour on one side only keeps weight 1/2 on it. Both residuals of an edge act on the same
difference, so each edge reduces to one weight ``s_e`` and target. The system is a weighted graph Laplacian,
solved for all components at once (they share no edge, so each keeps its own free constant).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from geoprior.surface.grid import PixelGraph
from geoprior.surface.linear import ConvergenceError, SparseSolver
from geoprior.surface.normals import GradientField

__all__ = ["SolveResult", "solve_weighted"]

_logger = logging.getLogger(__name__)

#: An edge is a discontinuity when both one-sided weights are below this ...
CUT_WEIGHT = 0.1
#: ... and the depth difference disagrees with both pixels' normals by more than this (pixel units).
CUT_RESIDUAL = 1.0
#: Refinement: an edge is smooth when its step and the edge normal's differ by at most this (pixels) ...
SMOOTH_TOLERANCE = 0.5
#: ... or have the same sign and differ by at most this factor.
SMOOTH_RATIO = 3.0


@dataclass
class SolveResult:
    """y [N]; iterations (weighted solves); final energy and its history; converged; cut [E] bool edges judged
    discontinuous; solver_iterations (conjugate-gradient steps, all solves)."""

    y: np.ndarray
    iterations: int
    energy: float
    energies: list[float] = field(default_factory=list)
    converged: bool = True
    cut: np.ndarray | None = None
    solver_iterations: int = 0
    backend: str = ""


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * x))


class _Edges:
    """Per-edge copies of the two endpoint pixels' equations."""

    def __init__(self, graph: PixelGraph, gradient: GradientField) -> None:
        rows, cols = graph.rows, graph.cols
        facing = gradient.facing[rows, cols]
        b_u, b_v = gradient.b_u[rows, cols], gradient.b_v[rows, cols]
        self.axis = graph.axis
        self.p, self.q = graph.p, graph.q
        self.f_p, self.f_q = facing[self.p], facing[self.q]
        u = self.axis == 0
        self.b_p = np.where(u, b_u[self.p], b_v[self.p])
        self.b_q = np.where(u, b_u[self.q], b_v[self.q])
        self.f_e, self.b_e = (self.f_p + self.f_q) / 2, (self.b_p + self.b_q) / 2  # the edge normal's equation
        self.num_pixels = graph.num_pixels

    def system(self, alpha: np.ndarray, beta: np.ndarray, smooth: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
        """(edge weights s [E], right-hand side [N]) of the weighted least squares; ``smooth`` [E] bool edges
        use the edge-normal residual (weight 1) instead of the one-sided pair."""
        s = alpha * self.f_p**2 + beta * self.f_q**2
        g = alpha * self.f_p * self.b_p + beta * self.f_q * self.b_q
        if smooth is not None:
            s = np.where(smooth, self.f_e**2, s)
            g = np.where(smooth, self.f_e * self.b_e, g)
        N = self.num_pixels
        return s, np.bincount(self.q, g, N) - np.bincount(self.p, g, N)

    def energy(self, y: np.ndarray, alpha: np.ndarray, beta: np.ndarray, smooth: np.ndarray | None = None
               ) -> float:
        delta = y[self.q] - y[self.p]
        one_sided = alpha * (self.f_p * delta - self.b_p) ** 2 + beta * (self.f_q * delta - self.b_q) ** 2
        if smooth is not None:
            one_sided = np.where(smooth, (self.f_e * delta - self.b_e) ** 2, one_sided)
        return float(np.sum(one_sided))

    def smooth(self, y: np.ndarray) -> np.ndarray:
        """[E] bool: edges whose step in ``y`` agrees with the edge normal's (see SMOOTH_TOLERANCE, SMOOTH_RATIO)."""
        delta = y[self.q] - y[self.p]
        step = self.b_e / np.maximum(self.f_e, 1e-3)
        small, large = np.minimum(np.abs(delta), np.abs(step)), np.maximum(np.abs(delta), np.abs(step))
        return (np.abs(delta - step) <= SMOOTH_TOLERANCE) | ((delta * step > 0) & (large <= SMOOTH_RATIO * small))

    def weights(self, y: np.ndarray, k: float) -> tuple[np.ndarray, np.ndarray]:
        """(alpha, beta) [E]: weight of p's forward and q's backward residual on each edge."""
        N = self.num_pixels
        delta = y[self.q] - y[self.p]
        forward = np.full((2, N), np.nan)
        backward = np.full((2, N), np.nan)
        forward[self.axis, self.p] = delta
        backward[self.axis, self.q] = delta
        both = np.isfinite(forward) & np.isfinite(backward)
        w = np.full((2, N), 0.5)
        w[both] = _sigmoid(k * (backward[both] ** 2 - forward[both] ** 2))
        return w[self.axis, self.p], 1.0 - w[self.axis, self.q]

    def cuts(self, y: np.ndarray, alpha: np.ndarray, beta: np.ndarray) -> np.ndarray:
        """Edges judged discontinuous: both weights small and the step unexplained by either normal."""
        delta = y[self.q] - y[self.p]
        slope_p = self.b_p / np.maximum(self.f_p, 1e-3)
        slope_q = self.b_q / np.maximum(self.f_q, 1e-3)
        return ((np.maximum(alpha, beta) < CUT_WEIGHT) & (np.abs(delta - slope_p) > CUT_RESIDUAL)
                & (np.abs(delta - slope_q) > CUT_RESIDUAL))


def solve_weighted(
    graph: PixelGraph,
    gradient: GradientField,
    *,
    k: float | None = 2.0,
    max_iter: int = 150,
    tol: float = 1e-4,
    solver: SparseSolver | None = None,
    callback: Callable[[int, float], None] | None = None,
    refine: bool = True,
    y0: np.ndarray | None = None,
) -> SolveResult:
    """Masked least squares (``k=None``) or bilateral integration with stiffness ``k`` (see module docstring).

    Raises :class:`ConvergenceError` if bilateral integration has not met ``tol`` after ``max_iter`` iterations.
    ``callback(iteration, energy)`` is called after every weighted solve.
    """
    if k is not None and not k > 0:
        raise ValueError(f"stiffness k must be positive, got {k}")
    if max_iter < 1 or not tol > 0:
        raise ValueError(f"need max_iter >= 1 and tol > 0, got {max_iter} and {tol}")
    solver = solver or SparseSolver()
    edges = _Edges(graph, gradient)
    laplacian = graph.laplacian()
    E = graph.p.size
    alpha = beta = np.full(E, 0.5)
    everywhere = np.ones(E, bool)
    cg_steps = 0

    def solve(alpha: np.ndarray, beta: np.ndarray, smooth: np.ndarray | None, y0: np.ndarray) -> np.ndarray:
        nonlocal cg_steps
        s, rhs = edges.system(alpha, beta, smooth)
        shift = 1e-9 * (float(s.mean()) if E else 1.0) + 1e-300
        y_new, steps = solver.solve(laplacian.set(s, shift), rhs, y0)
        cg_steps += steps
        return y_new

    backend = solver.resolve(graph.num_pixels)
    # iteration 1: least squares with edge normals (the "poisson" result, and bilateral integration's start)
    first = everywhere if k is None else None
    if y0 is not None and k is not None:
        alpha, beta = edges.weights(y0, k)
    y = solve(alpha, beta, first, np.zeros(graph.num_pixels))
    energy = edges.energy(y, alpha, beta, first)
    energies = [energy]
    if callback is not None:
        callback(1, energy)
    if k is None or E == 0:
        return SolveResult(y, 1, energy, energies, True, np.zeros(E, bool), cg_steps, backend)

    tiny = 1e-12 * max(graph.num_pixels, 1)
    iteration, converged = 1, False
    while not converged and iteration < max_iter:
        alpha, beta = edges.weights(y, k)
        y = solve(alpha, beta, None, y)
        iteration += 1
        new_energy = edges.energy(y, alpha, beta)
        if not np.isfinite(new_energy):
            raise ConvergenceError(f"bilateral integration diverged (energy {new_energy}) at iteration {iteration}")
        if iteration >= 3:  # compare bilateral energies only (iteration 1 minimised another one)
            change = abs(energy - new_energy) / max(energy, tiny)
            if iteration >= 4:
                change = min(change, abs(energies[-2] - new_energy) / max(energies[-2], tiny))
            converged = change < tol
        converged = converged or new_energy <= tiny
        energy = new_energy
        energies.append(energy)
        if callback is not None:
            callback(iteration, energy)
    if not converged:
        change = abs(energies[-2] - energies[-1]) / max(energies[-2], tiny) if len(energies) > 2 else float("nan")
        raise ConvergenceError(f"bilateral integration did not converge in {max_iter} iterations (last relative "
                               f"energy change {change:.2e} > tol {tol:g}); raise max_iter or tol")
    smooth = None
    if refine:
        smooth = edges.smooth(y)
        y = solve(alpha, beta, smooth, y)
        iteration += 1
        energy = edges.energy(y, alpha, beta, smooth)
        energies.append(energy)
        if callback is not None:
            callback(iteration, energy)
    cut = edges.cuts(y, alpha, beta) if smooth is None else edges.cuts(y, alpha, beta) & ~smooth
    _logger.info("bilateral integration: %d iterations, energy %.4g, %d CG steps", iteration, energy, cg_steps)
    return SolveResult(y, iteration, energy, energies, True, cut, cg_steps, backend)

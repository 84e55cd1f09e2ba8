"""Masked least squares and bilateral normal integration (Cao et al., ECCV 2022), on one pixel graph.

Bilateral integration is written from the paper's equations. Every masked pixel p has, per image axis, a
*forward* residual ``facing_p (y[next] - y[p]) - b_p`` and a *backward* one ``facing_p (y[p] - y[prev]) - b_p``
(see :mod:`geoprior.surface.normals`; bilateral integration multiplies each axis by the factor that makes them
Cao et al.'s log-depth equations, ``GradientField.scale_u`` / ``scale_v``), weighted ``w_p`` and ``1 - w_p``. A side
whose neighbour is outside the mask is a zero row of the paper's one-sided difference operator: its residual is
the constant ``-b_p``, in the energy but not in the solve. Starting from y = 0 and weights 1/2, each iteration

1. solves the weighted least squares by Jacobi-preconditioned conjugate gradients, warm-started from the last y
   and stopped at a residual of PAPER_CG_RTOL (1e-3) of the right-hand side, as the paper does;
2. re-weights from the new depth: ``w_p = sigmoid(k * (A_p^2 - F_p^2))``, with F_p and A_p the forward and
   backward residuals without their targets (``facing_p * step``; 0 for a side with no neighbour);
3. computes the energy with the new weights, and stops when it changed by less than ``tol`` relative to the
   previous iteration's (the first compares with the energy of y = 0). Iterations are these solves.

The loose inner tolerance is part of the method, not a shortcut: solved exactly, the same re-weighting lands on
DiLiGenT cat / reading / harvest at 0.103 / 0.326 / 3.36 mm instead of the published 0.07 / 0.26 / 1.84 mm
(perspective, k = 2); a tolerance of 3e-3 gives 0.079 / 0.452 / 3.06 (docs/performance.md).

``scheme="paper"`` stops there. ``scheme="geoprior"`` (the default) adds one more solve (the same solver, warm-
started; solved exactly instead, harvest lands on 2.16 mm instead of 1.84) with the same weights, in which every
*smooth* edge uses the edge normal instead of its two one-sided residuals: one residual ``F (y[q] - y[p]) - B``
with ``F = (facing_p + facing_q) / 2``, ``B = (b_p + b_q) / 2``, i.e. the tangent of n_p + n_q, exact wherever
the surface's section along the edge is a circular arc (spheres, under both cameras) and second-order elsewhere,
where one-sided residuals are first-order and biased at a sphere's rim. An edge is smooth when the converged
step agrees with the edge normal's within SMOOTH_TOLERANCE pixels; steps that only the one-sided residuals
explain (occluding contours, the foot of a wall) keep their bilateral weights. A looser rule (same sign and
within a factor 3, tuned on renders) smoothed real depth steps away: cat 0.23 mm instead of 0.064.

``scheme="sharp"`` (:mod:`geoprior.surface.sharp`) is tuned on renders: it keeps the step of a rendered box and
the rim of a 128² orthographic hemisphere, and loses on real normal maps.

Least squares (the ``"poisson"`` method, ``k = None``) is the edge-normal residual on every edge: one solve.
Both residuals of an edge act on the same difference, so each edge reduces to one weight ``s_e`` and target. The
system is a weighted graph Laplacian, solved for all components at once (they share no edge, so each keeps its
own free constant).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from geoprior.surface.edges import Edges, WeightedSystem
from geoprior.surface.grid import PixelGraph
from geoprior.surface.linear import ConvergenceError, SparseSolver
from geoprior.surface.normals import GradientField
from geoprior.surface.sharp import solve_sharp

__all__ = ["SolveResult", "solve_weighted"]

_logger = logging.getLogger(__name__)

#: The paper's inner solver: Jacobi-preconditioned CG to this residual relative to the right-hand side ...
PAPER_CG_RTOL = 1e-3
#: ... in at most this many steps.
PAPER_CG_MAXITER = 5000

Scheme = Literal["geoprior", "paper", "sharp"]


@dataclass
class SolveResult:
    """y [N]; iterations (re-weighting solves, at most max_iter); final energy and the energy after each
    iteration; converged; cut [E] bool edges judged discontinuous; solver_iterations (CG steps, all solves)."""

    y: np.ndarray
    iterations: int
    energy: float
    energies: list[float] = field(default_factory=list)
    converged: bool = True
    cut: np.ndarray | None = None
    solver_iterations: int = 0
    backend: str = ""


def solve_weighted(
    graph: PixelGraph,
    gradient: GradientField,
    *,
    k: float | None = 2.0,
    max_iter: int = 150,
    tol: float = 1e-4,
    solver: SparseSolver | None = None,
    callback: Callable[[int, float], None] | None = None,
    scheme: Scheme = "geoprior",
) -> SolveResult:
    """Masked least squares (``k=None``) or bilateral integration with stiffness ``k`` and ``scheme`` "geoprior"
    or "paper" (see module docstring) or "sharp" (:mod:`geoprior.surface.sharp`). ``solver``: backend of the
    least squares and of scheme "sharp" ("geoprior" and "paper" use the paper's Jacobi CG, on which they depend).

    Raises :class:`ConvergenceError` if bilateral integration has not met ``tol`` after ``max_iter`` iterations.
    ``callback(iteration, energy)`` is called after every re-weighting iteration.
    """
    if k is not None and not k > 0:
        raise ValueError(f"stiffness k must be positive, got {k}")
    if max_iter < 1 or not tol > 0:
        raise ValueError(f"need max_iter >= 1 and tol > 0, got {max_iter} and {tol}")
    if scheme not in ("geoprior", "paper", "sharp"):
        raise ValueError(f"scheme must be 'geoprior', 'paper' or 'sharp', got {scheme!r}")
    solver = solver or SparseSolver()
    if scheme == "sharp" and k is not None:
        y, iterations, energy, energies, cut, steps = solve_sharp(graph, gradient, k, max_iter, tol, solver, callback)
        return SolveResult(y, iterations, energy, energies, True, cut, steps, solver.resolve(graph.num_pixels))
    E = graph.p.size
    edges = Edges(graph, gradient, paper_units=k is not None)
    system = WeightedSystem(graph, edges)
    backend = solver.resolve(graph.num_pixels)
    if k is None:
        ones, everywhere = np.ones(E), np.ones(E, bool)
        y = system.solve(solver, ones, ones, everywhere, np.zeros(graph.num_pixels))
        energy = edges.energy(y, ones, ones, everywhere)
        if callback is not None:
            callback(1, energy)
        return SolveResult(y, 1, energy, [energy], True, np.zeros(E, bool), system.steps, backend)

    y, alpha, beta, energies = _reweight(graph, edges, system, k, max_iter, tol, callback)
    energy = energies[-1]
    backend = "cg"
    if scheme == "geoprior" and E:
        smooth = edges.smooth(y)
        y = system.solve(_paper_solver(), alpha, beta, smooth, y)
        energy = edges.energy(y, alpha, beta, smooth)
        cut = edges.cuts(y, alpha, beta) & ~smooth  # smooth edges are never cut
    else:
        cut = edges.cuts(y, alpha, beta)
    _logger.info("bilateral integration (%s): %d iterations, energy %.4g, %d CG steps", scheme, len(energies),
                 energy, system.steps)
    return SolveResult(y, len(energies), energy, energies, True, cut, system.steps, backend)


def _paper_solver() -> SparseSolver:
    return SparseSolver("cg", rtol=PAPER_CG_RTOL, maxiter=PAPER_CG_MAXITER)


def _reweight(graph: PixelGraph, edges: Edges, system: WeightedSystem, k: float, max_iter: int, tol: float,
              callback: Callable[[int, float], None] | None
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[float]]:
    """Cao et al.'s iterations (module docstring, steps 1-3): (y [N], alpha, beta [E], energy per iteration)."""
    solver = _paper_solver()
    alpha = beta = np.full(graph.p.size, 0.5)
    y = np.zeros(graph.num_pixels)
    energy = edges.energy(y, alpha, beta) + edges.open_energy(np.zeros(edges.b_sq.shape))
    energies: list[float] = []
    tiny = 1e-12 * max(graph.num_pixels, 1)
    while len(energies) < max_iter:
        y = system.solve(solver, alpha, beta, None, y)
        alpha, beta, open_energy = edges.weights(y, k)
        new_energy = edges.energy(y, alpha, beta) + open_energy
        if not np.isfinite(new_energy):
            raise ConvergenceError(f"bilateral integration diverged (energy {new_energy}) at iteration "
                                   f"{len(energies) + 1}")
        converged = abs(energy - new_energy) < tol * max(energy, tiny) or new_energy <= tiny or graph.p.size == 0
        energies.append(new_energy)
        if callback is not None:
            callback(len(energies), new_energy)
        if converged:
            return y, alpha, beta, energies
        energy = new_energy
    change = abs(energies[-2] - energies[-1]) / max(energies[-2], tiny) if len(energies) > 1 else float("nan")
    raise ConvergenceError(f"bilateral integration did not converge in {max_iter} iterations (last relative "
                           f"energy change {change:.2e} > tol {tol:g}); raise max_iter or tol")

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

Least squares (the ``"poisson"`` method, ``k = None``) is this residual on every edge: one solve.

``scheme="paper"`` is Cao et al.'s scheme as is: start from weights 1/2 and re-weight until the energy settles.
``scheme="geoprior"`` (the default) makes four changes. None of them is in the paper, and each was added for a
failure we measured (docs/performance.md):

1. The first weights come from the normals rather than 1/2. Each pixel leans toward the neighbour whose tangent
   along the axis is closer to its own: ``w_p = sigmoid(NORMAL_STIFFNESS * (cos_next - cos_prev))``. A smooth
   first solve puts the step of a wall's foot one pixel off, and the depth-based rule then keeps it there.
2. An edge that both sides reject (alpha + beta < WEAK_FLOOR) keeps weight WEAK_FLOOR in total, split in the
   ratio alpha : beta. Its step then follows the residual that is less rejected, not the solver's tiny
   regularisation.
3. The weights are damped: each iteration uses the mean of the new and the previous weights (DAMPING), so
   pixels do not flip between two states.
4. After convergence, one more solve puts the edge-normal residual back on every *smooth* edge. An edge counts as
   smooth when its step agrees with the edge normal's: within ``SMOOTH_TOLERANCE`` pixels, or the same sign and
   within a factor ``SMOOTH_RATIO``. A step that only the one-sided residuals explain (an occluding contour, the
   foot of a wall) keeps its bilateral weights.

A pixel with a neighbour on one side only keeps weight 1/2 on it. Both residuals of an edge act on the same
difference, so each edge reduces to one weight ``s_e`` and target. The system is a weighted graph Laplacian,
solved for all components at once (they share no edge, so each keeps its own free constant).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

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
#: scheme "geoprior": stiffness of the first, normal-based weights (cosines are dimensionless) ...
NORMAL_STIFFNESS = 50.0
#: ... the total weight an edge keeps when both of its sides reject it ...
WEAK_FLOOR = 1e-3
#: ... and the share of the previous weights in each iteration's.
DAMPING = 0.5

#: Relative residual of the re-weighting iterations' warm-started solves (the first and last use the solver's).
INNER_RTOL = 1e-4

Scheme = Literal["geoprior", "paper"]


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


def _log_sigmoid(x: np.ndarray) -> np.ndarray:
    return -np.logaddexp(0.0, -x)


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

    def _per_pixel(self, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Edge values [E] -> (value of each pixel's forward edge, of its backward edge), [2 (axis), N], NaN where
        the pixel has no such neighbour."""
        forward = np.full((2, self.num_pixels), np.nan)
        backward = np.full((2, self.num_pixels), np.nan)
        forward[self.axis, self.p] = values
        backward[self.axis, self.q] = values
        return forward, backward

    def _weights_from(self, logits: np.ndarray, floor: float) -> tuple[np.ndarray, np.ndarray]:
        """Per-pixel forward logits [2, N] (0 where a side is missing) -> (alpha, beta) [E], see the module
        docstring (``floor`` > 0: change 2)."""
        x_p, x_q = logits[self.axis, self.p], logits[self.axis, self.q]
        alpha, beta = _sigmoid(x_p), _sigmoid(-x_q)
        if floor > 0:
            weak = alpha + beta < floor
            share = _sigmoid(_log_sigmoid(x_p) - _log_sigmoid(-x_q))  # alpha / (alpha + beta), without underflow
            alpha = np.where(weak, floor * share, alpha)
            beta = np.where(weak, floor * (1.0 - share), beta)
        return alpha, beta

    def weights(self, y: np.ndarray, k: float, floor: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """(alpha, beta) [E]: weight of p's forward and q's backward residual on each edge (the paper's rule)."""
        forward, backward = self._per_pixel(y[self.q] - y[self.p])
        both = np.isfinite(forward) & np.isfinite(backward)
        logits = np.zeros_like(forward)
        logits[both] = k * (backward[both] ** 2 - forward[both] ** 2)
        return self._weights_from(logits, floor)

    def normal_weights(self, floor: float) -> tuple[np.ndarray, np.ndarray]:
        """First weights of scheme "geoprior": lean toward the neighbour whose tangent along the axis is closer."""
        cosine = (self.f_p * self.f_q + self.b_p * self.b_q) / np.maximum(
            np.hypot(self.f_p, self.b_p) * np.hypot(self.f_q, self.b_q), 1e-12)
        forward, backward = self._per_pixel(cosine)
        both = np.isfinite(forward) & np.isfinite(backward)
        logits = np.zeros_like(forward)
        logits[both] = NORMAL_STIFFNESS * (forward[both] - backward[both])
        return self._weights_from(logits, floor)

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
    scheme: Scheme = "geoprior",
) -> SolveResult:
    """Masked least squares (``k=None``) or bilateral integration with stiffness ``k`` and ``scheme`` "geoprior"
    or "paper" (see module docstring).

    Raises :class:`ConvergenceError` if bilateral integration has not met ``tol`` after ``max_iter`` iterations.
    ``callback(iteration, energy)`` is called after every weighted solve.
    """
    if k is not None and not k > 0:
        raise ValueError(f"stiffness k must be positive, got {k}")
    if max_iter < 1 or not tol > 0:
        raise ValueError(f"need max_iter >= 1 and tol > 0, got {max_iter} and {tol}")
    if scheme not in ("geoprior", "paper"):
        raise ValueError(f"scheme must be 'geoprior' or 'paper', got {scheme!r}")
    ours = scheme == "geoprior"
    floor = WEAK_FLOOR if ours else 0.0
    solver = solver or SparseSolver()
    edges = _Edges(graph, gradient)
    laplacian = graph.laplacian()
    E = graph.p.size
    alpha = beta = np.full(E, 0.5)
    everywhere = np.ones(E, bool)
    cg_steps = 0

    def solve(alpha: np.ndarray, beta: np.ndarray, smooth: np.ndarray | None, y0: np.ndarray,
              rtol: float | None = None) -> np.ndarray:
        nonlocal cg_steps
        s, rhs = edges.system(alpha, beta, smooth)
        shift = 1e-9 * (float(s.mean()) if E else 1.0) + 1e-300
        y_new, steps = solver.solve(laplacian.set(s, shift), rhs, y0, rtol=rtol)
        cg_steps += steps
        return y_new

    backend = solver.resolve(graph.num_pixels)
    # iteration 1: least squares with edge normals (k None), or bilateral weights 1/2 (paper) / from the normals
    first = everywhere if k is None else None
    if k is not None and ours:
        alpha, beta = edges.normal_weights(floor)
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
        new_alpha, new_beta = edges.weights(y, k, floor)
        if ours:
            alpha, beta = DAMPING * alpha + (1 - DAMPING) * new_alpha, DAMPING * beta + (1 - DAMPING) * new_beta
        else:
            alpha, beta = new_alpha, new_beta
        y = solve(alpha, beta, None, y, rtol=max(solver.rtol, INNER_RTOL))  # re-weighting: inexact solves
        iteration += 1
        new_energy = edges.energy(y, alpha, beta)
        if not np.isfinite(new_energy):
            raise ConvergenceError(f"bilateral integration diverged (energy {new_energy}) at iteration {iteration}")
        if iteration >= 3:  # from the second re-weighting on: iteration 1's weights (1/2, or the normals') are not
            # the depth rule's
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
    if ours:
        smooth = edges.smooth(y)
        y = solve(alpha, beta, smooth, y)
        iteration += 1
        energy = edges.energy(y, alpha, beta, smooth)
        energies.append(energy)
        if callback is not None:
            callback(iteration, energy)
    cut = edges.cuts(y, alpha, beta)
    if smooth is not None:
        cut &= ~smooth  # smooth edges are never cut
    _logger.info("bilateral integration: %d iterations, energy %.4g, %d CG steps", iteration, energy, cg_steps)
    return SolveResult(y, iteration, energy, energies, True, cut, cg_steps, backend)

"""Scheme "sharp": bilateral integration tuned on rendered and analytic surfaces (boxes, spheres), not on real normals.

Cao et al.'s re-weighting (:mod:`geoprior.surface.bini`) with exact solves and four changes, each added for a
failure measured on renders (docs/performance.md); on DiLiGenT's real normal maps they lose (cat / reading /
harvest 0.23 / 1.44 / 9.9 mm against the paper's 0.07 / 0.26 / 1.84), which is why this is not the default:

1. The first weights come from the normals rather than 1/2. Each pixel leans toward the neighbour whose tangent
   along the axis is closer to its own: ``w_p = sigmoid(NORMAL_STIFFNESS * (cos_next - cos_prev))``.
2. An edge that both sides reject (alpha + beta < WEAK_FLOOR) keeps weight WEAK_FLOOR in total, split in the
   ratio alpha : beta.
3. The weights are damped: each iteration uses the mean of the new and the previous weights (DAMPING).
4. After convergence, one more solve puts the edge-normal residual back on every edge whose step agrees with the
   edge normal's within SMOOTH_TOLERANCE pixels, or has the same sign and is within a factor SMOOTH_RATIO.

Weights come from the raw steps ``y[next] - y[p]``; a pixel with a neighbour on one side only keeps weight 1/2
on it. Stops when the energy changes by less than ``tol`` (relative) from the previous iteration, or from the one
before it (a few pixels can flip between two states).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from geoprior.surface.edges import Edges, WeightedSystem, sigmoid
from geoprior.surface.grid import PixelGraph
from geoprior.surface.linear import ConvergenceError, SparseSolver
from geoprior.surface.normals import GradientField

__all__ = ["solve_sharp"]

#: Stiffness of the first, normal-based weights (cosines are dimensionless) ...
NORMAL_STIFFNESS = 50.0
#: ... the total weight an edge keeps when both of its sides reject it ...
WEAK_FLOOR = 1e-3
#: ... and the share of the previous weights in each iteration's.
DAMPING = 0.5
#: Refinement: an edge is smooth when its step and the edge normal's differ by at most this (pixels) ...
SMOOTH_TOLERANCE = 0.5
#: ... or have the same sign and differ by at most this factor.
SMOOTH_RATIO = 3.0
#: Relative residual of the re-weighting iterations' warm-started solves (the first and last use the solver's).
INNER_RTOL = 1e-4


def _log_sigmoid(x: np.ndarray) -> np.ndarray:
    return -np.logaddexp(0.0, -x)


class _SharpEdges(Edges):
    """:class:`Edges` with the render-tuned weights and smooth-edge rule."""

    def smooth(self, y: np.ndarray) -> np.ndarray:
        delta = y[self.q] - y[self.p]
        step = self.b_e / np.maximum(self.f_e, 1e-3)
        small, large = np.minimum(np.abs(delta), np.abs(step)), np.maximum(np.abs(delta), np.abs(step))
        return (np.abs(delta - step) <= SMOOTH_TOLERANCE) | ((delta * step > 0) & (large <= SMOOTH_RATIO * small))

    def _logits(self, values: np.ndarray, sign: float) -> np.ndarray:
        """Edge values [E] -> per-pixel logits [2 (axis), N]: ``sign * (value of the backward edge - value of the
        forward edge)``, 0 where a side is missing."""
        forward = np.full(self.b_sq.shape, np.nan)
        backward = np.full(self.b_sq.shape, np.nan)
        forward[self.axis, self.p] = values
        backward[self.axis, self.q] = values
        both = np.isfinite(forward) & np.isfinite(backward)
        logits = np.zeros(self.b_sq.shape)
        logits[both] = sign * (backward[both] - forward[both])
        return logits

    def floored(self, logits: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-pixel forward logits [2, N] -> (alpha, beta) [E] with change 2's floor."""
        x_p, x_q = logits[self.axis, self.p], logits[self.axis, self.q]
        alpha, beta = sigmoid(x_p), sigmoid(-x_q)
        weak = alpha + beta < WEAK_FLOOR
        share = sigmoid(_log_sigmoid(x_p) - _log_sigmoid(-x_q))  # alpha / (alpha + beta), without underflow
        return np.where(weak, WEAK_FLOOR * share, alpha), np.where(weak, WEAK_FLOOR * (1.0 - share), beta)

    def step_weights(self, y: np.ndarray, k: float) -> tuple[np.ndarray, np.ndarray]:
        delta = y[self.q] - y[self.p]
        return self.floored(k * self._logits(delta**2, 1.0))

    def normal_weights(self) -> tuple[np.ndarray, np.ndarray]:
        cosine = (self.f_p * self.f_q + self.b_p * self.b_q) / np.maximum(
            np.hypot(self.f_p, self.b_p) * np.hypot(self.f_q, self.b_q), 1e-12)
        return self.floored(NORMAL_STIFFNESS * self._logits(cosine, -1.0))


def solve_sharp(graph: PixelGraph, gradient: GradientField, k: float, max_iter: int, tol: float,
                solver: SparseSolver, callback: Callable[[int, float], None] | None
                ) -> tuple[np.ndarray, int, float, list[float], np.ndarray, int]:
    """(y [N], iterations (re-weighting solves, <= max_iter), final energy, energy per iteration, cut [E] bool,
    CG steps) of scheme "sharp"; ConvergenceError after ``max_iter`` iterations without meeting ``tol``."""
    edges = _SharpEdges(graph, gradient)
    system = WeightedSystem(graph, edges)
    alpha, beta = edges.normal_weights()
    y = system.solve(solver, alpha, beta, None, np.zeros(graph.num_pixels))
    energies = [edges.energy(y, alpha, beta)]
    if callback is not None:
        callback(1, energies[0])
    tiny = 1e-12 * max(graph.num_pixels, 1)
    inner = SparseSolver(solver.backend, rtol=max(solver.rtol, INNER_RTOL), maxiter=solver.maxiter)
    converged = graph.p.size == 0
    while not converged and len(energies) < max_iter:
        new_alpha, new_beta = edges.step_weights(y, k)
        alpha, beta = DAMPING * alpha + (1 - DAMPING) * new_alpha, DAMPING * beta + (1 - DAMPING) * new_beta
        y = system.solve(inner, alpha, beta, None, y)
        energy = edges.energy(y, alpha, beta)
        if not np.isfinite(energy):
            raise ConvergenceError(f"bilateral integration diverged (energy {energy}) at iteration "
                                   f"{len(energies) + 1}")
        if len(energies) >= 2:  # from the second re-weighting on (iteration 1's weights are the normals')
            recent = energies[-1:] if len(energies) == 2 else energies[-2:]
            change = min(abs(e - energy) / max(e, tiny) for e in recent)
            converged = change < tol
        converged = converged or energy <= tiny
        energies.append(energy)
        if callback is not None:
            callback(len(energies), energy)
    if not converged:
        change = abs(energies[-2] - energies[-1]) / max(energies[-2], tiny) if len(energies) > 1 else float("nan")
        raise ConvergenceError(f"bilateral integration did not converge in {max_iter} iterations (last relative "
                               f"energy change {change:.2e} > tol {tol:g}); raise max_iter or tol")
    smooth = edges.smooth(y)
    y = system.solve(solver, alpha, beta, smooth, y)  # the refinement (change 4): not a re-weighting iteration
    cut = edges.cuts(y, alpha, beta) & ~smooth
    return y, len(energies), edges.energy(y, alpha, beta, smooth), energies, cut, system.steps

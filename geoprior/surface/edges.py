"""Per-edge equations of the pixel graph shared by the bilateral schemes: weighted systems, energies, weights, cuts.

See :mod:`geoprior.surface.bini` for the equations and the schemes that use them.
"""

from __future__ import annotations

import numpy as np

from geoprior.surface.grid import PixelGraph
from geoprior.surface.linear import SparseSolver
from geoprior.surface.normals import GradientField

__all__ = ["CUT_RESIDUAL", "CUT_WEIGHT", "SMOOTH_TOLERANCE", "Edges", "WeightedSystem"]

#: An edge is a discontinuity when both one-sided weights are below this ...
CUT_WEIGHT = 0.1
#: ... and the depth difference disagrees with both pixels' normals by more than this (pixel units).
CUT_RESIDUAL = 1.0
#: scheme "geoprior": an edge is smooth when its step and the edge normal's differ by at most this (pixels). Chosen
#: on DiLiGenT cat / reading / harvest: 0.1 gives 0.064 / 0.249 / 1.836 mm, 0.5 0.085 / 0.224 / 1.849 (normals
#: renormalised), against the paper's 0.074 / 0.256 / 1.838.
SMOOTH_TOLERANCE = 0.1


def sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * x))


class Edges:
    """Per-edge copies of the two endpoint pixels' equations (``paper_units``: scaled to Cao et al.'s)."""

    def __init__(self, graph: PixelGraph, gradient: GradientField, paper_units: bool = False) -> None:
        rows, cols = graph.rows, graph.cols
        facing = gradient.facing[rows, cols]
        scale = (gradient.scale_u, gradient.scale_v) if paper_units else (1.0, 1.0)
        b = np.stack([gradient.b_u[rows, cols] * scale[0], gradient.b_v[rows, cols] * scale[1]])  # [2 (axis), N]
        self.axis, self.p, self.q = graph.axis, graph.p, graph.q
        edge_scale = np.where(self.axis == 0, scale[0], scale[1])
        self.f_p, self.f_q = facing[self.p] * edge_scale, facing[self.q] * edge_scale
        self.b_p, self.b_q = b[self.axis, self.p], b[self.axis, self.q]
        self.f_e, self.b_e = (self.f_p + self.f_q) / 2, (self.b_p + self.b_q) / 2  # the edge normal's equation
        self.b_sq = b**2
        self.has_forward, self.has_backward = np.zeros(b.shape, bool), np.zeros(b.shape, bool)
        self.has_forward[self.axis, self.p] = True
        self.has_backward[self.axis, self.q] = True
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
        """Weighted energy of the residuals on edges [scalar] (the open sides' constants not included)."""
        delta = y[self.q] - y[self.p]
        one_sided = alpha * (self.f_p * delta - self.b_p) ** 2 + beta * (self.f_q * delta - self.b_q) ** 2
        if smooth is not None:
            one_sided = np.where(smooth, (self.f_e * delta - self.b_e) ** 2, one_sided)
        return float(np.sum(one_sided))

    def smooth(self, y: np.ndarray) -> np.ndarray:
        """[E] bool: edges whose step in ``y`` agrees with the edge normal's within SMOOTH_TOLERANCE."""
        step = self.b_e / np.maximum(self.f_e, 1e-3)
        return np.abs(y[self.q] - y[self.p] - step) <= SMOOTH_TOLERANCE

    def weights(self, y: np.ndarray, k: float) -> tuple[np.ndarray, np.ndarray, float]:
        """(alpha, beta) [E], the weights of p's forward and q's backward residual on each edge, and the energy
        of the open sides' constant residuals (see the module docstring, step 2)."""
        delta = y[self.q] - y[self.p]
        forward, backward = np.zeros(self.b_sq.shape), np.zeros(self.b_sq.shape)
        forward[self.axis, self.p] = self.f_p * delta
        backward[self.axis, self.q] = self.f_q * delta
        logits = k * (backward**2 - forward**2)  # [2, N] per pixel and axis
        alpha, beta = sigmoid(logits[self.axis, self.p]), sigmoid(-logits[self.axis, self.q])
        return alpha, beta, self.open_energy(logits)

    def open_energy(self, logits: np.ndarray) -> float:
        """Energy of the one-sided residuals that have no neighbour, for per-pixel forward logits [2, N]."""
        forward = np.where(self.has_forward, 0.0, sigmoid(logits))
        backward = np.where(self.has_backward, 0.0, sigmoid(-logits))
        return float(np.sum((forward + backward) * self.b_sq))

    def cuts(self, y: np.ndarray, alpha: np.ndarray, beta: np.ndarray) -> np.ndarray:
        """Edges judged discontinuous: both weights small and the step unexplained by either normal."""
        delta = y[self.q] - y[self.p]
        slope_p = self.b_p / np.maximum(self.f_p, 1e-3)
        slope_q = self.b_q / np.maximum(self.f_q, 1e-3)
        return ((np.maximum(alpha, beta) < CUT_WEIGHT) & (np.abs(delta - slope_p) > CUT_RESIDUAL)
                & (np.abs(delta - slope_q) > CUT_RESIDUAL))


class WeightedSystem:
    """The weighted Laplacian of one graph, solved repeatedly; counts the CG steps."""

    def __init__(self, graph: PixelGraph, edges: Edges) -> None:
        self.edges, self.laplacian, self.steps = edges, graph.laplacian(), 0

    def solve(self, solver: SparseSolver, alpha: np.ndarray, beta: np.ndarray, smooth: np.ndarray | None,
              y0: np.ndarray) -> np.ndarray:
        s, rhs = self.edges.system(alpha, beta, smooth)
        shift = 1e-9 * (float(s.mean()) if s.size else 1.0) + 1e-300
        y, steps = solver.solve(self.laplacian.set(s, shift), rhs, y0)
        self.steps += steps
        return y



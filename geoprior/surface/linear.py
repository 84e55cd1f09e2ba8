"""Sparse symmetric solves ``L y = rhs`` for the integrators (scipy; pyamg, when installed, as preconditioner).

Backends: ``"direct"`` (sparse LU, small problems), ``"amg"`` (conjugate gradients preconditioned by a pyamg
classical (Ruge-Stuben) hierarchy, which suits these M-matrices; kept across re-weighted solves and rebuilt once
a solve needs more extra CG iterations than a new hierarchy costs, ``AMG_SETUP_ITERATIONS``: a rule on iteration
counts, not on clocks, so that the same input gives the same depth on any machine and load) and ``"cg"``
(Jacobi-preconditioned conjugate gradients, no extra dependency, slow on large grids). ``"auto"`` picks direct
up to 6 000 unknowns, then amg if pyamg imports, else cg. Memory of every backend is linear in the unknowns
except direct (fill-in), which is why it is kept to small problems.

Solves run with one BLAS thread (:func:`geoprior.blas.one_blas_thread`): the vector operations of CG are
memory-bound, and a second BLAS thread that has to wait for a busy core made a 128 x 128 solve ten times slower.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Literal

import numpy as np

from geoprior.blas import one_blas_thread
from geoprior.extras import require

__all__ = ["AMG_SETUP_ITERATIONS", "ConvergenceError", "SparseSolver", "conjugate_gradients"]

_logger = logging.getLogger(__name__)
_said_no_pyamg = False  # the warning above is given once per process

Backend = Literal["auto", "direct", "amg", "cg"]
_DIRECT_MAX = 6_000
#: The cost of building a pyamg hierarchy in preconditioned CG iterations: 6-8 on 128²-256² bilateral solves
#: (2-core AMD EPYC, 2026-12-16). A kept hierarchy is rebuilt after a solve that needed more iterations than
#: this over the count of its first solve.
AMG_SETUP_ITERATIONS = 8


class ConvergenceError(RuntimeError):
    """An iterative solve or re-weighting loop stopped before meeting its tolerance."""


def _have_pyamg() -> bool:
    try:
        import pyamg  # noqa: F401
    except ImportError:
        return False
    return True


def conjugate_gradients(matrix, rhs: np.ndarray, x0: np.ndarray | None, rtol: float, maxiter: int,
                        precondition: Callable[..., np.ndarray]) -> tuple[np.ndarray, int, bool]:
    """Preconditioned CG on ``matrix`` [N, N] (SPD): (x [N], steps, converged), stopped when the residual is
    below ``rtol * |rhs|``. The arithmetic of scipy's ``cg`` step for step (so the same iterates, which the
    paper's loose-tolerance solves depend on), without its per-step allocations; ``precondition(r)`` -> M r."""
    b_norm = float(np.linalg.norm(rhs))
    if b_norm == 0:
        return rhs.copy(), 0, True
    atol = rtol * b_norm
    x = np.zeros_like(rhs) if x0 is None else np.array(x0, dtype=np.float64)
    r = rhs - matrix @ x if x.any() else rhs.copy()
    p, q, step = np.empty_like(r), np.empty_like(r), np.empty_like(r)
    rho_prev = 0.0
    for iteration in range(maxiter):
        if np.linalg.norm(r) < atol:
            return x, iteration, True
        z = precondition(r)
        rho = float(np.dot(r, z))
        if iteration:
            p *= rho / rho_prev
            p += z
        else:
            p[:] = z
        np.copyto(q, matrix @ p)
        alpha = rho / float(np.dot(p, q))
        np.multiply(p, alpha, out=step)
        x += step
        np.multiply(q, alpha, out=step)
        r -= step
        rho_prev = rho
    return x, maxiter, bool(np.linalg.norm(r) < atol)


class SparseSolver:
    """Repeated solves of SPD (or PSD with a consistent right-hand side) systems that share one pattern.

    ``rtol``: relative residual of the iterative backends. ``maxiter``: their iteration cap (default 20 * sqrt(N)
    + 200 for cg, 400 for amg); running into it raises :class:`ConvergenceError`.
    """

    def __init__(self, backend: Backend = "auto", *, rtol: float = 1e-6, maxiter: int | None = None) -> None:
        if backend not in ("auto", "direct", "amg", "cg"):
            raise ValueError(f"solver must be 'auto', 'direct', 'amg' or 'cg', got {backend!r}")
        if backend == "amg":
            require("pyamg", "solver='amg'")
        self.backend = backend
        self.rtol, self.maxiter = float(rtol), maxiter
        self._hierarchy = None
        self._iters_at_build, self._fresh = 0, False
        self.total_iterations = 0
        self.builds = 0

    def resolve(self, num_unknowns: int) -> str:
        """The backend actually used for ``num_unknowns`` unknowns."""
        if self.backend != "auto":
            return self.backend
        if num_unknowns <= _DIRECT_MAX:
            return "direct"
        if _have_pyamg():
            return "amg"
        global _said_no_pyamg
        if not _said_no_pyamg:
            _said_no_pyamg = True
            _logger.warning("pyamg is not installed: %d unknowns are solved by Jacobi-preconditioned CG, which is "
                            "slow on large grids; pip install 'geoprior[surface]' for the multigrid solver",
                            num_unknowns)
        return "cg"

    def solve(self, matrix, rhs: np.ndarray, x0: np.ndarray | None = None, *, rtol: float | None = None
              ) -> tuple[np.ndarray, int]:
        """(solution [N], iterations: 1 for direct). ``matrix`` [N, N] CSR, may change between calls; ``rtol``
        overrides the iterative backends' tolerance for this solve."""
        with one_blas_thread():
            return self._solve(matrix, rhs, x0, self.rtol if rtol is None else float(rtol))

    def _solve(self, matrix, rhs: np.ndarray, x0: np.ndarray | None, rtol: float) -> tuple[np.ndarray, int]:
        from scipy.sparse import linalg  # lazy: scipy.sparse costs start-up time

        N = rhs.size
        backend = self.resolve(N)
        if backend == "direct":
            y = linalg.spsolve(matrix.tocsc(), rhs)
            if not np.isfinite(y).all():
                raise ConvergenceError("sparse LU produced NaN/Inf (singular system)")
            return y, 1
        if backend == "amg":
            precondition = self._amg(matrix).matvec
            maxiter = self.maxiter or 400
        else:
            diag = matrix.diagonal()
            inv = np.where(diag > 0, 1.0 / np.where(diag > 0, diag, 1.0), 1.0)

            def precondition(r: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
                return np.multiply(inv, r, out=out)

            maxiter = self.maxiter or int(20 * np.sqrt(N) + 200)
        y, count, converged = conjugate_gradients(matrix, rhs, x0, rtol, maxiter, precondition)
        self.total_iterations += count
        if not converged or not np.isfinite(y).all():
            raise ConvergenceError(f"conjugate gradients ({backend}) did not reach rtol {rtol:g} in {maxiter} "
                                   "iterations")
        if backend == "amg":
            if self._fresh:
                self._iters_at_build, self._fresh = count, False
            elif count - self._iters_at_build > AMG_SETUP_ITERATIONS:
                self._hierarchy = None  # the extra iterations cost more than a new hierarchy: rebuild next solve
        return y, count

    def _amg(self, matrix):
        import pyamg

        if self._hierarchy is None:
            self._hierarchy = pyamg.ruge_stuben_solver(matrix, max_coarse=100, coarse_solver="pinv")
            self.builds += 1
            self._fresh = True
        return self._hierarchy.aspreconditioner(cycle="V")

"""Sparse symmetric solves ``L y = rhs`` for the integrators (scipy; pyamg, when installed, as preconditioner).

Backends: ``"direct"`` (sparse LU, small problems), ``"amg"`` (conjugate gradients preconditioned by a pyamg
classical (Ruge-Stuben) hierarchy, which suits these M-matrices; kept across re-weighted solves and rebuilt once
a solve needs more extra CG iterations than a new hierarchy costs, ``AMG_SETUP_ITERATIONS``: a rule on iteration
counts, not on clocks, so that the same input gives the same depth on any machine and load) and ``"cg"``
(Jacobi-preconditioned conjugate gradients, no extra dependency, slow on large grids). ``"auto"`` picks direct
up to 6 000 unknowns, then amg if pyamg imports, else cg. Memory of every backend is linear in the unknowns
except direct (fill-in), which is why it is kept to small problems.

Solves run with one BLAS thread (threadpoolctl, when installed): the vector operations of CG are memory-bound, and
a second BLAS thread that has to wait for a busy core made a 128 x 128 solve ten times slower.
"""

from __future__ import annotations

import contextlib
import logging
from typing import Literal

import numpy as np

__all__ = ["AMG_SETUP_ITERATIONS", "ConvergenceError", "SparseSolver", "import_scipy"]

_logger = logging.getLogger(__name__)

Backend = Literal["auto", "direct", "amg", "cg"]
_DIRECT_MAX = 6_000
#: The cost of building a pyamg hierarchy in preconditioned CG iterations: 6-8 on 128²-256² bilateral solves
#: (2-core AMD EPYC, 2026-12-16). A kept hierarchy is rebuilt after a solve that needed more iterations than
#: this over the count of its first solve.
AMG_SETUP_ITERATIONS = 8


class ConvergenceError(RuntimeError):
    """An iterative solve or re-weighting loop stopped before meeting its tolerance."""


def import_scipy():
    """``scipy.sparse`` and ``scipy.sparse.linalg``, or an ImportError saying how to install them."""
    try:
        from scipy import sparse
        from scipy.sparse import linalg
    except ImportError as err:
        raise ImportError("surface integration needs scipy: pip install 'geoprior[surface]' (or pip install scipy)"
                          ) from err
    return sparse, linalg


def _have_pyamg() -> bool:
    try:
        import pyamg  # noqa: F401
    except ImportError:
        return False
    return True


def _one_blas_thread():
    """Context limiting BLAS to one thread (a no-op without threadpoolctl)."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return contextlib.nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


class SparseSolver:
    """Repeated solves of SPD (or PSD with a consistent right-hand side) systems that share one pattern.

    ``rtol``: relative residual of the iterative backends. ``maxiter``: their iteration cap (default 20 * sqrt(N)
    + 200 for cg, 400 for amg); running into it raises :class:`ConvergenceError`.
    """

    def __init__(self, backend: Backend = "auto", *, rtol: float = 1e-6, maxiter: int | None = None) -> None:
        if backend not in ("auto", "direct", "amg", "cg"):
            raise ValueError(f"solver must be 'auto', 'direct', 'amg' or 'cg', got {backend!r}")
        if backend == "amg" and not _have_pyamg():
            raise ImportError("solver='amg' needs pyamg: pip install 'geoprior[surface]' (or pip install pyamg)")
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
        return "amg" if _have_pyamg() else "cg"

    def solve(self, matrix, rhs: np.ndarray, x0: np.ndarray | None = None, *, rtol: float | None = None
              ) -> tuple[np.ndarray, int]:
        """(solution [N], iterations: 1 for direct). ``matrix`` [N, N] CSR, may change between calls; ``rtol``
        overrides the iterative backends' tolerance for this solve."""
        with _one_blas_thread():
            return self._solve(matrix, rhs, x0, self.rtol if rtol is None else float(rtol))

    def _solve(self, matrix, rhs: np.ndarray, x0: np.ndarray | None, rtol: float) -> tuple[np.ndarray, int]:
        _, linalg = import_scipy()
        N = rhs.size
        backend = self.resolve(N)
        if backend == "direct":
            y = linalg.spsolve(matrix.tocsc(), rhs)
            if not np.isfinite(y).all():
                raise ConvergenceError("sparse LU produced NaN/Inf (singular system)")
            return y, 1
        if backend == "amg":
            preconditioner = self._amg(matrix)
            maxiter = self.maxiter or 400
        else:
            diag = matrix.diagonal()
            inv = np.where(diag > 0, 1.0 / np.where(diag > 0, diag, 1.0), 1.0)
            preconditioner = linalg.LinearOperator((N, N), matvec=lambda x: inv * x, dtype=np.float64)
            maxiter = self.maxiter or int(20 * np.sqrt(N) + 200)
        count = [0]

        def callback(_: np.ndarray) -> None:
            count[0] += 1

        y, info = linalg.cg(matrix, rhs, x0=x0, rtol=rtol, atol=0.0, maxiter=maxiter, M=preconditioner,
                            callback=callback)
        self.total_iterations += count[0]
        if info != 0 or not np.isfinite(y).all():
            raise ConvergenceError(f"conjugate gradients ({backend}) did not reach rtol {rtol:g} in {maxiter} "
                                   "iterations")
        if backend == "amg":
            if self._fresh:
                self._iters_at_build, self._fresh = count[0], False
            elif count[0] - self._iters_at_build > AMG_SETUP_ITERATIONS:
                self._hierarchy = None  # the extra iterations cost more than a new hierarchy: rebuild next solve
        return y, count[0]

    def _amg(self, matrix):
        import pyamg

        if self._hierarchy is None:
            self._hierarchy = pyamg.ruge_stuben_solver(matrix, max_coarse=100, coarse_solver="pinv")
            self.builds += 1
            self._fresh = True
        return self._hierarchy.aspreconditioner(cycle="V")

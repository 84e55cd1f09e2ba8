"""BLAS threads: one thread for the solvers' small dense products.

Bottom layer. OpenBLAS parallelises small products; where a core is busy (torch's own threads after the network,
another process) its threads wait on each other: the shading stage's joint steps made ``tests/test_eval_capture.py``
take 236 s instead of 62 s (``docs/demo_model.md``), and a 128 x 128 least-squares solve ran ten times slower
(``docs/performance.md``). The shading stage's joint steps and the surface solves
run inside :func:`one_blas_thread`.
"""

from __future__ import annotations

from contextlib import AbstractContextManager

from threadpoolctl import threadpool_limits

__all__ = ["one_blas_thread"]


def one_blas_thread() -> AbstractContextManager:
    """A context in which BLAS (OpenBLAS, MKL, BLIS) uses one thread; the earlier limits come back on exit."""
    return threadpool_limits(limits=1, user_api="blas")

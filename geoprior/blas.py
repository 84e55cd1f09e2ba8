"""BLAS threads: one thread for the solvers' small dense products.

Bottom layer. OpenBLAS parallelises products as small as 64 x 64 x 15,000; where a core is busy (torch's own
threads after the network, another process) its threads wait on each other and such a product runs ten or more
times slower than on one thread (``docs/performance.md``). The shading stage's joint steps and the surface solves
run inside :func:`one_blas_thread`.
"""

from __future__ import annotations

from contextlib import AbstractContextManager

from threadpoolctl import threadpool_limits

__all__ = ["one_blas_thread"]


def one_blas_thread() -> AbstractContextManager:
    """A context in which BLAS (OpenBLAS, MKL, BLIS) uses one thread; the earlier limits come back on exit."""
    return threadpool_limits(limits=1, user_api="blas")

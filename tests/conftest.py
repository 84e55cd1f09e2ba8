"""Shared pytest fixtures, and one torch thread per pytest-xdist worker."""
import os

import pytest
import torch

from geoprior import GeometryBranch

if os.environ.get("PYTEST_XDIST_WORKER"):
    # ``-n 2`` (pyproject's addopts): two workers on a 2-core machine, each on one thread, rather than four threads
    # contending for two cores. Tests that need another count set it themselves and put it back.
    torch.set_num_threads(1)


@pytest.fixture(scope="module")
def branch() -> GeometryBranch:
    """A seeded micro geometry branch, one per test module (grafts may change its freezing state)."""
    torch.manual_seed(1)
    return GeometryBranch.from_preset("micro")

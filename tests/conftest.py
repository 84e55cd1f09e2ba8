"""Shared pytest fixtures."""
import pytest
import torch

from geoprior import GeometryBranch


@pytest.fixture(scope="module")
def branch() -> GeometryBranch:
    """A seeded micro geometry branch, one per test module (grafts may change its freezing state)."""
    torch.manual_seed(1)
    return GeometryBranch.from_preset("micro")

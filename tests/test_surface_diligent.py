"""Bilateral integration on a real DiLiGenT normal map (``../shared/real_dev/diligent_depth/cat``), scored as
Cao et al. (ECCV 2022) do: perspective, k = 2, mean absolute depth error in mm after the median scale."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
from fixtures_util import ROOT, shared_file_missing

from geoprior.surface import integrate

_spec = importlib.util.spec_from_file_location("surface_diligent", ROOT / "benchmarks" / "surface_diligent.py")
_bench = importlib.util.module_from_spec(_spec)  # the benchmark's loader and score, so both measure the same
_spec.loader.exec_module(_bench)
AUTHORS_MADE, load_object, made = _bench.AUTHORS_MADE, _bench.load_object, _bench.made

DATA = ROOT.parent / "shared" / "real_dev" / "diligent_depth"


def _cat() -> tuple:
    folder = DATA / "cat"
    if not (folder / "normal_map.png").is_file():
        shared_file_missing(f"DiLiGenT development object {folder} is absent (place shared/ beside the repo)")
    return load_object(folder)


@pytest.mark.parametrize("scheme, bar", [("paper", "paper"), ("geoprior", "default")])
def test_cat_depth_error_meets_the_published_figure(scheme: str, bar: str) -> None:
    normals, mask, camera, depth_gt = _cat()
    surface = integrate(normals, mask, camera, "bini", k=2.0, scheme=scheme, back_facing="clamp")
    error = made(surface.depth, depth_gt, mask)
    published = AUTHORS_MADE["cat"]  # 0.07 mm
    # the bars: paper within 5 % or 0.03 mm; default at most +10 % or +0.03 mm. Measured 0.0742 / 0.0640 mm
    if bar == "paper":
        assert abs(error - published) <= max(0.05 * published, 0.03), error
        assert 9 <= surface.iterations <= 13  # measured 11: the paper's stopping rule on its own iterates
    else:
        assert error <= published + max(0.1 * published, 0.03), error  # the render-tuned "sharp": 0.23 mm


def test_load_object_reads_the_diligent_frame() -> None:
    normals, mask, camera, depth_gt = _cat()
    assert normals.shape == (*mask.shape, 3) and mask.sum() == 44319
    assert np.median(normals[mask][:, 2]) > 0.5  # z toward the camera
    assert camera.fx == pytest.approx(3772.077, abs=1e-3) and camera.cx == pytest.approx(305.875)
    assert 1400 < np.median(depth_gt[mask]) < 1600  # mm

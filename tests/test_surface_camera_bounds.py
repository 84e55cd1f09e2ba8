"""Intrinsics are bounded: a focal of 1e40 px (or 0.5, NaN, ...) is refused with a message naming where it came
from, by ``integrate --focal``, by an intrinsics file and by :func:`check_focal`, which ``predict`` shares; never an
overflow deep in the writers ("negative dimensions are not allowed", issue 32)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from helpers import run_cli, sphere_normals

from geoprior.io.normal_maps import write_normal_png
from geoprior.surface.projection import FOCAL_RANGE_PX, PerspectiveCamera, check_focal, read_intrinsics


@pytest.mark.parametrize("value", [1e40, float("inf"), float("nan"), 0.0, 0.5, -5.0, "wide"])
def test_check_focal_refuses_what_is_no_focal_length(value) -> None:
    with pytest.raises(ValueError, match="--focal: a focal length must be"):
        check_focal(value)


def test_check_focal_passes_the_range_and_cameras_share_it(tmp_path: Path) -> None:
    low, high = FOCAL_RANGE_PX
    assert check_focal("600") == 600.0 and check_focal(low) == low and check_focal(high) == high
    with pytest.raises(ValueError, match="fx: a focal length must be between"):
        PerspectiveCamera.from_focal(1e40, (24, 24))
    with pytest.raises(ValueError, match="principal point"):
        PerspectiveCamera(600.0, 600.0, 1e40, 12.0)
    path = tmp_path / "K.txt"
    np.savetxt(path, [[600, 0, 12], [0, 1e40, 12], [0, 0, 1]])
    with pytest.raises(ValueError, match=r"K.txt: fy: a focal length must be between"):
        read_intrinsics(path)


@pytest.mark.parametrize(("focal", "fragment"), [("1e40", "got 1e+40"), ("0.001", "got 0.001")])
def test_integrate_refuses_an_unbounded_focal_before_anything_runs(focal: str, fragment: str, tmp_path: Path,
                                                                  capsys) -> None:
    pytest.importorskip("scipy")
    normals, mask = sphere_normals(24, 24, 9.0)
    write_normal_png(tmp_path / "n.png", normals, 16, mask=mask)
    out = tmp_path / "out"
    status, _, stderr = run_cli(capsys, "integrate", tmp_path / "n.png", "-o", out, "--focal", focal,
                                "--method", "poisson")
    assert status == 1 and "--focal: a focal length must be between 1 and 1e+07 pixels" in stderr, stderr
    assert fragment in stderr and "negative dimensions" not in stderr and "Traceback" not in stderr
    assert not out.exists()
    assert run_cli(capsys, "integrate", tmp_path / "n.png", "-o", out, "--focal", "600", "--method", "poisson")[0] == 0

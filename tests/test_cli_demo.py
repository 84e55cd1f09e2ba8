"""The README's main job (``geoprior demo``) end to end on the embedded scene."""
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from geoprior.cli import main
from geoprior.render.blob import render_blob


def test_blob_scene_is_deterministic_and_consistent():
    a, b = render_blob(48, 6, seed=3), render_blob(48, 6, seed=3)
    assert np.array_equal(a.images, b.images) and not np.array_equal(a.images, render_blob(48, 6, seed=4).images)
    n = a.normals[a.mask]
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1, atol=1e-5)
    assert (n[:, 2] > 0).all()


def test_demo_writes_pictures_and_results(tmp_path):
    """The shipped demo weights (no --checkpoint), as a user runs it: both methods reach their measured error."""
    out = tmp_path / "demo"
    assert main(["demo", "-o", str(out), "--size", "48"]) == 0
    results = json.loads((out / "results.json").read_text())
    assert set(results["methods"]) == {"woodham", "geounips", "geounips+shading"}
    assert results["checkpoint"].endswith("demo.safetensors")
    assert results["methods"]["woodham"]["mae_deg"] < 10  # calibrated least squares on a glossy blob: 3.7 measured
    # GeoUniPS, the shipped demo weights as their sidecar says (one tile, decoder chunks of 1024), 48² scene:
    # measured 11.12 (seed 0), 12.81 (1), 9.93 (2) deg; band = that range widened by its width on each side. Random
    # weights score ~80, 512² defaults fail the band only in time, a lost preset fails to load.
    assert 7.0 <= results["methods"]["geounips"]["mae_deg"] <= 15.7
    # the same K = 16 normals refined with the shading, no lights given: measured 4.74 (seed 0), 5.53 (1), 2.96 (2)
    # deg at 48²; the bar is 8 deg, and the network alone is above it
    shading = results["methods"]["geounips+shading"]
    assert not shading["calibrated"] and shading["mae_deg"] <= 8.0 < results["methods"]["geounips"]["mae_deg"]
    assert shading["by_k"]["K=1"] is None and shading["by_k"]["K=16"]["depth_scale"] > 1.0  # highlights unflatten
    summary = cv2.imread(str(out / "summary.png"))
    assert summary is not None and summary.shape[1] == 8 * 192
    assert summary.shape[0] == 2 * (192 + 22)  # a row for K = 16 and a row for K = 1
    assert results["ks"] == [16, 1] and results["methods"]["woodham"]["by_k"]["K=1"] is None  # needs 3 lights
    by_k = results["methods"]["geounips"]["by_k"]
    assert set(by_k) == {"K=16", "K=1"} and by_k["K=16"]["mae_deg"] == results["methods"]["geounips"]["mae_deg"]
    sidecar = json.loads((Path(results["checkpoint"]).with_suffix(".json")).read_text())
    # K = 1 (one image, the prior's part): measured 11.67 deg (seed 0; 12.71 / 12.10 for seeds 1 / 2) at 48²,
    # about the K = 16 figure, as the network ignores most shading; band +-4 deg
    assert by_k["K=1"]["mae_deg"] == pytest.approx(11.67, abs=4.0)
    assert results["model"] == sidecar["what"]  # one line: what the model is
    assert cv2.imread(str(out / "geounips_k1_normal.png")) is not None
    for name in ("inputs.png", "normal_gt.png", "woodham_normal.png", "woodham_error30.png", "geounips_normal.png",
                 "geounips_shading_normal.png", "geounips_shading_error30.png"):
        assert cv2.imread(str(out / name)) is not None, name
    assert main(["demo", "-o", str(out), "--size", "48"]) == 1  # refuses to overwrite without --overwrite


def test_demo_real_runs_the_shipped_hand_held_capture_and_keeps_the_shading_detail(tmp_path):
    """demo --real: the basket shipped with the package (LINO-UniPS's, MIT, its licence beside it) through the
    default pipeline: the stage refuses its frame (gap 4.06 < 4.5 measured) but keeps its detail on the network's,
    so the default is not the network's smooth map; the shading forced on differs again."""
    from geoprior.captures import basket_folder

    folder = basket_folder()
    assert sorted(p.name for p in folder.iterdir()) == [f"L_{i}.png" for i in range(1, 9)]
    licence = (folder.parent / "LICENSE.lino_basket").read_text()
    assert "MIT License" in licence and "Copyright (c) 2025 houyuanchen111" in licence
    assert "github.com/houyuanchen111/LINO_UniPS" in (folder.parent / "README.md").read_text()
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+; a wheel carries them only if package-data names them

    declared = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())["tool"]["setuptools"][
        "package-data"]["geoprior.captures"]
    shipped = {p.relative_to(folder.parent) for p in folder.parent.rglob("*") if p.is_file() and p.suffix != ".py"
               and "__pycache__" not in p.parts}
    assert shipped == {p.relative_to(folder.parent) for pattern in declared for p in folder.parent.glob(pattern)}
    out = tmp_path / "real"
    assert main(["demo", "--real", "-o", str(out)]) == 0
    results = json.loads((out / "results.json").read_text())
    assert "LINO-UniPS" in results["capture"] and results["images"] == 8 and results["size"] == [320, 320]
    assert results["default"]["outcome"] == "detail" and results["default"]["detail"]["sigma_px"] == 16.0
    maps = {name: cv2.imread(str(out / f"{name}_normal.png")).astype(np.float64) / 255 * 2 - 1
            for name in ("network", "default", "shading_on")}

    def mean_angle(a, b):
        cosine = np.sum(a * b, -1) / np.linalg.norm(a, axis=-1) / np.linalg.norm(b, axis=-1)
        return float(np.degrees(np.arccos(np.clip(cosine, -1, 1))).mean())

    assert mean_angle(maps["default"], maps["network"]) > 5 and mean_angle(maps["default"], maps["shading_on"]) > 5
    summary = cv2.imread(str(out / "summary.png"))
    assert summary.shape == (256 + 22, 4 * 256, 3)
    assert main(["demo", "--real", "-o", str(out)]) == 1  # not empty: --overwrite to replace

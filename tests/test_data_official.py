"""Golden parity of geoprior.data.official.load_official with the official loader (shared fixture realdata_loader).

Fixture layout and conventions: shared/fixtures/README.md section 6. Every configuration value comes from
expected.json; reference tensors from expected.safetensors (official layout: I [1, 3, h, h, K], N [1, 3, H0, W0]).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from fixtures_util import require_fixture

from geoprior.data.official import list_official_images, load_official

FIXTURE_DIR = (require_fixture("realdata_loader/expected.json", "realdata_loader/expected.safetensors")
               / "realdata_loader")

EXPECTED = json.loads((FIXTURE_DIR / "expected.json").read_text())
LOADER_ARGS = EXPECTED["loader_args"]
RUNS = sorted(EXPECTED["runs"])

# The fixture README asks for parity within 1e-6 on every loaded value.
ATOL = 1e-6
# Sums over 512 x 512 pixels depend on the summation order, so the stats are compared relatively.
RTOL_STATS = 1e-6


@pytest.fixture(scope="module")
def reference() -> dict[str, np.ndarray]:
    safetensors_numpy = pytest.importorskip("safetensors.numpy", reason="safetensors is needed to read the fixture")
    return safetensors_numpy.load_file(str(FIXTURE_DIR / "expected.safetensors"))


def _load(run: str):
    cfg = EXPECTED["runs"][run]
    return load_official(
        FIXTURE_DIR / cfg["object"],
        cfg["max_image_num"],
        cfg["np_seed"],
        margin=LOADER_ARGS["mask_margin"],
        max_res=LOADER_ARGS["max_image_res"],
        prefix=LOADER_ARGS["test_prefix"].rstrip("*"),
    )


@pytest.fixture(scope="module")
def loaded() -> dict:
    return {run: _load(run) for run in RUNS}


@pytest.mark.parametrize("obj", sorted(EXPECTED["objects"]))
def test_fixture_object_files(obj: str) -> None:
    info = EXPECTED["objects"][obj]
    folder = FIXTURE_DIR / obj
    assert sorted(p.name for p in folder.iterdir()) == info["files"]
    assert obj.endswith(LOADER_ARGS["test_ext"])


@pytest.mark.parametrize("run", RUNS)
def test_fixture_selection_and_roi(run: str, loaded: dict, reference: dict) -> None:
    cfg, data = EXPECTED["runs"][run], loaded[run]
    info = EXPECTED["objects"][cfg["object"]]
    files = list_official_images(FIXTURE_DIR / cfg["object"], LOADER_ARGS["test_prefix"].rstrip("*"))
    assert [p.name for p in files] == cfg["sorted_files"]
    assert data.order.tolist() == cfg["order"] == reference[f"{run}/order"].tolist()
    assert [data.files[i].name for i in data.order] == cfg["order_files"]
    assert data.full_hw == (info["H0"], info["W0"])
    assert [*data.full_hw, *data.roi] == cfg["roi"] == reference[f"{run}/roi"][0].tolist()
    assert data.working_size == cfg["h"]
    assert [len(data.order)] == cfg["nImgArray"] == reference[f"{run}/nImgArray"].tolist()


@pytest.mark.parametrize("run", RUNS)
def test_fixture_images(run: str, loaded: dict, reference: dict) -> None:
    cfg, data = EXPECTED["runs"][run], loaded[run]
    image = data.images.transpose(3, 1, 2, 0)[None]  # [K, h, h, 3] -> official [1, 3, h, h, K]
    assert list(image.shape) == cfg["I_shape"] == reference[f"{run}/I_shape"].tolist()
    rows = reference[f"{run}/I_grid_rows"]
    np.testing.assert_allclose(image[:, :, rows][:, :, :, rows], reference[f"{run}/I_grid"], rtol=0, atol=ATOL)
    r0, c0 = reference[f"{run}/I_crop_origin"]
    np.testing.assert_allclose(image[:, :, r0 : r0 + 24, c0 : c0 + 24], reference[f"{run}/I_crop"], rtol=0, atol=ATOL)

    planes = image[0].astype(np.float64)  # [3, h, h, K]
    stats = np.stack([planes.sum(axis=(1, 2)), (planes**2).sum(axis=(1, 2)), planes.max(axis=(1, 2))], axis=-1)
    np.testing.assert_allclose(stats.transpose(1, 0, 2), reference[f"{run}/I_stats64"], rtol=RTOL_STATS, atol=ATOL)
    assert abs(float(np.abs(image).max()) - cfg["max_abs_I"]) <= ATOL
    channel_mean = data.images.mean(axis=3)  # [K, h, h]
    np.testing.assert_allclose(channel_mean[:, data.mask].max(axis=1), cfg["max_rgb_mean_in_mask"], rtol=0, atol=ATOL)


@pytest.mark.parametrize("run", RUNS)
def test_fixture_mask(run: str, loaded: dict, reference: dict) -> None:
    cfg, data = EXPECTED["runs"][run], loaded[run]
    assert [1, 1, *data.mask.shape] == cfg["mask_shape"] == reference[f"{run}/mask_shape"].tolist()
    assert int(data.mask.sum()) == cfg["mask_sum"]
    np.testing.assert_array_equal(np.packbits(data.mask.ravel()), reference[f"{run}/mask_packbits"])


@pytest.mark.parametrize("run", RUNS)
def test_fixture_normal_gt(run: str, loaded: dict, reference: dict) -> None:
    cfg, data = EXPECTED["runs"][run], loaded[run]
    normals = data.normal_gt.transpose(2, 0, 1)[None]  # [H0, W0, 3] -> [1, 3, H0, W0]
    assert list(normals.shape) == cfg["N_shape"] == reference[f"{run}/N_shape"].tolist()
    np.testing.assert_allclose(normals[:, :, ::4, ::4], reference[f"{run}/N_grid"], rtol=0, atol=ATOL)
    planes = normals[0].astype(np.float64)
    stats = np.stack([planes.sum(axis=(1, 2)), (planes**2).sum(axis=(1, 2)), np.abs(planes).max(axis=(1, 2))], -1)
    np.testing.assert_allclose(stats, reference[f"{run}/N_stats64"], rtol=RTOL_STATS, atol=ATOL)
    assert abs(float(np.abs(normals).max()) - cfg["max_abs_N"]) <= ATOL


@pytest.mark.parametrize("run", RUNS)
def test_fixture_rerun_identical(run: str, loaded: dict) -> None:
    again = _load(run)
    assert EXPECTED["runs"][run]["rerun_identical"]
    np.testing.assert_array_equal(again.images, loaded[run].images)
    np.testing.assert_array_equal(again.order, loaded[run].order)

"""The capture check (:mod:`geoprior.eval.capture`): one test per finding, each against a clean counterpart.

Real cases are built from the DiLiGenT development objects (``../shared/real_dev/diligent_crop``; skipped when
absent): every other image shifted by 3 px, 8 images whose calibrated lights lie within 10 deg of one direction,
4x exposure clipped to full scale, 2 images, room light (0.3 x the mean image added to each), a repeated image;
the clean cases are K = 16 (the subsets of ``predict --max-images 16 --seed S``) and all 96 images.
"""

from __future__ import annotations

import functools
import importlib.util
import json

import cv2
import numpy as np
import pytest
from fixtures_util import ROOT, shared_file_missing

from geoprior.eval.capture import (
    THRESHOLDS,
    CaptureCheck,
    check_capture,
    check_folder,
    check_object,
    light_coverage_image,
    light_spread_deg,
)
from geoprior.io.objects import PSObject, read_object
from geoprior.predict import select_images
from geoprior.render.blob import render_blob, write_diligent

_spec = importlib.util.spec_from_file_location("capture_check", ROOT / "benchmarks" / "capture_check.py")
_bench = importlib.util.module_from_spec(_spec)  # the benchmark's cases, so the docs' figures are these tests'
_spec.loader.exec_module(_bench)
alike_indices, quantised, shifted, OBJECTS = _bench.alike_indices, _bench.quantised, _bench.shifted, _bench.OBJECTS

DATA = ROOT.parent / "shared" / "real_dev" / "diligent_crop"


@functools.lru_cache(maxsize=None)
def _diligent(name: str) -> PSObject:
    folder = DATA / name
    if not (folder / "filenames.txt").is_file():
        shared_file_missing(f"DiLiGenT development object {folder} is absent (place shared/ beside the repo)")
    return read_object(folder)


def _codes(check: CaptureCheck) -> list[str]:
    return [f.code for f in check.findings]


def _subset(obj: PSObject, indices: np.ndarray, images: np.ndarray | None = None) -> CaptureCheck:
    stack = obj.images[indices] if images is None else images
    return check_capture(stack, obj.mask, names=[obj.files[i].name for i in indices], name=obj.name,
                         calibrated=obj.light_dirs[indices])


# --------------------------------------------------------------------------------------- clean real captures


@pytest.mark.parametrize("name", OBJECTS)
def test_predict_subsets_of_16_have_no_finding_and_the_calibrated_spread(name: str) -> None:
    obj = _diligent(name)
    for seed in range(3):
        check = _subset(obj, select_images(obj.num_images, 16, seed))
        assert check.ok, (seed, [f.line() for f in check.findings])
        true = light_spread_deg(obj.light_dirs[select_images(obj.num_images, 16, seed)])
        # the bar: the spread fitted from the images within 5 deg of the calibration's (measured <= 2.6)
        assert abs(check.measures["light_spread_deg"] - true) <= 5.0, (seed, check.measures["light_spread_deg"], true)


@pytest.mark.parametrize("name", OBJECTS)
def test_all_96_images_have_no_finding_and_the_calibrated_spread(name: str) -> None:
    obj = _diligent(name)
    check = check_object(obj)
    assert check.ok, [f.line() for f in check.findings]
    true = light_spread_deg(obj.light_dirs)
    assert abs(check.measures["light_spread_deg"] - true) <= 5.0, (check.measures["light_spread_deg"], true)
    assert check.measures["calibrated_light_spread_deg"] == pytest.approx(true)


# ---------------------------------------------------------------------------------------- one per finding


@pytest.mark.parametrize("name", OBJECTS)
def test_every_other_image_shifted_by_3_px_is_moved(name: str) -> None:
    obj = _diligent(name)
    indices = select_images(obj.num_images, 16, 0)
    check = _subset(obj, indices, shifted(obj.images[indices], 3))
    moved = [f for f in check.findings if f.code == "moved"]
    assert moved and moved[0].value > THRESHOLDS["shift_px"] and moved[0].images, _codes(check)
    assert moved[0].images[0].endswith(".png")  # the images are named


@pytest.mark.parametrize("name", OBJECTS)
def test_lights_within_10_deg_of_one_direction_are_alike(name: str) -> None:
    obj = _diligent(name)
    indices = alike_indices(obj.light_dirs, 8, 10.0)
    check = _subset(obj, indices)
    assert _codes(check) == ["lights_alike"], [f.line() for f in check.findings]
    assert check.measures["light_spread_deg"] < THRESHOLDS["light_spread_deg"]  # calibrated 7.2-7.3 deg


@pytest.mark.parametrize("name", OBJECTS)
def test_four_times_the_exposure_is_overexposed(name: str) -> None:
    obj = _diligent(name)
    indices = select_images(obj.num_images, 16, 0)
    check = _subset(obj, indices, quantised(4 * obj.images[indices]))
    over = [f for f in check.findings if f.code == "overexposed"]
    assert over and over[0].value > THRESHOLDS["clipped_fraction"], _codes(check)
    assert check.measures["clipped_fraction_max"] == over[0].value


@pytest.mark.parametrize("name", OBJECTS)
def test_two_images_are_too_few(name: str) -> None:
    obj = _diligent(name)
    check = _subset(obj, select_images(obj.num_images, 2, 0))
    assert _codes(check) == ["too_few_images"] and len(check.findings[0].images) == 2


@pytest.mark.parametrize("name", OBJECTS)
def test_room_light_is_found(name: str) -> None:
    obj = _diligent(name)
    indices = select_images(obj.num_images, 16, 0)
    room = 0.3 * obj.images.mean(axis=0)  # a broad light on in every shot
    check = _subset(obj, indices, quantised(obj.images[indices] + room))
    assert "room_light" in _codes(check), check.measures
    assert check.measures["constant_share"] > THRESHOLDS["constant_share"]


@pytest.mark.parametrize("name", OBJECTS)
def test_a_repeated_image_is_a_duplicate(name: str) -> None:
    obj = _diligent(name)
    indices = np.concatenate([select_images(obj.num_images, 16, 0), select_images(obj.num_images, 16, 0)[:1]])
    check = check_capture(obj.images[indices], obj.mask, names=[f"{k}_{obj.files[i].name}"
                                                               for k, i in enumerate(indices)])
    duplicates = [f for f in check.findings if f.code == "duplicates"]
    assert duplicates and set(duplicates[0].images) == {f"0_{obj.files[indices[0]].name}",
                                                        f"16_{obj.files[indices[0]].name}"}, _codes(check)


# ------------------------------------------------------------------------------------ rendered captures


@pytest.mark.parametrize("seed", range(3))
def test_the_demo_blob_has_no_finding(seed: int) -> None:
    scene = render_blob(seed=seed)
    check = check_capture(scene.images, scene.mask, calibrated=scene.light_dirs)
    assert check.ok, [f.line() for f in check.findings]
    assert abs(check.measures["light_spread_deg"] - light_spread_deg(scene.light_dirs)) <= 5.0


def test_a_dim_capture_is_underexposed() -> None:
    scene = render_blob(seed=0)
    assert "underexposed" not in _codes(check_capture(scene.images, scene.mask))
    dim = np.rint(scene.images * 0.004 * 255) / 255  # 8-bit at 1/250 of the light: one or two levels
    check = check_capture(dim.astype(np.float32), scene.mask)
    assert "underexposed" in _codes(check)
    assert check.measures["dark_fraction_max"] > THRESHOLDS["dark_fraction"]


def test_a_bright_background_without_a_mask_is_found() -> None:
    scene = render_blob(seed=0)
    dark = check_capture(scene.images, None)
    assert "bright_background" not in _codes(dark), dark.measures
    bright = np.where(scene.mask[None, :, :, None], scene.images, 0.5).astype(np.float32)
    check = check_capture(bright, None)
    assert "bright_background" in _codes(check)
    assert "bright_background" not in _codes(check_capture(bright, scene.mask))  # a mask is the fix


@pytest.mark.parametrize("kind", ["bit depth", "size"])
def test_images_of_mixed_bit_depth_or_size_are_found(tmp_path, kind: str) -> None:
    folder = write_diligent(render_blob(size=64, num_lights=8, seed=0), tmp_path / "blobPNG")
    assert "mixed_files" not in _codes(check_folder(folder))
    image = cv2.imread(str(folder / "003.png"), cv2.IMREAD_UNCHANGED)
    odd = (image // 257).astype(np.uint8) if kind == "bit depth" else cv2.resize(image, (48, 48))
    cv2.imwrite(str(folder / "003.png"), odd)
    check = check_folder(folder)
    assert _codes(check) == ["mixed_files"] and check.findings[0].images == ("003.png",)


def test_the_spread_is_the_mean_angle_from_the_mean_direction() -> None:
    polar = np.radians(30.0)
    azimuth = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    ring = np.stack([np.sin(polar) * np.cos(azimuth), np.sin(polar) * np.sin(azimuth),
                     np.full(12, np.cos(polar))], axis=1)
    assert light_spread_deg(ring) == pytest.approx(30.0)
    assert light_spread_deg(3.0 * ring) == pytest.approx(30.0)  # lengths (intensities) do not count


def test_the_record_and_the_picture() -> None:
    scene = render_blob(seed=0)
    check = check_capture(scene.images, scene.mask, calibrated=scene.light_dirs)
    record = json.loads(json.dumps(check.to_json()))
    assert record["ok"] and record["findings"] == [] and len(record["fitted_lights"]) == 16
    picture = light_coverage_image(check, size=200)
    assert picture.shape == (240, 200, 3) and picture.dtype == np.uint8
    orange = (picture[..., 0] > 200) & (picture[..., 1] > 100) & (picture[..., 1] < 180) & (picture[..., 2] < 60)
    assert orange.sum() > 16 * 10  # 16 fitted dots (and the legend's)
    flagged = check_capture(scene.images[:2], scene.mask)
    assert flagged.findings[0].line().startswith("too_few_images: 2 image(s)")

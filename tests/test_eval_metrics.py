"""geoprior.eval.metrics: angular error, the two MAE protocols, and the table formatter."""

from __future__ import annotations

import csv
import io

import numpy as np
import pytest

from geoprior.eval import angular_error_map, format_error_table, gt_valid_mask, mean_angular_error


def _tilt(normals: np.ndarray, degrees: float) -> np.ndarray:
    """Each unit normal turned by exactly ``degrees`` (towards a perpendicular direction)."""
    side = np.cross(normals, [1.0, 0.0, 0.0])
    side /= np.linalg.norm(side, axis=-1, keepdims=True)
    t = np.radians(degrees)
    return np.cos(t) * normals + np.sin(t) * side


def _field(h: int = 6, w: int = 7) -> np.ndarray:
    rng = np.random.default_rng(0)
    normals = rng.normal(size=(h, w, 3))
    normals[..., 2] = np.abs(normals[..., 2]) + 0.5
    return normals / np.linalg.norm(normals, axis=-1, keepdims=True)


def test_identical_maps_have_zero_error() -> None:
    gt = _field()
    err = angular_error_map(gt, gt)
    assert err.shape == gt.shape[:2] and err.max() < 1e-5
    assert mean_angular_error(gt, gt, np.ones(gt.shape[:2], bool)) < 1e-5
    # the official UniPS eps (|n| + 1e-12) and 1 - 1e-12 clip leave about 1e-4 deg on a perfect pixel
    assert 0 < mean_angular_error(gt, gt, protocol="gt_valid") < 2e-4


def test_known_rotation_and_scale_invariance() -> None:
    gt = _field()
    pred = 3.0 * _tilt(gt, 30.0)  # renormalised before comparing
    np.testing.assert_allclose(angular_error_map(pred, gt), 30.0, atol=1e-9)
    np.testing.assert_allclose(angular_error_map(-gt, gt), 180.0, atol=1e-4)


def test_mask_zeroes_error_map_outside() -> None:
    gt = _field()
    mask = np.zeros(gt.shape[:2], bool)
    mask[2:4, 3:5] = True
    err = angular_error_map(_tilt(gt, 10.0), gt, mask)
    assert not err[~mask].any()
    np.testing.assert_allclose(err[mask], 10.0, atol=1e-9)


def test_protocols_differ_on_zero_gt_and_invalid_predictions() -> None:
    gt = _field(4, 5)
    gt[0, 0] = 0.0  # GT hole inside the object mask (DiLiGenT pot2 has 73 such pixels)
    mask = np.ones((4, 5), bool)
    pred = gt.copy()
    pred[0, 0] = (0.0, 0.0, 1.0)
    pred[1, 1] = 0.0  # invalid prediction (outside the roi / failed validity test)
    pred[2, 2] = np.nan
    # "mask" (DiLiGenT official): 20 pixels, three of them at 90 deg (GT hole, zero and NaN predictions)
    assert mean_angular_error(pred, gt, mask, protocol="mask") == pytest.approx(3 * 90 / 20, abs=1e-3)
    # "gt_valid" (UniPS family): the GT hole is not counted; invalid predictions still count 90 deg
    assert gt_valid_mask(gt).sum() == 19
    assert mean_angular_error(pred, gt, protocol="gt_valid") == pytest.approx(2 * 90 / 19, abs=1e-3)
    sub = np.zeros((4, 5), bool)
    sub[1:, 1:] = True  # intersected with a mask when one is given (LINO multiplies GT by mask.png)
    assert mean_angular_error(pred, gt, sub, protocol="gt_valid") == pytest.approx(2 * 90 / 12, abs=1e-3)


def test_gt_valid_threshold() -> None:
    gt = np.zeros((1, 4, 3))
    gt[0, :, 2] = [1.0, 1.49, 1.5, 0.4]
    np.testing.assert_array_equal(gt_valid_mask(gt)[0], [True, True, False, False])


def test_metric_errors() -> None:
    gt = _field()
    with pytest.raises(ValueError, match="needs a mask"):
        mean_angular_error(gt, gt)
    with pytest.raises(ValueError, match="no pixel"):
        mean_angular_error(gt, gt, np.zeros(gt.shape[:2], bool))
    with pytest.raises(ValueError, match="protocol"):
        mean_angular_error(gt, gt, protocol="median")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="differ in shape"):
        angular_error_map(gt[:2], gt)


def test_markdown_table_with_mean_row() -> None:
    table = format_error_table({"ball": 4.1, "bear": 8.39, "cat": 8.41})
    lines = table.strip().splitlines()
    assert lines[0] == "| object | MAE |"
    assert lines[1] == "|---|---:|"
    assert lines[2] == "| ball | 4.10 |"
    assert lines[-1] == f"| mean | {(4.1 + 8.39 + 8.41) / 3:.2f} |"


def test_csv_table_multiple_columns_and_missing_entries() -> None:
    results = {"ball": {"L2": 4.10, "ours": 2.0}, "bear": {"L2": 8.39}}
    rows = list(csv.reader(io.StringIO(format_error_table(results, fmt="csv", digits=3))))
    assert rows[0] == ["object", "L2", "ours"]
    assert rows[1] == ["ball", "4.100", "2.000"]
    assert rows[2] == ["bear", "8.390", ""]
    assert rows[3] == ["mean", f"{(4.10 + 8.39) / 2:.3f}", "2.000"]
    assert len(format_error_table(results, mean_row=False).strip().splitlines()) == 4
    with pytest.raises(ValueError, match="format"):
        format_error_table(results, fmt="html")  # type: ignore[arg-type]

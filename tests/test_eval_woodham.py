"""Woodham least squares on a synthetic Lambertian sphere in DiLiGenT's file formats; read_diligent round trip."""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers import angles_deg

from geoprior.eval import RGB2GRAY_WEIGHTS, mean_angular_error, woodham, woodham_object
from geoprior.io import read_diligent, read_object

H, W = 48, 56
NUM_LIGHTS = 12


def _sphere() -> tuple[np.ndarray, np.ndarray]:
    """Normals [H, W, 3] (x right, y up, z to the camera) of a sphere and the mask [H, W] of its central cap."""
    rows, cols = np.mgrid[:H, :W].astype(np.float64)
    x, y = (cols - 28) / 20, -(rows - 24) / 20
    z = np.sqrt(np.clip(1 - x**2 - y**2, 0, None))
    mask = z > np.cos(np.radians(50))  # every light below sees every mask pixel: no attached shadows
    normals = np.stack([x, y, z], axis=-1) * mask[..., None]
    return normals, mask


def _lights(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    polar = np.radians(rng.uniform(5, 30, NUM_LIGHTS))
    azimuth = rng.uniform(0, 2 * np.pi, NUM_LIGHTS)
    dirs = np.stack([np.sin(polar) * np.cos(azimuth), np.sin(polar) * np.sin(azimuth), np.cos(polar)], axis=-1)
    intensities = rng.uniform(0.4, 1.2, (NUM_LIGHTS, 3))  # strongly coloured, so channel order matters
    return dirs, intensities


@pytest.fixture()
def diligent_object(tmp_path: Path) -> dict:
    """A DiLiGenT-format folder ``pmsData/spherePNG`` with everything the real one holds (spec datasets.md 1.1)."""
    rng = np.random.default_rng(7)
    normals, mask = _sphere()
    dirs, intensities = _lights(rng)
    rows, cols = np.mgrid[:H, :W]
    albedo = np.array([0.65, 0.5, 0.35]) * (0.8 + 0.2 * np.sin(rows / 5.0) * np.cos(cols / 7.0))[..., None]
    folder = tmp_path / "pmsData" / "spherePNG"
    folder.mkdir(parents=True)
    names = [f"{k + 1:03d}.png" for k in range(NUM_LIGHTS)]
    written = []
    for k, name in enumerate(names):
        shading = np.clip(normals @ dirs[k], 0, None) * mask
        image = albedo * intensities[k] * shading[..., None]  # [H, W, 3] RGB, below 1
        pixels = np.rint(image * 65535).astype(np.uint16)
        assert cv2.imwrite(str(folder / name), np.ascontiguousarray(pixels[..., ::-1]))
        written.append(pixels)
    (folder / "filenames.txt").write_text("\n".join(names) + "\n")
    np.savetxt(folder / "light_directions.txt", dirs, fmt="%.8f")
    np.savetxt(folder / "light_intensities.txt", intensities, fmt="%.8f")
    assert cv2.imwrite(str(folder / "mask.png"), np.repeat(mask[..., None].astype(np.uint8) * 255, 3, axis=2))
    png = np.minimum(np.rint((normals + 1) * 128), 255).astype(np.uint8) * mask[..., None].astype(np.uint8)
    assert cv2.imwrite(str(folder / "Normal_gt.png"), np.ascontiguousarray(png[..., ::-1]))
    try:
        from scipy.io import savemat
    except ImportError:
        has_mat = False
    else:
        savemat(folder / "Normal_gt.mat", {"Normal_gt": normals})
        has_mat = True
    return {"folder": folder, "normals": normals, "mask": mask, "dirs": dirs, "intensities": intensities,
            "pixels": np.stack(written), "names": names, "has_mat": has_mat}


def test_read_diligent_round_trip(diligent_object: dict) -> None:
    obj = read_diligent(diligent_object["folder"])
    assert obj.name == "sphere" and obj.bit_depth == 16
    assert [p.name for p in obj.files] == diligent_object["names"]
    np.testing.assert_allclose(obj.images, diligent_object["pixels"] / 65535.0, atol=1e-7)
    np.testing.assert_allclose(obj.light_dirs, diligent_object["dirs"], atol=1e-7)
    np.testing.assert_allclose(obj.light_intensities, diligent_object["intensities"], atol=1e-7)
    np.testing.assert_array_equal(obj.mask, diligent_object["mask"])
    if diligent_object["has_mat"]:
        assert obj.meta["normal_file"] == "Normal_gt.mat"
        np.testing.assert_allclose(obj.normal_gt, diligent_object["normals"], atol=1e-6)
    assert read_object(diligent_object["folder"]).meta == {**obj.meta, "format": "diligent"}


def test_diligent_folder_without_light_files_keeps_its_ground_truth(diligent_object: dict, caplog) -> None:
    """What an uncalibrated user has: images, filenames.txt, mask.png, Normal_gt.* -- no light files."""
    folder = diligent_object["folder"]
    (folder / "light_directions.txt").unlink()
    (folder / "light_intensities.txt").unlink()
    with caplog.at_level("INFO", logger="geoprior.io.objects"):
        obj = read_object(folder)
    assert obj.meta["format"] == "diligent"
    assert obj.light_dirs is None and obj.light_intensities is None
    assert [p.name for p in obj.files] == diligent_object["names"]
    assert obj.normal_gt is not None and obj.meta["normal_file"] in ("Normal_gt.mat", "Normal_gt.png")
    np.testing.assert_array_equal(obj.mask, diligent_object["mask"])
    said = caplog.text
    assert "read as diligent" in said and "GT normals from Normal_gt" in said and "no lights" in said


def test_read_diligent_png_gt_uses_diligent_decoding(diligent_object: dict) -> None:
    obj = read_diligent(diligent_object["folder"], normal_source="png")
    mask, normals = diligent_object["mask"], diligent_object["normals"]
    assert obj.meta["normal_file"] == "Normal_gt.png"
    assert not obj.normal_gt[~mask].any()
    assert angles_deg(obj.normal_gt[mask], normals[mask]).max() < 0.5  # 8-bit quantisation, v / 128 - 1


def test_read_diligent_follows_filenames_txt_order(diligent_object: dict) -> None:
    folder = diligent_object["folder"]
    reordered = diligent_object["names"][::-1]
    (folder / "filenames.txt").write_text("\n".join(reordered))
    dirs = diligent_object["dirs"][::-1]
    np.savetxt(folder / "light_directions.txt", dirs, fmt="%.8f")
    np.savetxt(folder / "light_intensities.txt", diligent_object["intensities"][::-1], fmt="%.8f")
    obj = read_diligent(folder)
    assert [p.name for p in obj.files] == reordered
    np.testing.assert_allclose(obj.images[0], diligent_object["pixels"][-1] / 65535.0, atol=1e-7)


def test_woodham_recovers_sphere_normals(diligent_object: dict) -> None:
    obj = read_diligent(diligent_object["folder"], normal_source="png")
    mask, normals = diligent_object["mask"], diligent_object["normals"]
    estimate = woodham_object(obj)
    assert estimate.shape == (H, W, 3)
    assert not estimate[~mask].any()
    errors = angles_deg(estimate[mask], normals[mask])
    assert errors.max() < 0.5  # noise-free Lambertian data; only 16-bit quantisation remains
    assert mean_angular_error(estimate, normals, mask, protocol="mask") < 0.5


def test_woodham_with_bgr_intensities_is_wrong(diligent_object: dict) -> None:
    obj = read_diligent(diligent_object["folder"])
    mask, normals = diligent_object["mask"], diligent_object["normals"]
    swapped = woodham(obj.images, obj.light_dirs, obj.mask, obj.light_intensities[:, ::-1])
    assert angles_deg(swapped[mask], normals[mask]).mean() > 1.0


def test_woodham_clamps_grey_like_matlab() -> None:
    dirs = np.array([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8], [0.0, 0.6, 0.8], [-0.6, 0.0, 0.8]])
    grey = np.array([0.9, 1.7, 0.5, 0.3])  # one specular observation above 1
    images = np.repeat(grey[:, None, None, None], 3, axis=3) * np.ones((1, 1, 1, 3))
    clamped = woodham(images, dirs)[0, 0]
    expected = np.linalg.lstsq(dirs, np.minimum(grey, 1.0), rcond=None)[0]
    np.testing.assert_allclose(clamped, expected / np.linalg.norm(expected), atol=1e-12)
    unclamped = woodham(images, dirs, clamp=False)[0, 0]
    assert angles_deg(clamped, unclamped) > 1.0
    np.testing.assert_allclose(RGB2GRAY_WEIGHTS, [0.298936, 0.587043, 0.114021], atol=1e-6)


def test_woodham_input_checks() -> None:
    images = np.ones((2, 4, 4, 3))
    with pytest.raises(ValueError, match="at least 3"):
        woodham(images, np.eye(3)[:2])
    with pytest.raises(ValueError, match="light_dirs"):
        woodham(np.ones((4, 4, 4, 3)), np.eye(3))


def test_diligent_reader_errors_name_the_file(diligent_object: dict) -> None:
    folder = diligent_object["folder"]
    np.savetxt(folder / "light_directions.txt", diligent_object["dirs"][:-1], fmt="%.8f")
    with pytest.raises(ValueError, match=r"light_directions\.txt"):
        read_diligent(folder)
    (folder / diligent_object["names"][3]).unlink()
    with pytest.raises(FileNotFoundError, match=re.escape(diligent_object["names"][3])):
        read_diligent(folder)

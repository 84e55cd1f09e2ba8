"""geoprior.io.objects readers and the official preprocessing in geoprior.data.transforms (synthetic folders)."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers import angles_deg

from geoprior.data.official import list_official_images, load_official
from geoprior.data.transforms import (
    crop_and_resize,
    mask_bounding_crop,
    max_normalise,
    uncrop_normals,
    working_size,
)
from geoprior.io import PSObject, detect_format, read_image_folder, read_luces, read_object, read_ps_folder
from geoprior.io.normal_maps import write_normal_png

H, W = 40, 48


def _write_rgb(path: Path, rgb: np.ndarray) -> None:
    assert cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1]))


def _ellipse(height: int, width: int, center: tuple[int, int], axes: tuple[int, int]) -> np.ndarray:
    rows, cols = np.mgrid[:height, :width]
    return ((rows - center[0]) / axes[0]) ** 2 + ((cols - center[1]) / axes[1]) ** 2 <= 1


def _ellipsoid_normals(mask: np.ndarray) -> np.ndarray:
    rows, cols = np.nonzero(mask)
    r0, c0 = rows.mean(), cols.mean()
    y = -(np.arange(mask.shape[0])[:, None] - r0) / (np.ptp(rows) / 2 + 1)
    x = (np.arange(mask.shape[1])[None, :] - c0) / (np.ptp(cols) / 2 + 1)
    x, y = np.broadcast_arrays(x, y)
    z = np.sqrt(np.clip(1 - x**2 - y**2, 0.05, None))
    normals = np.stack([x, y, z], -1)
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    return (normals * mask[..., None]).astype(np.float32)


def _make_ps_folder(root: Path, num_images: int = 4, dtype: type = np.uint8) -> tuple[Path, np.ndarray, np.ndarray]:
    folder = root / "thing.data"
    folder.mkdir()
    rng = np.random.default_rng(1)
    top = np.iinfo(dtype).max
    for k in range(num_images):
        _write_rgb(folder / f"L{k + 1:02d}.png", rng.integers(1, top, (H, W, 3)).astype(dtype))
    mask = _ellipse(H, W, (20, 24), (10, 14))
    assert cv2.imwrite(str(folder / "mask.png"), mask.astype(np.uint8) * 255)
    normals = _ellipsoid_normals(mask)
    write_normal_png(folder / "gt_normal.png", normals, 16, mask=mask)
    return folder, mask, normals


def _snapshot(folder: Path) -> dict[str, tuple[int, int, str]]:
    return {
        str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns, hashlib.sha256(p.read_bytes()).hexdigest())
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


# ----------------------------------------------------------------------------------------------------- readers


def test_ps_folder_reads_images_mask_and_gt(tmp_path: Path) -> None:
    folder, mask, normals = _make_ps_folder(tmp_path)
    obj = read_ps_folder(folder)
    assert isinstance(obj, PSObject) and obj.name == "thing"
    assert obj.images.shape == (4, H, W, 3) and obj.images.dtype == np.float32 and obj.bit_depth == 8
    assert [p.name for p in obj.files] == ["L01.png", "L02.png", "L03.png", "L04.png"]
    raw = cv2.imread(str(folder / "L02.png"), cv2.IMREAD_UNCHANGED)[..., ::-1]
    np.testing.assert_allclose(obj.images[1], raw / 255.0, atol=1e-7)
    np.testing.assert_array_equal(obj.mask, mask)
    assert angles_deg(obj.normal_gt[mask], normals[mask]).max() < 0.01  # 16-bit quantisation
    assert not obj.normal_gt[~mask].any()
    assert obj.light_dirs is None and obj.light_intensities is None


def test_ps_folder_glob_takes_only_real_images(tmp_path: Path) -> None:
    folder, _, _ = _make_ps_folder(tmp_path, num_images=2)
    (folder / "L03.txt").write_text("notes")
    (folder / "L07.tiff.bak").write_bytes(b"backup")  # the official glob takes this one and crashes
    (folder / "Lnotes.md").write_text("x")
    _write_rgb(folder / "L09.PNG", np.full((H, W, 3), 7, np.uint8))  # upper-case suffix is an image
    _write_rgb(folder / "other.png", np.full((H, W, 3), 7, np.uint8))  # wrong prefix
    obj = read_ps_folder(folder)
    assert [p.name for p in obj.files] == ["L01.png", "L02.png", "L09.PNG"]
    official = [p.name for p in list_official_images(folder)]
    assert "L07.tiff.bak" in official and "L03.txt" not in official


def test_size_mismatch_names_the_file(tmp_path: Path) -> None:
    folder, _, _ = _make_ps_folder(tmp_path, num_images=2)
    _write_rgb(folder / "L03.png", np.full((H + 1, W, 3), 9, np.uint8))
    with pytest.raises(ValueError, match=r"L03\.png.*size"):
        read_ps_folder(folder)


def test_rendered_scene_json_lights(tmp_path: Path) -> None:
    """Lights come from a render's scene.json by file name, only when each image has one directional light;
    light_directions.txt wins; any other scene.json leaves the object uncalibrated."""
    folder, _, _ = _make_ps_folder(tmp_path, num_images=2)

    def directional(d: list[float], c: list[float]) -> list[dict]:
        return [{"type": "directional", "direction": d, "intensity": 2.0, "colour": c}]

    images = [{"file": "L02.png", "lights": directional([0.0, 0.6, 0.8], [1.0, 0.5, 0.5])},
              {"file": "L01.png", "lights": directional([0.6, 0.0, 0.8], [1.0, 1.0, 1.0])}]
    (folder / "scene.json").write_text(json.dumps({"images": images}))
    obj = read_ps_folder(folder)
    np.testing.assert_allclose(obj.light_dirs, [[0.6, 0.0, 0.8], [0.0, 0.6, 0.8]], atol=1e-7)
    np.testing.assert_allclose(obj.light_intensities, [[2.0, 2.0, 2.0], [2.0, 1.0, 1.0]])
    images[0]["lights"] += directional([0.0, 0.0, 1.0], [1.0, 1.0, 1.0])  # two lights in one image
    (folder / "scene.json").write_text(json.dumps({"images": images}))
    assert read_ps_folder(folder).light_dirs is None
    np.savetxt(folder / "light_directions.txt", [[0.0, 0.0, 1.0]] * 2)
    assert read_ps_folder(folder).light_dirs[0, 2] == 1.0
    (folder / "light_directions.txt").unlink()
    for other in ({"images": images[:1]}, {"objects": []}, [1, 2], "{not json"):  # L01.png not described, ...
        (folder / "scene.json").write_text(other if isinstance(other, str) else json.dumps(other))
        obj = read_ps_folder(folder)  # some other tool's scene.json: read as uncalibrated
        assert obj.light_dirs is None and obj.light_intensities is None and obj.images.shape[0] == 2


def test_bit_depth_mismatch_names_the_file(tmp_path: Path) -> None:
    folder, _, _ = _make_ps_folder(tmp_path, num_images=2)
    _write_rgb(folder / "L03.png", np.full((H, W, 3), 900, np.uint16))
    with pytest.raises(ValueError, match=r"L03\.png.*bit depth"):
        read_ps_folder(folder)


def test_mask_size_mismatch_and_empty_folder(tmp_path: Path) -> None:
    folder, _, _ = _make_ps_folder(tmp_path, num_images=1)
    assert cv2.imwrite(str(folder / "mask.png"), np.full((H, W + 2), 255, np.uint8))
    with pytest.raises(ValueError, match=r"mask\.png"):
        read_ps_folder(folder)
    (tmp_path / "empty.data").mkdir()
    with pytest.raises(ValueError, match="no images"):
        read_ps_folder(tmp_path / "empty.data")
    with pytest.raises(FileNotFoundError):
        read_ps_folder(tmp_path / "missing.data")


def _make_luces(root: Path) -> tuple[Path, np.ndarray]:
    folder = root / "BALL"
    folder.mkdir()
    rng = np.random.default_rng(2)
    for k in (1, 2, 10):
        _write_rgb(folder / f"{k:02d}.png", rng.integers(1, 65535, (H, W, 3)).astype(np.uint16))
    mask = _ellipse(H, W, (20, 24), (10, 10))
    assert cv2.imwrite(str(folder / "mask.png"), mask.astype(np.uint8) * 255)
    normals = _ellipsoid_normals(mask)
    write_normal_png(folder / "normals.png", normals, 16, mask=mask)
    (folder / "led_params.txt").write_text("header\n3 1536 2048 1000 768 1024 500\n" + "1 2 3 0 0 1 1 1 1 0.5\n" * 3)
    return folder, normals


def test_luces_reader(tmp_path: Path) -> None:
    folder, normals = _make_luces(tmp_path)
    obj = read_luces(folder)
    assert [p.name for p in obj.files] == ["01.png", "02.png", "10.png"]
    assert obj.bit_depth == 16 and obj.images.shape == (3, H, W, 3)
    assert obj.light_dirs is None
    assert obj.meta["led_params"]["camera"][:3] == [3.0, 1536.0, 2048.0]
    assert len(obj.meta["led_params"]["leds"]) == 3
    np.testing.assert_allclose(obj.normal_gt, normals, atol=1e-4)


def test_image_folder_natural_order(tmp_path: Path) -> None:
    folder = tmp_path / "scene"
    folder.mkdir()
    for k in (10, 2, 1):
        _write_rgb(folder / f"dir_{k}_mip6.jpg", np.full((H, W, 3), 10 * k, np.uint8))
    assert cv2.imwrite(str(folder / "mask.png"), np.full((H, W), 255, np.uint8))
    obj = read_image_folder(folder)
    assert [p.name for p in obj.files] == ["dir_1_mip6.jpg", "dir_2_mip6.jpg", "dir_10_mip6.jpg"]
    assert obj.mask is not None and obj.mask.all()
    assert obj.normal_gt is None


def test_image_folder_reads_the_ground_truth_it_knows(tmp_path: Path) -> None:
    """A plain image folder with DiLiGenT's Normal_gt.png keeps its GT (and the mask it implies)."""
    folder = tmp_path / "scene"
    folder.mkdir()
    for k in (1, 2):
        _write_rgb(folder / f"img{k}.png", np.full((H, W, 3), 40 * k, np.uint8))
    gt = np.zeros((H, W, 3), np.uint8)
    gt[1:-1, 1:-1] = (128, 128, 255)  # DiLiGenT v/128 - 1: facing the camera
    _write_rgb(folder / "Normal_gt.png", gt)
    obj = read_object(folder)
    assert obj.meta["format"] == "image_folder" and obj.meta["normal_file"] == "Normal_gt.png"
    assert obj.num_images == 2 and obj.normal_gt is not None
    np.testing.assert_allclose(obj.normal_gt[2, 2], (0, 0, 1), atol=1e-6)  # decoded, then unit length
    assert obj.mask is not None and obj.mask.sum() == (H - 2) * (W - 2)


def test_input_fingerprint_tells_same_named_folders_apart(tmp_path: Path) -> None:
    from geoprior.io.objects import input_fingerprint

    a, b = tmp_path / "a" / "blob", tmp_path / "b" / "blob"
    for folder, value in ((a, 10), (b, 10)):
        folder.mkdir(parents=True)
        _write_rgb(folder / "L1.png", np.full((H, W, 3), value, np.uint8))
    first = input_fingerprint(a)
    assert first == input_fingerprint(a)  # stable
    assert first["path"] != input_fingerprint(b)["path"]
    (a / "notes.md").write_text("not read by any reader")
    assert input_fingerprint(a) == first
    _write_rgb(a / "L1.png", np.full((H, W, 3), 200, np.uint8))  # same name, other content
    import os
    os.utime(a / "L1.png", ns=(1, 1))
    assert input_fingerprint(a)["digest"] != first["digest"]


def test_read_object_detects_formats(tmp_path: Path) -> None:
    ps_folder, _, _ = _make_ps_folder(tmp_path)
    luces, _ = _make_luces(tmp_path)
    plain = tmp_path / "plain"
    plain.mkdir()
    _write_rgb(plain / "a.png", np.full((H, W, 3), 50, np.uint8))
    diligent = tmp_path / "ballPNG"
    diligent.mkdir()
    (diligent / "filenames.txt").write_text("001.png\n")
    assert detect_format(diligent) == "diligent"  # uncalibrated: filenames.txt alone
    (diligent / "light_directions.txt").write_text("0 0 1\n")
    assert detect_format(ps_folder) == "ps_folder"
    assert detect_format(luces) == "luces"
    assert detect_format(plain) == "image_folder"
    assert detect_format(diligent) == "diligent"
    assert read_object(ps_folder).normal_gt is not None
    assert read_object(plain).num_images == 1


def test_readers_never_modify_anything(tmp_path: Path) -> None:
    ps_folder, _, _ = _make_ps_folder(tmp_path)
    luces, _ = _make_luces(tmp_path)
    (ps_folder / "baseColor.tif").write_bytes(b"kept")  # a file the UniPS PS-Wild loader deletes
    before = _snapshot(tmp_path)
    read_ps_folder(ps_folder)
    read_object(ps_folder)
    read_luces(luces)
    read_image_folder(ps_folder)
    load_official(ps_folder, 3, 0)
    assert _snapshot(tmp_path) == before


# ----------------------------------------------------------------------------------------------------- transforms


def test_bounding_crop_spec_example() -> None:
    mask = np.zeros((700, 900), bool)
    mask[100:400, 200:650] = True  # rows 100-399, cols 200-649
    roi = mask_bounding_crop(mask, margin=8)
    assert roi == (17, 482, 192, 657)
    assert (roi[1] - roi[0], roi[3] - roi[2]) == (465, 465)


def test_bounding_crop_quirks() -> None:
    mask = np.zeros((100, 80), bool)
    mask[8:50, 20:40] = True  # rowmin - margin == 0: the official `<= 0` test disables cropping
    assert mask_bounding_crop(mask, margin=8) is None
    mask[:] = False
    mask[9:50, 20:40] = True
    assert mask_bounding_crop(mask, margin=8) == (1, 57, 2, 57)  # row 40 > col 19: cols widened by e = 10
    mask[:] = False
    mask[20:80, 10:20] = True  # tall object near the left edge: the column start clamps to 0
    assert mask_bounding_crop(mask, margin=8) == (12, 87, 0, 52)
    mask[:] = False
    mask[20:30, 9:72] = True  # colmax + margin == W is still allowed (<=), and W - colmax - 1 < margin
    assert mask_bounding_crop(mask, margin=8) == (0, 63, 1, 79)  # e = int(0.5 * 53) = 26
    with pytest.raises(ValueError, match="empty"):
        mask_bounding_crop(np.zeros((5, 5), bool))


@pytest.mark.parametrize(
    ("crop", "max_res", "expected"),
    [((300, 200), 512, 512), ((1100, 900), 512, 512), ((1100, 900), 2048, 1024), ((1600, 10), 768, 768),
     ((2000, 10), 4096, 1536), ((100, 100), 256, 512)],
)
def test_working_size(crop: tuple[int, int], max_res: int, expected: int) -> None:
    assert working_size(*crop, max_res=max_res) == expected


def test_crop_and_resize_scales_native_types() -> None:
    images = np.full((2, 30, 40, 3), 65535, np.uint16)
    images[1] //= 2
    mask = np.zeros((30, 40), bool)
    mask[5:25, 10:30] = True
    resized, mask_out = crop_and_resize(images, mask, (4, 26, 9, 31), 16)
    assert resized.shape == (2, 16, 16, 3) and resized.dtype == np.float32
    np.testing.assert_allclose(resized[0], 1.0)
    np.testing.assert_allclose(resized[1], 32767 / 65535, atol=1e-6)
    assert mask_out.dtype == bool and mask_out.shape == (16, 16) and mask_out[8, 8] and not mask_out[0, 0]
    full, ones = crop_and_resize(images[:, :, :, :], None, None, 8)
    assert full.shape == (2, 8, 8, 3) and ones.all()


def test_max_normalise_sets_masked_max_mean_to_one() -> None:
    rng = np.random.default_rng(3)
    images = rng.random((3, 8, 8, 3), dtype=np.float32) * np.float32([[[[0.2]]], [[[1.0]]], [[[3.0]]]])
    mask = np.zeros((8, 8), bool)
    mask[2:6, 2:6] = True
    out = max_normalise(images, mask)
    np.testing.assert_allclose(out.mean(axis=3)[:, mask].max(axis=1), 1.0, atol=1e-5)
    assert out.max() > 1.0  # pixels outside the mask are scaled too, not clipped


def test_uncrop_normals_round_trip() -> None:
    mask = _ellipse(60, 50, (30, 25), (20, 15))
    normals = _ellipsoid_normals(mask)
    roi = (5, 55, 3, 47)
    small, _ = crop_and_resize(normals[None].astype(np.float32), mask, roi, 64)
    back = uncrop_normals(small[0], roi, (60, 50))
    assert back.shape == (60, 50, 3)
    assert not back[:5].any() and not back[:, :3].any() and not back[55:].any()
    norms = np.linalg.norm(back, axis=2)
    valid = norms > 0
    np.testing.assert_allclose(norms[valid], 1.0, atol=1e-5)
    inner = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    assert angles_deg(back[inner], normals[inner]).mean() < 1.0


def test_load_official_without_mask_or_gt_uses_whole_image(tmp_path: Path) -> None:
    folder = tmp_path / "bare.data"
    folder.mkdir()
    rng = np.random.default_rng(4)
    for k in range(3):
        _write_rgb(folder / f"L{k}.png", rng.integers(1, 255, (H, W, 3)).astype(np.uint8))
    data = load_official(folder, None, 0)
    assert data.roi == (0, H, 0, W) and data.mask.all() and data.mask.shape == (512, 512)
    assert data.order.tolist() == [0, 1, 2]
    assert not data.normal_gt.any() and data.normal_gt.shape == (H, W, 3)


def test_load_official_rng_stream_matches_official_order(tmp_path: Path) -> None:
    folder, _, _ = _make_ps_folder(tmp_path, num_images=5)
    rng = np.random.RandomState(11)
    data = load_official(folder, 3, rng)
    reference = np.random.RandomState(11)
    expected_order = reference.permutation(5)[:3]
    reference.rand(3)  # the official loader draws and discards rand(N)
    assert data.order.tolist() == expected_order.tolist()
    assert rng.rand() == reference.rand()  # the caller's stream continues exactly where the official one would
    assert data.roi == mask_bounding_crop(read_ps_folder(folder).mask, 8) == (0, 40, 2, 46)


# ----------------------------------------------------------------------------------------------------- official layout


def _official_layout_folder(root: Path, gt_names: tuple[str, ...]) -> tuple[Path, np.ndarray]:
    """60 x 70 object: L01-L03 and GT maps under ``gt_names`` (the first holds the true normals, the others a
    mirrored decoy), no mask.png. Object box rows 10..29, cols 12..41."""
    folder = root / "layout.data"
    folder.mkdir()
    mask = np.zeros((60, 70), bool)
    mask[10:30, 12:42] = True
    normals = _ellipsoid_normals(mask)
    rng = np.random.default_rng(3)
    for k in range(3):
        _write_rgb(folder / f"L0{k + 1}.png", (rng.uniform(20, 255, (60, 70, 3)) * mask[..., None]).astype(np.uint8))
    for i, name in enumerate(gt_names):
        decoy = normals * np.float32([-1, 1, 1])
        if name.endswith(".tif"):
            encoded = np.rint(65535 * (1 + (normals if i == 0 else decoy)) / 2).astype(np.uint16) * mask[..., None]
            assert cv2.imwrite(str(folder / name), np.ascontiguousarray(encoded[..., ::-1]))
        else:
            write_normal_png(folder / name, normals if i == 0 else decoy, 16, mask=mask)
    return folder, normals


@pytest.mark.parametrize("gt_names", [("normal.png", "gt_normal.png"), ("normal.tif", "gt_normal.png"),
                                      ("normal.png", "normal.tif")])
def test_official_gt_names_and_gt_derived_mask_on_both_paths(tmp_path: Path, gt_names: tuple[str, ...]) -> None:
    folder, normals = _official_layout_folder(tmp_path, gt_names)
    obj = read_ps_folder(folder)
    official = load_official(folder, None)
    assert obj.meta["normal_file"] == gt_names[0]
    assert obj.meta["mask_source"] == "valid pixels of the GT normal map"
    expected_mask = np.zeros((60, 70), bool)
    expected_mask[10:30, 12:42] = True
    np.testing.assert_array_equal(obj.mask, expected_mask)
    for gt in (obj.normal_gt, official.normal_gt):
        dots = np.sum(gt[expected_mask].astype(np.float64) * normals[expected_mask], -1)
        angles = np.degrees(np.arccos(np.clip(dots, -1, 1)))
        assert angles.max() < 0.05  # 16-bit rounding; the first name wins: the mirrored decoy is far off
        assert np.degrees(np.arccos(np.clip(dots.min(), -1, 1))) < 0.05
    # official crop, written out: rowmin 10, rowmax 29, colmin 12, colmax 41, margin 8; rows are the shorter
    # side (19 vs 29), widened by int(0.5 * 10) = 5 and clamped: (max(10 - 5 - 8, 0), 29 + 5 + 8, 12 - 8, 41 + 8)
    assert official.roi == (0, 42, 4, 49)
    from geoprior.predict import prepare_images

    assert prepare_images(obj.images, obj.mask).roi == (0, 42, 4, 49)

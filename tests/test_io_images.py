"""geoprior.io.images: readers (bit depth, channel order, alpha, errors) and atomic writers."""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers import angles_deg

from geoprior.io import (
    read_image,
    read_image_native,
    read_mask,
    read_mask_with_source,
    write_error_map,
    write_tiled_preview,
)
from geoprior.io.normal_maps import (
    decode_normal_map,
    decode_vectors,
    read_normal_file,
    read_normal_map,
    read_vector_file,
    write_normal_exr,
    write_normal_npy,
    write_normal_png,
)


def _write_rgb(path: Path, rgb: np.ndarray) -> Path:
    assert cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1]))
    return path


def _sphere_normals(size: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals [S, S, 3] of a sphere (y up) and its mask [S, S]."""
    coords = (np.arange(size) + 0.5) / size * 2 - 1
    x, y = np.meshgrid(coords, -coords)
    r2 = x**2 + y**2
    mask = r2 < 0.8
    normals = np.stack([x, y, np.sqrt(np.clip(1 - r2, 0, None))], axis=-1) * mask[..., None]
    return normals.astype(np.float32), mask


@pytest.mark.parametrize(("dtype", "bits"), [(np.uint8, 8), (np.uint16, 16)])
def test_png_bit_depth_and_rgb_order(tmp_path: Path, dtype: type, bits: int) -> None:
    top = 2**bits - 1
    rgb = np.zeros((4, 5, 3), dtype)
    rgb[..., 0] = top  # pure red
    rgb[1, 2] = (1, 2, 3)
    _write_rgb(tmp_path / "img.png", rgb)
    native = read_image_native(tmp_path / "img.png")
    assert native.bit_depth == bits and native.pixels.dtype == dtype and native.alpha is None
    np.testing.assert_array_equal(native.pixels, rgb)
    image = read_image(tmp_path / "img.png")
    assert image.pixels.dtype == np.float32 and image.pixels.shape == (4, 5, 3)
    np.testing.assert_allclose(image.pixels, rgb / top, atol=1e-7)
    assert image.pixels[0, 0].tolist() == [1.0, 0.0, 0.0]


def test_grayscale_becomes_three_channels(tmp_path: Path) -> None:
    gray = np.arange(20, dtype=np.uint8).reshape(4, 5) + 1
    assert cv2.imwrite(str(tmp_path / "g.png"), gray)
    image = read_image(tmp_path / "g.png")
    assert image.pixels.shape == (4, 5, 3)
    for c in range(3):
        np.testing.assert_allclose(image.pixels[..., c], gray / 255.0, atol=1e-7)


def test_rgba_alpha_becomes_mask(tmp_path: Path) -> None:
    bgra = np.full((4, 5, 4), 100, np.uint8)
    bgra[..., 3] = 0
    bgra[1:3, 1:4, 3] = 255
    assert cv2.imwrite(str(tmp_path / "a.png"), bgra)
    image = read_image(tmp_path / "a.png")
    assert image.pixels.shape == (4, 5, 3)
    assert image.alpha is not None and image.alpha.dtype == bool
    assert image.alpha.sum() == 6 and image.alpha[1:3, 1:4].all()


def test_jpg_and_16bit_tiff(tmp_path: Path) -> None:
    rgb8 = np.full((8, 8, 3), 128, np.uint8)
    _write_rgb(tmp_path / "a.jpg", rgb8)
    jpg = read_image(tmp_path / "a.jpg")
    assert jpg.bit_depth == 8 and abs(float(jpg.pixels.mean()) - 128 / 255) < 2 / 255
    rgb16 = (np.arange(8 * 8 * 3, dtype=np.uint16).reshape(8, 8, 3) + 1) * 300
    _write_rgb(tmp_path / "b.tif", rgb16)
    tif = read_image_native(tmp_path / "b.tif")
    assert tif.bit_depth == 16
    np.testing.assert_array_equal(tif.pixels, rgb16)


def test_missing_file_raises_file_not_found(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match=r"nope\.png"):
        read_image(tmp_path / "nope.png")


def test_corrupt_and_truncated_files_name_the_file(tmp_path: Path) -> None:
    (tmp_path / "junk.png").write_bytes(b"not an image at all")
    with pytest.raises(ValueError, match=r"junk\.png.*corrupt"):
        read_image(tmp_path / "junk.png")
    _write_rgb(tmp_path / "full.png", np.random.default_rng(0).integers(1, 255, (32, 32, 3), dtype=np.uint8))
    data = (tmp_path / "full.png").read_bytes()
    (tmp_path / "cut.png").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=r"cut\.png"):
        read_image(tmp_path / "cut.png")


def test_all_black_image_rejected(tmp_path: Path) -> None:
    _write_rgb(tmp_path / "black.png", np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(ValueError, match=r"black\.png.*all black"):
        read_image(tmp_path / "black.png")
    assert read_image(tmp_path / "black.png", allow_black=True).pixels.max() == 0


def test_float_image_with_nan_rejected(tmp_path: Path) -> None:
    image = np.full((4, 4, 3), 0.5, np.float32)
    image[1, 1, 0] = np.nan
    assert cv2.imwrite(str(tmp_path / "nan.tif"), image)
    with pytest.raises(ValueError, match=r"nan\.tif.*NaN"):
        read_image(tmp_path / "nan.tif")


def test_float_tiff_read_unscaled(tmp_path: Path) -> None:
    image = np.full((4, 4, 3), 2.5, np.float32)
    image[0, 0] = (0.25, 0.5, 0.75)
    _write_rgb(tmp_path / "hdr.tif", image)
    read = read_image(tmp_path / "hdr.tif")
    assert read.bit_depth == 32
    np.testing.assert_array_equal(read.pixels, image)


def test_mask_reader(tmp_path: Path) -> None:
    mask = np.zeros((6, 7), np.uint8)
    mask[2:4, 3:6] = 255
    assert cv2.imwrite(str(tmp_path / "mask.png"), np.stack([mask] * 3, axis=-1))
    read = read_mask(tmp_path / "mask.png")
    assert read.dtype == bool and read.shape == (6, 7)
    np.testing.assert_array_equal(read, mask > 0)
    assert cv2.imwrite(str(tmp_path / "empty.png"), np.zeros((6, 7), np.uint8))
    with pytest.raises(ValueError, match=r"empty\.png.*empty"):
        read_mask(tmp_path / "empty.png")


@pytest.mark.parametrize("bits", [8, 16])
def test_normal_png_official_encoding(tmp_path: Path, bits: int) -> None:
    normals, mask = _sphere_normals()
    path = write_normal_png(tmp_path / "normal.png", normals, bits, mask=mask)
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)[..., ::-1]  # file RGB
    top = 2**bits - 1
    assert raw.dtype == (np.uint8 if bits == 8 else np.uint16)
    np.testing.assert_array_equal(raw[mask], np.rint(top * (1 + normals[mask]) / 2))
    assert (raw[~mask] == round(top / 2)).all()  # the encoded zero vector (128 / 32768) outside the mask
    black = write_normal_png(tmp_path / "black.png", normals, bits, mask=mask, background="black")
    assert not cv2.imread(str(black), cv2.IMREAD_UNCHANGED)[~mask].any()
    decoded = read_normal_file(path)
    assert not decoded[~mask].any()
    max_err = 0.5 if bits == 8 else 0.01  # quantisation: half a level of 2/top per component
    assert angles_deg(decoded[mask], normals[mask]).max() < max_err


def test_one_codec_for_every_normal_map_reader(tmp_path: Path) -> None:
    """Issue 35: one decode of stored values (io.normal_maps): the object readers' unit normals, the training scenes'
    raw vectors and the deprecated read_normal_map all go through decode_vectors."""
    normals, mask = _sphere_normals()
    path = write_normal_png(tmp_path / "normal.png", normals, 16, mask=mask)
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)[..., ::-1]
    vectors = decode_vectors(raw, 16, "offset")
    np.testing.assert_array_equal(read_vector_file(path), vectors)  # the scenes' reader: not normalised
    np.testing.assert_array_equal(read_normal_file(path), decode_normal_map(raw, 16, "offset"))
    assert np.abs(np.linalg.norm(read_normal_file(path)[mask], axis=-1) - 1).max() < 1e-6
    with pytest.raises(ValueError, match="differs from the images'"):
        read_normal_file(path, size=(3, 3))
    with pytest.warns(FutureWarning, match="read_normal_file"):
        old = read_normal_map(path)
    np.testing.assert_array_equal(old, read_normal_file(path))
    with pytest.warns(FutureWarning, match="encoding='offset'"):
        np.testing.assert_array_equal(decode_normal_map(raw, 16, "unit"), read_normal_file(path))
    dili = np.rint((normals + 1) * 128).clip(0, 255).astype(np.uint8)
    np.testing.assert_allclose(decode_vectors(dili, 8, "diligent")[mask], normals[mask], atol=1 / 128)
    with pytest.raises(ValueError, match="8-bit only"):
        decode_vectors(raw, 16, "diligent")


def test_writers_refuse_to_overwrite_and_leave_no_temp_files(tmp_path: Path) -> None:
    normals, mask = _sphere_normals(8)
    target = tmp_path / "n.png"
    write_normal_png(target, normals, mask=mask)
    before = target.read_bytes()
    with pytest.raises(FileExistsError, match=r"n\.png"):
        write_normal_png(target, -normals, mask=mask)
    assert target.read_bytes() == before
    write_normal_png(target, -normals, mask=mask, overwrite=True)
    assert target.read_bytes() != before
    with pytest.raises(ValueError):
        write_normal_png(tmp_path / "n.unknownext", normals, mask=mask)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["n.png"]


def test_normal_npy_round_trip(tmp_path: Path) -> None:
    normals, mask = _sphere_normals(8)
    normals[0, 0] = (0.0, 0.0, 1.0)  # outside the mask: written as zero
    path = write_normal_npy(tmp_path / "n.npy", normals, mask=mask)
    loaded = np.load(path)
    assert loaded.dtype == np.float32 and loaded.shape == normals.shape
    np.testing.assert_array_equal(loaded[mask], normals[mask])
    assert not loaded[~mask].any()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["n.npy"]


def test_normal_exr_round_trip(tmp_path: Path) -> None:
    pytest.importorskip("OpenEXR", reason="OpenEXR package not installed")
    normals, mask = _sphere_normals(16)
    path = write_normal_exr(tmp_path / "n.exr", normals, mask=mask)
    read = read_image(path)
    assert read.bit_depth == 32
    np.testing.assert_array_equal(read.pixels[mask], normals[mask])
    assert not read.pixels[~mask].any()


def test_exr_without_openexr_gives_clear_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (tmp_path / "x.exr").write_bytes(b"\x76\x2f\x31\x01")
    monkeypatch.setitem(sys.modules, "OpenEXR", None)  # makes `import OpenEXR` fail
    with pytest.raises(ImportError, match="pip install OpenEXR"):
        read_image(tmp_path / "x.exr")
    with pytest.raises(ImportError, match="OpenEXR"):
        write_normal_exr(tmp_path / "y.exr", np.zeros((2, 2, 3), np.float32))


def test_error_map_colours(tmp_path: Path) -> None:
    err = np.array([[0.0, 15.0, 30.0, 60.0]])
    mask = np.array([[True, True, True, False]])
    path = write_error_map(tmp_path / "err.png", err, 30, mask=mask)
    colour = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert colour.shape == (1, 4, 3) and colour.dtype == np.uint8
    lut = cv2.applyColorMap(np.array([[0, 128, 255]], np.uint8), cv2.COLORMAP_JET)
    np.testing.assert_array_equal(colour[0, :3], lut[0])
    assert not colour[0, 3].any()  # outside the mask
    wide = write_error_map(tmp_path / "err90.png", np.array([[90.0, 200.0]]), vmax=90)
    saturated = cv2.imread(str(wide))
    np.testing.assert_array_equal(saturated[0, 0], saturated[0, 1])


def test_tiled_preview_layout(tmp_path: Path) -> None:
    images = np.zeros((5, 4, 6, 3), np.float32)
    for k in range(5):
        images[k] = (k + 1) / 10
    path = write_tiled_preview(tmp_path / "tiled.png", images)
    tiled = cv2.imread(str(path))[..., ::-1]
    assert tiled.shape == (2 * 4, 3 * 6, 3)  # ceil(sqrt(5)) = 3 columns, 2 rows
    assert tiled[0, 0, 0] == round(255 * 0.1) and tiled[4, 6, 0] == round(255 * 0.5)
    assert not tiled[4:, 12:].any()  # the empty sixth cell


def test_radiance_hdr_read_as_float(tmp_path: Path) -> None:
    image = np.full((4, 6, 3), 0.25, np.float32)
    image[..., 0] = 3.0  # HDR: above 1, kept
    _write_rgb(tmp_path / "light.hdr", image)
    read = read_image(tmp_path / "light.hdr")
    assert read.bit_depth == 32 and read.pixels.dtype == np.float32
    np.testing.assert_allclose(read.pixels, image, rtol=1e-2)  # RGBE keeps ~8 bits of mantissa


# ----------------------------------------------------------------------------------------------------- mask rules


def _square(value, shape=(8, 9)) -> np.ndarray:
    image = np.zeros((*shape, len(value)), np.uint8)
    image[2:5, 3:7] = value
    return image


def test_red_mask_on_black_is_read(tmp_path: Path) -> None:
    assert cv2.imwrite(str(tmp_path / "mask.png"), _square((0, 0, 255)))  # BGR: pure red, blue channel 0
    mask, source = read_mask_with_source(tmp_path / "mask.png")
    assert int(mask.sum()) == 12 and mask[2:5, 3:7].all()
    assert source == "any colour channel > 0"


def test_colour_coded_mask_keeps_every_region(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    image = np.zeros((8, 12, 3), np.uint8)
    image[1:3, 1:3] = (255, 0, 0)  # blue region
    image[4:6, 4:6] = (0, 255, 0)  # green region: blue 0
    image[6:8, 9:11] = (0, 0, 255)  # red region: blue 0
    assert cv2.imwrite(str(tmp_path / "mask.png"), image)
    with caplog.at_level("WARNING"):
        mask = read_mask(tmp_path / "mask.png")
    assert int(mask.sum()) == 12
    assert "12 pixels" in caplog.text and "(4 pixels)" in caplog.text  # ours and the official blue-channel count


def test_mask_alpha_is_used_when_it_varies_and_ignored_when_uniform(tmp_path: Path) -> None:
    varying = np.zeros((6, 6, 4), np.uint8)
    varying[..., :3] = 255  # white everywhere: only the alpha carries the shape
    varying[1:3, 1:4, 3] = 255
    assert cv2.imwrite(str(tmp_path / "a.png"), varying)
    mask, source = read_mask_with_source(tmp_path / "a.png")
    assert source == "alpha channel > 0" and int(mask.sum()) == 6
    opaque = np.full((6, 6, 4), 255, np.uint8)
    opaque[..., :3] = 0
    opaque[2:4, 2:5, :3] = 200
    assert cv2.imwrite(str(tmp_path / "b.png"), opaque)
    mask, source = read_mask_with_source(tmp_path / "b.png")
    assert int(mask.sum()) == 6 and "uniform alpha ignored" in source

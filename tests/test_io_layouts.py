"""Output layouts, each read back the way its tool does (file names, dtype, encoding, background, frame), with
decoders written here from the tools' documented conventions, and by our own reader; predict --layout end to end."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers import FAST, SIZE, decode_exr, run_cli, sphere_in, write_sphere_object

from geoprior.io.layouts import LAYOUTS, layout_frame, write_layout
from geoprior.io.normal_maps import read_normals

ALBEDO = np.stack([*np.meshgrid(np.linspace(0.1, 0.9, SIZE), np.linspace(0.2, 1.0, SIZE)),
                   np.full((SIZE, SIZE), 0.5)], axis=2).astype(np.float32)


def png(path: Path) -> np.ndarray:
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert raw is not None, path
    return raw[:, :, ::-1] if raw.ndim == 3 else raw


def check_unit_png(raw: np.ndarray, expected: np.ndarray, mask: np.ndarray, *, bits: int, background: int) -> None:
    """A (n + 1) / 2 PNG: dtype, RGB = x, y, z of ``expected`` to half a level, ``background`` outside the mask."""
    top = 2**bits - 1
    assert raw.dtype == (np.uint8 if bits == 8 else np.uint16) and raw.shape == (SIZE, SIZE, 3)
    assert np.abs(raw[mask] / top * 2 - 1 - expected[mask]).max() <= 1 / top + 1e-6
    assert (raw[~mask] == background).all()


def check_mask_png(path: Path, mask: np.ndarray) -> None:
    raw = png(path)
    assert raw.dtype == np.uint8 and raw.ndim == 2
    np.testing.assert_array_equal(raw > 125, mask)  # RNb-NeuS2's own threshold; Meshroom: non-zero
    assert set(np.unique(raw)) == {0, 255}


def check_albedo_png(raw: np.ndarray, mask: np.ndarray, bits: int) -> None:
    top = 2**bits - 1
    np.testing.assert_array_equal(raw[mask], np.rint(top * ALBEDO[mask]))  # linear, no sRGB curve
    assert not raw[~mask].any()


def test_layout_frames_and_refusals() -> None:
    assert layout_frame("ours") == "diligent" and layout_frame("meshroom") == "opengl"
    assert layout_frame("rnb-neus2") == "opengl" and layout_frame("meshroom", "opencv") == "opencv"
    with pytest.raises(ValueError, match="rnb-neus2.*opengl.*not 'opencv'"):
        layout_frame("rnb-neus2", "opencv")
    with pytest.raises(ValueError, match="unknown layout"):
        layout_frame("colmap")


@pytest.mark.parametrize("frame", ["opengl", "opencv"])
def test_meshroom_layout_reads_as_the_meshroom_nodes_write(tmp_path: Path, frame: str) -> None:
    """meshroom = meshroom-plugin: meshroomHub's PNG16 is trunc(65535 (n + 1) / 2), background 32767 (issue 36)."""
    pytest.importorskip("OpenEXR", reason="OpenEXR package not installed")
    ours, mask = sphere_in("diligent")
    expected, _ = sphere_in(frame)
    for layout in ("meshroom", "meshroom-plugin"):
        (tmp_path / layout).mkdir()
        names = write_layout(tmp_path / layout, "pose7", ours, mask, layout=layout, frame=frame, formats=["exr"],
                             albedo=ALBEDO)
        assert names == ["pose7_normals.png", "pose7_normals.exr", "pose7_normals_w.exr", "pose7_mask.png",
                         "pose7_albedo.png"]
    folder = tmp_path / "meshroom"
    raw = png(folder / "pose7_normals.png")
    assert raw.dtype == np.uint16 and (raw[~mask] == 32767).all()
    np.testing.assert_array_equal(raw[mask], np.trunc(65535 * (expected[mask] + 1) / 2).astype(np.uint16))
    exr, _ = decode_exr(folder / "pose7_normals.exr")
    np.testing.assert_array_equal(exr, expected)  # float, background 0
    check_mask_png(folder / "pose7_mask.png", mask)
    check_albedo_png(png(folder / "pose7_albedo.png"), mask, 16)
    for name in ("pose7_normals.png", "pose7_normals.exr"):
        read = read_normals(folder / name, frame=frame if name.endswith("png") else None)
        assert read.frame == frame and np.abs(read.normals[mask] - ours[mask]).max() <= 3 / 65535  # truncated


def test_rnb_neus2_layout_reads_as_rnb_neus2_does(tmp_path: Path) -> None:
    ours, mask = sphere_in("diligent")
    expected, _ = sphere_in("opengl")  # camera frame, OpenGL axes
    scene = tmp_path / "scene"
    for view in ("000", "001"):
        (scene / view).mkdir(parents=True)
        names = write_layout(scene / view, view, ours, mask, layout="rnb-neus2", albedo=ALBEDO)
        assert names == [f"../normal/{view}.png", f"../mask/{view}.png", f"../albedo/{view}.png"]
    for sub in ("normal", "mask", "albedo"):  # RNb-NeuS2 pairs the sorted files of each folder
        assert sorted(p.name for p in (scene / sub).iterdir()) == ["000.png", "001.png"]
    raw = png(scene / "normal" / "001.png")
    check_unit_png(raw, expected, mask, bits=16, background=0)
    rnb = raw.astype(np.float32) / 65535.0 * 2.0 - 1.0  # RNb-NeuS2's load_normal for PNG: [0, 1] -> [-1, 1]
    assert np.abs(rnb[mask] - expected[mask]).max() <= 1 / 65535 + 1e-6
    check_mask_png(scene / "mask" / "000.png", mask)
    check_albedo_png(png(scene / "albedo" / "000.png"), mask, 16)
    with pytest.raises(ValueError, match="not 'opencv'"):
        write_layout(scene / "000", "002", ours, mask, layout="rnb-neus2", frame="opencv")
    assert not (scene / "normal" / "002.png").exists()


@pytest.mark.parametrize("frame", ["diligent", "opengl", "opencv"])
def test_our_layout_in_each_frame(tmp_path: Path, frame: str) -> None:
    pytest.importorskip("OpenEXR", reason="OpenEXR package not installed")
    ours, mask = sphere_in("diligent")
    expected, _ = sphere_in(frame)
    names = write_layout(tmp_path, "obj", ours, mask, frame=frame, formats=["png16", "exr", "npy"], albedo=ALBEDO)
    assert names == ["normal.png", "normal16.png", "normal.exr", "normal.npy", "mask.png", "albedo.png", "albedo.exr"]
    check_unit_png(png(tmp_path / "normal.png"), expected, mask, bits=8, background=128)
    check_unit_png(png(tmp_path / "normal16.png"), expected, mask, bits=16, background=32768)
    exr, header = decode_exr(tmp_path / "normal.exr")
    assert header["normal_frame"] == frame
    np.testing.assert_array_equal(exr, expected)
    np.testing.assert_array_equal(np.load(tmp_path / "normal.npy"), expected)
    check_albedo_png(png(tmp_path / "albedo.png"), mask, 8)
    albedo_exr, _ = decode_exr(tmp_path / "albedo.exr")
    np.testing.assert_array_equal(albedo_exr[mask], ALBEDO[mask])
    assert not albedo_exr[~mask].any()


def test_predict_layouts_end_to_end(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    obj = write_sphere_object(tmp_path / "data" / "ball")
    out = tmp_path / "M"
    status, _, stderr = run_cli(capsys, "predict", obj, "-o", out, "--random-weights", *FAST, "--layout", "meshroom",
                                "--frame", "opencv", "--format", "exr")
    assert status == 0, stderr
    record = json.loads((out / "ball" / "result.json").read_text())
    assert (record["frame"], record["layout"]) == ("opencv", "meshroom")
    assert {"ball_normals.png", "ball_normals.exr", "ball_mask.png"} <= set(record["outputs"])
    # our reader finds the frame in result.json beside the PNG, and the EXR header agrees
    png_read = read_normals(out / "ball" / "ball_normals.png")
    exr_read = read_normals(out / "ball" / "ball_normals.exr")
    assert png_read.frame == exr_read.frame == "opencv" and "result.json" in png_read.frame_source
    assert np.abs(png_read.normals - exr_read.normals).max() <= 3 / 65535  # the plugin truncates
    status, stdout, _ = run_cli(capsys, "predict", obj, "-o", out, "--random-weights", *FAST, "--layout", "meshroom",
                                "--frame", "opencv", "--format", "exr")
    assert status == 0 and "kept" in stdout
    # rnb-neus2 refuses the OpenCV frame before anything runs or is written
    refused = tmp_path / "N"
    status, _, stderr = run_cli(capsys, "predict", obj, "-o", refused, "--random-weights", *FAST,
                                "--layout", "rnb-neus2", "--frame", "opencv")
    assert status == 1 and "not 'opencv'" in stderr and not refused.exists()
    assert set(LAYOUTS) == {"ours", "meshroom", "meshroom-plugin", "alicevision", "rnb-neus2", "bini"}

"""Camera frames: the one converter, Prediction.normals_in, and every frame x file format written then read back,
by our reader and by an independent decoder that follows the frame's documented axes (no geoprior code)."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from helpers import SIZE, decode_exr, sphere_in

from geoprior.frames import FRAMES, convert_frame, convert_normals
from geoprior.io.normal_maps import read_normals, write_normal_exr, write_normal_npy, write_normal_png
from geoprior.predict import Prediction


def decode_png(path: Path) -> tuple[np.ndarray, int]:
    """Independent PNG decode: file RGB (OpenCV reads BGR) -> v / max * 2 - 1, and the maximum level."""
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)[:, :, ::-1]
    top = 255 if raw.dtype == np.uint8 else 65535
    return raw.astype(np.float64) / top * 2 - 1, top


def test_converter_is_the_documented_rotation_for_numpy_and_torch() -> None:
    v = np.array([[0.1, 0.2, 0.97], [-0.3, 0.5, -0.2]], np.float32)
    np.testing.assert_array_equal(convert_frame(v, "opencv", "diligent"), v * [1, -1, -1])
    np.testing.assert_array_equal(convert_frame(v, "diligent", "opencv"), v * [1, -1, -1])
    np.testing.assert_array_equal(convert_frame(v, "opengl", "diligent"), v)
    t = torch.from_numpy(v)
    assert torch.equal(convert_normals(t, "diligent", "opencv"), t * torch.tensor([1.0, -1.0, -1.0]))
    for src in FRAMES:
        for dst in FRAMES:
            np.testing.assert_array_equal(convert_frame(convert_frame(v, src, dst), dst, src), v)
    with pytest.raises(ValueError, match="unknown camera frame 'blender'"):
        convert_frame(v, "blender")


@pytest.mark.parametrize("frame", sorted(FRAMES))
def test_prediction_normals_in_each_frame_is_the_sphere_of_that_frame(frame: str) -> None:
    normals, mask = sphere_in("diligent")
    prediction = Prediction(normals, mask, np.arange(3), (0, SIZE, 0, SIZE), SIZE, 1, 0, 0, 0.1)
    np.testing.assert_array_equal(prediction.normals_in(frame), sphere_in(frame)[0])


@pytest.mark.parametrize("fmt", ["png8", "png16", "exr", "npy"])
@pytest.mark.parametrize("frame", sorted(FRAMES))
def test_sphere_written_in_each_frame_reads_back(tmp_path: Path, frame: str, fmt: str) -> None:
    """geoprior-frame normals written in ``frame``: the file holds the sphere of ``frame`` (exact to the encoding),
    the background is the stated one, and our reader gives the normals back to 1e-6 / one quantisation step."""
    if fmt == "exr":
        pytest.importorskip("OpenEXR", reason="OpenEXR package not installed")
    ours, mask = sphere_in("diligent")
    expected, _ = sphere_in(frame)  # what the file must hold, from the frame's own axes
    if fmt.startswith("png"):
        bits = 8 if fmt == "png8" else 16
        path = write_normal_png(tmp_path / "n.png", ours, bits, mask=mask, frame=frame)
        decoded, top = decode_png(path)
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)[:, :, ::-1]
        levels = np.rint(np.float32(top) * (1 + expected[mask]) / 2)  # round(max (1 + n) / 2), float32 as written
        np.testing.assert_array_equal(raw[mask], levels)
        assert (raw[~mask] == round(top / 2)).all()  # the encoded zero vector
        assert np.abs(decoded[mask] - expected[mask]).max() <= 1 / top + 1e-6  # half a step (+ float32 rounding)
        tolerance = 2 / top  # one quantisation step
    elif fmt == "exr":
        path = write_normal_exr(tmp_path / "n.exr", ours, mask=mask, frame=frame)
        decoded, header = decode_exr(path)
        assert header["normal_frame"] == frame
        np.testing.assert_array_equal(decoded, expected)  # background 0 included
        tolerance = 1e-6
    else:
        path = write_normal_npy(tmp_path / "n.npy", ours, mask=mask, frame=frame)
        np.testing.assert_array_equal(np.load(path), expected)
        tolerance = 1e-6
    read = read_normals(path, frame=frame if fmt != "exr" else None)
    assert read.frame == frame
    assert np.abs(read.normals[mask] - ours[mask]).max() <= tolerance
    assert not read.normals[~mask].any()


def test_a_recorded_frame_wins_and_a_contradicting_one_is_refused(tmp_path: Path) -> None:
    pytest.importorskip("OpenEXR", reason="OpenEXR package not installed")
    ours, mask = sphere_in("diligent")
    path = write_normal_exr(tmp_path / "n.exr", ours, mask=mask, frame="opencv")
    read = read_normals(path, default_frame="diligent")
    assert (read.frame, read.frame_source) == ("opencv", f"{path} (EXR header)")
    np.testing.assert_array_equal(read.normals, ours)
    with pytest.raises(ValueError, match=r"n\.exr.*'opencv' frame.*not 'diligent'"):
        read_normals(path, frame="diligent")

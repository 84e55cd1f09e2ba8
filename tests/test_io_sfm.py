"""Issue 36: SfMData in and out, as AliceVision reads and the Meshroom photometric-stereo nodes write it.

Conventions followed (read from the tools' source): AliceVision ``src/aliceVision/sfmDataIO/jsonIO.cpp``
``loadIntrinsic`` (the focal length and principal point by file version) and ``jsonIO.hpp`` ``saveMatrix`` /
``loadPose3`` (9 rotation numbers in Eigen's column-major order, ``center``); the output SfMData of the nodes (one
view per pose, the view whose id is the pose id, its path set to the output image: meshroomHub
``meshroom/SDM-UniPS/SDM-UniPS.py`` ``createOutputSfmData``, AliceVision's ``writeOutputSfmData``);
``photometricDataIO.cpp`` ``convertNormalMap2png`` for AliceVision's false-colour PNG.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers import FAST, decode_exr, rotation_about_y, run_cli, write_sfm

from geoprior.frames import convert_normals
from geoprior.io.meshroom import alicevision_png
from geoprior.io.sfm import read_sfm

RANDOM = ["--random-weights", *FAST, "--shading", "off"]


def test_read_sfm_follows_alicevisions_version_rules(tmp_path: Path) -> None:
    new = write_sfm(tmp_path / "a", version=["1", "2", "5"], intrinsic={
        "focalLength": "35", "sensorWidth": "7", "pixelRatio": "2", "principalPoint": ["1.5", "-2"]})
    poses, _ = read_sfm(new)
    assert [p.pose_id for p in poses] == ["1000", "1001"] and all(len(p.images) == 6 for p in poses)
    assert poses[0].representative == "1000" and poses[0].view_ids[2] == "1000"
    fx = 35 / 7 * 56
    np.testing.assert_allclose(poses[0].intrinsics, [[fx, 0, 28 + 1.5], [0, fx * 2, 24 - 2], [0, 0, 1]])
    np.testing.assert_allclose(poses[1].rotation, rotation_about_y(60.0), atol=1e-12)
    old = write_sfm(tmp_path / "b", version=["1", "0", "0"], intrinsic={
        "pxFocalLength": "600", "principalPoint": ["27.5", "23.5"]})
    np.testing.assert_allclose(read_sfm(old)[0][0].intrinsics, [[600, 0, 27.5], [0, 600, 23.5], [0, 0, 1]])
    before_125 = write_sfm(tmp_path / "c", version=["1", "2", "4"], intrinsic={
        "focalLength": "35", "sensorWidth": "7", "pixelRatio": "2", "principalPoint": ["0", "0"]})
    assert read_sfm(before_125)[0][0].intrinsics[1, 1] == pytest.approx(fx / 2)  # then it held fx / fy
    bad = json.loads(new.read_text())
    bad["views"][0]["path"] = str(tmp_path / "missing.png")
    (tmp_path / "bad.sfm").write_text(json.dumps(bad))
    with pytest.raises(ValueError, match=r"views\[0\]: image .*missing.png does not exist"):
        read_sfm(tmp_path / "bad.sfm")


@pytest.mark.parametrize("layout", ["meshroom-plugin", "alicevision"])
def test_sfm_round_trip_for_both_writers(tmp_path: Path, capsys: pytest.CaptureFixture[str], layout: str) -> None:
    """2 poses x 8 lights in; per pose the node's files, and normalMaps.sfm listing one view per pose with its
    intrinsics and pose kept; the normals decode to one another in each named frame."""
    sfm = write_sfm(tmp_path / "capture", version=["1", "2", "5"], intrinsic={
        "focalLength": "35", "sensorWidth": "7", "pixelRatio": "1", "principalPoint": ["0", "0"]}, lights=8)
    assert [len(pose.images) for pose in read_sfm(sfm)[0]] == [8, 8]
    out = tmp_path / "node"
    status, _, stderr = run_cli(capsys, "predict", "--sfm", sfm, "-o", out, *RANDOM, "--layout", layout)
    assert status == 0, stderr
    source = json.loads(sfm.read_text())
    listed = json.loads((out / "normalMaps.sfm").read_text())
    assert [v["viewId"] for v in listed["views"]] == ["1000", "1001"]
    assert [v["path"] for v in listed["views"]] == [str((out / f"{p}_normals_w.exr").resolve()) for p in (1000, 1001)]
    assert listed["intrinsics"] == source["intrinsics"] and listed["poses"] == source["poses"]
    assert "structure" not in listed and listed["views"][0]["metadata"] == {"Exif:Make": "test"}
    for p, pose in zip(("1000", "1001"), read_sfm(sfm)[0], strict=True):
        camera, header = decode_exr(out / f"{p}_normals.exr")
        mask = cv2.imread(str(out / f"{p}_mask.png"), cv2.IMREAD_GRAYSCALE) > 0
        assert mask.any() and np.abs(np.linalg.norm(camera[mask], axis=-1) - 1).max() < 1e-4
        camera_cv = camera if layout == "alicevision" else convert_normals(camera, "opengl", "opencv")
        world, _ = decode_exr(out / f"{p}_normals_w.exr")
        np.testing.assert_allclose(world[mask], camera_cv[mask] @ pose.rotation, atol=1e-5)  # R^T n, row-wise
        png = cv2.imread(str(out / f"{p}_normals.png"), cv2.IMREAD_UNCHANGED)[:, :, ::-1]
        if layout == "meshroom-plugin":  # OpenGL camera frame, trunc(65535 (n + 1) / 2), background 32767
            assert header["normal_frame"] == "opengl" and png.dtype == np.uint16 and (png[~mask] == 32767).all()
            assert np.abs(png[mask] / 65535 * 2 - 1 - camera[mask]).max() <= 2 / 65535
        else:  # AliceVision: OpenCV camera frame, its false-colour bytes, black background
            assert header["normal_frame"] == "opencv" and png.dtype == np.uint8 and not png[~mask].any()
            np.testing.assert_array_equal(png, alicevision_png(camera, mask))
            assert (out / f"{p}_normals_w.png").is_file()
    if layout == "alicevision":
        assert json.loads((out / "normalMapsPNG.sfm").read_text())["views"][1]["path"].endswith("1001_normals_w.png")
    # a rerun keeps every pose; an SfMData of someone else's in OUT is never replaced
    status, stdout, _ = run_cli(capsys, "predict", "--sfm", sfm, "-o", out, *RANDOM, "--layout", layout)
    assert status == 0 and stdout.count("complete already, kept") == 2
    (out / "normalMaps.sfm").write_text(json.dumps({"views": [{"viewId": "1", "path": "/elsewhere/x.exr"}]}))
    status, _, stderr = run_cli(capsys, "predict", "--sfm", sfm, "-o", out, *RANDOM, "--layout", layout)
    assert status == 1 and "not replaced" in stderr


def test_alicevision_false_colour_bytes_on_known_normals() -> None:
    """convertNormalMap2png on vectors worked by hand: R = floor(255 (x + 1) / 2), G = -floor(255 (y + 1) / 2) and
    B = -floor(255 z), each as an unsigned byte; 0 for a zero vector."""
    normals = np.array([[[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 0.0]]])
    rgb = alicevision_png(normals, np.ones((1, 4), bool))
    np.testing.assert_array_equal(rgb[0], [[127, 129, 255], [255, 129, 0], [127, 0, 0], [0, 0, 0]])


def test_sfm_needs_a_meshroom_layout(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    sfm = write_sfm(tmp_path, version=["1", "2", "5"], intrinsic={"focalLength": "35", "principalPoint": ["0", "0"]},
                    poses=1)
    status, _, stderr = run_cli(capsys, "predict", "--sfm", sfm, "-o", tmp_path / "o", *RANDOM)
    assert status == 1 and "--layout meshroom-plugin or alicevision" in stderr
    status, _, stderr = run_cli(capsys, "predict", tmp_path / "pose0", "--sfm", sfm, "-o", tmp_path / "o", *RANDOM)
    assert status == 1 and "one of the two" in stderr

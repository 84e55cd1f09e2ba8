"""Light files (geoprior.io.lights), read and written: RTI .lp, AliceVision's lights JSON, DiLiGenT's text files.

Each file is written here the way its tool writes or reads it (the file and function named at each test), and the
directions must come back in geoprior's frame (x right, y up, z toward the camera).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from helpers import LIGHTS, write_sphere_object

from geoprior.io.lights import lights_for_object, lights_record, match_lights, read_lights, write_lights_json, write_lp
from geoprior.io.objects import read_object

DIRS = LIGHTS[:4] / np.linalg.norm(LIGHTS[:4], axis=1, keepdims=True)


def _files(names: list[str]) -> list[Path]:
    return [Path("/data/obj") / n for n in names]


def test_lp_as_relight_parses_it_matched_by_name(tmp_path: Path) -> None:
    """relight src/lp.cpp parseLP: first line N, then 'filename x y z'; RTIBuilder writes full (Windows) paths
    and AliceVision matches names without case (photometricDataIO.cpp buildLightMatFromLP, iequals). Lights in
    another order than the images are matched by name; the axes are ours (AliceVision reads them as (x, -y, -z)
    into its OpenCV frame)."""
    lines = [f"C:\\dome\\capture\\IMG_{k:02d}.JPG {x * 2:.6f} {y * 2:.6f} {z * 2:.6f}" for k, (x, y, z) in
             enumerate(DIRS)]
    path = tmp_path / "dome.lp"
    path.write_text("4\n" + "\n".join(lines[::-1]) + "\n")
    lights = read_lights(path)
    assert lights.format == "lp" and lights.names == tuple(f"IMG_{k:02d}.JPG" for k in (3, 2, 1, 0))
    directions, intensities = match_lights(lights, _files([f"img_{k:02d}.jpg" for k in range(4)]))
    np.testing.assert_allclose(directions, DIRS, atol=1e-6)  # unit again, in image order
    assert intensities is None


def test_lp_errors_name_the_file_and_line(tmp_path: Path) -> None:
    path = tmp_path / "bad.lp"
    path.write_text("3\na.png 0 0 1\nb.png 0 1\nc.png 1 0 0\n")
    with pytest.raises(ValueError, match=r"bad\.lp, line 3: expected 'filename x y z'"):
        read_lights(path)
    path.write_text("3\na.png 0 0 1\nb.png 0 1 0\n")
    with pytest.raises(ValueError, match="says 3 lights on its first line but has 2"):
        read_lights(path)
    path.write_text("a.png 0 0 1\n")
    with pytest.raises(ValueError, match="first line must be the number of lights"):
        read_lights(path)
    path.write_text("2\na.png 0 0 1\nb.png 0 0 0\n")
    with pytest.raises(ValueError, match="zero length.*b.png"):
        read_lights(path)
    path.write_text("2\na.png 0 0 1\nb.png 0 1 0\n")
    lights = read_lights(path)
    with pytest.raises(ValueError, match=r"bad\.lp: no light for c\.png"):
        match_lights(lights, _files(["a.png", "c.png"]))
    with pytest.raises(ValueError, match=r"bad\.lp: 1 light\(s\) match no image of the object: b\.png"):
        match_lights(lights, _files(["a.png"]))


def test_alicevision_json_list_by_order_from_opencv_frame(tmp_path: Path) -> None:
    """AliceVision lightingCalibration.cpp writeJSON: {"lights": [{"viewId", "type": "directional", "direction",
    "intensity": [i, i, i]}]}, directions in its OpenCV camera frame (x right, y down, z forward: its sphere
    normals have n_z = -sqrt(...)); view ids are SfMData's, so the list is matched by order."""
    entries = [{"viewId": 1000 + k, "type": "directional", "direction": [x, -y, -z], "intensity": [0.5 + k] * 3}
               for k, (x, y, z) in enumerate(DIRS)]
    path = tmp_path / "lights.json"
    path.write_text(json.dumps({"lights": entries}))
    lights = read_lights(path)
    assert lights.format == "alicevision" and lights.names is None
    directions, intensities = match_lights(lights, _files([f"{k}.png" for k in range(4)]))
    np.testing.assert_allclose(directions, DIRS, atol=1e-9)
    np.testing.assert_allclose(intensities[:, 0], [0.5, 1.5, 2.5, 3.5])
    with pytest.raises(ValueError, match=r"lights\.json: 4 lights for 3 images \(matched by order"):
        match_lights(lights, _files(["a.png", "b.png", "c.png"]))
    path.write_text(json.dumps({"lights": [{**entries[0], "type": "SH"}]}))
    with pytest.raises(ValueError, match="of type 'SH'; only directional"):
        read_lights(path)
    path.write_text(json.dumps({"light": []}))
    with pytest.raises(ValueError, match="no 'lights' list or object"):
        read_lights(path)


def test_alicevision_json_by_name_as_older_photometric_stereo(tmp_path: Path) -> None:
    """photometricDataIO.cpp buildLightMatFromJSON (image list): {"lights": {name: {"intensity", "direction"}}},
    the light whose name the image's stem contains, without case; an exact stem wins over a contained one."""
    names = {"L1": DIRS[0], "L10": DIRS[1], "l2": DIRS[2]}
    path = tmp_path / "named.json"
    path.write_text(json.dumps({"lights": {k: {"direction": list(v * [1, -1, -1]), "intensity": [1, 1, 1]}
                                           for k, v in names.items()}}))
    directions, _ = match_lights(read_lights(path), _files(["scene_l2.png", "L10.png", "l1.png"]))
    np.testing.assert_allclose(directions, DIRS[[2, 1, 0]], atol=1e-9)
    with pytest.raises(ValueError, match=r"more than one light matches x_L10_L2\.png"):
        match_lights(read_lights(path), _files(["x_L10_L2.png", "L10.png", "l1.png"]))


def test_diligent_text_with_intensities_beside_and_lights_object(tmp_path: Path) -> None:
    """DiLiGenT: light_directions.txt (N rows x y z, our frame) with light_intensities.txt beside it (r g b), in
    filenames.txt order; 'object' is the object's own files; a mismatch of counts names the file."""
    folder = write_sphere_object(tmp_path / "ball", num_images=6)
    np.savetxt(folder / "light_intensities.txt", np.tile([[1.0, 2.0, 3.0]], (6, 1)))
    obj = read_object(folder)
    lights = read_lights(folder / "light_directions.txt")
    assert lights.format == "diligent" and [f.name for f in lights.files] == ["light_directions.txt",
                                                                             "light_intensities.txt"]
    moved = lights_for_object(obj, lights)
    np.testing.assert_allclose(moved.light_dirs, obj.light_dirs, atol=1e-6)
    np.testing.assert_allclose(moved.light_intensities, np.tile([1.0, 2.0, 3.0], (6, 1)))
    assert lights_for_object(obj, "object") is obj
    lone = tmp_path / "five" / "light_directions.txt"
    lone.parent.mkdir()
    np.savetxt(lone, LIGHTS[:5])
    with pytest.raises(ValueError, match=r"five/light_directions\.txt: 5 lights for 6 images"):
        lights_for_object(obj, read_lights(lone))
    bare = read_object(write_sphere_object(tmp_path / "bare", lights=False))
    with pytest.raises(ValueError, match="--lights object, but the object has no light_directions.txt"):
        lights_for_object(bare, "object")
    with pytest.raises(FileNotFoundError, match="no such lights file"):
        read_lights(tmp_path / "missing.lp")


def _lights() -> np.ndarray:
    directions = np.array([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8], [np.nan, np.nan, np.nan], [0.0, -0.6, 0.8]])
    return directions * np.array([[2.0], [1.0], [1.0], [3.0]])  # strengths 2, 1, -, 3: mean 2


def test_lights_json_directions_intensities_and_frame(tmp_path: Path) -> None:
    names = ["a.png", "b.png", "c.png", "d.png"]
    path = write_lights_json(tmp_path / "lights.json", _lights(), names, ambient=np.array([1.0, 1.0, 1.0, 0.5]))
    record = json.loads(path.read_text())
    rows = record["images"]
    assert [r["file"] for r in rows] == names and record["frame"] == "diligent"
    assert rows[0]["intensity"] == pytest.approx(1.0) and rows[1]["intensity"] == pytest.approx(0.5)
    assert rows[2]["direction"] is None and rows[2]["intensity"] is None and rows[3]["ambient"] == pytest.approx(0.25)
    np.testing.assert_allclose(rows[1]["direction"], [0.6, 0.0, 0.8])
    opencv = lights_record(_lights(), names, frame="opencv")["images"]
    np.testing.assert_allclose(opencv[3]["direction"], [0.0, 0.6, -0.8])  # (x, -y, -z)
    with pytest.raises(FileExistsError):
        write_lights_json(tmp_path / "lights.json", _lights(), names)
    with pytest.raises(ValueError, match="one name per row"):
        lights_record(_lights(), names[:3])


def test_lp_file_lists_the_images_with_a_light(tmp_path: Path) -> None:
    names = ["a.png", "b.png", "c.png", "d.png"]
    lines = write_lp(tmp_path / "lights.lp", _lights(), names).read_text().splitlines()
    assert lines[0] == "3" and len(lines) == 4
    name, *xyz = lines[2].split()
    assert name == "b.png" and np.allclose([float(v) for v in xyz], [0.6, 0.0, 0.8])
    assert lines[3].startswith("d.png ") and np.isclose(np.linalg.norm([float(v) for v in lines[3].split()[1:]]), 1)
    with pytest.raises(ValueError, match="white space"):
        write_lp(tmp_path / "other.lp", _lights(), ["a b.png", "b.png", "c.png", "d.png"])


def test_lp_written_is_read_back_as_it_was(tmp_path: Path) -> None:
    """The writer and the reader of .lp files agree: the lights the stage writes are the lights --lights reads."""
    names = ["a.png", "b.png", "c.png", "d.png"]
    write_lp(tmp_path / "out.lp", _lights(), names)
    lit = [0, 1, 3]
    read = read_lights(tmp_path / "out.lp")
    directions, _ = match_lights(read, [tmp_path / names[k] for k in lit])
    expected = _lights()[lit] / np.linalg.norm(_lights()[lit], axis=1, keepdims=True)
    np.testing.assert_allclose(directions, expected, atol=1e-6)

"""lights.json and RTI's .lp: directions in the frame asked for, relative intensities, images without a light."""
import json

import numpy as np
import pytest

from geoprior.io.lights import lights_record, write_lights_json, write_lp


def _lights():
    directions = np.array([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8], [np.nan, np.nan, np.nan], [0.0, -0.6, 0.8]])
    return directions * np.array([[2.0], [1.0], [1.0], [3.0]])  # strengths 2, 1, -, 3: mean 2


def test_lights_json_directions_intensities_and_frame(tmp_path):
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


def test_lp_file_lists_the_images_with_a_light(tmp_path):
    names = ["a.png", "b.png", "c.png", "d.png"]
    lines = write_lp(tmp_path / "lights.lp", _lights(), names).read_text().splitlines()
    assert lines[0] == "3" and len(lines) == 4
    name, *xyz = lines[2].split()
    assert name == "b.png" and np.allclose([float(v) for v in xyz], [0.6, 0.0, 0.8])
    assert lines[3].startswith("d.png ") and np.isclose(np.linalg.norm([float(v) for v in lines[3].split()[1:]]), 1)
    with pytest.raises(ValueError, match="white space"):
        write_lp(tmp_path / "other.lp", _lights(), ["a b.png", "b.png", "c.png", "d.png"])

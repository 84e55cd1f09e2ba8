"""Lights on the command line: ``geoprior lights`` writes an .lp from a mirror sphere, ``predict --lights`` runs the
calibrated stage with it (recorded in result.json), ``eval --method woodham --lights`` uses a file's lights."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
from helpers import FAST, LIGHTS, run_cli, write_sphere_object

from geoprior.io.lights import read_lights


def _mirror_ball(folder: Path, lights: np.ndarray, size: int = 96) -> Path:
    """Images of a mirror sphere (a sharp Gaussian lobe around each light's reflection) and its mask file."""
    folder.mkdir(parents=True)
    rows, cols = np.indices((size, size), dtype=np.float64)
    nx, ny = (cols - 47.3) / 36.0, -(rows - 48.6) / 36.0
    inside = nx**2 + ny**2 < 1
    nz = np.sqrt(np.clip(1 - nx**2 - ny**2, 0, None))
    reflected = np.stack([2 * nz * nx, 2 * nz * ny, 2 * nz * nz - 1], axis=-1)
    for k, light in enumerate(lights):
        angle = np.arccos(np.clip(reflected @ light, -1, 1))
        value = np.where(inside, np.exp(-0.5 * (angle / np.radians(4.0)) ** 2) + 0.03, 0.0)
        cv2.imwrite(str(folder / f"L{k + 1:02d}.png"), np.rint(255 * value).astype(np.uint8))
    sphere = folder.parent / "sphere.png"
    cv2.imwrite(str(sphere), np.where(inside, 255, 0).astype(np.uint8))
    return sphere


def test_lights_command_then_predict_with_its_lp(tmp_path: Path, capsys) -> None:
    """The chrome-ball .lp of a rig, then a Lambertian object shot under the same lights: predict --lights runs
    the calibrated stage (the random network alone is meaningless), close to the ground truth."""
    dirs = LIGHTS[:6] / np.linalg.norm(LIGHTS[:6], axis=1, keepdims=True)
    sphere = _mirror_ball(tmp_path / "ball", dirs)
    lp = tmp_path / "rig.lp"
    status, stdout, stderr = run_cli(capsys, "lights", tmp_path / "ball", "--sphere", sphere, "-o", lp)
    assert status == 0, stderr
    assert "6 lights ->" in stdout and lp.read_text().splitlines()[0] == "6"
    found = read_lights(lp)
    assert found.names == tuple(f"L{k:02d}.png" for k in range(1, 7))
    assert np.degrees(np.arccos(np.clip(np.sum(found.directions * dirs, axis=1), -1, 1))).max() < 1.0
    status, _, stderr = run_cli(capsys, "lights", tmp_path / "ball", "--sphere", sphere, "-o", lp)
    assert status == 1 and "exists; pass --overwrite" in stderr

    objects = tmp_path / "objects"
    obj = write_sphere_object(objects / "blob", num_images=6)
    (obj / "light_directions.txt").unlink()  # the lights come from the rig's file only
    out = tmp_path / "out"
    status, stdout, stderr = run_cli(capsys, "predict", objects, "-o", out, "--random-weights", *FAST,
                                     "--lights", lp)
    assert status == 0, stderr
    record = json.loads((out / "blob" / "result.json").read_text())
    assert record["shading"]["applied"] and record["shading"]["statistics"]["stage"] == "calibrated"
    assert record["shading"]["thresholds"] == {"lambertian_residual": 0.25, "fitted_fraction": 0.5}
    assert record["lights"]["format"] == "lp" and record["lights"]["files"][0]["name"] == "rig.lp"
    assert record["mae_deg"] < 3.0, record["mae_deg"]
    assert (out / "blob" / "albedo.png").is_file()

    network = tmp_path / "network"
    status, _, stderr = run_cli(capsys, "predict", objects, "-o", network, "--random-weights", *FAST)
    assert status == 0, stderr
    assert json.loads((network / "blob" / "result.json").read_text())["mae_deg"] > 2 * record["mae_deg"]

    lp.write_text(lp.read_text().replace("L03.png", "L99.png"))  # a light for another image: an error naming both
    status, _, stderr = run_cli(capsys, "predict", objects, "-o", tmp_path / "bad", "--random-weights", *FAST,
                                "--lights", lp)
    assert status == 1 and "rig.lp: no light for L03.png" in stderr


def test_eval_woodham_with_a_lights_file_and_lights_object(tmp_path: Path, capsys) -> None:
    obj = write_sphere_object(tmp_path / "data" / "ball", num_images=6)
    moved = tmp_path / "calibration" / "light_directions.txt"
    moved.parent.mkdir()
    shutil.move(obj / "light_directions.txt", moved)
    status, stdout, stderr = run_cli(capsys, "eval", tmp_path / "data", "--method", "woodham", "--lights", moved,
                                     "--json", tmp_path / "w.json")
    assert status == 0, stderr
    mae = json.loads((tmp_path / "w.json").read_text())["mean_mae"]
    assert mae < 2.0, mae
    status, _, stderr = run_cli(capsys, "eval", tmp_path / "data", "--method", "woodham", "--lights", "object")
    assert status == 1 and "--lights object, but the object has no light_directions.txt" in stderr
    status, _, stderr = run_cli(capsys, "eval", tmp_path / "data", "--method", "woodham", "--lights",
                                tmp_path / "none.lp")
    assert status == 1 and "none.lp: no such lights file" in stderr


def test_lights_are_part_of_a_results_identity(tmp_path: Path, capsys) -> None:
    """A rerun with the same lights file keeps the result; another lights file's contents (same name) or no lights
    is another result, refused without --overwrite; eval --method geounips --lights object runs the stage too."""
    objects = tmp_path / "objects"
    obj = write_sphere_object(objects / "blob", num_images=6)
    lights = tmp_path / "cal" / "light_directions.txt"
    lights.parent.mkdir()
    shutil.copy(obj / "light_directions.txt", lights)
    out = tmp_path / "out"
    args = ("predict", objects, "-o", out, "--random-weights", *FAST)
    assert run_cli(capsys, *args, "--lights", lights)[0] == 0
    status, stdout, _ = run_cli(capsys, *args, "--lights", lights)
    assert status == 0 and "complete already, kept" in stdout
    np.savetxt(lights, np.loadtxt(lights) * [1.0, -1.0, 1.0])  # the same file name, other lights
    status, _, stderr = run_cli(capsys, *args, "--lights", lights)
    assert status == 1 and "lights:" in stderr and "--overwrite" in stderr
    status, _, stderr = run_cli(capsys, *args)
    assert status == 1 and "lights:" in stderr
    status, _, stderr = run_cli(capsys, "eval", objects, "--method", "geounips", "--random-weights", *FAST,
                                "--lights", "object", "--json", tmp_path / "e.json")
    assert status == 0, stderr
    assert json.loads((tmp_path / "e.json").read_text())["mean_mae"] < 3.0


def test_shading_detail_runs_without_lights_and_is_refused_with_them(tmp_path: Path, capsys) -> None:
    """``--shading detail``: the network's frame with the stage's detail (result.json's outcome says so); with
    ``--lights`` the calibrated stage knows the frame, so the pair is refused before anything is written."""
    objects = tmp_path / "objects"
    write_sphere_object(objects / "blob", num_images=6)
    out = tmp_path / "out"
    status, stdout, stderr = run_cli(capsys, "predict", objects, "-o", out, "--random-weights", *FAST,
                                     "--shading", "detail")
    assert status == 0, stderr
    assert "shading detail (shading 'detail' asked for" in stdout  # the object's line says what the stage did
    shading = json.loads((out / "blob" / "result.json").read_text())["shading"]
    assert shading["mode"] == "detail" and shading["outcome"] == "detail" and not shading["applied"]
    refused = tmp_path / "refused"
    status, _, stderr = run_cli(capsys, "predict", objects, "-o", refused, "--random-weights", *FAST,
                                "--lights", "object", "--shading", "detail")
    assert status == 1 and "shading 'detail'" in stderr and "--lights" in stderr
    assert not refused.exists()
    records = tmp_path / "eval.json"
    status, _, stderr = run_cli(capsys, "eval", objects, "--method", "geounips", "--random-weights", *FAST,
                                "--lights", "object", "--shading", "detail", "--json", records)
    assert status == 1 and "shading 'detail'" in stderr and not records.exists()  # eval: the same rule, first

"""Reruns never hand back a stale or foreign result, and commands check their arguments before the work.

Every case of issue 24's first two sections: a setting removed, added or changed, the input changed under the
same name, two objects with one output name, late checks of the surface options and of eval's output files, a
surface that fails without taking the normals with it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from helpers import FAST, run_cli, write_sphere_object

import geoprior.cli.eval
import geoprior.cli.predict as cli
from geoprior.io.identity import setting_differences

RANDOM = ["--random-weights", *FAST]


@pytest.fixture()
def reads(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """The object folders ``predict`` read (each read means the network ran on it)."""
    seen: list[str] = []
    original = cli.read_object

    def counting(folder, **options):  # options: the reader's own (exclude)
        seen.append(Path(folder).name)
        return original(folder, **options)

    monkeypatch.setattr(cli, "read_object", counting)
    return seen


def _snapshot(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


# --------------------------------------------------------------------------------------------- the comparison


def test_setting_differences_compares_both_ways() -> None:
    saved = {"seed": 0, "refine_shading": True, "surface": None}
    assert setting_differences(saved, dict(saved)) == []
    removed = {"seed": 0, "surface": None}
    assert setting_differences(saved, removed) == ["refine_shading: True -> '<absent>'"]
    assert setting_differences(removed, saved) == ["refine_shading: '<absent>' -> True"]  # added
    assert setting_differences(saved, {**saved, "seed": 1}) == ["seed: 0 -> 1"]
    assert setting_differences({"surface": None}, {}) == ["surface: None -> '<absent>'"]  # None is not absent


# --------------------------------------------------------------------------------------------- predict reruns


@pytest.mark.parametrize(("first", "second", "key"), [
    (["--refine-shading"], [], "shading"),                 # a flag removed (the case)
    ([], ["--format", "npy"], "formats"),                  # one added
    (["--seed", "0"], ["--seed", "1"], "seed"),            # one changed
])
def test_predict_rerun_with_other_settings_is_refused_naming_the_key(
        first: list[str], second: list[str], key: str, tmp_path: Path, capsys, reads) -> None:
    obj = write_sphere_object(tmp_path / "sphere.data", num_images=6, size=(24, 24))
    out = tmp_path / "out"
    assert run_cli(capsys, "predict", obj, "-o", out, *RANDOM, *first)[0] == 0
    before = _snapshot(out)
    reads.clear()
    status, stdout, stderr = run_cli(capsys, "predict", obj, "-o", out, *RANDOM, *second)
    assert status == 1 and "kept" not in stdout
    assert f"{key}:" in stderr and "--overwrite" in stderr
    assert _snapshot(out) == before  # refused: nothing changed
    status, stdout, _ = run_cli(capsys, "predict", obj, "-o", out, *RANDOM, *second, "--overwrite")
    assert status == 0 and "kept" not in stdout
    record = json.loads((out / "sphere" / "result.json").read_text())
    assert record["settings"]["shading"] == ("on" if "--refine-shading" in second else "auto")


def test_predict_rerun_on_another_input_of_the_same_name_is_refused(tmp_path: Path, capsys, reads) -> None:
    first = write_sphere_object(tmp_path / "data" / "blob", num_images=4, size=(24, 24))
    other = write_sphere_object(tmp_path / "other" / "blob", num_images=5, size=(24, 24))
    out = tmp_path / "out"
    assert run_cli(capsys, "predict", first, "-o", out, *RANDOM)[0] == 0
    record = json.loads((out / "blob" / "result.json").read_text())
    assert record["input"] == str(first.resolve())
    assert run_cli(capsys, "predict", first, "-o", out, *RANDOM)[1].count("complete already, kept") == 1
    before = _snapshot(out)
    status, stdout, stderr = run_cli(capsys, "predict", other, "-o", out, *RANDOM)
    assert status == 1 and "kept" not in stdout and "input:" in stderr
    assert _snapshot(out) == before
    # the same folder with a file changed in place (same names, new content) is another input too
    (first / "L01.png").write_bytes((first / "L02.png").read_bytes())
    status, _, stderr = run_cli(capsys, "predict", first, "-o", out, *RANDOM)
    assert status == 1 and "input:" in stderr


def test_two_objects_with_one_output_name_fail_before_anything_runs(tmp_path: Path, capsys, reads) -> None:
    data = tmp_path / "data"
    write_sphere_object(data / "ball", num_images=3, size=(24, 24))
    write_sphere_object(data / "ball.data", num_images=3, size=(24, 24))
    out = tmp_path / "out"
    status, _, stderr = run_cli(capsys, "predict", data, "-o", out, *RANDOM)
    assert status == 1 and "same output folder" in stderr and "ball.data" in stderr
    assert reads == [] and not out.exists()


# --------------------------------------------------------------------------------------------- predict --surface


def _intrinsics(path: Path, focal: float) -> Path:
    np.savetxt(path, [[focal, 0, 12], [0, focal, 12], [0, 0, 1]])
    return path


def test_surface_reruns_compare_the_scheme_and_the_intrinsics_contents(tmp_path: Path, capsys, reads) -> None:
    obj = write_sphere_object(tmp_path / "sphere.data", num_images=3, size=(24, 24))
    K = _intrinsics(tmp_path / "K.txt", 600)
    out = tmp_path / "out"
    surface = ["--surface", "--intrinsics", K]
    assert run_cli(capsys, "predict", obj, "-o", out, *RANDOM, *surface)[0] == 0
    saved = json.loads((out / "sphere" / "surface.json").read_text())
    assert saved["scheme"] == "geoprior" and saved["camera"]["fx"] == 600
    assert json.loads((out / "sphere" / "result.json").read_text())["surface"]["scheme"] == "geoprior"
    before = _snapshot(out)
    status, _, stderr = run_cli(capsys, "predict", obj, "-o", out, *RANDOM, *surface, "--scheme", "paper")
    assert status == 1 and "scheme" in stderr
    _intrinsics(K, 60)  # same file name, other contents
    status, _, stderr = run_cli(capsys, "predict", obj, "-o", out, *RANDOM, *surface)
    assert status == 1 and "600" in stderr and "60.0" in stderr
    assert _snapshot(out) == before
    assert run_cli(capsys, "predict", obj, "-o", out, *RANDOM, *surface, "--overwrite")[0] == 0
    assert json.loads((out / "sphere" / "surface.json").read_text())["camera"]["fx"] == 60


@pytest.mark.parametrize(("flags", "message"), [
    (["--intrinsics", "missing.txt"], "missing.txt"),
    (["--focal", "-5"], "--focal"),
    (["--max-iter", "0"], "--max-iter"),
])
def test_surface_options_are_checked_before_the_first_object(flags: list[str], message: str, tmp_path: Path,
                                                              capsys, reads) -> None:
    obj = write_sphere_object(tmp_path / "sphere.data", num_images=3, size=(24, 24))
    flags = [str(tmp_path / f) if f.endswith(".txt") else f for f in flags]
    status, _, stderr = run_cli(capsys, "predict", obj, "-o", tmp_path / "out", *RANDOM, "--surface", *flags)
    assert status == 1 and message in stderr
    assert reads == [] and not (tmp_path / "out").exists()


def test_a_failing_surface_keeps_the_normals(tmp_path: Path, capsys, monkeypatch: pytest.MonkeyPatch) -> None:
    from geoprior.cli import common as surface_cli  # integrate_with_progress lives there
    from geoprior.surface.linear import ConvergenceError

    def fails(*args, **kwargs):
        raise ConvergenceError("conjugate gradients did not converge in 3 iterations")

    monkeypatch.setattr(surface_cli, "integrate", fails)
    obj = write_sphere_object(tmp_path / "sphere.data", num_images=3, size=(24, 24))
    out = tmp_path / "out"
    status, _, stderr = run_cli(capsys, "predict", obj, "-o", out, *RANDOM, "--surface")
    assert status == 1 and "surface" in stderr and "did not converge" in stderr
    record = json.loads((out / "sphere" / "result.json").read_text())
    assert "did not converge" in record["surface"]["error"]
    names = {p.name for p in (out / "sphere").iterdir()}
    assert {"normal.png", "mask.png", "result.json"} <= names and "depth.npy" not in names
    assert set(record["outputs"]) == names


# --------------------------------------------------------------------------------------------- eval


def test_eval_records_of_another_input_of_the_same_name_are_refused(tmp_path: Path, capsys) -> None:
    for root, lights in (("data", 6), ("other", 4)):
        write_sphere_object(tmp_path / root / "blob", num_images=lights, size=(24, 24))
    records = tmp_path / "records"
    args = ["--method", "woodham", "--records", records]
    status, stdout, _ = run_cli(capsys, "eval", tmp_path / "data", *args)
    assert status == 0
    saved = (records / "blob.json").read_text()
    status, stdout, stderr = run_cli(capsys, "eval", tmp_path / "other", *args)
    assert status == 1 and "input:" in stderr and "other settings or another input" in stderr
    assert (records / "blob.json").read_text() == saved
    status, _, _ = run_cli(capsys, "eval", tmp_path / "other", *args, "--overwrite")
    assert status == 0 and json.loads((records / "blob.json").read_text())["runs"][0]["num_images"] == 4


def test_eval_json_into_a_missing_folder_fails_before_evaluating(tmp_path: Path, capsys,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    write_sphere_object(tmp_path / "data" / "blob", num_images=4, size=(24, 24))
    ran: list[str] = []
    monkeypatch.setattr(geoprior.cli.eval, "start_processes", lambda args: ran.append("started"))
    status, _, stderr = run_cli(capsys, "eval", tmp_path / "data", "--method", "woodham", "--json",
                                tmp_path / "nodir" / "out.json")
    assert status == 1 and "nodir" in stderr and "does not exist" in stderr and ran == []


def test_eval_seed_list_and_k_beyond_the_images(tmp_path: Path, capsys) -> None:
    write_sphere_object(tmp_path / "data" / "blob", num_images=6, size=(24, 24))
    status, _, stderr = run_cli(capsys, "eval", tmp_path / "data", "--method", "woodham", "--seed", ",")
    assert status == 2 and "at least one integer" in stderr
    status, stdout, stderr = run_cli(capsys, "eval", tmp_path / "data", "--method", "woodham", "--k", "3,100")
    assert status == 1 and "K=100 asked, but blob has 6 images" in stderr
    assert "K=3" in stdout

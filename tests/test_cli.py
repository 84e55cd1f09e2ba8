"""The ``geoprior`` command line and the eval runner, on tiny synthetic objects in tmp_path.

The network runs use the micro preset at a 32 x 32 working size (``--tile-size 32 --max-res 32``) so the whole
module stays within a few seconds per model run on CPU.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from helpers import FAST, run_cli, save_micro_checkpoint, sphere_normals, write_sphere_object

from geoprior.cli import build_parser
from geoprior.config import InferenceDefaults
from geoprior.eval.runner import (
    evaluate_dataset,
    find_objects,
    records_to_json,
    records_to_table,
)
from geoprior.io.normal_maps import read_normal_file
from geoprior.models import GeoUniPS
from geoprior.models.pretrained import default_checkpoint

REPO = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------------------------- parser


def test_parser_has_the_commands_and_the_shipped_demo_model_loads() -> None:
    from geoprior.models.pretrained import load_model

    parser = build_parser()
    commands = next(a.choices for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    assert {"predict", "eval", "convert", "info", "demo", "render", "train"} <= set(commands)
    ckpt = default_checkpoint()
    assert ckpt is not None and ckpt.name == "demo.safetensors" and ckpt.stat().st_size < 20 * 2**20
    model, source = load_model(None)
    assert source["preset"] == "demo" and source["checkpoint"] == str(ckpt) and not source["random_weights"]
    # the library gives the same model and settings: preset inferred, sidecar read (trained on 64² tiles, run up to
    # 512² as one tile, the decoder at every pixel in chunks of 1024)
    library = GeoUniPS.from_pretrained(ckpt)
    assert library.preset == "demo" and library.inference_defaults == model.inference_defaults
    assert library.inference_defaults == InferenceDefaults(max_res=512, tile_size=64, scalable=False,
                                                           pixel_samples=1024)
    assert all(torch.equal(a, b) for a, b in zip(library.state_dict().values(), model.state_dict().values()))


def test_every_command_is_registered_directly() -> None:
    """One module per command under geoprior.cli, each registered by build_parser (no plugin loader): the
    parser has exactly these commands, and each runs its own module's function."""
    import geoprior.cli

    parser = build_parser()
    commands = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices
    assert set(commands) == {"predict", "check", "eval", "convert", "info", "weights", "integrate", "render", "train",
                             "ablation", "demo", "report", "lights"}
    for name, sub in commands.items():
        func = sub.get_default("func")
        module = sys.modules[func.__module__]
        assert module.__name__.startswith("geoprior.cli.") and module in geoprior.cli.COMMANDS, (name, module)


def test_python_dash_m_runs(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    done = subprocess.run([sys.executable, "-m", "geoprior", "--help"], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=120, check=False)
    assert done.returncode == 0, done.stderr
    assert "predict" in done.stdout and "convert" in done.stdout


# --------------------------------------------------------------------------------------------- predict


def test_predict_writes_every_output(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                     caplog: pytest.LogCaptureFixture) -> None:
    pytest.importorskip("OpenEXR")
    obj = write_sphere_object(tmp_path / "in" / "sphere.data")
    out = tmp_path / "out"
    status, stdout, stderr = run_cli(capsys, "predict", obj, "-o", out, "--random-weights", *FAST,
                                     "--seed", "3", "--max-images", "4", "--format", "png16,exr,npy")
    assert status == 0, stderr
    assert "RANDOM weights" in stderr  # the loud warning
    folder = out / "sphere"
    expected = {"normal.png", "normal16.png", "normal.exr", "normal.npy", "mask.png", "error.png", "error30.png",
                "inputs.png", "result.json"}
    assert {p.name for p in folder.iterdir()} == expected
    assert [p.name for p in out.iterdir()] == ["sphere"]  # no temporary leftovers
    result = json.loads((folder / "result.json").read_text())
    assert result["seed"] == 3 and result["num_images"] == 4 and result["random_weights"] is True
    assert len(result["images"]) == 4 and all(name.startswith("L") for name in result["images"])
    assert result["preset"] == "micro" and result["working_size"] == 32
    assert result["mask_source"] == "mask.png (grey value > 0)"
    assert [f["code"] for f in result["capture_findings"]] == ["too_few_images"]  # 4 images: the check warned
    assert "sphere: capture: too_few_images: 4 image(s)" in caplog.text  # logged before the network ran
    normals = np.load(folder / "normal.npy")
    assert normals.shape == (48, 56, 3) and normals.dtype == np.float32
    # The reported MAE, recomputed from the written normals and the sphere's true normals (the official formula
    # written out: GT-valid pixels, dot clipped to +-(1 - 1e-12), predictions outside the mask count as 90 deg).
    truth, inside = sphere_normals(48, 56)
    unit = normals / (np.linalg.norm(normals, axis=2, keepdims=True) + 1e-12)
    dots = np.clip(np.sum(unit * truth, axis=2), -1 + 1e-12, 1 - 1e-12)
    assert result["mae_deg"] == pytest.approx(float(np.degrees(np.arccos(dots))[inside].mean()), abs=1e-3)
    # Random micro weights (seeded by --seed): measured 66.0 deg at seed 3, 66-100 over seeds 0-4; band = twice
    # that spread around its middle. A broken pipeline (flipped axes, lost mask) lands far outside.
    assert 46 <= result["mae_deg"] <= 114
    mask = cv2.imread(str(folder / "mask.png"), cv2.IMREAD_UNCHANGED) > 0
    np.testing.assert_allclose(np.linalg.norm(normals[mask], axis=1), 1, atol=1e-5)
    assert not normals[~mask].any()
    png16 = read_normal_file(folder / "normal16.png")
    np.testing.assert_allclose(png16[mask], normals[mask], atol=1e-3)
    assert "sphere: MAE" in stdout

    # Same output again: refused without --overwrite (nothing touched), replaced with it.
    before = (folder / "normal.png").read_bytes()
    status, _, stderr = run_cli(capsys, "predict", obj, "-o", out, "--random-weights", *FAST, "--seed", "3",
                                "--max-images", "4")
    assert status == 1 and "--overwrite" in stderr
    assert (folder / "normal.png").read_bytes() == before and (folder / "normal.exr").exists()
    status, _, stderr = run_cli(capsys, "predict", obj, "-o", out, "--random-weights", *FAST, "--seed", "3",
                                "--max-images", "4", "--overwrite")
    assert status == 0, stderr
    assert (folder / "normal.png").read_bytes() == before  # same seed, same result
    assert not (folder / "normal.exr").exists()  # the folder was replaced as a whole
    assert [p.name for p in out.iterdir()] == ["sphere"]


def test_predict_folder_of_objects_continues_after_a_failure(tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    root = tmp_path / "dataset"
    write_sphere_object(root / "a_good.data", gt=False, num_images=3)
    bad = write_sphere_object(root / "b_bad.data", num_images=3)
    (bad / "L02.png").write_bytes(b"\x89PNG not really")
    out = tmp_path / "out"
    status, _, stderr = run_cli(capsys, "predict", root, "-o", out, "--random-weights", *FAST)
    assert status == 1
    assert "L02.png" in stderr and "corrupt" in stderr and "1 of 2" in stderr
    assert [p.name for p in out.iterdir()] == ["a_good"]
    names = {p.name for p in (out / "a_good").iterdir()}
    assert "error.png" not in names and {"normal.png", "mask.png", "result.json"} <= names  # no GT: no error map
    assert json.loads((out / "a_good" / "result.json").read_text())["mae_deg"] is None


def test_predict_requires_a_checkpoint(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                      monkeypatch: pytest.MonkeyPatch) -> None:
    import geoprior.models.pretrained

    # as in a build without the demo model
    monkeypatch.setattr(geoprior.models.pretrained, "default_checkpoint", lambda: None)
    obj = write_sphere_object(tmp_path / "sphere.data", num_images=3)
    status, _, stderr = run_cli(capsys, "predict", obj, "-o", tmp_path / "out", "--preset", "micro")
    assert status == 1 and "no checkpoint" in stderr and "--random-weights" in stderr
    assert not any((tmp_path / "out").iterdir())


# --------------------------------------------------------------------------------------------- checkpoints


def test_info_convert_and_predict_from_checkpoint(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ckpt = save_micro_checkpoint(tmp_path / "ckpt.pytmodel")
    status, stdout, stderr = run_cli(capsys, "info", ckpt)
    assert status == 0, stderr
    assert "matches preset(s): micro" in stdout and "module." in stdout
    n_params = sum(p.numel() for p in GeoUniPS.from_preset("micro", device="meta").state_dict().values())
    assert f"{n_params:,}" in stdout

    converted = tmp_path / "micro.safetensors"
    status, stdout, stderr = run_cli(capsys, "convert", ckpt, converted)
    assert status == 0, stderr
    assert converted.is_file()
    status, _, stderr = run_cli(capsys, "convert", ckpt, converted)
    assert status == 1 and "--overwrite" in stderr
    status, stdout, _ = run_cli(capsys, "info", converted)
    assert status == 0 and "micro" in stdout
    loaded = GeoUniPS.from_pretrained(converted, config="micro")
    reference = torch.load(ckpt, weights_only=True)
    for key, value in loaded.state_dict().items():
        torch.testing.assert_close(value, reference["module." + key], rtol=0, atol=0)

    obj = write_sphere_object(tmp_path / "sphere.data", num_images=3)
    status, _, stderr = run_cli(capsys, "predict", obj, "-o", tmp_path / "out", "--checkpoint", converted,
                                *FAST[2:])  # no --preset: inferred from the keys
    assert status == 0, stderr
    result = json.loads((tmp_path / "out" / "sphere" / "result.json").read_text())
    assert result["preset"] == "micro" and result["checkpoint"] == str(converted) and not result["random_weights"]


def test_info_reports_key_problems(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    sd = {k: v for k, v in torch.load(save_micro_checkpoint(tmp_path / "c.pt", prefix=""), weights_only=True).items()}
    sd.pop(next(iter(sd)))
    sd["regressor.extra.weight"] = torch.zeros(1)
    torch.save(sd, tmp_path / "broken.pt")
    status, stdout, _ = run_cli(capsys, "info", tmp_path / "broken.pt")
    assert status == 1
    assert "closest is micro" in stdout and "1 missing, 1 unexpected" in stdout and "regressor.extra.weight" in stdout


# --------------------------------------------------------------------------------------------- eval


def test_find_objects(tmp_path: Path) -> None:
    a = write_sphere_object(tmp_path / "ds" / "a.data", num_images=3)
    b = write_sphere_object(tmp_path / "ds" / "b.data", num_images=3)
    (tmp_path / "ds" / "notes").mkdir()
    assert find_objects(tmp_path / "ds") == [a, b]
    assert find_objects(a) == [a]


def test_eval_woodham_k_subsets_and_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = tmp_path / "ds"
    write_sphere_object(root / "s8.data")
    write_sphere_object(root / "s16.data", bits=16)
    report = tmp_path / "report.json"
    table_csv = tmp_path / "table.csv"
    status, stdout, stderr = run_cli(capsys, "eval", root, "--method", "woodham", "--k", "1,4,all",
                                     "--seed", "0,1", "--json", report, "--csv", table_csv)
    assert status == 1  # K=1 cannot work for Woodham: reported per run, the rest still runs
    assert "needs at least 3 images" in stderr and "K=1" in stderr
    assert "| object | K=4 | K=all |" in stdout and "| mean |" in stdout
    summary = json.loads(report.read_text())
    assert summary["method"] == "woodham" and set(summary["objects"]) == {"s8", "s16"}
    for name, entry in summary["objects"].items():
        assert entry["mae"] == entry["mae_by_k"]["K=all"] < 3.0, name  # Lambertian sphere: near-exact
        assert len(entry["runs"]) == 6 and {r["seed"] for r in entry["runs"]} == {0, 1}
        four = [r for r in entry["runs"] if r["k"] == 4]
        assert all(r["num_images"] == 4 for r in four) and four[0]["images"] != four[1]["images"]
    assert summary["mean_mae"] == pytest.approx(np.mean([o["mae"] for o in summary["objects"].values()]))
    assert table_csv.read_text().splitlines()[0] == "object,K=4,K=all"


def test_eval_geounips_runner_records(tmp_path: Path) -> None:
    from geoprior.predict import Predictor

    write_sphere_object(tmp_path / "ds" / "s.data", num_images=4)
    predictor = Predictor(GeoUniPS.from_preset("micro"), max_res=32, tile_size=32, pixel_samples=2048)
    records = evaluate_dataset(tmp_path / "ds", "geounips", predictor=predictor, ks=(2, None), seeds=(5,))
    assert [(r.k, r.num_images, r.ok) for r in records] == [(2, 2, True), (None, 4, True)]
    assert records[1].images == ["L01.png", "L02.png", "L03.png", "L04.png"]
    assert set(records_to_table(records)["s"]) == {"K=2", "K=all"}
    summary = records_to_json(records, "geounips")
    assert summary["objects"]["s"]["mae"] == records[1].mae and summary["mean_mae"] == records[1].mae


def test_eval_geounips_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    write_sphere_object(tmp_path / "ds" / "s.data", num_images=3)
    report = tmp_path / "r.json"
    status, stdout, stderr = run_cli(capsys, "eval", tmp_path / "ds", "--method", "geounips", "--random-weights",
                                     *FAST, "--k", "all", "--json", report, "--table", "csv")
    assert status == 0, stderr
    assert stdout.splitlines()[1] == "object,K=all"
    summary = json.loads(report.read_text())
    assert set(summary) >= {"method", "objects", "mean_mae"}
    # random micro weights: measured 77.5 deg at seed 0, 66-100 over seeds 0-4 (twice the spread around its middle)
    assert 46 <= summary["objects"]["s"]["mae"] <= 114


def test_failed_object_leaves_nothing_half_written(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """The last writer of an object folder fails: no OUT/<object>, no hidden partial folder; with --overwrite the
    previous result stays whole."""
    import geoprior.predict.outputs as cli  # where the output pipeline writes the preview

    obj = write_sphere_object(tmp_path / "in" / "sphere.data", num_images=3)
    out = tmp_path / "out"

    def broken_preview(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(cli, "write_tiled_preview", broken_preview)
    status, _, stderr = run_cli(capsys, "predict", obj, "-o", out, "--random-weights", *FAST)
    assert status == 1 and "No space left" in stderr
    assert list(out.iterdir()) == []
    monkeypatch.undo()
    assert run_cli(capsys, "predict", obj, "-o", out, "--random-weights", *FAST)[0] == 0
    before = {p.name: p.read_bytes() for p in (out / "sphere").iterdir()}
    monkeypatch.setattr(cli, "write_tiled_preview", broken_preview)
    status, _, _ = run_cli(capsys, "predict", obj, "-o", out, "--random-weights", *FAST, "--overwrite")
    assert status == 1
    assert [p.name for p in out.iterdir()] == ["sphere"]
    assert {p.name: p.read_bytes() for p in (out / "sphere").iterdir()} == before


# --------------------------------------------------------------------------------------------- shading refinement


def test_predict_shading_stage_sharpens_the_shipped_model(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The demo blob: the uncalibrated stage (which takes no lights) is the default; it brings the shipped model's
    error down, writes the albedo it recovered, and result.json says what ran and why."""
    from geoprior.render.blob import render_blob, write_diligent

    scene = render_blob(size=48, num_lights=16, seed=1)
    folder = write_diligent(scene, tmp_path / "blobPNG")  # lights for Woodham
    maes, records = {}, {}
    for label, flag in (("off", ["--shading", "off"]), ("auto", []), ("on", ["--refine-shading"])):
        out = tmp_path / label
        status, stdout, stderr = run_cli(capsys, "predict", folder, "-o", out, *flag)
        assert status == 0, stderr
        assert (", shading applied ->" in stdout) is (label != "off") and (", shading " in stdout) is (label != "off")
        records[label] = record = json.loads((out / "blobPNG" / "result.json").read_text())
        assert record["settings"]["shading"] == label and record["shading"]["mode"] == label
        maes[label] = record["mae_deg"]
        assert ("albedo.png" in record["outputs"]) is (label != "off")
        assert ("lights.json" in record["outputs"] and "lights.lp" in record["outputs"]) is (label != "off")
    assert records["off"]["shading"] == {"mode": "off", "applied": False, "outcome": "network",
                                         "reason": "shading off"}
    auto = records["auto"]["shading"]
    assert auto["applied"] and auto["outcome"] == "applied" and auto["reason"]
    assert auto["statistics"]["integrability_gap"] >= auto["thresholds"]["integrability_gap"]
    albedo = cv2.imread(str(tmp_path / "auto" / "blobPNG" / "albedo.png"), cv2.IMREAD_UNCHANGED)
    assert albedo is not None and albedo.shape[:2] == (48, 48) and albedo[~read_mask_png(tmp_path / "auto")].max() == 0
    assert maes["on"] == pytest.approx(maes["auto"])  # auto applied it: the same normals
    assert maes["auto"] < 8.0 < maes["off"]  # measured 5.53 against 12.81
    lights = json.loads((tmp_path / "auto" / "blobPNG" / "lights.json").read_text())["images"]
    found = {row["file"]: row["direction"] for row in lights if row["direction"] is not None}
    truth = dict(zip(records["auto"]["images"], records["auto"]["indices"]))
    angles = [np.degrees(np.arccos(np.clip(np.dot(found[name], scene.light_dirs[truth[name]]), -1, 1)))
              for name in found]
    assert len(found) >= 12 and np.mean(angles) < 10.0  # the stage's lights, no lights given
    lp = (tmp_path / "auto" / "blobPNG" / "lights.lp").read_text().splitlines()
    assert int(lp[0]) == len(found) == len(lp) - 1


def test_predict_ambient_photograph_is_subtracted_and_recorded(tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    """--ambient FILE: the light-off photograph is part of the result's identity and the stage says it used it;
    one of another size fails that object with the reason."""
    from geoprior.render.blob import BlobScene, render_blob, write_diligent

    scene = render_blob(size=48, num_lights=16, seed=1)
    photo = (0.2 * scene.mask[..., None] * np.ones(3)).astype(np.float32)
    lit = BlobScene(np.clip(scene.images + photo[None], 0, 1).astype(np.float32), scene.normals, scene.mask,
                    scene.light_dirs, scene.light_intensities)
    folder = write_diligent(lit, tmp_path / "blobPNG")
    cv2.imwrite(str(tmp_path / "off.png"), np.rint(photo[..., ::-1] * 65535).astype(np.uint16))
    status, _, stderr = run_cli(capsys, "predict", folder, "-o", tmp_path / "out", "--ambient", tmp_path / "off.png",
                                *FAST, "--random-weights")
    assert status == 0, stderr
    record = json.loads((tmp_path / "out" / "blobPNG" / "result.json").read_text())
    assert record["settings"]["ambient"]["path"] == str((tmp_path / "off.png").resolve())
    assert len(record["settings"]["ambient"]["sha256"]) == 64 and record["shading"]["statistics"]["ambient_photo"]
    cv2.imwrite(str(tmp_path / "small.png"), np.full((40, 40, 3), 9, np.uint16))
    status, _, stderr = run_cli(capsys, "predict", folder, "-o", tmp_path / "out2", "--ambient",
                                tmp_path / "small.png", *FAST, "--random-weights")
    assert status == 1 and "ambient photo" in stderr


def test_predict_ambient_pattern_names_one_photograph_per_object(tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    """--ambient '{folder}/dark{1}.png': each object's own light-off photograph (a brace that is no placeholder is
    part of the name), in its identity; a dark frame that the object's reader would take as an image (a plain image
    folder) is left out before it is read, even all black; one object without its photograph stops the run before
    anything is written, naming it."""
    import shutil

    from geoprior.render.blob import render_blob, write_diligent

    root = tmp_path / "objects"
    listed = write_diligent(render_blob(size=40, num_lights=12, seed=2), root / "listed")
    plain = root / "plain"  # no filenames.txt: the plain image-folder reader takes every image file
    shutil.copytree(listed, plain, ignore=shutil.ignore_patterns("filenames.txt", "light_*.txt"))
    for folder, level in ((listed, 5000), (plain, 0)):  # the plain folder's: all black
        cv2.imwrite(str(folder / "dark{1}.png"), np.full((40, 40, 3), level, np.uint16))
    status, _, stderr = run_cli(capsys, "predict", root, "-o", tmp_path / "out", "--ambient", "{folder}/dark{1}.png",
                                *FAST, "--random-weights")
    assert status == 0, stderr
    for name, folder in (("listed", listed), ("plain", plain)):
        record = json.loads((tmp_path / "out" / name / "result.json").read_text())
        assert record["settings"]["ambient"]["path"] == str((folder / "dark{1}.png").resolve())
        assert record["num_images"] == 12  # the plain folder's dark frame is not a 13th image
        assert record["shading"]["statistics"]["ambient_photo"]
    (listed / "dark{1}.png").unlink()
    status, _, stderr = run_cli(capsys, "predict", root, "-o", tmp_path / "out2", "--ambient", "{folder}/dark{1}.png",
                                *FAST, "--random-weights")
    assert status == 1 and "1 of 2 object(s) have no ambient photograph: listed:" in stderr, stderr
    assert not (tmp_path / "out2").exists()


def read_mask_png(out: Path) -> np.ndarray:
    return cv2.imread(str(out / "blobPNG" / "mask.png"), cv2.IMREAD_GRAYSCALE) > 0


@pytest.mark.parametrize("flags", [["--refine-shading"], ["--shading", "detail"]])
def test_predict_refine_shading_needs_six_images(tmp_path: Path, capsys: pytest.CaptureFixture[str], flags) -> None:
    obj = write_sphere_object(tmp_path / "sphere.data", num_images=6)
    status, _, stderr = run_cli(capsys, "predict", obj, "-o", tmp_path / "out", *flags,
                                "--max-images", "4", *FAST, "--random-weights")
    assert status == 1 and "at least 6 images" in stderr
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())

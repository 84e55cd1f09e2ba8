"""``geoprior check``: exit status 1 with findings, 0 without, ``--json``, ``-o DIR``, many objects, no network."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import pytest
from helpers import run_cli

import geoprior.cli
import geoprior.cli.common
import geoprior.models.pretrained
from geoprior.render.blob import render_blob, write_diligent


def _blob(folder: Path, num_lights: int = 12) -> Path:
    return write_diligent(render_blob(size=64, num_lights=num_lights, seed=1), folder)


@pytest.fixture(autouse=True)
def _no_network(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*args, **kwargs):
        raise AssertionError("geoprior check loaded a model")

    for module in (geoprior.models.pretrained, geoprior.cli.common):  # the modules holding the name
        monkeypatch.setattr(module, "load_model", refuse)


def test_a_clean_object_exits_0(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    status, out, err = run_cli(capsys, "check", _blob(tmp_path / "blobPNG"))
    assert status == 0, out + err
    assert "blob: 12 images" in out and "no findings" in out


def test_findings_exit_1_and_name_the_images(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    folder = _blob(tmp_path / "blobPNG", num_lights=2)
    status, out, _ = run_cli(capsys, "check", folder)
    assert status == 1
    assert "too_few_images: 2 image(s)" in out and "[001.png, 002.png]" in out


def test_json_and_output_folder_for_a_folder_of_objects(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = tmp_path / "captures"
    _blob(root / "goodPNG")
    bad = _blob(root / "badPNG")
    image = cv2.imread(str(bad / "002.png"), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(bad / "005.png"), image)  # the same shot twice
    status, out, _ = run_cli(capsys, "check", root, "--json", "-o", tmp_path / "out")
    assert status == 1
    records = {r["object"]: r for r in json.loads(out)}
    assert set(records) == {"good", "bad"} and records["good"]["ok"] and not records["bad"]["ok"]
    assert [f["code"] for f in records["bad"]["findings"]] == ["duplicates"]
    assert set(records["bad"]["findings"][0]["images"]) == {"002.png", "005.png"}
    for name in ("good", "bad"):
        assert json.loads((tmp_path / "out" / name / "check.json").read_text())["object"] == name
        picture = cv2.imread(str(tmp_path / "out" / name / "light_coverage.png"))
        assert picture is not None and picture.shape[2] == 3


def test_an_unreadable_object_is_an_error_and_the_others_are_checked(tmp_path: Path,
                                                                      capsys: pytest.CaptureFixture[str]) -> None:
    root = tmp_path / "captures"
    _blob(root / "goodPNG")
    broken = _blob(root / "brokenPNG")
    (broken / "004.png").write_bytes(b"not a png")
    status, out, err = run_cli(capsys, "check", root)
    assert status == 1
    assert "good: 12 images" in out and "no findings" in out
    assert "geoprior check: error:" in err and "brokenPNG" in err

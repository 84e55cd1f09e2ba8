"""``geoprior report`` shows what the results hold and nothing else: only pictures a result.json lists that resolve
inside the results folder, a placeholder and a warning for one that is missing, cut or outside, a message naming a
result.json that is no result, and every value escaped (issue 32)."""

from __future__ import annotations

import base64
import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers import run_cli

from geoprior.eval.report import build_report


def _png(path: Path, value: int, size: int = 12) -> np.ndarray:
    path.parent.mkdir(parents=True, exist_ok=True)
    pixels = np.full((size, size, 3), value, np.uint8)
    pixels[0, 0] = (value + 1) % 256  # never a plain colour another picture could equal by chance
    assert cv2.imwrite(str(path), pixels)
    return pixels


def _result(folder: Path, outputs: list[str], **fields) -> None:
    record = {"object": folder.name, "mae_deg": 5.0, "num_images": 4, "time_s": 0.5, "frame": "diligent",
              "layout": "ours", "input": "/data/" + folder.name, "outputs": outputs + ["result.json"], **fields}
    (folder / "result.json").write_text(json.dumps(record))


def _pictures(page: str) -> list[np.ndarray]:
    uris = re.findall(r'<img[^>]* src="data:image/png;base64,([^"]*)"', page)
    return [cv2.imdecode(np.frombuffer(base64.b64decode(u), np.uint8), cv2.IMREAD_UNCHANGED) for u in uris]


def _shows(page: str, pixels: np.ndarray) -> bool:
    return any(p.shape == pixels.shape and np.array_equal(p, pixels) for p in _pictures(page))


@pytest.fixture()
def results(tmp_path: Path) -> Path:
    """results/ball with its normal map and inputs, and a private folder beside the results."""
    ball = tmp_path / "results" / "ball"
    _png(ball / "normal.png", 100)
    _png(ball / "inputs.png", 110)
    _png(tmp_path / "private" / "secret_normal.png", 200)
    _result(ball, ["normal.png", "inputs.png"])
    return tmp_path / "results"


def _warnings(caplog) -> str:
    return "\n".join(r.getMessage() for r in caplog.records if r.levelname == "WARNING")


def test_a_listed_file_outside_the_results_is_not_embedded(results: Path, caplog) -> None:
    secret = cv2.imread(str(results.parent / "private" / "secret_normal.png"))
    ball = results / "ball"
    _result(ball, ["../../private/secret_normal.png", "inputs.png"])
    page = build_report(results)
    assert not _shows(page, secret) and _shows(page, cv2.imread(str(ball / "inputs.png")))
    assert "lies outside the results folder" in page and "secret_normal.png" in _warnings(caplog)
    # a link inside the results folder that leads out is followed and refused as well
    (ball / "normal.png").unlink()
    (ball / "normal.png").symlink_to(results.parent / "private" / "secret_normal.png")
    _result(ball, ["normal.png", "inputs.png"])
    assert not _shows(build_report(results), secret)


def test_only_listed_files_are_embedded_and_the_results_folder_is_the_bound(results: Path) -> None:
    ball = results / "ball"
    stray = _png(ball / "error.png", 50)  # there, but not listed by the result: not shown
    page = build_report(results)
    assert _shows(page, cv2.imread(str(ball / "normal.png"))) and not _shows(page, stray)
    shared = _png(results / "normal" / "ball.png", 60)  # rnb-neus2: ../normal/<view>.png, inside the results
    _result(ball, ["../normal/ball.png", "inputs.png"], layout="rnb-neus2")
    assert _shows(build_report(results), shared)


@pytest.mark.parametrize("damage", ["missing", "cut", "a folder"])
def test_a_listed_picture_missing_or_unreadable_is_a_placeholder_and_a_warning(damage: str, results: Path,
                                                                               caplog) -> None:
    normal = results / "ball" / "normal.png"
    data = normal.read_bytes()
    normal.unlink()
    if damage == "cut":
        normal.write_bytes(data[: len(data) - 20])
    elif damage == "a folder":
        normal.mkdir()
    page = build_report(results)
    word = "missing" if damage == "missing" else "unreadable"
    assert f'<div class="missing">{word}: normal.png' in page
    assert len(_pictures(page)) == 1 and all(p is not None for p in _pictures(page))  # the inputs only
    assert "normal.png" in _warnings(caplog) and "placeholder" in _warnings(caplog)


@pytest.mark.parametrize(("content", "fragment"), [
    ("[1, 2]", "not a geoprior result"), ("{", "not a readable result.json"),
    ('{"outputs": "normal.png"}', '"outputs" must be a list'),
])
def test_a_result_json_that_is_no_result_is_named(content: str, fragment: str, results: Path, capsys) -> None:
    (results / "ball" / "result.json").write_text(content)
    with pytest.raises(ValueError, match=re.escape(fragment)):
        build_report(results)
    status, _, stderr = run_cli(capsys, "report", results, "-o", results.parent / "page.html")
    assert status == 1 and str(results / "ball" / "result.json") in stderr and "Traceback" not in stderr
    assert not (results.parent / "page.html").exists()


def test_every_value_from_a_file_is_escaped(results: Path, tmp_path: Path) -> None:
    ball = results / "ball"
    hostile = "<script>alert(1)</script>"
    _result(ball, ["normal.png", "inputs.png"], object=hostile, input='"><img src=x onerror=alert(2)>',
            layout="a&b", frame="<i>", mae_deg="<b>5</b>", time_s=[1, "<u>"])
    page = build_report(results)
    for raw in (hostile, "<img src=x", "<i>", "<b>5", "<u>"):
        assert raw not in page, raw
    for escaped in ("&lt;script&gt;alert(1)&lt;/script&gt;", "&quot;&gt;&lt;img src=x onerror=alert(2)&gt;", "a&amp;b"):
        assert escaped in page, escaped
    records = tmp_path / "records"
    records.mkdir()
    (records / "x.json").write_text(json.dumps({"runs": [{"name": hostile, "k": 3, "mae": 4.0,
                                                          "method": "<em>m</em>"}]}))
    page = build_report(records)
    assert hostile not in page and "<em>" not in page and "&lt;script&gt;" in page and "&lt;em&gt;" in page

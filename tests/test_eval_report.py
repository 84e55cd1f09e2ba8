"""``geoprior report``: the page's content against the results it reads, and the page in a real headless Chromium
(loads with no console message, every image resolves, a non-blank screenshot). Chromium is the system package
(Debian: ``apt-get install chromium``); without it the browser test skips, except under CI=true or
GEOPRIOR_REQUIRE_FIXTURES=1, where it fails."""
from __future__ import annotations

import base64
import json
import os
import re
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers import FAST, run_cli, write_sphere_object

from geoprior.eval.report import build_report


@pytest.fixture(scope="module")
def results(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A predict output (two objects, one with a surface) and an eval --json summary over K = 3, 4, all."""
    from geoprior.cli import main

    root = tmp_path_factory.mktemp("report")
    data = root / "data"
    write_sphere_object(data / "ball")
    write_sphere_object(data / "dome", num_images=5)
    assert main(["predict", str(data), "-o", str(root / "R"), "--random-weights", *FAST, "--surface",
                 "--surface-method", "poisson"]) == 0
    assert main(["eval", str(data), "--method", "woodham", "--k", "3,4,all", "--json", str(root / "E.json"),
                 "--records", str(root / "records")]) == 0
    return {"predict": root / "R", "eval": root / "E.json", "records": root / "records", "root": root}


def images_of(page: str) -> list[str]:
    return re.findall(r'<img[^>]* src="([^"]*)"', page)


def decode(uri: str) -> np.ndarray:
    assert uri.startswith("data:image/png;base64,"), uri[:40]
    image = cv2.imdecode(np.frombuffer(base64.b64decode(uri.split(",", 1)[1]), np.uint8), cv2.IMREAD_UNCHANGED)
    assert image is not None
    return image


def test_predict_report_holds_every_picture_and_the_table(results: dict[str, Path]) -> None:
    page = build_report(results["predict"])
    assert "http://" not in page.replace('xmlns="http://www.w3.org/2000/svg"', "") and "https://" not in page
    uris = images_of(page)
    for name in ("ball", "dome"):
        folder = results["predict"] / name
        record = json.loads((folder / "result.json").read_text())
        assert f"<td>{name}</td><td>{record['mae_deg']:.2f}</td><td>{record['num_images']}</td>" in page
        for file_name in ("inputs.png", "normal.png", "error.png", "error30.png", "preview.png", "depth.png"):
            expected = cv2.imread(str(folder / file_name), cv2.IMREAD_UNCHANGED)
            assert any(np.array_equal(decode(u), expected) for u in uris if decode(u).shape == expected.shape), \
                f"{name}/{file_name} missing from the page"
    bars = [decode(u) for u in re.findall(r'<img class="bar" src="([^"]*)"', page)]
    assert len(bars) == 4  # one colour bar per error map
    np.testing.assert_array_equal(bars[0][0, 0], cv2.applyColorMap(np.zeros((1, 1), np.uint8), cv2.COLORMAP_JET)[0, 0])
    assert "0&deg;" in page and "90&deg;" in page and "30&deg;" in page
    dome = page[page.index("<h2>dome</h2>"):]
    assert "<li><b>too_few_images</b>: 5 image(s)" in dome  # its capture findings beside its results (5 images)


def test_eval_report_table_and_curve(results: dict[str, Path]) -> None:
    summary = json.loads(results["eval"].read_text())
    page = build_report(results["eval"])
    means = summary["mean_mae_by_k"]
    assert "<td>mean</td>" + "".join(f"<td>{means[k]:.2f}</td>" for k in ("K=3", "K=4", "K=all")) in page
    points = re.search(r'<polyline points="([^"]+)"', page).group(1).split()
    assert len(points) == 3
    heights = [float(p.split(",")[1]) for p in points]  # higher MAE = smaller y on the page
    assert np.argsort(heights).tolist() == np.argsort([-means[k] for k in ("K=3", "K=4", "K=all")]).tolist()
    from_records = build_report(results["records"])  # the --records folder gives the same table and curve
    assert from_records.split("<table>", 1)[1] == page.split("<table>", 1)[1]


def test_report_command_refuses_what_it_cannot_read_or_would_replace(results: dict[str, Path],
                                                                     capsys: pytest.CaptureFixture[str]) -> None:
    out = results["root"] / "page.html"
    assert run_cli(capsys, "report", results["predict"], "-o", out)[0] == 0
    status, _, stderr = run_cli(capsys, "report", results["predict"], "-o", out)
    assert status == 1 and "--overwrite" in stderr
    empty = results["root"] / "empty"
    empty.mkdir()
    status, _, stderr = run_cli(capsys, "report", empty, "-o", results["root"] / "x.html")
    assert status == 1 and "neither a predict output" in stderr and not (results["root"] / "x.html").exists()


# ----------------------------------------------------------------------------------------------- headless Chromium

PROBE = """<script>window.addEventListener("load", () => { document.body.setAttribute("data-images",
[...document.images].map(i => (i.complete && i.naturalWidth > 0) ? 1 : 0).join("")); });</script>"""


@pytest.fixture(scope="module")
def browser() -> str:
    """The Chromium binary (before ``results``, so a skip costs no predict run)."""
    for name in ("chromium", "chromium-browser", "google-chrome"):
        if shutil.which(name):
            return shutil.which(name)
    required = os.environ.get("CI", "").lower() == "true" or os.environ.get("GEOPRIOR_REQUIRE_FIXTURES", "") not in (
        "", "0")
    message = "no headless Chromium on PATH (Debian: apt-get install chromium)"
    if required:
        pytest.fail(f"{message} [CI / GEOPRIOR_REQUIRE_FIXTURES: the browser test is required]", pytrace=False)
    pytest.skip(message)


def run_chromium(browser: str, profile: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", "--enable-logging=stderr",
                           "--v=0", f"--user-data-dir={profile}", "--virtual-time-budget=5000", *args],
                          capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("kind", ["predict", "eval"])
def test_report_in_headless_chromium(browser: str, results: dict[str, Path], tmp_path: Path, kind: str) -> None:
    page = build_report(results[kind])
    count = len(images_of(page))
    (tmp_path / "report.html").write_text(page)
    # the probe (the page itself has no script) marks which images decoded; Chromium logs console messages
    (tmp_path / "probe.html").write_text(page.replace("</body>", PROBE + "</body>"))
    done = run_chromium(browser, tmp_path / "profile", "--dump-dom", (tmp_path / "probe.html").as_uri())
    assert done.returncode == 0, done.stderr[-2000:]
    flags = re.search(r'data-images="([01]*)"', done.stdout)
    assert flags is not None, "the page did not finish loading"
    assert flags.group(1) == "1" * count and (count > 0 or kind == "eval")
    console = [line for line in done.stderr.splitlines() if "CONSOLE" in line]
    assert not console, console
    shot = tmp_path / "shot.png"
    done = run_chromium(browser, tmp_path / "profile", f"--screenshot={shot}", "--window-size=1000,1400",
                        (tmp_path / "report.html").as_uri())
    assert done.returncode == 0 and shot.is_file(), done.stderr[-2000:]
    image = cv2.imread(str(shot))
    assert image.shape[:2] == (1400, 1000)
    assert image.std() > 10 and len(np.unique(image.reshape(-1, 3), axis=0)) > 50  # text, table, pictures

"""Nothing in an object folder or a dataset root is skipped without a word (what a first user trips on)."""
from __future__ import annotations

import logging
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers import FAST, run_cli, write_sphere_object

from geoprior.eval.runner import find_objects
from geoprior.io.objects import read_object


def _warnings(caplog: pytest.LogCaptureFixture) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]


def test_entries_left_out_are_named_with_the_reason(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    obj = write_sphere_object(tmp_path / "obj.data", num_images=3, size=(16, 16))
    (obj / "notes.txt").write_text("captured on Monday")
    (obj / "L03.png.bak").write_bytes((obj / "L03.png").read_bytes())
    (obj / "extra").mkdir()
    cv2.imwrite(str(obj / "thumb.png"), np.zeros((4, 4, 3), np.uint8))
    (obj / ".DS_Store").write_bytes(b"")  # hidden: never reported
    with caplog.at_level(logging.WARNING):
        loaded = read_object(obj)
    assert [p.name for p in loaded.files] == ["L01.png", "L02.png", "L03.png"]
    (message,) = _warnings(caplog)
    assert message == (f"{obj}: ignored 4 entries that are not images of the object: L03.png.bak (not an image "
                       "suffix); extra/ (a folder); notes.txt (not an image suffix); thumb.png (name does not start "
                       "with 'L')")  # mask.png, gt_normal.png, light_directions.txt and .DS_Store are not listed


def test_a_clean_object_folder_reads_without_a_warning(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    obj = write_sphere_object(tmp_path / "obj.data", num_images=3, size=(16, 16))
    np.save(obj / "depth.npy", np.zeros((16, 16), np.float32))  # what geoprior render writes beside the images
    (obj / "scene.json").write_text("{}")
    with caplog.at_level(logging.WARNING):
        assert read_object(obj).num_images == 3
    assert _warnings(caplog) == []


@pytest.mark.parametrize("kind", ["folder", "broken link"])
def test_an_image_slot_that_is_not_a_file_is_an_error(tmp_path: Path, kind: str) -> None:
    obj = write_sphere_object(tmp_path / "obj.data", num_images=3, size=(16, 16))
    (obj / "L02.png").unlink()
    if kind == "folder":
        (obj / "L02.png").mkdir()  # e.g. an unzip that made L02.png/ with the image inside
    else:
        os.symlink(tmp_path / "missing.png", obj / "L02.png")
    with pytest.raises(ValueError, match=f"L02.png: named like one of the object's images but is a {kind}"):
        read_object(obj)


def test_plain_image_folder_and_luces_check_their_slots_too(tmp_path: Path) -> None:
    plain = tmp_path / "plain"
    plain.mkdir()
    for name in ("a.png", "b.png"):
        cv2.imwrite(str(plain / name), np.full((8, 8, 3), 100, np.uint8))
    (plain / "c.jpg").mkdir()
    with pytest.raises(ValueError, match=r"c\.jpg: named like one of the object's images but is a folder"):
        read_object(plain)
    luces = tmp_path / "luces"
    luces.mkdir()
    (luces / "led_params.txt").write_text("header\n0 0 0\n")
    cv2.imwrite(str(luces / "01.png"), np.full((8, 8, 3), 100, np.uint16))
    (luces / "02.png").mkdir()
    with pytest.raises(ValueError, match=r"02\.png: named like one of the object's images but is a folder"):
        read_object(luces)


def test_find_objects_names_the_folders_it_leaves_out(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    root = tmp_path / "ds"
    a = write_sphere_object(root / "a.data", num_images=3, size=(16, 16))
    (root / "raw").mkdir()  # no images: a nested capture, or an empty folder
    write_sphere_object(root / "nested" / "b.data", num_images=3, size=(16, 16))
    with caplog.at_level(logging.WARNING):
        assert find_objects(root) == [a]
    assert _warnings(caplog) == [f"{root}: skipped sub-folder(s) without image files: nested, raw"]

    caplog.clear()
    cv2.imwrite(str(root / "preview.png"), np.zeros((4, 4, 3), np.uint8))  # a loose image makes root an object
    with caplog.at_level(logging.WARNING):
        assert find_objects(root) == [root]
    (message,) = _warnings(caplog)
    assert "read as one object" in message and "not processed: a.data" in message


def test_when_every_object_fails_the_last_line_says_why(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    obj = write_sphere_object(tmp_path / "in" / "obj1.data", num_images=3, size=(16, 16))
    (obj / "L02.png").unlink()
    (obj / "L02.png").mkdir()
    status, _, stderr = run_cli(capsys, "predict", tmp_path / "in", "-o", tmp_path / "out", "--random-weights", *FAST)
    assert status == 1
    last = stderr.splitlines()[-1]
    assert last.startswith("geoprior predict: 1 of 1 object(s) failed: obj1.data (first: ")
    assert "L02.png: named like one of the object's images but is a folder" in last

"""A mask, GT or light file whose name is there but which cannot be read (a folder, a broken link, garbage) is an
error naming it; the object is never read as if the file were absent (issue 32, no silent fall-backs)."""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path

import pytest
from helpers import FAST, run_cli, write_listed_object, write_sphere_object

from geoprior.io.objects import read_object


def _ps(tmp: Path) -> Path:
    return write_sphere_object(tmp / "obj.data", num_images=3, size=(24, 24))


def _plain(tmp: Path) -> Path:  # a plain image folder (no L* names)
    folder = write_sphere_object(tmp / "plain", num_images=3, size=(24, 24), lights=False)
    for k in range(3):
        (folder / f"L{k + 1:02d}.png").rename(folder / f"img{k + 1}.png")
    return folder


def _diligent(tmp: Path) -> Path:
    return write_listed_object(tmp / "ballPNG", ["001.png", "002.png", "003.png"])


def _folder_instead(path: Path) -> None:
    path.unlink(missing_ok=True)
    path.mkdir()


def _broken_link_instead(path: Path) -> None:
    path.unlink(missing_ok=True)
    path.symlink_to(path.parent / "gone" / path.name)


BROKEN: dict[str, Callable[[Path], None]] = {"folder": _folder_instead, "broken link": _broken_link_instead}
LAYOUTS = {"ps_folder": _ps, "image_folder": _plain, "diligent": _diligent}


@pytest.mark.parametrize("kind", sorted(BROKEN))
@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_a_mask_that_is_not_a_file_is_an_error(layout: str, kind: str, tmp_path: Path) -> None:
    folder = LAYOUTS[layout](tmp_path)
    assert read_object(folder).mask is not None
    BROKEN[kind](folder / "mask.png")
    with pytest.raises(ValueError, match=rf"mask.png: is a {kind}.*not a readable file"):
        read_object(folder)


@pytest.mark.parametrize(("layout", "name", "removed"), [
    ("ps_folder", "gt_normal.png", ""), ("ps_folder", "normal.png", ""), ("ps_folder", "light_directions.txt", ""),
    ("ps_folder", "light_intensities.txt", ""), ("ps_folder", "scene.json", "light_directions.txt"),
    ("image_folder", "Normal_gt.png", "gt_normal.png"), ("diligent", "Normal_gt.png", ""),
    ("diligent", "Normal_gt.mat", ""), ("diligent", "light_directions.txt", ""),
    ("diligent", "light_intensities.txt", ""),
])
def test_a_gt_or_light_file_that_is_not_a_file_is_an_error(layout: str, name: str, removed: str,
                                                          tmp_path: Path) -> None:
    folder = LAYOUTS[layout](tmp_path)
    if removed:  # a file read before this one, or instead of it
        (folder / removed).unlink()
    _broken_link_instead(folder / name)
    with pytest.raises(ValueError, match=rf"{name}: is a broken link"):
        read_object(folder)


@pytest.mark.parametrize(("name", "content", "message"), [
    ("mask.png", b"\x89PNG\r\n\x1a\n garbage", "corrupt mask"),
    ("light_directions.txt", b"\x89\xff\x00 garbage \xfe", "not a text file"),
])
def test_a_companion_that_is_garbage_is_an_error(name: str, content: bytes, message: str, tmp_path: Path) -> None:
    folder = _ps(tmp_path)
    (folder / name).write_bytes(content)
    with pytest.raises(ValueError, match=rf"{name}: .*{message}"):
        read_object(folder)


def test_a_scene_json_that_is_not_json_is_named_in_a_warning(tmp_path: Path, caplog) -> None:
    folder = _ps(tmp_path)
    (folder / "light_directions.txt").unlink()  # scene.json is read only without light files
    (folder / "scene.json").write_bytes(b'{"images": [')  # another tool's file: uncalibrated, but said so
    assert read_object(folder).light_dirs is None
    assert any("scene.json: not JSON" in r.getMessage() and r.levelname == "WARNING" for r in caplog.records)


def test_predict_stops_on_a_mask_folder_instead_of_running_without_a_mask(tmp_path: Path, capsys) -> None:
    folder = _ps(tmp_path)
    shutil.rmtree(folder / "gt_normal.png", ignore_errors=True)
    _folder_instead(folder / "mask.png")
    status, _, stderr = run_cli(capsys, "predict", folder, "-o", tmp_path / "out", "--random-weights", *FAST)
    assert status == 1 and "mask.png: is a folder" in stderr and "Traceback" not in stderr
    assert not (tmp_path / "out" / "obj").exists()

"""``filenames.txt`` entries are read only inside the object folder: ``..``, an absolute path or a link that leads
out is an error naming the list file, the line and the entry, both when reading and when fingerprinting (issue 32)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from helpers import write_listed_object, write_sphere_object

from geoprior.io.objects import input_fingerprint, read_object

NAMES = ["001.png", "002.png", "003.png"]


@pytest.fixture()
def listed(tmp_path: Path) -> Path:
    """A DiLiGenT-style object, and beside it a folder of images that are not the object's."""
    write_sphere_object(tmp_path / "private", num_images=3, size=(24, 24))
    return write_listed_object(tmp_path / "ballPNG", NAMES)


def _list(folder: Path, *entries: str) -> None:
    (folder / "filenames.txt").write_text("".join(f"{entry}\n" for entry in entries))


def _refused(folder: Path, *fragments: str) -> None:
    for read in (read_object, input_fingerprint):
        with pytest.raises(ValueError) as caught:
            read(folder)
        for fragment in fragments:
            assert fragment in str(caught.value), (read.__name__, str(caught.value))


def test_a_parent_path_entry_is_refused(listed: Path) -> None:
    _list(listed, "001.png", "", "../private/L01.png", "003.png")
    _refused(listed, "filenames.txt, line 3", "'../private/L01.png'", "inside the object folder")
    _list(listed, "001.png", "sub/../../private/L02.png", "003.png")
    _refused(listed, "line 2", "sub/../../private/L02.png")


def test_an_absolute_entry_is_refused(listed: Path, tmp_path: Path) -> None:
    outside = str(tmp_path / "private" / "L01.png")
    _list(listed, outside, "002.png", "003.png")
    _refused(listed, "filenames.txt, line 1", repr(outside))
    # an absolute path naming a file inside the object is refused as well: the list names files relative to it
    _list(listed, str(listed / "001.png"), "002.png", "003.png")
    _refused(listed, "line 1", "absolute path")


def test_a_link_that_leads_out_is_refused_and_one_inside_is_read(listed: Path, tmp_path: Path) -> None:
    (listed / "002.png").unlink()
    (listed / "002.png").symlink_to(tmp_path / "private" / "L02.png")
    _refused(listed, "filenames.txt, line 2", "leads outside the object folder", str(tmp_path / "private"))
    (listed / "002.png").unlink()
    (listed / "sub").mkdir()
    (listed / "sub" / "second.png").symlink_to(listed / "003.png")  # within the folder: fine
    shutil.copy(listed / "001.png", listed / "002.png")
    _list(listed, "001.png", "sub/second.png", "002.png")
    obj = read_object(listed)
    assert [f.relative_to(listed).as_posix() for f in obj.files] == ["001.png", "sub/second.png", "002.png"]
    assert input_fingerprint(listed)["files"] == 6  # 001-002 at the top, sub/second.png, the list and the mask


def test_a_listed_entry_that_is_missing_or_a_folder_names_the_line(listed: Path) -> None:
    _list(listed, "001.png", "002.png", "004.png")
    with pytest.raises(FileNotFoundError, match=r"004.png: listed in filenames.txt \(line 3\) but missing"):
        read_object(listed)
    (listed / "dir.png").mkdir()
    _list(listed, "dir.png", "002.png", "003.png")
    with pytest.raises(FileNotFoundError, match=r"line 1\) but a folder"):
        read_object(listed)

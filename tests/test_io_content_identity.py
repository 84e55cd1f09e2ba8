"""A result's input and checkpoint are known by their contents: a file replaced by another of the same size and
times, an image of a ``filenames.txt`` sub-folder replaced, new weights at the same path all change the identity;
times alone do not (issue 32, the stale result kept)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch
from helpers import (
    replace_keeping_size_and_times,
    same_size_png,
    save_micro_checkpoint,
    write_listed_object,
    write_sphere_object,
)

from geoprior.io.digest import HASH_NAME, file_digest
from geoprior.io.objects import input_fingerprint
from geoprior.models.pretrained import load_model


def test_file_digest_tells_contents_apart_and_names_an_unreadable_file(tmp_path: Path) -> None:
    a, b = tmp_path / "a.bin", tmp_path / "b.bin"
    a.write_bytes(b"x" * (9 << 20))  # more than one read chunk
    b.write_bytes(b"x" * ((9 << 20) - 1) + b"y")  # one byte differs, in the second chunk
    empty = tmp_path / "empty.bin"
    empty.touch()
    assert file_digest(a).startswith(f"{HASH_NAME}:") and len(file_digest(a)) == len(HASH_NAME) + 1 + 32
    assert file_digest(a) == file_digest(a) and file_digest(a) != file_digest(b)
    assert file_digest(empty) not in (file_digest(a), file_digest(b))
    with pytest.raises(OSError, match="missing.bin"):
        file_digest(tmp_path / "missing.bin")


def test_a_photo_replaced_with_size_and_times_kept_changes_the_fingerprint(tmp_path: Path) -> None:
    folder = write_sphere_object(tmp_path / "obj", num_images=4, size=(24, 24))
    same_size_png(folder / "L02.png")
    before = input_fingerprint(folder)
    info = (folder / "L02.png").stat()
    replace_keeping_size_and_times(folder / "L02.png", seed=1)
    after = (folder / "L02.png").stat()
    assert (after.st_size, after.st_mtime_ns) == (info.st_size, info.st_mtime_ns)  # what the old identity saw
    assert input_fingerprint(folder)["digest"] != before["digest"]


def test_times_alone_do_not_change_the_fingerprint(tmp_path: Path) -> None:
    folder = write_sphere_object(tmp_path / "obj", num_images=4, size=(24, 24))
    before = input_fingerprint(folder)
    os.utime(folder / "L01.png", ns=(10**9, 10**9))
    assert input_fingerprint(folder) == before


def test_an_image_in_a_listed_sub_folder_is_part_of_the_fingerprint(tmp_path: Path) -> None:
    folder = write_listed_object(tmp_path / "ballPNG", ["imgs/001.png", "imgs/002.png", "imgs/003.png"])
    same_size_png(folder / "imgs" / "002.png")
    before = input_fingerprint(folder)
    assert before["files"] == 5  # three listed images, filenames.txt and mask.png
    replace_keeping_size_and_times(folder / "imgs" / "002.png", seed=2)
    assert input_fingerprint(folder)["digest"] != before["digest"]


def test_the_checkpoint_identity_is_its_content(tmp_path: Path) -> None:
    ckpt = save_micro_checkpoint(tmp_path / "ckpt.pytmodel")
    _, source = load_model(ckpt)
    assert source["checkpoint_digest"] == file_digest(ckpt)
    info = ckpt.stat()
    state = torch.load(ckpt, weights_only=True)
    torch.save({k: v + 1 if v.is_floating_point() else v for k, v in state.items()}, ckpt)  # new weights
    os.utime(ckpt, ns=(info.st_atime_ns, info.st_mtime_ns))
    _, again = load_model(ckpt)
    assert again["checkpoint"] == source["checkpoint"] and again["checkpoint_digest"] != source["checkpoint_digest"]
    _, random = load_model(None, "micro", random_weights=True)
    assert random["checkpoint_digest"] is None

"""The one atomic writer: unique temporary names, fsync, the umask's modes, atomic no-overwrite, clean-up.

And "nothing half-written" for each kind of output that goes through it: image writers, ``.safetensors``, text
(tables, result.json, config.json) and training checkpoints (``tests/test_train_resume.py`` kills a run for real).
"""
from __future__ import annotations

import os
import stat
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from geoprior.checkpoint import save_safetensors
from geoprior.io import atomic as atomic_mod
from geoprior.io.atomic import atomic_write, atomic_write_text, commit_folder, staging_folder
from geoprior.io.images import write_error_map, write_mask, write_tiled_preview
from geoprior.io.normal_maps import write_normal_npy, write_normal_png


@pytest.fixture
def umask() -> Iterator[None]:
    old = os.umask(0o022)
    try:
        yield
    finally:
        os.umask(old)


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def _names(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


@pytest.mark.parametrize(("mask", "file_mode", "dir_mode"),
                         [(0o022, 0o644, 0o755), (0o002, 0o664, 0o775), (0o077, 0o600, 0o700)])
def test_modes_follow_the_umask(tmp_path: Path, umask: None, mask: int, file_mode: int, dir_mode: int) -> None:
    os.umask(mask)
    assert _mode(atomic_write_text(tmp_path / "a.txt", "x")) == file_mode
    assert _mode(write_normal_png(tmp_path / "n.png", np.tile([0.0, 0.0, 1.0], (4, 4, 1)))) == file_mode
    assert _mode(save_safetensors({"w": torch.ones(2)}, tmp_path / "w.safetensors")) == file_mode
    with staging_folder(tmp_path / "obj") as tmp:
        atomic_write_text(tmp / "result.json", "{}")
        commit_folder(tmp, tmp_path / "obj")
    assert _mode(tmp_path / "obj") == dir_mode
    assert _mode(tmp_path / "obj" / "result.json") == file_mode
    plain = tmp_path / "plain.txt"
    plain.write_text("x")  # what open() gives: the reference the writer must match
    assert _mode(plain) == file_mode


def test_no_overwrite_is_atomic_against_a_racing_writer(tmp_path: Path) -> None:
    target = tmp_path / "out.txt"

    def write(tmp: Path) -> None:
        tmp.write_text("mine")
        target.write_text("theirs")  # another process creates the name after the early check

    with pytest.raises(FileExistsError, match="out.txt"):
        atomic_write(target, write)
    assert target.read_text() == "theirs"
    assert _names(tmp_path) == ["out.txt"]


def test_two_writers_get_distinct_temporary_names(tmp_path: Path) -> None:
    target, seen = tmp_path / "out.txt", []

    def outer(tmp: Path) -> None:
        seen.append(tmp)
        tmp.write_text("outer")
        atomic_write(target, inner, overwrite=True)  # a second writer while the first is half-way
        assert tmp.read_text() == "outer"

    def inner(tmp: Path) -> None:
        seen.append(tmp)
        tmp.write_text("inner")

    atomic_write(target, outer, overwrite=True)
    assert seen[0] != seen[1]
    assert target.read_text() == "outer"
    assert _names(tmp_path) == ["out.txt"]


def test_data_and_folder_are_fsynced(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    synced: list[str] = []
    real_fsync = os.fsync

    def fsync(fd: int) -> None:
        synced.append(os.readlink(f"/proc/self/fd/{fd}"))
        real_fsync(fd)

    monkeypatch.setattr(atomic_mod.os, "fsync", fsync)
    atomic_write_text(tmp_path / "a.txt", "hello")
    assert any(".a." in Path(p).name for p in synced)  # the data, under the temporary name, before publishing
    assert str(tmp_path) in synced  # the folder entry
    synced.clear()
    with staging_folder(tmp_path / "obj") as tmp:
        (tmp / "inner.bin").write_bytes(b"1")  # a file written by a third-party encoder
        commit_folder(tmp, tmp_path / "obj")
    assert any(p.endswith("inner.bin") for p in synced) and str(tmp_path) in synced


def test_failed_write_leaves_nothing_and_keeps_the_old_file(tmp_path: Path) -> None:
    target = tmp_path / "out.txt"
    target.write_text("old")

    def broken(tmp: Path) -> None:
        tmp.write_text("half")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        atomic_write(target, broken, overwrite=True)
    assert target.read_text() == "old"
    assert _names(tmp_path) == ["out.txt"]


@pytest.mark.parametrize("kind", ["png", "npy", "mask", "error", "preview", "safetensors", "text", "torch"])
def test_nothing_half_written_for_each_kind_of_output(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                      kind: str) -> None:
    """Each writer, its encoder failing after writing part of the file: no output, no temporary file."""
    normals = np.tile(np.float32([0.0, 0.0, 1.0]), (4, 4, 1))
    writers = {
        "png": lambda p: write_normal_png(p, normals),
        "npy": lambda p: write_normal_npy(p, normals),
        "mask": lambda p: write_mask(p, np.ones((4, 4), bool)),
        "error": lambda p: write_error_map(p, np.zeros((4, 4))),
        "preview": lambda p: write_tiled_preview(p, np.zeros((1, 4, 4, 3))),
        "safetensors": lambda p: save_safetensors({"w": torch.ones(3)}, p),
        "text": lambda p: atomic_write_text(p, "{}"),
        "torch": lambda p: atomic_write(p, lambda tmp: torch.save({"w": torch.ones(3)}, tmp)),
    }
    real_fsync = atomic_mod._fsync_path

    def fail_after_writing(path: Path) -> None:
        if path.is_file():
            assert path.stat().st_size > 0  # the encoder did write something
            raise OSError(28, "No space left on device")
        real_fsync(path)

    monkeypatch.setattr(atomic_mod, "_fsync_path", fail_after_writing)
    suffix = {"text": ".json", "torch": ".pt", "error": ".png", "preview": ".png", "mask": ".png"}.get(kind, f".{kind}")
    target = tmp_path / f"out{suffix}"
    with pytest.raises(OSError, match="No space"):
        writers[kind](target)
    assert _names(tmp_path) == []


def test_commit_folder_refuses_to_replace_and_replaces_on_request(tmp_path: Path) -> None:
    dest = tmp_path / "obj"
    dest.mkdir()
    (dest / "normal.png").write_bytes(b"precious")
    with staging_folder(dest) as tmp:
        (tmp / "normal.png").write_bytes(b"new")
        with pytest.raises(FileExistsError, match="obj"):
            commit_folder(tmp, dest)
    assert (dest / "normal.png").read_bytes() == b"precious"
    assert _names(tmp_path) == ["obj"]
    with staging_folder(dest) as tmp:
        (tmp / "normal.png").write_bytes(b"new")
        commit_folder(tmp, dest, overwrite=True)
    assert (dest / "normal.png").read_bytes() == b"new"
    assert _names(tmp_path) == ["obj"]


def test_commit_folder_puts_the_old_result_back_when_the_swap_fails(tmp_path: Path,
                                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    dest = tmp_path / "obj"
    dest.mkdir()
    (dest / "normal.png").write_bytes(b"precious")
    real_rename, calls = os.rename, []

    def rename(src: os.PathLike[str], dst: os.PathLike[str]) -> None:
        calls.append((Path(src), Path(dst)))
        if len(calls) == 3:  # 1: tmp -> dest (refused: exists), 2: dest -> aside, 3: tmp -> dest
            raise OSError(5, "Input/output error")
        real_rename(src, dst)

    monkeypatch.setattr(atomic_mod.os, "rename", rename)
    with staging_folder(dest) as tmp:
        (tmp / "normal.png").write_bytes(b"new")
        with pytest.raises(OSError, match="Input/output"):
            commit_folder(tmp, dest, overwrite=True)
    assert (dest / "normal.png").read_bytes() == b"precious"
    assert _names(tmp_path) == ["obj"]  # no hidden folder left behind

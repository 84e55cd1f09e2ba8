"""``predict`` reruns compare contents: a photo replaced with its size and times kept, an image of a
``filenames.txt`` sub-folder replaced, or new weights at the same checkpoint path is another input or model, never
"complete already, kept" with the old normals (issue 32)."""

from __future__ import annotations

import os
from pathlib import Path

import torch
from helpers import (
    FAST,
    replace_keeping_size_and_times,
    run_cli,
    same_size_png,
    save_micro_checkpoint,
    write_listed_object,
    write_sphere_object,
)

RANDOM = ["--random-weights", *FAST]


def _refused(capsys, folder: Path, out: Path, *flags: str, key: str) -> None:
    status, stdout, stderr = run_cli(capsys, "predict", folder, "-o", out, *flags)
    assert status == 1 and "kept" not in stdout, stdout
    assert f"{key}:" in stderr and "--overwrite" in stderr, stderr


def test_a_photo_replaced_with_size_and_times_kept_is_another_input(tmp_path: Path, capsys) -> None:
    folder = write_sphere_object(tmp_path / "sphere.data", num_images=4, size=(24, 24))
    same_size_png(folder / "L03.png")
    out = tmp_path / "out"
    assert run_cli(capsys, "predict", folder, "-o", out, *RANDOM)[0] == 0
    replace_keeping_size_and_times(folder / "L03.png", seed=3)
    _refused(capsys, folder, out, *RANDOM, key="input")
    assert run_cli(capsys, "predict", folder, "-o", out, *RANDOM, "--overwrite")[0] == 0
    os.utime(folder / "L01.png", ns=(10**9, 10**9))  # times alone: the same input, kept
    assert "complete already, kept" in run_cli(capsys, "predict", folder, "-o", out, *RANDOM)[1]


def test_an_image_of_a_listed_sub_folder_replaced_is_another_input(tmp_path: Path, capsys) -> None:
    folder = write_listed_object(tmp_path / "ballPNG", ["img/001.png", "img/002.png", "img/003.png"])
    same_size_png(folder / "img" / "001.png")
    out = tmp_path / "out"
    assert run_cli(capsys, "predict", folder, "-o", out, *RANDOM)[0] == 0
    replace_keeping_size_and_times(folder / "img" / "001.png", seed=4)
    _refused(capsys, folder, out, *RANDOM, key="input")


def test_new_weights_at_the_same_checkpoint_path_are_another_model(tmp_path: Path, capsys) -> None:
    folder = write_sphere_object(tmp_path / "sphere.data", num_images=4, size=(24, 24))
    ckpt = save_micro_checkpoint(tmp_path / "ckpt.pytmodel")
    flags = ["--checkpoint", ckpt, *FAST]
    out = tmp_path / "out"
    assert run_cli(capsys, "predict", folder, "-o", out, *flags)[0] == 0
    info = ckpt.stat()
    state = torch.load(ckpt, weights_only=True)
    torch.save({k: v * 0.5 if v.is_floating_point() else v for k, v in state.items()}, ckpt)
    os.utime(ckpt, ns=(info.st_atime_ns, info.st_mtime_ns))
    _refused(capsys, folder, out, *flags, key="checkpoint_digest")
    status, stdout, _ = run_cli(capsys, "predict", folder, "-o", out, *flags, "--overwrite")
    assert status == 0 and "kept" not in stdout

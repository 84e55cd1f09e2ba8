"""Every bad input of issue 3 through ``geoprior predict``: a clear error naming the file and the problem, exit
status != 0, and nothing (not even a temporary) left in the output folder.

Each case builds its input in tmp_path and returns the command line; the model is the micro preset with random
weights (or a micro checkpoint), and no case gets as far as running the network.
"""

from __future__ import annotations

import builtins
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from helpers import FAST, run_cli, save_micro_checkpoint, write_sphere_object

RANDOM = ["--random-weights", *FAST]


class _RunsCode:
    """Unpickling this would call ``open(marker, "w")``, i.e. run code (and leave the marker behind)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (builtins.open, (str(self.marker), "w"))


def _object(tmp: Path, **kwargs) -> Path:
    return write_sphere_object(tmp / "in" / "obj.data", num_images=3, **kwargs)


def case_missing_folder(tmp: Path) -> tuple[list, list[str]]:
    return [tmp / "nowhere", *RANDOM], ["nowhere", "no such folder"]


def case_empty_folder(tmp: Path) -> tuple[list, list[str]]:
    (tmp / "empty").mkdir()
    return [tmp / "empty", *RANDOM], ["empty", "folder is empty"]


def case_no_matching_images(tmp: Path) -> tuple[list, list[str]]:
    folder = tmp / "notes"
    folder.mkdir()
    (folder / "readme.txt").write_text("no images here")
    (folder / "L01.txt").write_text("not an image either")
    return [folder, *RANDOM], ["notes", "no images found"]


def case_only_a_mask(tmp: Path) -> tuple[list, list[str]]:
    folder = tmp / "maskonly"
    folder.mkdir()
    cv2.imwrite(str(folder / "mask.png"), np.full((8, 8), 255, np.uint8))
    return [folder, *RANDOM], ["maskonly", "no images found"]


def case_corrupt_image(tmp: Path) -> tuple[list, list[str]]:
    folder = _object(tmp)
    (folder / "L02.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    return [folder, *RANDOM], ["L02.png", "corrupt"]


def case_different_sizes(tmp: Path) -> tuple[list, list[str]]:
    folder = _object(tmp)
    cv2.imwrite(str(folder / "L03.png"), np.full((30, 30, 3), 80, np.uint8))
    return [folder, *RANDOM], ["L03.png", "size", "differs"]


def case_mixed_bit_depths(tmp: Path) -> tuple[list, list[str]]:
    folder = _object(tmp)
    image = cv2.imread(str(folder / "L02.png"), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(folder / "L02.png"), image.astype(np.uint16) * 257)
    return [folder, *RANDOM], ["L02.png", "bit depth 16", "differs"]


def case_mask_of_another_size(tmp: Path) -> tuple[list, list[str]]:
    folder = _object(tmp)
    cv2.imwrite(str(folder / "mask.png"), np.full((20, 24), 255, np.uint8))
    return [folder, *RANDOM], ["mask.png", "size (20, 24)"]


def case_mask_all_zero(tmp: Path) -> tuple[list, list[str]]:
    folder = _object(tmp)
    cv2.imwrite(str(folder / "mask.png"), np.zeros((48, 56), np.uint8))
    return [folder, *RANDOM], ["mask.png", "empty"]


def case_all_black_images(tmp: Path) -> tuple[list, list[str]]:
    folder = _object(tmp, gt=False)
    for k in range(3):
        cv2.imwrite(str(folder / f"L{k + 1:02d}.png"), np.zeros((48, 56, 3), np.uint8))
    return [folder, *RANDOM], ["L01.png", "all black"]


def case_nan_in_exr(tmp: Path) -> tuple[list, list[str]]:
    openexr = pytest.importorskip("OpenEXR")
    folder = tmp / "in" / "hdr.data"
    folder.mkdir(parents=True)
    for k in range(3):
        plane = np.full((16, 16), 0.5, np.float32)
        if k == 1:
            plane[3, 4] = np.nan
            plane[5, 6] = np.inf
        header = {"compression": openexr.ZIP_COMPRESSION, "type": openexr.scanlineimage}
        with openexr.File(header, {c: plane.copy() for c in "RGB"}) as exr:
            exr.write(str(folder / f"L{k + 1:02d}.exr"))
    return [folder, *RANDOM], ["L02.exr", "NaN/Inf"]


def case_max_images_zero(tmp: Path) -> tuple[list, list[str]]:
    return [_object(tmp), *RANDOM, "--max-images", "0"], ["--max-images", "positive integer", "got 0"]


def case_max_images_negative(tmp: Path) -> tuple[list, list[str]]:
    return [_object(tmp), *RANDOM, "--max-images", "-2"], ["--max-images", "positive integer", "got -2"]


def case_truncated_checkpoint(tmp: Path) -> tuple[list, list[str]]:
    ckpt = save_micro_checkpoint(tmp / "ckpt.pytmodel")
    data = ckpt.read_bytes()
    ckpt.write_bytes(data[: len(data) // 2])
    return [_object(tmp), "--checkpoint", ckpt, *FAST], ["ckpt.pytmodel", "cannot be read"]


def case_checkpoint_of_another_model(tmp: Path) -> tuple[list, list[str]]:
    ckpt = tmp / "resnet.pth"
    torch.save({"conv1.weight": torch.zeros(4, 3, 3, 3), "fc.weight": torch.zeros(10, 4)}, ckpt)
    return [_object(tmp), "--checkpoint", ckpt, *FAST], ["resnet.pth", "not a GeoUniPS checkpoint"]


def case_vggt_checkpoint(tmp: Path) -> tuple[list, list[str]]:
    ckpt = tmp / "vggt.pt"
    torch.save({"aggregator.camera_token": torch.zeros(1, 2, 1, 8), "camera_head.w": torch.zeros(1)}, ckpt)
    return [_object(tmp), "--checkpoint", ckpt, *FAST], ["vggt.pt", "VGGT-1B"]


def case_checkpoint_of_another_preset(tmp: Path) -> tuple[list, list[str]]:
    ckpt = save_micro_checkpoint(tmp / "micro.pt")
    args = [_object(tmp), "--checkpoint", ckpt, *FAST]
    args[args.index("micro")] = "tiny"  # --preset tiny
    return args, ["micro.pt", "does not match preset 'tiny'", "mis-shaped"]


def case_pickle_that_runs_code(tmp: Path) -> tuple[list, list[str]]:
    ckpt = tmp / "evil.pt"
    torch.save({"weight": _RunsCode(tmp / "pwned")}, ckpt)
    return [_object(tmp), "--checkpoint", ckpt, *FAST], ["evil.pt", "refused to unpickle"]


def case_output_is_a_file(tmp: Path) -> tuple[list, list[str]]:
    (tmp / "out").write_text("I am a file")
    return [_object(tmp), *RANDOM], ["out", "not a folder"]


def case_output_not_creatable(tmp: Path) -> tuple[list, list[str]]:
    (tmp / "blocker").write_text("a file where a folder should be")
    return [_object(tmp), *RANDOM, "-o", tmp / "blocker" / "out"], ["blocker", "not writable"]


CASES: dict[str, Callable[[Path], tuple[list, list[str]]]] = {
    name.removeprefix("case_"): fn for name, fn in globals().items() if name.startswith("case_")
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_input_is_reported(case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args, fragments = CASES[case](tmp_path)
    args = [str(a) for a in args]
    out = tmp_path / "out"
    if "-o" not in args:
        args += ["-o", str(out)]
    status, _, stderr = run_cli(capsys, "predict", *args)
    assert status != 0, case
    for fragment in fragments:
        assert fragment in stderr, f"{case}: {fragment!r} not in {stderr!r}"
    assert "Traceback" not in stderr
    if out.is_dir():
        assert not any(out.iterdir()), f"{case}: left {sorted(p.name for p in out.iterdir())}"
    assert not (tmp_path / "pwned").exists()  # no code ran while loading


def test_unwritable_output_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                  monkeypatch: pytest.MonkeyPatch) -> None:
    """A folder the user may not write to. As root (CI) mode bits do not stop writes, so the kernel's refusal is
    simulated instead: every mkdir/open-for-writing inside the folder fails with EACCES, as it would for a user."""
    import os

    out = tmp_path / "locked"
    out.mkdir()
    as_root = hasattr(os, "geteuid") and os.geteuid() == 0
    if as_root:
        real_mkdir, real_open = os.mkdir, os.open

        def inside(path: object) -> bool:
            return Path(os.fsdecode(path)).resolve().parent == out.resolve()

        def mkdir(path, *args, **kwargs):
            if inside(path):
                raise PermissionError(13, "Permission denied", os.fsdecode(path))
            return real_mkdir(path, *args, **kwargs)

        def open_(path, flags, *args, **kwargs):
            if inside(path) and flags & (os.O_WRONLY | os.O_RDWR | os.O_CREAT):
                raise PermissionError(13, "Permission denied", os.fsdecode(path))
            return real_open(path, flags, *args, **kwargs)

        monkeypatch.setattr(os, "mkdir", mkdir)
        monkeypatch.setattr(os, "open", open_)
    else:
        out.chmod(0o500)
    try:
        status, _, stderr = run_cli(capsys, "predict", _object(tmp_path), *RANDOM, "-o", out)
    finally:
        monkeypatch.undo()
        out.chmod(0o700)
    assert status == 1 and "locked" in stderr and "not writable" in stderr
    assert not any(out.iterdir())


def test_existing_output_is_not_overwritten(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    obj = _object(tmp_path)
    out = tmp_path / "out"
    (out / "obj").mkdir(parents=True)
    (out / "obj" / "normal.png").write_bytes(b"precious")
    status, _, stderr = run_cli(capsys, "predict", obj, *RANDOM, "-o", out)
    assert status == 1 and "exists" in stderr and "--overwrite" in stderr
    assert (out / "obj" / "normal.png").read_bytes() == b"precious"
    assert sorted(p.name for p in out.iterdir()) == ["obj"]

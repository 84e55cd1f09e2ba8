"""Issue 32, the output side: a command deletes or replaces only what it wrote and recorded; an output folder that
is, contains or lies inside an input is refused before anything runs; shared layouts are collision-free and
resumable; temporary names stay short. Each case below was a loss of data (or a traceback) on the tree at 8adbbef."""

from __future__ import annotations

import hashlib
import json
import os
import random
from pathlib import Path

import numpy as np
import pytest
from helpers import FAST, run_cli, write_sphere_object

RANDOM = ["--random-weights", *FAST, "--shading", "off"]


def snapshot(root: Path, skip: Path | None = None) -> dict[str, str]:
    """Every file below ``root`` (links as their target) -> a digest of its bytes; ``skip``: a sub-tree left out."""
    found = {}
    for path in sorted(root.rglob("*")):
        if skip is not None and (path == skip or skip in path.parents):
            continue
        if path.is_symlink():
            found[str(path.relative_to(root))] = "link:" + os.readlink(path)
        elif path.is_file():
            found[str(path.relative_to(root))] = hashlib.sha256(path.read_bytes()).hexdigest()
    return found


def test_results_next_to_the_capture_are_refused_and_the_photos_stay(tmp_path: Path,
                                                                      capsys: pytest.CaptureFixture[str]) -> None:
    """``predict in/blob -o in`` made OUT/blob the input folder itself; with --overwrite the photos were replaced."""
    blob = write_sphere_object(tmp_path / "in" / "blob")
    before = snapshot(tmp_path / "in")
    for extra in ([], ["--overwrite"]):
        status, _, stderr = run_cli(capsys, "predict", blob, "-o", tmp_path / "in", *RANDOM, *extra)
        assert status == 1 and "contains the input folder" in stderr, stderr
        status, _, stderr = run_cli(capsys, "predict", tmp_path / "in", "-o", blob / "results", *RANDOM, *extra)
        assert status == 1 and "lies inside the input folder" in stderr, stderr
    assert snapshot(tmp_path / "in") == before


def test_the_same_folder_by_another_spelling_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    blob = write_sphere_object(tmp_path / "in" / "blob")
    (blob / "sub").mkdir()
    (tmp_path / "alias").symlink_to(tmp_path / "in", target_is_directory=True)
    before = snapshot(tmp_path / "in")
    for out in (tmp_path / "alias", f"{blob}/sub/../..", f"{tmp_path / 'in'}/", tmp_path / "alias" / "blob" / "x"):
        status, _, stderr = run_cli(capsys, "predict", blob, "-o", out, *RANDOM, "--overwrite")
        assert status == 1 and "input folder" in stderr, (out, stderr)
    assert snapshot(tmp_path / "in") == before


def test_from_inside_an_object_folder_other_results_stay(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """``predict . -o ../../out`` had an empty object name: OUT itself was its result folder, and --overwrite emptied
    it. The name is the folder's own, however it is spelt (``.``, ``blob/sub/..``)."""
    ball = write_sphere_object(tmp_path / "data" / "ball")
    blob = write_sphere_object(tmp_path / "data" / "blob")
    out = tmp_path / "out"
    assert run_cli(capsys, "predict", ball, "-o", out, *RANDOM)[0] == 0
    kept = snapshot(out / "ball")
    monkeypatch.chdir(blob)
    status, stdout, stderr = run_cli(capsys, "predict", ".", "-o", "../../out", *RANDOM, "--overwrite")
    assert status == 0, stderr
    assert (out / "blob" / "result.json").is_file() and snapshot(out / "ball") == kept
    (blob / "sub").mkdir()
    status, stdout, _ = run_cli(capsys, "predict", "sub/..", "-o", "../../out", *RANDOM)
    assert status == 0 and "blob:" in stdout and "kept" in stdout


def test_overwrite_replaces_only_what_the_result_recorded(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ball = write_sphere_object(tmp_path / "data" / "ball")
    out = tmp_path / "out"
    assert run_cli(capsys, "predict", ball, "-o", out, *RANDOM)[0] == 0
    (out / "ball" / "notes.txt").write_text("my notes on the capture\n")
    (out / "ball" / "mine").mkdir()
    (out / "ball" / "mine" / "photo.png").write_bytes(b"not ours")
    notes_inode = (out / "ball" / "notes.txt").stat().st_ino
    status, _, stderr = run_cli(capsys, "predict", ball, "-o", out, *RANDOM, "--overwrite", "--seed", "1")
    assert status == 0, stderr
    assert (out / "ball" / "notes.txt").read_text() == "my notes on the capture\n"
    assert (out / "ball" / "notes.txt").stat().st_ino == notes_inode  # the user's own file, not a copy
    assert (out / "ball" / "mine" / "photo.png").read_bytes() == b"not ours"
    assert json.loads((out / "ball" / "result.json").read_text())["seed"] == 1
    # a folder that holds no result of ours is never emptied, --overwrite or not
    (out / "ball2").mkdir()
    (out / "ball2" / "keep.txt").write_text("x")
    os.rename(tmp_path / "data" / "ball", tmp_path / "data" / "ball2")
    status, _, stderr = run_cli(capsys, "predict", tmp_path / "data" / "ball2", "-o", out, *RANDOM, "--overwrite")
    assert status == 1 and "holds no result of geoprior's" in stderr
    assert sorted(p.name for p in (out / "ball2").iterdir()) == ["keep.txt"]


def test_a_users_file_the_new_result_would_replace_is_refused(tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    ball = write_sphere_object(tmp_path / "data" / "ball")
    out = tmp_path / "out"
    assert run_cli(capsys, "predict", ball, "-o", out, *RANDOM)[0] == 0
    (out / "ball" / "normal.npy").write_bytes(b"the user's own array")  # not in the first result's outputs
    status, _, stderr = run_cli(capsys, "predict", ball, "-o", out, *RANDOM, "--overwrite", "--format", "npy")
    assert status == 1 and "not written by geoprior" in stderr
    assert (out / "ball" / "normal.npy").read_bytes() == b"the user's own array"


def test_rnb_neus2_names_of_its_own_folders_are_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """An object named ``mask`` made --overwrite delete another object's ``mask/ball.png`` (now ``mask/000.png``)."""
    write_sphere_object(tmp_path / "data" / "ball")
    out = tmp_path / "out"
    assert run_cli(capsys, "predict", tmp_path / "data", "-o", out, *RANDOM, "--layout", "rnb-neus2")[0] == 0
    before = snapshot(out)
    for name in ("mask", "Normal"):
        write_sphere_object(tmp_path / f"data_{name}" / name)
        status, _, stderr = run_cli(capsys, "predict", tmp_path / f"data_{name}", "-o", out, *RANDOM,
                                    "--layout", "rnb-neus2", "--overwrite")
        assert status == 1 and "layout's own folders" in stderr, stderr
    assert snapshot(out) == before and (out / "mask" / "000.png").is_file()


def test_rnb_neus2_run_stopped_half_way_resumes(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    """After Ctrl-C a partial ``normal/blob.png`` (now ``normal/000.png``, named by view index) stayed and the rerun
    refused to go on without --overwrite."""
    from geoprior.io import layouts

    blob = write_sphere_object(tmp_path / "data" / "blob")
    PENDING = ".pending"  # geoprior.io.PENDING, written out so that this test runs on older trees too
    out = tmp_path / "out"
    real_write_mask = layouts.write_mask

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(layouts, "write_mask", interrupted)  # stopped after normal/blob.png was written
    assert run_cli(capsys, "predict", blob, "-o", out, *RANDOM, "--layout", "rnb-neus2")[0] == 130  # Ctrl-C
    monkeypatch.setattr(layouts, "write_mask", real_write_mask)
    status, _, stderr = run_cli(capsys, "predict", blob, "-o", out, *RANDOM, "--layout", "rnb-neus2")
    assert status == 0, stderr
    assert (out / "normal" / "000.png").is_file() and (out / "mask" / "000.png").is_file()
    # stopped while the shared files are moved into place: result.json already claims them, so the rerun redoes it
    (out / "normal" / "000.png").unlink()
    real_replace, moved = os.replace, []

    def stop_at_the_normals(src, dst):
        if f"{os.sep}normal{os.sep}" in str(dst):  # the mask (sorted first) is moved, the normals are not
            raise KeyboardInterrupt
        moved.append(dst)
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", stop_at_the_normals)
    assert run_cli(capsys, "predict", blob, "-o", out, *RANDOM, "--layout", "rnb-neus2")[0] == 130
    monkeypatch.setattr(os, "replace", real_replace)
    assert moved and (out / "blob" / PENDING).is_dir()
    status, stdout, stderr = run_cli(capsys, "predict", blob, "-o", out, *RANDOM, "--layout", "rnb-neus2")
    assert status == 0 and "kept" not in stdout, stderr  # files still pending: redone, not kept
    assert not (out / "blob" / PENDING).exists() and (out / "normal" / "000.png").is_file()
    # a file of the shared folder that no result records is not ours to replace
    (out / "normal" / "000.png").unlink()
    (out / "normal" / "000.png").write_bytes(b"someone else's")
    (out / "blob" / "result.json").unlink()
    status, _, stderr = run_cli(capsys, "predict", blob, "-o", out, *RANDOM, "--layout", "rnb-neus2", "--overwrite")
    assert status == 1 and (out / "normal" / "000.png").read_bytes() == b"someone else's"


def test_a_long_object_name_gets_short_temporary_names(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A 240-character object name failed with ``File name too long`` on a temporary name the user never chose."""
    name = "x" * 240
    obj = write_sphere_object(tmp_path / "data" / name)
    status, _, stderr = run_cli(capsys, "predict", obj, "-o", tmp_path / "out", *RANDOM)
    assert status == 0, stderr
    assert (tmp_path / "out" / name / "normal.png").is_file()
    longer = write_sphere_object(tmp_path / "data2" / ("y" * 245))  # + "_normals.png" is 257 bytes
    status, _, stderr = run_cli(capsys, "predict", longer, "-o", tmp_path / "m", *RANDOM, "--layout", "meshroom")
    assert status == 1 and "255-byte limit" in stderr and "Traceback" not in stderr
    assert not (tmp_path / "m").exists()


def test_other_commands_refuse_an_output_among_their_inputs(tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    ball = write_sphere_object(tmp_path / "data" / "ball")
    before = snapshot(tmp_path / "data")
    status, _, stderr = run_cli(capsys, "eval", tmp_path / "data", "--method", "woodham", "--records", ball / "rec")
    assert status == 1 and "lies inside the input folder" in stderr, stderr
    (tmp_path / "link").symlink_to(ball, target_is_directory=True)
    np.save(ball / "n.npy", np.dstack([np.zeros((8, 8, 2)), np.ones((8, 8))]).astype(np.float32))
    before = snapshot(tmp_path / "data")
    status, _, stderr = run_cli(capsys, "integrate", ball / "n.npy", "-o", tmp_path / "link", "--overwrite")
    assert status == 1 and "input" in stderr
    status, _, stderr = run_cli(capsys, "render", ball / "scenes", "--scenes", "1", "--meshes", ball)
    assert status == 1 and "lies inside the input folder" in stderr, stderr
    status, _, stderr = run_cli(capsys, "train", "--data", tmp_path / "data", "--preset", "micro",
                                "--out", tmp_path / "data" / "run", "--steps", "1")
    assert status == 1 and "lies inside the input folder" in stderr, stderr
    assert snapshot(tmp_path / "data") == before


PLACES = ("sibling", "elsewhere", "input", "input_parent", "in_input", "in_object", "link_to_data", "in_link", "root")


def _tree_case(root: Path, rng: random.Random, place: str) -> tuple[Path, str, list[str]]:
    """An input (a folder of objects or one object) and an output placed against it in one of many ways, spelt in
    one of many ways (``.``, ``..``, links, trailing slashes) -> (input, output text, expected: "refuse" or "ok")."""
    data = root / "data"
    objects = [write_sphere_object(data / f"o{k}", num_images=4, size=(24, 28)) for k in range(rng.randint(1, 2))]
    (data / "o0" / "user_notes.txt").write_text("keep me")
    (root / "elsewhere").mkdir()
    (root / "elsewhere" / "mine.txt").write_text("mine")
    (root / "to_data").symlink_to(data, target_is_directory=True)
    source = rng.choice([data, objects[0]])
    places = {  # where the output goes, and whether it may
        "sibling": (root / "out", True), "elsewhere": (root / "elsewhere", True),
        "input": (source, False), "input_parent": (source.parent, False), "in_input": (source / "r", False),
        "in_object": (objects[0] / "r", False), "link_to_data": (root / "to_data", False),
        "in_link": (root / "to_data" / "o0" / "r", False), "root": (root, False),
    }
    out, allowed = places[place]
    spelling = rng.choice(["plain", "slash", "dotdot", "dot"])
    text = str(out)
    if spelling == "slash":
        text += "/"
    elif spelling == "dotdot":  # through an existing real sub-folder of the parent and back
        via = sorted(p.name for p in out.parent.iterdir() if p.is_dir() and not p.is_symlink())
        text = f"{out.parent}/{via[0]}/../{out.name}" if via else text
    elif spelling == "dot":
        text = f"{out.parent}/./{out.name}"
    return source, text, ["ok" if allowed else "refuse", place, spelling]


@pytest.mark.parametrize("place", PLACES)
def test_property_no_input_or_foreign_file_changes(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                   place: str) -> None:
    """Over generated folder trees (each place of the output against the input, the input and the spelling drawn):
    after predict, with or without --overwrite, every input file and every file the command did not write is
    byte-identical, and every new file lies in a result folder of ours."""
    rng = random.Random(PLACES.index(place))
    source, out_text, (expected, place, spelling) = _tree_case(tmp_path, rng, place)
    before = snapshot(tmp_path)
    for extra in ([], ["--overwrite"], ["--overwrite", "--seed", "1"]):
        status, _, stderr = run_cli(capsys, "predict", source, "-o", out_text, *RANDOM, *extra)
        assert status == (0 if expected == "ok" else 1), (place, spelling, stderr)
        after = snapshot(tmp_path)
        assert [rel for rel in before if after.get(rel) != before[rel]] == [], (place, spelling)
        new = [rel for rel in after if rel not in before]
        assert all(any((tmp_path / parent / "result.json").is_file() for parent in Path(rel).parents)
                   for rel in new), (place, spelling, new)

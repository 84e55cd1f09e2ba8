"""Issue 36: the layouts read as the other tools' own code reads them. Each test decodes our output the way that
tool's source does, naming the file and the lines it follows (read from the tools' repositories, not from their
documentation):

- BiNI, github.com/xucao-42/bilateral_normal_integration, ``bilateral_normal_integration_cpu.py`` (and
  ``_numpy.py``), the ``__main__`` block: ``normal_map = cv2.cvtColor(cv2.imread(os.path.join(arg.path,
  "normal_map.png"), cv2.IMREAD_UNCHANGED), cv2.COLOR_RGB2BGR)``; for uint16 ``normal_map/65535 * 2 - 1``;
  ``mask = cv2.imread(os.path.join(arg.path, "mask.png"), cv2.IMREAD_GRAYSCALE).astype(bool)``;
  ``K = np.loadtxt(K_path) if os.path.exists(K_path) else None``; normals with red = x right, green = y up, blue = z
  toward the viewer (the coordinate comment of ``bilateral_normal_integration``), K in OpenCV pixel form.
- RNb-NeuS2, github.com/RobinBruneau/RNb-NeuS2, ``rnb_neus2/dataloaders/rnb_loader.py``, ``RnbDataLoader.load``:
  ``n_images = max(int(k.split("_")[-1]) for k in camera_dict.keys()) + 1``; ``first_img =
  sorted(os.listdir(normal_dir))[0]``; ``n_digits = len(first_img.split(".")[0])``; ``filename =
  "{:0{n}d}.png".format(i, n=n_digits)`` under ``normal/``, ``mask/`` (optional per view) and ``albedo/``; normals
  through ``rnb_neus2/image_io.py`` ``load_normal``: uint16 ``/ 65535.0``, BGR -> RGB, ``* 2.0 - 1.0``.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers import FAST, run_cli, write_sphere_object

from geoprior.frames import convert_normals
from geoprior.io.images import read_mask
from geoprior.io.normal_maps import read_normals
from geoprior.surface.projection import PerspectiveCamera

RANDOM = ["--random-weights", *FAST, "--shading", "off"]


def bini_reads(folder: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(normals [H, W, 3], mask [H, W], K or None) as the BiNI script's ``__main__`` block reads a folder."""
    raw = cv2.cvtColor(cv2.imread(os.path.join(folder, "normal_map.png"), cv2.IMREAD_UNCHANGED), cv2.COLOR_RGB2BGR)
    assert raw.dtype == np.uint16, "BiNI divides by 65535 only for uint16 files"
    normals = raw / 65535 * 2 - 1
    mask = cv2.imread(os.path.join(folder, "mask.png"), cv2.IMREAD_GRAYSCALE).astype(bool)
    k_path = os.path.join(folder, "K.txt")
    return normals, mask, np.loadtxt(k_path) if os.path.exists(k_path) else None


def test_bini_script_reads_our_bini_layout(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    obj = write_sphere_object(tmp_path / "data" / "ball")
    out = tmp_path / "out"
    status, _, stderr = run_cli(capsys, "predict", obj, "-o", out, *RANDOM, "--layout", "bini", "--focal", "600",
                                "--format", "npy")
    assert status == 0, stderr
    normals, mask, K = bini_reads(out / "ball")
    ours = read_normals(out / "ball" / "normal_map.png")  # our reader, through result.json's frame
    assert ours.frame == "opengl"
    np.testing.assert_array_equal(mask, read_mask(out / "ball" / "mask.png"))  # the mask our readers take
    assert mask.sum() > 0.9 * read_mask(obj / "mask.png").sum()
    expected = convert_normals(ours.normals, "diligent", "opengl")
    assert np.abs(normals[mask] - expected[mask]).max() <= 2 / 65535  # ours renormalises, BiNI does not
    # the script's K is ours: the principal point at the centre of the pixel grid, focal 600
    np.testing.assert_allclose(K, PerspectiveCamera.from_focal(600, mask.shape).matrix)
    # without a camera there is no K.txt, so the script runs orthographic, as geoprior integrate does
    status, _, _ = run_cli(capsys, "predict", obj, "-o", tmp_path / "ortho", *RANDOM, "--layout", "bini")
    assert status == 0 and bini_reads(tmp_path / "ortho" / "ball")[2] is None


def test_bini_layout_records_the_camera(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """K.txt is part of the result: a rerun with another focal length is another result, not 'kept'."""
    obj = write_sphere_object(tmp_path / "data" / "ball")
    out = tmp_path / "out"
    assert run_cli(capsys, "predict", obj, "-o", out, *RANDOM, "--layout", "bini", "--focal", "600")[0] == 0
    status, _, stderr = run_cli(capsys, "predict", obj, "-o", out, *RANDOM, "--layout", "bini", "--focal", "700")
    assert status == 1 and "camera" in stderr
    assert run_cli(capsys, "predict", obj, "-o", out, *RANDOM, "--layout", "bini", "--focal", "700",
                   "--overwrite")[0] == 0
    assert bini_reads(out / "ball")[2][0, 0] == 700


def rnb_loader_views(data_dir: Path) -> list[dict[str, Path | None]]:
    """The views RNb-NeuS2's ``RnbDataLoader.load`` finds in ``data_dir`` (its index scheme, written out here)."""
    with np.load(data_dir / "cameras.npz") as cameras:
        n_images = max(int(k.split("_")[-1]) for k in cameras.files) + 1
    normal_dir = data_dir / "normal"
    n_digits = len(sorted(os.listdir(normal_dir))[0].split(".")[0])
    views = []
    for i in range(n_images):
        filename = "{:0{n}d}.png".format(i, n=n_digits)
        mask = data_dir / "mask" / filename
        views.append({"normal": normal_dir / filename, "mask": mask if mask.exists() else None})
    return views


def rnb_load_normal(path: Path) -> np.ndarray:
    """RNb-NeuS2's ``image_io.load_normal`` for a PNG: [0, 1] after BGR -> RGB, then * 2 - 1."""
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert image is not None, f"RNb-NeuS2 cannot read {path}"
    image = cv2.cvtColor(image.astype(np.float32) / 65535.0, cv2.COLOR_BGR2RGB)
    return image * 2.0 - 1.0


def test_rnb_neus2_loader_finds_every_view_in_order(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    sizes = {"e": (40, 44), "a": (36, 40), "d": (44, 48), "b": (32, 36), "c": (48, 52)}  # a view's size tells it
    for name, size in sizes.items():
        write_sphere_object(tmp_path / "data" / name, size=size)
    order = ["e", "a", "d", "b", "c"]  # the camera order, not the alphabetical one
    (tmp_path / "views.txt").write_text("# camera order\n" + "\n".join(order) + "\n")
    cameras = {f"{kind}_mat_{i}": np.eye(4) for kind in ("world", "scale") for i in range(5)}
    np.savez(tmp_path / "cameras.npz", **cameras)
    out = tmp_path / "rnb"
    status, _, stderr = run_cli(capsys, "predict", tmp_path / "data", "-o", out, *RANDOM, "--layout", "rnb-neus2",
                                "--views", tmp_path / "views.txt", "--cameras", tmp_path / "cameras.npz")
    assert status == 0, stderr
    assert (out / "cameras.npz").read_bytes() == (tmp_path / "cameras.npz").read_bytes()
    views = rnb_loader_views(out)
    assert len(views) == 5
    for i, (name, view) in enumerate(zip(order, views, strict=True)):
        assert view["normal"].is_file() and view["mask"] is not None, (i, name)
        normals = rnb_load_normal(view["normal"])
        assert normals.shape[:2] == sizes[name]  # view i is the i-th object of --views
        mask = cv2.imread(str(view["mask"]), cv2.IMREAD_GRAYSCALE) > 0
        assert np.abs(np.linalg.norm(normals[mask], axis=-1) - 1).max() < 1e-3
        assert np.all(normals[~mask] == -1)  # background 0 in the file, as RNb-NeuS2's own writer leaves it
    # a list that leaves out an object, or names one twice, is refused before anything runs
    (tmp_path / "bad.txt").write_text("e\na\nd\nb\nb\n")
    status, _, stderr = run_cli(capsys, "predict", tmp_path / "data", "-o", tmp_path / "x", *RANDOM,
                                "--layout", "rnb-neus2", "--views", tmp_path / "bad.txt")
    assert status == 1 and "listed twice: b" in stderr and "objects not listed: c" in stderr
    np.savez(tmp_path / "four.npz", **{k: v for k, v in cameras.items() if not k.endswith("_4")})
    status, _, stderr = run_cli(capsys, "predict", tmp_path / "data", "-o", tmp_path / "y", *RANDOM,
                                "--layout", "rnb-neus2", "--cameras", tmp_path / "four.npz")
    assert status == 1 and "world_mat_4" in stderr and not (tmp_path / "y").exists()

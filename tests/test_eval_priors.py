"""The geometry priors alone as baselines: ``geoprior eval --method vggt-depth / moge-normal`` and the frame."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import run_cli, sphere_normals, write_sphere_object
from moge_util import SMALL, random_moge_file

from geoprior.baselines.vggt_depth import VGGT_DEPTH_TINY, VGGTDepth
from geoprior.frames import opencv_to_diligent


def _expected_mae(direction: np.ndarray) -> float:
    """MAE of a constant DiLiGenT-frame prediction against the test sphere (its mask protocol)."""
    gt, mask = sphere_normals()
    cos = np.clip(gt[mask] @ (direction / np.linalg.norm(direction)), -1, 1)
    return float(np.degrees(np.arccos(cos)).mean())


def test_opencv_to_diligent_flips_y_and_z():
    n = torch.tensor([[0.2, -0.3, -0.93]])
    torch.testing.assert_close(opencv_to_diligent(n), torch.tensor([[0.2, 0.3, 0.93]]))
    torch.testing.assert_close(opencv_to_diligent(opencv_to_diligent(n)), n)
    with pytest.raises(ValueError, match=r"\[\.\.\., 3\]"):
        opencv_to_diligent(torch.zeros(2, 2))


def _flat_vggt_file(path: Path) -> Path:
    """Tiny VGGT whose depth head predicts a constant depth (a fronto-parallel plane) and FoV 1 rad."""
    torch.manual_seed(0)
    model = VGGTDepth(VGGT_DEPTH_TINY)
    last = model.depth_head.scratch.output_conv2[2]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.tensor([0.7, 0.0]))
        fc2 = model.camera_head.pose_branch.fc2
        fc2.weight.zero_()
        fc2.bias.zero_()
        fc2.bias[7:] = 0.25  # 4 refinement steps -> fov 1.0
    torch.save(model.state_dict(), path)
    return path


def test_eval_vggt_depth_cli(tmp_path, capsys):
    root = tmp_path / "ds"
    write_sphere_object(root / "s.data")
    vggt = _flat_vggt_file(tmp_path / "vggt.pt")
    report = tmp_path / "r.json"
    for extra in ((), ("--focal", "300")):
        status, out, err = run_cli(capsys, "eval", root, "--method", "vggt-depth", "--vggt", vggt,
                                   "--vggt-config", "tiny", "--k", "2", "--prior-resolution", "112", "--json", report,
                                   "--overwrite", *extra)
        assert status == 0, err
        summary = json.loads(report.read_text())
        # a plane facing the camera is n = (0, 0, 1) in the DiLiGenT frame
        assert summary["objects"]["s"]["mae"] == pytest.approx(_expected_mae(np.array([0, 0, 1.0])), abs=0.05)
    status, _, err = run_cli(capsys, "eval", root, "--method", "vggt-depth")
    assert status != 0 and "--vggt" in err


def test_eval_moge_normal_cli(tmp_path, capsys):
    root = tmp_path / "ds"
    write_sphere_object(root / "s.data")
    path, model = random_moge_file(tmp_path, 2)
    obj = torch.load(path, weights_only=True)
    head = "normal_head.output_blocks.4."
    obj["model"][head + "weight"].zero_()
    obj["model"][head + "bias"].copy_(torch.tensor([0.3, -0.4, -0.866]))  # OpenCV, camera-facing
    torch.save(obj, path)
    sizes = ",".join(str(SMALL[k]) for k in ("embed_dim", "depth", "num_heads"))
    status, out, err = run_cli(capsys, "eval", root, "--method", "moge-normal", "--moge", path,
                               "--moge-sizes", sizes, "--prior-resolution", "112", "--json", tmp_path / "m.json")
    assert status == 0, err
    mae = json.loads((tmp_path / "m.json").read_text())["objects"]["s"]["mae"]
    assert mae == pytest.approx(_expected_mae(np.array([0.3, 0.4, 0.866])), abs=0.05)  # y and z flipped
    status, _, err = run_cli(capsys, "eval", root, "--method", "moge-normal", "--moge", path,
                             "--moge-sizes", sizes, "--focal", "100")
    assert status != 0 and "focal applies to the vggt-depth baseline only" in err

"""Fixture 8 (vggt_depth_tiny): VGGT's depth and camera heads end to end, and normals from depth (reference recipe)."""
import numpy as np
import pytest
import torch
from fixtures_util import assert_probe, fixture_frames, load_fixture, require_fixture, subtree

from geoprior.baselines.vggt_depth import VGGT_DEPTH_TINY, VGGTDepth
from geoprior.depth_normals import depth_to_normals


def _K(f: float, H: int, W: int) -> torch.Tensor:
    return torch.tensor([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]], dtype=torch.float64)


@pytest.fixture(scope="module")
def fixture8():
    return load_fixture("vggt_depth_tiny")


@pytest.fixture(scope="module")
def model_file(fixture8, tmp_path_factory):
    """The fixture weights as one VGGT-style ``model.pt`` (plus a point-head tensor that must be ignored)."""
    _, t = fixture8
    sd = {k: v for k, v in t.items() if k.startswith(("aggregator.", "depth_head.", "camera_head."))}
    sd["point_head.norm.weight"] = torch.ones(128)
    path = tmp_path_factory.mktemp("vggt") / "model.pt"
    torch.save(sd, path)
    return path


def test_fixture_vggt_depth_recipe_ns(fixture8):
    _, t = fixture8
    depth = t["ns/depth/depth"][0, ..., 0].double()
    K = t["ns/camera/intrinsics"][0].double()
    normals, valid = depth_to_normals(depth, K)
    assert torch.equal(valid, t["ns/normals/valid"].bool())
    torch.testing.assert_close(normals, t["ns/normals/normal"].double(), rtol=0, atol=1e-4)
    mask = t["ns/normals_masked/mask"].bool()
    normals, valid = depth_to_normals(depth[0], K[0], mask)
    assert torch.equal(valid, t["ns/normals_masked/valid"].bool())
    torch.testing.assert_close(normals, t["ns/normals_masked/normal"].double(), rtol=0, atol=1e-4)


def test_fixture_vggt_depth_recipe_sphere(fixture8):
    _, t = fixture8
    H, W = t["sphere/depth"].shape
    depth = t["sphere/depth"].double()
    normals, valid = depth_to_normals(depth, _K(120.0, H, W), t["sphere/mask"].bool())
    assert torch.equal(valid, t["sphere/valid"].bool())
    # sphere/normal was made from the float64 depth; from the stored float32 depth the JSON measures 5.95e-6
    torch.testing.assert_close(normals, t["sphere/normal"].double(), rtol=0, atol=1e-5)
    gt = t["sphere/normal_gt"].double()
    err = torch.rad2deg(torch.acos((normals * gt).sum(-1)[valid].clamp(-1, 1)))
    assert abs(err.mean().item() - 0.2367) < 0.01  # README section 8: 0.24 deg mean, dominated by the 1-px rim
    doubled, _ = depth_to_normals(depth, _K(240.0, H, W), t["sphere/mask"].bool())
    err2 = torch.rad2deg(torch.acos((doubled * gt).sum(-1)[valid].clamp(-1, 1)))
    assert err2.mean().item() > 10  # the focal length matters far more than the stencil (16.5 deg)
    plane = t["sphere_on_plane/depth"].double()
    n_plane, v_plane = depth_to_normals(plane, _K(120.0, H, W), edge_rtol=0.04)
    assert torch.equal(v_plane, t["sphere_on_plane/valid"].bool())
    torch.testing.assert_close(n_plane, t["sphere_on_plane/normal"].double(), rtol=0, atol=1e-5)
    _, v_no_edge = depth_to_normals(plane, _K(120.0, H, W))
    assert torch.equal(v_no_edge, t["sphere_on_plane/valid_without_edge_test"].bool())


def _check_cameras(out, t, case):
    torch.testing.assert_close(out.pose_enc, t[f"{case}/camera/pose_enc"], rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(out.intrinsics, t[f"{case}/camera/intrinsics"], rtol=1e-5, atol=1e-3)
    torch.testing.assert_close(out.extrinsics, t[f"{case}/camera/extrinsics"], rtol=1e-4, atol=1e-4)


def test_fixture_vggt_depth_end_to_end_ns(fixture8, model_file):
    _, t = fixture8
    model = VGGTDepth.from_vggt(model_file, VGGT_DEPTH_TINY)
    images = t["inputs/ns/images_u8"].float() / 255
    with torch.no_grad():
        out = model(images)
        iterations = model.camera_head(model.aggregator(images, [3])[0])
        normals, valid = model.normals(images)
    for i, ref in enumerate(t["ns/camera/pose_enc_iterations"]):
        torch.testing.assert_close(iterations[i], ref, rtol=1e-4, atol=1e-4)
    _check_cameras(out, t, "ns")
    torch.testing.assert_close(out.depth, t["ns/depth/depth"][..., 0], rtol=1e-4, atol=0)
    torch.testing.assert_close(out.confidence, t["ns/depth/depth_conf"], rtol=1e-4, atol=0)
    common = valid[0] & t["ns/normals/valid"].bool()
    assert common.sum() == t["ns/normals/valid"].sum()
    torch.testing.assert_close(normals[0][common], t["ns/normals/normal"][common], rtol=0, atol=1e-3)


def test_fixture_vggt_depth_end_to_end_sq(fixture8, model_file):
    meta, t = fixture8
    folder = require_fixture("vggt_aggregator_tiny_inputs") / "vggt_aggregator_tiny_inputs"
    images = fixture_frames(folder, "sq", 518, 518, 3)
    torch.testing.assert_close(images.sum((2, 3, 4))[0].double() * 255, t["inputs/sq/frame_sums"].double(),
                               rtol=1e-6, atol=0)
    model = VGGTDepth.from_vggt(model_file, VGGT_DEPTH_TINY)
    with torch.no_grad():
        out = model(images)
        normals, valid = depth_to_normals(out.depth[0].double(), out.intrinsics[0].double())
    _check_cameras(out, t, "sq")
    assert_probe(out.depth[0][:, None], subtree(t, "sq/depth/depth/"), atol=1e-4)
    # confidence up to 44: README rel 1e-4 -> abs 5e-3 on the probe values
    assert_probe(out.confidence[0][:, None], subtree(t, "sq/depth/depth_conf/"), atol=5e-3)
    assert torch.equal(valid.sum((1, 2)), t["sq/normals/valid_count"])
    packed = np.packbits(valid.numpy().ravel())
    assert np.array_equal(packed, t["sq/normals/valid_packbits"].numpy().astype(np.uint8))
    # end to end: README abs 1e-3
    assert_probe(normals.permute(0, 3, 1, 2).float(), subtree(t, "sq/normals/normal/"), atol=1e-3)


def test_fixture_vggt_depth_heads_share_a_geounips_aggregator(fixture8, model_file):
    """GeoUniPS users: the geometry branch's own aggregator + VGGT's heads give the same depth as VGGT."""
    from geoprior.branches.aggregator import filter_vggt_1b
    from geoprior.checkpoint import load_strict

    _, t = fixture8
    agg = VGGTDepth(VGGT_DEPTH_TINY).aggregator
    load_strict(agg, filter_vggt_1b(t))
    model = VGGTDepth.heads_from_vggt(model_file, agg, VGGT_DEPTH_TINY)
    assert model.aggregator is agg
    images = t["inputs/ns/images_u8"].float() / 255
    with torch.no_grad():
        out = model(images)
    torch.testing.assert_close(out.depth, t["ns/depth/depth"][..., 0], rtol=1e-4, atol=0)

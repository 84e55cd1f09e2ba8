"""Fixture 7 (moge_tiny): MoGe-1 / MoGe-2 taps, head inputs and raw forward from files laid out like model.pt."""
import pytest
import torch
from fixtures_util import assert_probe, subtree
from moge_util import TINY_SIZES, fixture_file

from geoprior import GeometryBranch, MoGeConfig
from geoprior.baselines.moge import load_moge

ATOL = 1e-4  # README section 7: taps and ns tensors abs 1e-4; sq518 probes abs 5e-4


def _image(t, case):
    return t[f"inputs/{case}/image_u8"].float() / 255


def _stats_close(x: torch.Tensor, stats: torch.Tensor) -> None:
    """x [B, C, h, w] against a stored stats64 [B, C, 3] (sum, sum of squares, max |x|)."""
    assert_probe(x, {"stats64": stats}, atol=ATOL)


@pytest.mark.parametrize("version", [1, 2])
def test_fixture_moge_ns_taps_head_inputs_and_outputs(tmp_path, version):
    path, meta, t = fixture_file(tmp_path, version)
    model = load_moge(path, backbone_sizes=TINY_SIZES)
    ref = subtree(t, f"v{version}/ns/")
    x = _image(t, "ns")
    with torch.no_grad():
        prep = model.preprocess(x, 60)
        out = model(x, 60)
    torch.testing.assert_close((prep[0] if version == 1 else prep), ref["backbone_input"], rtol=0, atol=ATOL)
    grid = tuple(meta["cases"][f"v{version}/ns"]["token_grid"])
    assert out.grid == grid
    backbone = model.backbone if version == 1 else model.encoder.backbone
    torch.testing.assert_close(backbone.patch_pos_embed(*grid), ref["pos_embed_used"][:, 1:], rtol=0, atol=1e-5)
    for i in range(4):
        torch.testing.assert_close(out.taps[i], ref[f"taps/{i}/patch"], rtol=0, atol=ATOL)
        torch.testing.assert_close(out.cls[i], ref[f"taps/{i}/cls"], rtol=0, atol=ATOL)
    if version == 1:
        _stats_close(out.head_input, ref["stages/head_in/stats64"])
        assert out.normal is None and out.metric_scale is None
    else:
        torch.testing.assert_close(out.head_input, ref["encoder_map"], rtol=0, atol=ATOL)
        torch.testing.assert_close(out.cls[-1], ref["encoder_cls"], rtol=0, atol=ATOL)
        torch.testing.assert_close(out.metric_scale, ref["out/metric_scale"], rtol=1e-4, atol=0)
        torch.testing.assert_close(out.normal, ref["out/normal"], rtol=0, atol=ATOL)
    torch.testing.assert_close(out.points, ref["out/points"], rtol=0, atol=ATOL)
    torch.testing.assert_close(out.mask, ref["out/mask"], rtol=0, atol=ATOL)


@pytest.mark.parametrize("version", [1, 2])
def test_fixture_moge_sq518_branch_tokens(tmp_path, version):
    """At 518² the geometry branch's MoGe backbone is MoGe's own encoder path: taps equal the fixture's."""
    path, meta, t = fixture_file(tmp_path, version)
    taps = meta["config"]["taps"][f"v{version}"]
    cfg = MoGeConfig(version=version, **TINY_SIZES)
    branch = GeometryBranch.from_moge(path, version=version, layers=taps, encoder=cfg)
    ref = subtree(t, f"v{version}/sq518/")
    images = _image(t, "sq518")[:, None]  # [B=1, K=1, 3, 518, 518]
    with torch.no_grad():
        tokens = branch.tokens(images)
    idx = ref["taps/subset_idx"]
    for i, tok in enumerate(tokens):
        assert tok.shape == (1, 1, 1370, 64)
        patch = tok[:, 0, 1:]
        torch.testing.assert_close(tok[:, 0, 0], ref[f"taps/{i}/cls"], rtol=0, atol=ATOL)
        torch.testing.assert_close(patch[:, idx], ref[f"taps/{i}/patch_subset"], rtol=0, atol=ATOL)
        torch.testing.assert_close(patch.norm(dim=-1), ref[f"taps/{i}/patch_l2norm"], rtol=0, atol=ATOL)


@pytest.mark.parametrize("version", [1, 2])
def test_fixture_moge_sq518_outputs(tmp_path, version):
    path, meta, t = fixture_file(tmp_path, version)
    model = load_moge(path, backbone_sizes=TINY_SIZES)
    ref = subtree(t, f"v{version}/sq518/")
    with torch.no_grad():
        out = model(_image(t, "sq518"), 1369)
    if version == 1:
        _stats_close(out.head_input, ref["stages/head_in/stats64"])
    else:
        _stats_close(out.head_input, ref["stages/encoder_map/stats64"])
        torch.testing.assert_close(out.cls[-1], ref["encoder_cls"], rtol=0, atol=ATOL)
        assert_probe(out.normal.permute(0, 3, 1, 2), subtree(ref, "out/normal/"), atol=5e-4)
    assert_probe(out.points.permute(0, 3, 1, 2), subtree(ref, "out/points/"), atol=5e-4)
    assert_probe(out.mask[:, None], subtree(ref, "out/mask/"), atol=5e-4)

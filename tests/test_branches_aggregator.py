"""Fixtures 3 and 5: the VGGT (frame/global) aggregator with VGGT-1B key names, and the light aggregator."""
import pytest
import torch
from fixtures_util import aggregator_from_fixture, fixture_frames, load_fixture, require_fixture, subtree

from geoprior.branches.aggregator import filter_vggt_1b
from geoprior.checkpoint import load_strict


@pytest.mark.parametrize("case", ["sq", "ns"])
def test_fixture_vggt_aggregator(case):
    meta, t = load_fixture("vggt_aggregator_tiny")
    folder = require_fixture(meta["inputs"]["folder"]) / meta["inputs"]["folder"]
    agg = aggregator_from_fixture(meta["config"])
    load_strict(agg, filter_vggt_1b(t), source="vggt_aggregator_tiny")
    s = meta["shapes"][case]
    images = fixture_frames(folder, case, s["H"], s["W"], s["S"])
    idx = t[f"{case}/token_subset_idx"]
    with torch.no_grad():
        dino = agg.patch_embed(agg.standardize(images).flatten(0, 1))
        layers = agg(images)
    assert agg.patch_start_idx == s["patch_start_idx"] and len(layers) == s["num_layers"]
    torch.testing.assert_close(dino[:, idx[5:] - 5], t[f"{case}/dino_patchtokens_subset"], rtol=0, atol=1e-4)
    for i, x in enumerate(layers):
        assert list(x.shape) == s["token_shape"]
        torch.testing.assert_close(x[:, :, idx], t[f"{case}/layer{i}_tokens_subset"], rtol=0, atol=1e-4)
        torch.testing.assert_close(x.norm(dim=-1), t[f"{case}/layer{i}_token_l2norm"], rtol=0, atol=1e-4)
    if case == "ns":
        grid = (s["H"] // 14, s["W"] // 14)
        used = torch.cat((agg.patch_embed.pos_embed[:, :1], agg.patch_embed.patch_pos_embed(*grid)), dim=1)
        torch.testing.assert_close(used, t["ns/pos_embed_used"], rtol=0, atol=1e-6)


def test_fixture_vggt_aggregator_keeps_only_requested_layers():
    meta, t = load_fixture("vggt_aggregator_tiny")
    folder = require_fixture(meta["inputs"]["folder"]) / meta["inputs"]["folder"]
    agg = aggregator_from_fixture(meta["config"])
    load_strict(agg, filter_vggt_1b(t))
    images = fixture_frames(folder, "sq", 518, 518, 3)
    with torch.no_grad():
        picked = agg(images, layers=[2, 0])
    idx = t["sq/token_subset_idx"]
    assert len(picked) == 2
    torch.testing.assert_close(picked[0][:, :, idx], t["sq/layer2_tokens_subset"], rtol=0, atol=1e-4)
    torch.testing.assert_close(picked[1][:, :, idx], t["sq/layer0_tokens_subset"], rtol=0, atol=1e-4)


def test_fixture_light_aggregator_image_order():
    meta, lt = load_fixture("light_aggregator_tiny")
    _, g = load_fixture("geounips_tiny")
    agg = aggregator_from_fixture(meta["config"])
    load_strict(agg, subtree(g, "module.light_aggregator."))
    images = lt["inputs/images"]
    for run, info in meta["run"]["runs"].items():
        order = lt[f"{run}/frame_order"]
        assert order.tolist() == info["order"]
        with torch.no_grad():
            layers = agg(images[:, order])
        assert len(layers) == info["num_layers"]
        for i, x in enumerate(layers):
            torch.testing.assert_close(x, lt[f"{run}/layer{i}"], rtol=0, atol=1e-4, msg=f"{run} layer {i}")

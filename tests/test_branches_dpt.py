"""Fixture 4: one DPT head on given token lists (config read from the fixture's JSON)."""
import pytest
import torch
from fixtures_util import assert_probe, load_fixture, subtree

from geoprior import DPTHead
from geoprior.checkpoint import load_strict


@pytest.mark.parametrize("case", ["sq", "ns"])
def test_fixture_dpt_head(case):
    meta, t = load_fixture("dpt_head_tiny")
    c = meta["config"]
    head = DPTHead(c["dim_in"], features=c["features"], out_channels=c["out_channels"],
                   layer_indices=c["intermediate_layer_idx"], patch_size=c["patch_size"],
                   down_ratio=c["down_ratio"], frames_chunk_size=c["frames_chunk_size"])
    load_strict(head, subtree(t, "dpt."))
    s = meta["shapes"][case]
    tokens = [t[f"{case}/inputs/tokens{i}"] for i in range(c["token_list_length"])]
    with torch.no_grad():
        out = head(tokens, (s["H"], s["W"]), c["patch_start_idx"])
    assert list(out.shape) == t[f"{case}/expected/out_shape"].tolist()
    assert_probe(out.flatten(0, 1), subtree(t, f"{case}/expected/out/"), atol=5e-4)

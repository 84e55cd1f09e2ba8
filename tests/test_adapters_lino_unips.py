"""LINO-UniPS: the graft on the stand-in (real decoder anatomy and keys, stand-in encoder)."""
from __future__ import annotations

import pytest
import torch

from adapters_util import check_training_step, frozen_copy, read_key_listing
from geoprior.checkpoint import CheckpointError
from geoprior_adapters import load_grafted, save_grafted
from geoprior_adapters.lino_unips import (DECODER_PREFIXES, LinoUniPSStandIn, filter_lino_unips, graft,
                                          load_lino_unips)

RES, PATCH = 56, 28  # 2x2 polyphase sub-images of 28², geometry at 28 = 2 x 14 patches


def test_stand_in_decoder_matches_official_listing():
    spec = {k: v for k, v in read_key_listing("lino_unips_state_dict_keys.txt").items()
            if k.startswith(DECODER_PREFIXES)}
    with torch.device("meta"):
        net = LinoUniPSStandIn()
    ours = {k: tuple(v.shape) for k, v in net.state_dict().items() if not k.startswith("image_encoder.")}
    assert ours == spec


@pytest.fixture(scope="module")
def net() -> LinoUniPSStandIn:
    torch.manual_seed(0)
    return LinoUniPSStandIn(pixel_samples=32, patch_size=PATCH).eval()


@pytest.fixture(scope="module")
def inputs() -> tuple:
    g = torch.Generator().manual_seed(2)
    I = torch.rand(1, 3, RES, RES, 3, generator=g) + 0.1
    M = torch.zeros(1, 1, RES, RES)
    M[..., 22:32, 24:34] = 1
    return I, M


def _run(model, inputs) -> torch.Tensor:
    return model(*inputs, generator=torch.Generator().manual_seed(3))


@pytest.mark.parametrize("widen_aggregation", [False, True])
def test_graft_is_bit_exact_at_init(net, branch, inputs, widen_aggregation):
    grafted = graft(net, branch, geometry_resolution=PATCH, widen_aggregation=widen_aggregation).eval()
    C = branch.out_channels
    assert grafted.host.glc_upsample.comm.enc[0].mab.fc_q.in_features == 256 + C
    assert grafted.host.glc_aggregation.aggregation.enc[0].mab.fc_q.in_features == 256 + C * widen_aggregation
    with torch.no_grad():
        ref, out = _run(frozen_copy(net), inputs), _run(grafted, inputs)
    assert out.shape == ref.shape == (1, 3, RES, RES)
    assert torch.equal(ref, out)


def test_training_step_and_frozen_geometry(net, branch, inputs):
    grafted = graft(net, branch, geometry_resolution=PATCH, widen_aggregation=True)
    check_training_step(grafted, lambda m: _run(m, inputs))


def test_save_reload_and_baseline_checkpoint(net, branch, inputs, tmp_path):
    grafted = graft(net, branch, geometry_resolution=PATCH)
    with torch.no_grad():
        for p in grafted.new_parameters():
            p.normal_(std=0.05)
        expected = _run(grafted.eval(), inputs)
    path = save_grafted(grafted, tmp_path / "lino.safetensors", include_geometry=False)
    torch.manual_seed(10)
    other = graft(LinoUniPSStandIn(pixel_samples=32, patch_size=PATCH), branch, geometry_resolution=PATCH,
                  inplace=True)
    load_grafted(other, path)
    with torch.no_grad():
        assert torch.equal(_run(other.eval(), inputs), expected)

    # a LINO checkpoint: Lightning wrapper, foreign encoder keys (skipped for the stand-in), metric states dropped
    official = {k: v for k, v in net.state_dict().items() if k.startswith(DECODER_PREFIXES)}
    official["image_encoder.backbone.aggregator.camera_token"] = torch.zeros(1, 2, 1, 384)
    official["test_mae.mean_value"] = torch.zeros(())
    fresh = graft(LinoUniPSStandIn(pixel_samples=32, patch_size=PATCH), branch, geometry_resolution=PATCH,
                  inplace=True)
    load_lino_unips(fresh, {"state_dict": official})
    for k, v in official.items():
        if k.startswith(DECODER_PREFIXES):
            assert torch.equal(fresh.host.state_dict()[k], v)
    with pytest.raises(CheckpointError, match="not a LINO-UniPS checkpoint"):
        filter_lino_unips({"output_block.weight": torch.zeros(1)})

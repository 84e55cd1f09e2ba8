"""Uni MS-PS: the graft at each decoder site of the stand-in (real decoder layers)."""
from __future__ import annotations

import pytest
import torch

from adapters_util import check_training_step, frozen_copy
from geoprior.branches import GeometryBranch
from geoprior.checkpoint import CheckpointError
from geoprior_adapters import load_grafted, save_grafted
from geoprior_adapters.uni_msps import SITES, UniMSPSStandIn, filter_uni_msps, graft, load_uni_msps

RES, GEO_RES = 32, 28


@pytest.fixture(scope="module")
def net() -> UniMSPSStandIn:
    torch.manual_seed(0)
    return UniMSPSStandIn().eval()


@pytest.fixture(scope="module")
def x() -> tuple:
    g = torch.Generator().manual_seed(2)
    mask = torch.ones(1, 1, RES, RES, dtype=torch.bool)
    mask[..., 4:28, 6:30] = False
    return torch.rand(1, 3, 3, RES, RES, generator=g) + 0.1, mask


def test_real_decoder_shapes(net):
    shapes = {k: tuple(v.shape) for k, v in net.state_dict().items() if k.startswith(("up_block", "output_block"))}
    assert shapes == {"up_block1.0.weight": (512, 512, 4, 4), "up_block1.0.bias": (512,),
                      "up_block2.0.weight": (768, 256, 4, 4), "up_block2.0.bias": (256,),
                      "up_block3.0.weight": (384, 128, 4, 4), "up_block3.0.bias": (128,),
                      "output_block.weight": (3, 192, 3, 3), "output_block.bias": (3,)}


@pytest.mark.parametrize("site", sorted(SITES))
def test_graft_is_bit_exact_at_init(net, branch, x, site):
    grafted = graft(net, branch, site=site, geometry_resolution=GEO_RES).eval()
    with torch.no_grad():
        ref, out = frozen_copy(net)(x), grafted(x)
    assert set(out) == {"n", "loss"} and out["loss"] == []
    assert torch.equal(ref["n"], out["n"])
    with pytest.raises(RuntimeError, match="outside the host's forward"):
        grafted.host.get_submodule(site)(torch.zeros(1, 1, 4, 4))


def test_training_step_and_frozen_geometry(net, branch, x):
    grafted = graft(net, branch, geometry_resolution=GEO_RES, train_baseline=True)
    check_training_step(grafted, lambda m: m(x)["n"])


def test_save_reload_and_baseline_checkpoint(net, branch, x, tmp_path):
    grafted = graft(net, branch, site="up_block3", geometry_resolution=GEO_RES)
    with torch.no_grad():
        for p in grafted.new_parameters():
            p.normal_(std=0.05)
        expected = grafted.eval()(x)["n"]
    path = save_grafted(grafted, tmp_path / "unims.safetensors")
    torch.manual_seed(10)
    other = graft(UniMSPSStandIn(), GeometryBranch.from_preset("micro"), site="up_block3",
                  geometry_resolution=GEO_RES, inplace=True)
    load_grafted(other, path)
    with torch.no_grad():
        assert torch.equal(other.eval()(x)["n"], expected)

    multi = {f"module.Net_first.{k}": v for k, v in net.state_dict().items()}
    fresh = graft(UniMSPSStandIn(), branch, geometry_resolution=GEO_RES, inplace=True)
    load_uni_msps(fresh, multi, sub_network="Net_first")
    assert torch.equal(fresh.host.output_block.weight, net.output_block.weight)
    with pytest.raises(CheckpointError, match="sub_network"):
        filter_uni_msps(multi)

"""Uni MS-PS: the graft at each decoder site of the stand-in (real decoder layers), on one Transformer_8 and on
the multi-resolution driver that calls its stage networks' ``forward`` directly."""
from __future__ import annotations

import pytest
import torch
from adapters_util import check_freezing_policy, check_training_step, flags

from geoprior.branches import GeometryBranch
from geoprior.checkpoint import CheckpointError
from geoprior_adapters import load_grafted, save_grafted
from geoprior_adapters.testing import UniMSPSDriverStandIn, UniMSPSStandIn
from geoprior_adapters.uni_msps import SITES, filter_uni_msps, graft, load_uni_msps

RES, GEO_RES = 32, 28
SMALL = (8, 16, 32, 64)  # reduced widths keep the weight files of the checkpoint tests small


@pytest.fixture(scope="module")
def net() -> UniMSPSStandIn:
    torch.manual_seed(0)
    return UniMSPSStandIn().eval()  # parameters left trainable, as upstream's inference leaves them


@pytest.fixture(scope="module")
def x() -> tuple:
    g = torch.Generator().manual_seed(2)
    mask = torch.ones(1, 1, RES, RES, dtype=torch.bool)
    mask[..., 4:28, 6:30] = False
    return torch.rand(1, 3, 3, RES, RES, generator=g) + 0.1, mask


@pytest.fixture(scope="module")
def driver() -> UniMSPSDriverStandIn:
    torch.manual_seed(5)
    return UniMSPSDriverStandIn().eval()


@pytest.fixture(scope="module")
def driver_input() -> dict:
    g = torch.Generator().manual_seed(6)
    mask = torch.zeros(1, 1, 2 * RES, 2 * RES, dtype=torch.bool)
    mask[..., 10:54, 8:50] = True  # True = object, as upstream's loader gives it
    return {"imgs": torch.rand(1, 3, 3, 2 * RES, 2 * RES, generator=g) + 0.1, "mask": mask}


def test_real_decoder_shapes(net):
    shapes = {k: tuple(v.shape) for k, v in net.state_dict().items() if k.startswith(("up_block", "output_block"))}
    assert shapes == {"up_block1.0.weight": (512, 512, 4, 4), "up_block1.0.bias": (512,),
                      "up_block2.0.weight": (768, 256, 4, 4), "up_block2.0.bias": (256,),
                      "up_block3.0.weight": (384, 128, 4, 4), "up_block3.0.bias": (128,),
                      "output_block.weight": (3, 192, 3, 3), "output_block.bias": (3,)}


def test_stand_ins_mirror_upstream(net, x, driver, driver_input):
    """Trainable parameters; the pooling attention reads a non-contiguous view; the driver bypasses hooks."""
    assert all(p.requires_grad for p in net.parameters())
    seen = []
    handle = net.pool_block2.pma.mab.fc_k.register_forward_pre_hook(lambda m, a: seen.append(a[0].is_contiguous()))
    with torch.no_grad():
        net(x)
    handle.remove()
    assert seen == [False]
    calls = []
    hooks = [m.register_forward_pre_hook(lambda m, a: calls.append(m)) for m in (driver.Net_first, driver.Net_stage)]
    with torch.no_grad():
        out = driver.process(driver_input, 2)
    for h in hooks:
        h.remove()
    assert calls == []  # driver calls Net_first.forward / Net_stage.forward directly
    assert out["n"].shape == (1, 3, 2 * RES, 2 * RES) and set(out) == {"n"}


@pytest.mark.parametrize("site", sorted(SITES))
def test_graft_is_bit_exact_at_init(net, branch, x, site):
    """Against the host exactly as the user has it: trainable flags, eval, no_grad."""
    grafted = graft(net, branch, site=site, geometry_resolution=GEO_RES).eval()
    with torch.no_grad():
        ref, out = net(x), grafted(x)
    assert set(out) == {"n", "loss"} and out["loss"] == []
    assert torch.equal(ref["n"], out["n"])
    with pytest.raises(RuntimeError, match="outside its network's forward"):
        grafted.host.get_submodule(site)(torch.zeros(1, 1, 4, 4))


def test_graft_keeps_channels_last_host_exact(net, branch, x):
    host = UniMSPSStandIn().eval()
    host.load_state_dict(net.state_dict())
    host = host.to(memory_format=torch.channels_last)
    grafted = graft(host, branch, site="up_block3", geometry_resolution=GEO_RES).eval()
    seen = []
    grafted.host.up_block3[0].register_forward_pre_hook(lambda m, a: seen.append(a[0]))
    with torch.no_grad():
        ref, out = host(x), grafted(x)
    assert torch.equal(ref["n"], out["n"])
    assert seen[0].shape[1] == 384 + branch.out_channels


@pytest.mark.parametrize("site", ["up_block2", "output_block"])
def test_driver_graft_is_bit_exact_and_grafts_every_pass(driver, branch, driver_input, site):
    grafted = graft(driver, branch, site=site, geometry_resolution=GEO_RES).eval()
    assert isinstance(grafted.host, UniMSPSDriverStandIn)
    widened = {p: grafted.host.get_submodule(f"{p}.{SITES[site]}") for p in ("Net_first", "Net_stage")}
    inputs = []
    for path, layer in widened.items():
        layer.register_forward_pre_hook(lambda m, a, path=path: inputs.append((path, a[0].shape[1])))
    with torch.no_grad():
        ref, out = driver.process(driver_input, 2), grafted.process(driver_input, 2)
        assert torch.equal(driver(driver_input, 2)["n"], grafted(driver_input, 2)["n"])  # forward: same contract
    assert set(out) == set(ref) == {"n"} and torch.equal(ref["n"], out["n"])
    C = branch.out_channels
    assert [p for p, _ in inputs[:2]] == ["Net_first", "Net_stage"]  # coarse pass, then fine pass
    assert all(width == widened[p].in_features == widened[p].base_in + C for p, width in inputs)
    with torch.no_grad():
        for p in grafted.new_parameters():
            p.normal_(std=0.05)
        moved = grafted.process(driver_input, 2)["n"]
    assert not torch.equal(moved, ref["n"])
    assert sorted(grafted.new_parameter_names()) == sorted(
        f"host.{p}.{SITES[site]}.weight_extra" for p in ("Net_first", "Net_stage"))
    grafted.remove_hooks()
    assert "forward" not in vars(grafted.host.Net_first)


def test_training_step_freezing_and_frozen_geometry(net, branch, x):
    grafted = graft(net, branch, geometry_resolution=GEO_RES)
    check_freezing_policy(grafted, flags(net))
    grafted.set_trainable(baseline=True)
    check_freezing_policy(grafted, flags(net))
    check_training_step(grafted, lambda m: m(x)["n"])


def test_save_reload(branch, x, tmp_path):
    torch.manual_seed(9)
    grafted = graft(UniMSPSStandIn(dims=SMALL), branch, site="up_block3", geometry_resolution=GEO_RES)
    with torch.no_grad():
        for p in grafted.new_parameters():
            p.normal_(std=0.05)
        expected = grafted.eval()(x)["n"]
    path = save_grafted(grafted, tmp_path / "unims.safetensors")
    torch.manual_seed(10)
    other = graft(UniMSPSStandIn(dims=SMALL), GeometryBranch.from_preset("micro"), site="up_block3",
                  geometry_resolution=GEO_RES, inplace=True)
    load_grafted(other, path)
    with torch.no_grad():
        assert torch.equal(other.eval()(x)["n"], expected)


@pytest.fixture(scope="module")
def small_driver() -> UniMSPSDriverStandIn:
    torch.manual_seed(7)
    return UniMSPSDriverStandIn(dims=SMALL).eval()


def test_driver_weights_layouts_load_strictly(small_driver, branch, driver_input, tmp_path):
    """The layout upstream's ``load_weights`` reads: ``Net_first.*`` + ``Net_stage.*``
    (plain, wrapped, DataParallel)."""
    driver = small_driver
    sd = driver.state_dict()
    files = {"plain": sd, "wrapped": {"state_dict": sd}, "parallel": {f"module.{k}": v for k, v in sd.items()}}
    with torch.no_grad():
        ref = driver.process(driver_input, 2)["n"]
    for name, content in files.items():
        torch.save(content, tmp_path / f"{name}.pth")
        fresh = graft(UniMSPSDriverStandIn(dims=SMALL), branch, geometry_resolution=GEO_RES, inplace=True).eval()
        load_uni_msps(fresh, tmp_path / f"{name}.pth", decoder_only=False)
        with torch.no_grad():
            assert torch.equal(fresh.process(driver_input, 2)["n"], ref), name
    single = load_uni_msps(UniMSPSStandIn(c_in=6, dims=SMALL), tmp_path / "plain.pth", sub_network="Net_stage",
                           decoder_only=False)
    assert all(torch.equal(v, sd[f"Net_stage.{k}"]) for k, v in single.state_dict().items())
    # default for the stand-ins: only the decoder (its encoder is not the real one)
    torch.manual_seed(12)
    partial = UniMSPSDriverStandIn(dims=SMALL)
    encoder_before = partial.Net_first.patch_embed1.proj.weight.clone()
    load_uni_msps(partial, tmp_path / "plain.pth")
    assert torch.equal(partial.Net_stage.output_block.weight, driver.Net_stage.output_block.weight)
    assert torch.equal(partial.Net_first.patch_embed1.proj.weight, encoder_before)


def test_uni_msps_key_problems_are_named(small_driver, branch):
    sd = small_driver.state_dict()
    net = small_driver.Net_first
    fresh = graft(UniMSPSDriverStandIn(dims=SMALL), branch, geometry_resolution=GEO_RES, inplace=True)
    with pytest.raises(CheckpointError, match=r"missing \(1\): Net_stage\.output_block\.bias"):
        load_uni_msps(fresh, {k: v for k, v in sd.items() if k != "Net_stage.output_block.bias"}, decoder_only=False)
    with pytest.raises(CheckpointError, match=r"unexpected \(1\): Net_first\.light_block1\.enc\.0\.mab\.fc_q\.weight"):
        load_uni_msps(fresh, {**sd, "Net_first.light_block1.enc.0.mab.fc_q.weight": torch.zeros(1)},
                      decoder_only=False)
    with pytest.raises(CheckpointError,
                       match=r"mis-shaped \(1\): Net_first\.up_block2\.0\.bias: file \[2\] vs model \[32\]"):
        load_uni_msps(fresh, {**sd, "Net_first.up_block2.0.bias": torch.zeros(2)}, decoder_only=False)
    with pytest.raises(CheckpointError, match=r"'Net_first\.output_block\.weight', 'Net_stage\.output_block\.weight'"):
        filter_uni_msps({"x.weight": torch.zeros(1)})
    with pytest.raises(CheckpointError, match="under 'Net_stage'"):
        filter_uni_msps(net.state_dict(), sub_network="Net_stage")
    with pytest.raises(CheckpointError, match=r"\['Net_stage\.output_block\.weight'\] missing"):
        load_uni_msps(UniMSPSDriverStandIn(dims=SMALL),
                      {f"module.Net_first.{k}": v for k, v in net.state_dict().items()})

"""SDM-UniPS: our state-dict-compatible network and the geometry graft on it."""
from __future__ import annotations

import copy

import pytest
import torch
from adapters_util import check_freezing_policy, check_training_step, flags, read_key_listing

from geoprior.branches import GeometryBranch
from geoprior.checkpoint import CheckpointError
from geoprior_adapters import load_grafted, save_grafted
from geoprior_adapters.sdm_unips import GraftedSDMUniPS, SDMUniPSNet, filter_sdm_unips, graft, load_sdm_unips

RES, CANON, GEO_RES = 64, 32, 56  # 2x2 polyphase sub-images; geometry at 56 = 4 x 14 patches


@pytest.mark.parametrize("output, section", [("normal", 0), ("brdf", 1)])
def test_state_dict_matches_official_listing(output, section):
    spec = read_key_listing("sdm_unips_state_dict_keys.txt", section)
    with torch.device("meta"):
        net = SDMUniPSNet(output=output)
    ours = {k: tuple(v.shape) for k, v in net.state_dict().items()}
    assert list(ours) == list(spec)
    assert ours == spec
    assert sum(p.numel() for p in net.parameters()) == {"normal": 62_753_711, "brdf": 62_976_436}[output]


def test_filter_strips_data_parallel_prefix():
    sd = {"module.image_encoder.backbone.backbone.0.downsample_layers.0.0.weight": torch.zeros(1),
          "module.glc_upsample.comm.enc.0.mab.fc_q.weight": torch.zeros(1)}
    assert set(filter_sdm_unips({"state_dict": sd})) == {k[len("module."):] for k in sd}
    with pytest.raises(CheckpointError, match="not an SDM-UniPS checkpoint"):
        filter_sdm_unips({"aggregator.camera_token": torch.zeros(1)})


def test_an_sdm_unips_checkpoint_is_named_as_such_by_geoprior_and_not_loaded_as_geounips(tmp_path):
    """SDM-UniPS's nml.pytmodel (DataParallel keys, builder.py) shares GeoUniPS's decoder names: its image_encoder.*
    tells it apart, and GeoUniPS.from_pretrained names the loader to use."""
    from geoprior.checkpoint import read_weights_file
    from geoprior.models import GeoUniPS
    from geoprior.models.sidecar import identify_weights

    with torch.device("meta"):
        keys = list(SDMUniPSNet().state_dict())
    torch.save({f"module.{k}": torch.zeros(1) for k in keys}, tmp_path / "nml.pytmodel")
    assert identify_weights(read_weights_file(tmp_path / "nml.pytmodel")).name == "sdm-unips"
    with pytest.raises(CheckpointError, match="nml.pytmodel: this is an SDM-UniPS checkpoint, not a GeoUniPS "
                                              "checkpoint; .*load_sdm_unips"):
        GeoUniPS.from_pretrained(tmp_path / "nml.pytmodel")


@pytest.fixture(scope="module")
def net() -> SDMUniPSNet:
    torch.manual_seed(0)
    return SDMUniPSNet(pixel_samples=48).eval()


@pytest.fixture(scope="module")
def inputs() -> tuple:
    g = torch.Generator().manual_seed(2)
    imgs = torch.rand(1, 3, RES, RES, 3, generator=g) + 0.1
    M = torch.zeros(1, 1, RES, RES)
    M[..., 24:34, 26:36] = 1
    return imgs, M, torch.tensor([[3]]), torch.tensor([[RES]]), torch.tensor([[CANON]])


def _normals(model, inputs) -> torch.Tensor:
    return model(*inputs, generator=torch.Generator().manual_seed(3))[0]


@pytest.mark.parametrize("widen_aggregation", [False, True])
def test_graft_is_bit_exact_at_init(net, branch, inputs, widen_aggregation):
    """Against the host exactly as the user has it (trainable flags, eval, no_grad)."""
    assert all(p.requires_grad for p in net.parameters())
    grafted = graft(net, branch, geometry_resolution=GEO_RES, widen_aggregation=widen_aggregation).eval()
    assert isinstance(grafted, GraftedSDMUniPS)
    assert grafted.host.glc_upsample.comm.enc[0].mab.fc_q.in_features == 259 + branch.out_channels
    with torch.no_grad():
        ref, out = net(*inputs, generator=torch.Generator().manual_seed(3)), grafted(
            *inputs, generator=torch.Generator().manual_seed(3))
    assert len(out) == len(ref) == 4
    for a, b in zip(ref, out):
        assert torch.equal(a, b)  # split LayerNorm + split-sum projections: bit-exact
    assert net.glc_upsample.comm.enc[0].mab.fc_q.in_features == 259  # the original is untouched


SMALL = dict(depths=(1, 1, 1, 1), dims=(16, 32, 64, 128))  # a reduced encoder keeps the file (and bf16) small


@pytest.mark.parametrize("widen_aggregation", [False, True])
def test_graft_is_bit_exact_bfloat16_channels_last(branch, widen_aggregation):
    """A host run channels-last in bf16: its GLC arrives channels-last and stays so through the graft."""
    torch.manual_seed(4)
    host = SDMUniPSNet(pixel_samples=48, **SMALL).eval().to(torch.bfloat16, memory_format=torch.channels_last)
    grafted = graft(host, branch, geometry_resolution=GEO_RES, widen_aggregation=widen_aggregation).eval()
    glcs = []
    host.image_encoder.register_forward_hook(lambda m, a, out: glcs.append(out))
    grafted.host.image_encoder.register_forward_hook(lambda m, a, out: glcs.append(out))  # after the graft's hook
    g = torch.Generator().manual_seed(2)
    imgs = (torch.rand(1, 3, CANON, CANON, 3, generator=g) + 0.1).to(torch.bfloat16)
    M = torch.zeros(1, 1, CANON, CANON, dtype=torch.bfloat16)
    M[..., 10:20, 12:22] = 1
    args = (imgs, M, torch.tensor([[3]]), torch.tensor([[CANON]]), torch.tensor([[CANON]]))
    with torch.no_grad():
        ref = host(*args, generator=torch.Generator().manual_seed(3))
        out = grafted(*args, generator=torch.Generator().manual_seed(3))
    assert ref[0].dtype == torch.bfloat16 and all(torch.equal(a, b) for a, b in zip(ref, out))
    assert glcs[0].is_contiguous(memory_format=torch.channels_last) and not glcs[0].is_contiguous()
    assert glcs[1].dtype == torch.bfloat16 and glcs[1].shape[1] == 256 + branch.out_channels
    assert glcs[1].is_contiguous(memory_format=torch.channels_last)


def test_training_step_freezing_and_frozen_geometry(net, branch, inputs):
    grafted = graft(net, branch, geometry_resolution=GEO_RES, widen_aggregation=True)
    assert flags(grafted.host) == {**flags(net), **{n: True for n in flags(grafted.host) if n.endswith("_extra")}}
    check_freezing_policy(grafted, flags(net))
    check_training_step(grafted, lambda m: _normals(m, inputs))


def test_trainable_baseline_policy(branch):
    torch.manual_seed(4)
    net = SDMUniPSNet(pixel_samples=48, **SMALL)
    grafted = graft(net, branch, geometry_resolution=GEO_RES, train_baseline=True)
    check_freezing_policy(grafted, flags(net))
    assert not any(p.requires_grad for p in grafted.geometry.parameters())
    grafted.set_trainable(baseline=False, projector=True)
    check_freezing_policy(grafted, flags(net))
    grafted.train()
    grafted.set_trainable(baseline=True)  # while training: applied at once
    assert all(p.requires_grad for p in grafted.host.parameters())
    user_frozen = copy.deepcopy(net).requires_grad_(False)  # a host the user froze keeps its flags in eval mode
    check_freezing_policy(graft(user_frozen, branch, geometry_resolution=GEO_RES), flags(user_frozen))


def test_save_reload_and_baseline_checkpoint(branch, inputs, tmp_path):
    torch.manual_seed(4)
    net = SDMUniPSNet(pixel_samples=48, **SMALL).eval()
    grafted = graft(net, branch, geometry_resolution=GEO_RES, widen_aggregation=True)
    with torch.no_grad():
        for p in grafted.new_parameters():
            p.normal_(std=0.05)  # as if trained
        expected = _normals(grafted.eval(), inputs)
    path = save_grafted(grafted, tmp_path / "grafted.safetensors")
    torch.manual_seed(10)
    other = graft(SDMUniPSNet(pixel_samples=48, **SMALL), GeometryBranch.from_preset("micro"),
                  geometry_resolution=GEO_RES, widen_aggregation=True, inplace=True)
    load_grafted(other, path)
    with torch.no_grad():
        assert torch.equal(_normals(other.eval(), inputs), expected)

    # the baseline's own checkpoint (DataParallel keys) loads into a fresh graft; the new tensors stay zero
    fresh = graft(SDMUniPSNet(pixel_samples=48, **SMALL), branch, geometry_resolution=GEO_RES, inplace=True).eval()
    load_sdm_unips(fresh, {f"module.{k}": v for k, v in net.state_dict().items()})
    with torch.no_grad():
        assert torch.equal(_normals(fresh, inputs), net(*inputs, generator=torch.Generator().manual_seed(3))[0])
    with pytest.raises(CheckpointError, match=r"mis-shaped \(1\): regressor\.prediction_normal\.regression\.2\.bias"):
        bad = dict(net.state_dict())
        bad["regressor.prediction_normal.regression.2.bias"] = torch.zeros(4)
        load_sdm_unips(fresh, bad)


def _structure(net: torch.nn.Module) -> list[tuple[str, str, int]]:
    """(name, class, id) of every submodule, and its hooks, to see that nothing was swapped or added."""
    return [(name, type(m).__name__, id(m), len(m._forward_hooks) + len(m._forward_pre_hooks))
            for name, m in net.named_modules()]


@pytest.mark.parametrize("failure", ["resolution", "aggregation block"])
def test_failed_inplace_graft_leaves_the_host_as_it_was(branch, inputs, failure):
    """Validation before change: a graft that fails (a bad option, or a layer that cannot be widened after
    another one was) leaves the caller's network exactly as it was, and it still computes the same normals."""
    torch.manual_seed(0)
    host = SDMUniPSNet(pixel_samples=48, **SMALL).eval()
    with torch.no_grad():
        before = _normals(host, inputs)
    structure, state = _structure(host), {k: v.clone() for k, v in host.state_dict().items()}
    options = dict(geometry_resolution=GEO_RES, widen_aggregation=True, inplace=True)
    if failure == "resolution":
        options["geometry_resolution"] = 50  # not a multiple of 14
        match = "multiples of the patch size"
    else:  # the upsampling block can be widened, the aggregation block's ln0 cannot
        host.glc_aggregation.aggregation.enc[0].mab.ln0 = torch.nn.BatchNorm1d(4)
        structure, state = _structure(host), {k: v.clone() for k, v in host.state_dict().items()}
        match = "ln0 should be nn.LayerNorm"
    with pytest.raises((ValueError, TypeError), match=match):
        graft(host, branch, **options)
    assert _structure(host) == structure
    assert host.glc_upsample.comm.enc[0].mab.fc_q.in_features == 259
    after = host.state_dict()
    assert list(after) == list(state) and all(torch.equal(after[k], state[k]) for k in state)
    if failure == "resolution":
        with torch.no_grad():
            assert torch.equal(_normals(host, inputs), before)

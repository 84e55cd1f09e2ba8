"""LINO-UniPS: the graft on the stand-in (real decoder anatomy and keys, stand-in encoder mirroring upstream's
dtype, memory layout and numpy-RNG pixel sampling)."""
from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from adapters_util import check_freezing_policy, check_training_step, flags, read_key_listing

from geoprior.checkpoint import CheckpointError
from geoprior_adapters import load_grafted, save_grafted
from geoprior_adapters.lino_unips import DECODER_PREFIXES, filter_lino_unips, graft, load_lino_unips
from geoprior_adapters.testing import LinoUniPSStandIn

RES, PATCH, GEO = 24, 12, 28  # 2x2 polyphase sub-images of 12² (canonical 6); geometry at 28 = 2 x 14 patches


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
    return LinoUniPSStandIn(pixel_samples=16, patch_size=PATCH).eval()  # parameters left trainable, as upstream


def _batch(res: int, dtype=torch.float32) -> dict:
    g = torch.Generator().manual_seed(2)
    imgs = torch.rand(1, 3, res, res, 3, generator=g) + 0.1
    M = torch.zeros(1, 1, res, res)
    M[..., res // 2 - 5 : res // 2 + 5, res // 2 - 4 : res // 2 + 6] = 1
    return {"imgs": imgs.to(dtype), "mask": M.to(dtype)}


def _run(model, batch, seed: int = 3) -> torch.Tensor:
    np.random.seed(seed)  # upstream (and the stand-in) permute pixels with the global numpy RNG
    return model(batch)


def test_stand_in_mirrors_upstream(net):
    """bf16 + channels-last GLC from the encoder; numpy-RNG pixel sets (same seed, same output); trainable."""
    assert all(p.requires_grad for p in net.parameters())
    h = copy.deepcopy(net).to(torch.bfloat16)
    batch = _batch(PATCH, torch.bfloat16)
    glc, _ = h.image_encoder(batch["imgs"][0].permute(3, 0, 1, 2), np.array([3]), PATCH // 2)
    assert glc.dtype == torch.bfloat16 and glc.shape == (3, 256, PATCH, PATCH)
    assert glc.is_contiguous(memory_format=torch.channels_last) and not glc.is_contiguous()
    with torch.no_grad():
        a, b, c = _run(h, batch), _run(h, batch), _run(h, batch, seed=4)
    assert a.dtype == torch.bfloat16 and torch.equal(a, b)
    assert not torch.equal(a, c)  # 100 pixels in 7 sets of <= 16: the split depends on the numpy seed


@pytest.mark.parametrize("widen_aggregation", [False, True])
def test_graft_is_bit_exact_at_init_float32(net, branch, widen_aggregation):
    """Against the host exactly as the user has it (trainable flags, eval, no_grad), 2x2 sub-images."""
    before = flags(net)
    grafted = graft(net, branch, geometry_resolution=GEO, widen_aggregation=widen_aggregation).eval()
    C = branch.out_channels
    assert grafted.host.glc_upsample.comm.enc[0].mab.fc_q.in_features == 256 + C
    assert grafted.host.glc_aggregation.aggregation.enc[0].mab.fc_q.in_features == 256 + C * widen_aggregation
    batch = _batch(RES)
    with torch.no_grad():
        ref, out = _run(net, batch), _run(grafted, batch)
    assert out.shape == ref.shape == (1, 3, RES, RES)
    assert torch.equal(ref, out)
    assert flags(grafted.host) == {**before, **{n: True for n in flags(grafted.host) if n.endswith("_extra")}}


@pytest.mark.parametrize("widen_aggregation", [False, True])
def test_graft_is_bit_exact_at_init_bfloat16_channels_last(net, branch, widen_aggregation):
    """Upstream's precision and layout: the widened GLC stays bf16 and channels-last, so the depthwise
    smoothing takes the host's kernel and the normals are bit-identical."""
    host = copy.deepcopy(net).to(torch.bfloat16)
    grafted = graft(host, branch, geometry_resolution=GEO, widen_aggregation=widen_aggregation).eval()
    seen = []
    grafted.host.image_encoder.register_forward_hook(lambda m, a, out: seen.append(out[0]))  # after the graft's
    batch = _batch(PATCH, torch.bfloat16)
    with torch.no_grad():
        ref, out = _run(host, batch), _run(grafted, batch)
    assert out.dtype == torch.bfloat16 and torch.equal(ref, out)
    glc = seen[0]
    assert glc.dtype == torch.bfloat16 and glc.shape[1] == 256 + branch.out_channels
    assert glc.is_contiguous(memory_format=torch.channels_last)


def test_training_step_freezing_and_frozen_geometry(net, branch):
    grafted = graft(net, branch, geometry_resolution=GEO, widen_aggregation=True)
    check_freezing_policy(grafted, flags(net))
    check_training_step(grafted, lambda m: _run(m, _batch(PATCH)))
    assert flags(grafted.eval().host) == {**flags(net),
                                          **{n: True for n in flags(grafted.host) if n.endswith("_extra")}}


def test_save_reload(net, branch, tmp_path):
    grafted = graft(net, branch, geometry_resolution=GEO)
    batch = _batch(PATCH)
    with torch.no_grad():
        for p in grafted.new_parameters():
            p.normal_(std=0.05)
        expected = _run(grafted.eval(), batch)
    path = save_grafted(grafted, tmp_path / "lino.safetensors", include_geometry=False)
    torch.manual_seed(10)
    other = graft(LinoUniPSStandIn(pixel_samples=16, patch_size=PATCH), branch, geometry_resolution=GEO, inplace=True)
    load_grafted(other, path)
    with torch.no_grad():
        assert torch.equal(_run(other.eval(), batch), expected)


def _lino_pth(net) -> dict[str, torch.Tensor]:
    """A state dict in the ``lino.pth`` layout: LiNo_UniPS keys (the decoder's are the stand-in's, by the spec
    listing) including real encoder keys, which the stand-in skips."""
    sd = {k: v.clone() for k, v in net.state_dict().items() if k.startswith(DECODER_PREFIXES)}
    sd["image_encoder.backbone.aggregator.camera_token"] = torch.zeros(1, 2, 1, 384)
    sd["image_encoder.backbone.aggregator.patch_embed.cls_token"] = torch.zeros(1, 1, 384)
    return sd


def test_lino_pth_layouts_load_strictly(net, branch, tmp_path):
    sd = _lino_pth(net)
    plain, lightning, parallel = tmp_path / "lino.pth", tmp_path / "lino.ckpt", tmp_path / "dp.pth"
    torch.save(sd, plain)  # Hugging Face houyuanchen/lino: a plain LiNo_UniPS state dict
    torch.save({"state_dict": {**sd, "test_mae.mean_value": torch.zeros(())}}, lightning)
    torch.save({f"module.{k}": v for k, v in sd.items()}, parallel)
    batch = _batch(PATCH)
    with torch.no_grad():
        ref = _run(net, batch)
    for path in (plain, lightning, parallel):
        torch.manual_seed(11)
        fresh = graft(LinoUniPSStandIn(pixel_samples=16, patch_size=PATCH), branch, geometry_resolution=GEO,
                      inplace=True)
        encoder = {k: v.clone() for k, v in fresh.host.image_encoder.state_dict().items()}
        load_lino_unips(fresh, path)
        for k, v in sd.items():
            if k.startswith(DECODER_PREFIXES):
                assert torch.equal(fresh.host.state_dict()[k], v), (path.name, k)
        assert all(torch.equal(v, fresh.host.image_encoder.state_dict()[k]) for k, v in encoder.items())
    fresh.host.image_encoder.load_state_dict(net.image_encoder.state_dict())
    with torch.no_grad():
        assert torch.equal(_run(fresh.eval(), batch), ref)  # new tensors still zero: the baseline's output
    plain_net = load_lino_unips(LinoUniPSStandIn(pixel_samples=16, patch_size=PATCH), plain)
    assert torch.equal(plain_net.regressor.prediction_normal.out_layer.weight,
                       net.regressor.prediction_normal.out_layer.weight)


def test_a_lino_pth_is_named_as_such_by_geoprior_and_not_loaded_as_geounips(net, tmp_path):
    """LINO-UniPS shares GeoUniPS's decoder names (glc_upsample, regressor, img_embedding): its image_encoder.*
    tells it apart, in every layout, and GeoUniPS.from_pretrained names the loader to use."""
    from geoprior.checkpoint import read_weights_file
    from geoprior.models import GeoUniPS
    from geoprior.models.sidecar import identify_weights

    sd = _lino_pth(net)
    lightning = {"state_dict": {**sd, "test_mae.mean_value": torch.zeros(())}}
    for name, obj in (("plain.pth", sd), ("lightning.ckpt", lightning),
                      ("parallel.pth", {f"module.{k}": v for k, v in sd.items()})):
        torch.save(obj, tmp_path / name)
        assert identify_weights(read_weights_file(tmp_path / name)).name == "lino-unips", name
        with pytest.raises(CheckpointError, match=f"{name}: this is a LINO-UniPS checkpoint, not a GeoUniPS "
                                                  "checkpoint; .*load_lino_unips"):
            GeoUniPS.from_pretrained(tmp_path / name)


def test_lino_pth_key_problems_are_named(net, branch):
    sd = _lino_pth(net)
    fresh = graft(LinoUniPSStandIn(pixel_samples=16, patch_size=PATCH), branch, geometry_resolution=GEO,
                  inplace=True)
    missing = {k: v for k, v in sd.items() if k != "regressor.prediction_normal.out_layer.bias"}
    with pytest.raises(CheckpointError, match=r"missing \(1\): regressor\.prediction_normal\.out_layer\.bias"):
        load_lino_unips(fresh, missing)
    with pytest.raises(CheckpointError, match=r"unexpected \(1\): glc_upsample\.comm\.enc\.9\.mab\.fc_q\.weight"):
        load_lino_unips(fresh, {**sd, "glc_upsample.comm.enc.9.mab.fc_q.weight": torch.zeros(1)})
    with pytest.raises(CheckpointError, match=r"mis-shaped \(1\): img_embedding\.2\.bias: file \[7\] vs model \[256\]"):
        load_lino_unips(fresh, {**sd, "img_embedding.2.bias": torch.zeros(7)})
    with pytest.raises(CheckpointError, match="graft's own tensors"):
        load_lino_unips(fresh, {**sd, "glc_upsample.comm.enc.0.mab.fc_q.weight_extra": torch.zeros(1)})
    # the real LiNo_UniPS takes every key, the encoder's too: the stand-in's encoder keys are then missing
    with pytest.raises(CheckpointError, match=r"(?s)missing \(\d+\): image_encoder\.stem\.weight.*"
                                              r"unexpected \(2\): image_encoder\.backbone\.aggregator\.camera_token"):
        load_lino_unips(fresh, sd, skip_encoder=False)
    with pytest.raises(CheckpointError, match="not a LINO-UniPS checkpoint"):
        filter_lino_unips({"output_block.weight": torch.zeros(1)})

"""One copy of the weights: parameters built on meta take the checkpoint's tensors (values, dtype, flags, buffers)."""
from __future__ import annotations

import pytest
import torch
from torch import nn

from geoprior import CheckpointError, GeometryBranch, GeoUniPS
from geoprior.checkpoint import assign_state_dict, load_strict, parameters_on_meta, read_state_dict, save_safetensors
from geoprior_adapters.lino_unips import load_lino_unips
from geoprior_adapters.sdm_unips import SDMUniPSNet, load_sdm_unips
from geoprior_adapters.testing import LinoUniPSStandIn


@pytest.fixture(scope="module")
def micro() -> GeoUniPS:
    torch.manual_seed(0)
    return GeoUniPS.from_preset("micro").eval()


def _inputs():
    gen = torch.Generator().manual_seed(0)
    return torch.rand(1, 2, 3, 28, 28, generator=gen), None


def test_from_pretrained_assigns_the_files_tensors(micro, tmp_path):
    torch.save({"module." + k: v for k, v in micro.state_dict().items()}, tmp_path / "ckpt.pytmodel")
    save_safetensors(micro, tmp_path / "ckpt.safetensors")
    torch.save(micro.state_dict(), tmp_path / "legacy.pt", _use_new_zipfile_serialization=False)  # cannot be mapped
    expected = micro.state_dict()
    for name in ("ckpt.pytmodel", "ckpt.safetensors", "legacy.pt"):
        loaded = GeoUniPS.from_pretrained(tmp_path / name, "micro")
        assert not any(t.is_meta for t in (*loaded.parameters(), *loaded.buffers())), name
        state = loaded.state_dict()  # every tensor, exactly (one forward below shows it is the same network)
        assert state.keys() == expected.keys() and all(torch.equal(state[k], expected[k]) for k in expected), name
        assert not loaded.training and not loaded.geometry.backbone.training
        assert all(not p.requires_grad for p in loaded.geometry.backbone.parameters())  # frozen flags kept
        assert all(p.requires_grad for p in loaded.light.parameters())
        assert all(isinstance(p, nn.Parameter) for p in loaded.parameters())
    images, mask = _inputs()
    assert torch.equal(loaded(images, mask, generator=1), micro(images, mask, generator=1))


def test_target_dtype_converts_each_tensor_from_the_file(micro, tmp_path):
    save_safetensors(micro, tmp_path / "ckpt.safetensors")
    half = GeoUniPS.from_pretrained(tmp_path / "ckpt.safetensors", "micro", dtype=torch.bfloat16)
    assert {p.dtype for p in half.parameters()} == {torch.bfloat16}
    expected = {k: v.to(torch.bfloat16) for k, v in micro.state_dict().items()}
    assert all(torch.equal(v, expected[k]) for k, v in half.state_dict().items())
    # a bf16 file loads into the default dtype unless asked otherwise (the module's dtype wins, as before)
    save_safetensors(half, tmp_path / "half.safetensors")
    back = GeoUniPS.from_pretrained(tmp_path / "half.safetensors", "micro")
    assert {p.dtype for p in back.parameters()} == {torch.float32}


def test_from_vggt_reads_the_aggregator_onto_a_meta_backbone(tmp_path):
    torch.manual_seed(2)
    src = GeometryBranch.from_preset("micro")
    sd = {"aggregator." + k: v for k, v in src.backbone.state_dict().items()}
    sd["track_head.fnet.weight"] = torch.zeros(7)
    torch.save(sd, tmp_path / "model.pt")
    branch = GeometryBranch.from_vggt(tmp_path / "model.pt", preset="micro", dtype=torch.bfloat16)
    assert {p.dtype for p in branch.parameters()} == {torch.bfloat16}
    for k, v in src.backbone.state_dict().items():
        assert torch.equal(branch.backbone.state_dict()[k], v.to(torch.bfloat16)), k
    assert all(not p.requires_grad for p in branch.backbone.parameters())
    assert all(p.requires_grad and not p.is_meta for p in branch.projector.parameters())  # fresh projector


class _Standardise(nn.Module):
    """A layer with non-persistent constants made in __init__ (ImageNet mean / std) and a persistent buffer."""

    def __init__(self) -> None:
        super().__init__()
        self.proj = nn.Linear(3, 4)
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]), persistent=False)
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]), persistent=False)
        self.register_buffer("steps", torch.zeros((), dtype=torch.int64))

    def forward(self, x):
        return self.proj((x - self.mean) / self.std)


def test_non_persistent_buffers_survive_meta_construction(tmp_path):
    torch.manual_seed(3)
    real = _Standardise()
    real.steps.fill_(7)
    save_safetensors(real, tmp_path / "s.safetensors")
    with parameters_on_meta():
        shell = _Standardise()
    assert shell.proj.weight.is_meta and not shell.mean.is_meta  # only parameters lack storage
    load_strict(shell, read_state_dict(tmp_path / "s.safetensors"), dtype=torch.float64)
    assert torch.equal(shell.mean, real.mean) and torch.equal(shell.std, real.std)
    assert shell.steps.dtype == torch.int64 and int(shell.steps) == 7  # integer tensors keep their dtype
    assert shell.proj.weight.dtype == torch.float64
    x = torch.rand(5, 3)
    assert torch.allclose(shell.double()(x.double()), real(x).double(), atol=1e-6)
    assert nn.Module.register_parameter.__name__ == "register_parameter"  # restored after the block


def test_strict_checks_and_leftovers_still_raise(micro, tmp_path):
    sd = dict(micro.state_dict())
    sd.pop("regressor.prediction_normal.regression.2.bias")
    with parameters_on_meta():
        shell = GeoUniPS.from_preset("micro")
    with pytest.raises(CheckpointError, match="missing.*regressor.prediction_normal.regression.2.bias"):
        load_strict(shell, sd)
    with pytest.raises(CheckpointError, match="(?s)left without weights.*proj.bias"):
        with parameters_on_meta():
            layer = _Standardise()
        assign_state_dict(layer, {"proj.weight": torch.zeros(4, 3)})
    with pytest.raises(ValueError, match="parameters_on_meta"):
        load_strict(GeoUniPS.from_preset("micro"), micro.state_dict(), dtype=torch.bfloat16)
    with pytest.raises(RuntimeError):
        with parameters_on_meta():
            raise RuntimeError("boom")
    assert not nn.Linear(2, 2).weight.is_meta  # the patch is gone even after an error


def test_adapter_loaders_fill_meta_hosts(tmp_path):
    torch.manual_seed(4)
    net = SDMUniPSNet(pixel_samples=48, depths=(1, 1, 1, 1), dims=(16, 32, 64, 128)).eval()
    torch.save({"module." + k: v for k, v in net.state_dict().items()}, tmp_path / "nml.pytmodel")
    with parameters_on_meta():
        shell = SDMUniPSNet(pixel_samples=48, depths=(1, 1, 1, 1), dims=(16, 32, 64, 128))
    load_sdm_unips(shell, tmp_path)  # a folder holding one checkpoint
    assert all(torch.equal(v, net.state_dict()[k]) for k, v in shell.state_dict().items())
    # LINO's stand-in keeps its own encoder, so a meta-built stand-in cannot be filled from the file alone
    stand_in = LinoUniPSStandIn(pixel_samples=32)
    lino = {"state_dict": {k: v for k, v in stand_in.state_dict().items()}}
    torch.save(lino, tmp_path / "lino.pth")
    with parameters_on_meta():
        meta_stand_in = LinoUniPSStandIn(pixel_samples=32)
    with pytest.raises(CheckpointError, match="(?s)left without weights.*image_encoder"):
        load_lino_unips(meta_stand_in, tmp_path / "lino.pth")

"""Every public path on a ``cuda`` device without a GPU: tensors are fake (FakeTensorMode), devices are checked.

FakeTensorMode raises on any mix of devices (a tensor left on the CPU, a ``device=`` forgotten). It cannot
follow data-dependent shapes (``nonzero``): the Predictor draws its pixel chunks on the host, the model takes
explicit ``chunks``, and elsewhere :class:`ReplayIndices` records ``masked_indices`` in a real CPU run and
replays the same indices on the fake device. Random draws are checked by :class:`GeneratorCheck`: every draw
must run on its generator's device. CUDA autocast is switched on as on a bf16 GPU, so the precision policy's
regions really open on the ``cuda`` tensors.
"""
from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from torch._subclasses.fake_tensor import FakeTensorMode
from torch.utils._python_dispatch import TorchDispatchMode

import geoprior.decoder.pixel_decoder as pixel_decoder_module
import geoprior.train.ps as train_ps
from geoprior import GeoUniPS
from geoprior.decoder import split_into_chunks
from geoprior.predict import Predictor
from geoprior.train import (
    TrainConfig,
    TrainingStep,
    build_optimizer,
    build_scheduler,
    gather_targets,
    sample_pixels,
)
from geoprior.train.losses import normal_mse_loss

CUDA = torch.device("cuda", 0)


class GeneratorCheck(TorchDispatchMode):
    """Records every random draw that names a generator and whether it ran on the generator's device."""

    def __init__(self) -> None:
        super().__init__()
        self.draws: list[tuple[str, torch.device, torch.device]] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        gen = kwargs.get("generator")
        if isinstance(gen, torch.Generator):
            first = out[0] if isinstance(out, (tuple, list)) else out
            self.draws.append((str(func), gen.device, first.device))
        return out

    @property
    def mismatched(self) -> list[tuple[str, torch.device, torch.device]]:
        return [d for d in self.draws if d[1].type != d[2].type]


class ReplayIndices:
    """``masked_indices`` (a ``nonzero``) has no fake implementation: record its results in a real run, then
    replay them in the same order, moved to the device of the mask they are asked for."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch, *modules) -> None:
        self.monkeypatch, self.modules, self.calls = monkeypatch, modules, []
        self.original = {m: m.masked_indices for m in modules}

    def record(self) -> None:
        for m in self.modules:
            fn = self.original[m]
            self.monkeypatch.setattr(m, "masked_indices",
                                     lambda mask, fn=fn: self.calls.append(fn(mask)) or self.calls[-1])

    def replay(self) -> None:
        def replayed(mask):
            assert self.calls, "more masked_indices calls on the fake device than in the recorded run"
            return self.calls.pop(0).to(mask.device)
        for m in self.modules:
            self.monkeypatch.setattr(m, "masked_indices", replayed)


class FakeCuda:
    """``with FakeCuda():`` fake tensors, a generator check, and CUDA bf16 autocast allowed as on a GPU."""

    def __init__(self) -> None:
        self.mode, self.check = FakeTensorMode(allow_non_fake_inputs=True), GeneratorCheck()

    def __enter__(self) -> "FakeCuda":
        self.mode.__enter__()
        self.check.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self.check.__exit__(*exc)
        self.mode.__exit__(*exc)


@pytest.fixture
def fake_cuda(monkeypatch):
    monkeypatch.setattr(torch.cuda.amp.common, "amp_definitely_not_available", lambda: False)
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda *a, **k: True)
    fake = FakeCuda()
    yield fake
    assert not fake.check.mismatched, fake.check.mismatched


@pytest.fixture(scope="module")
def micro() -> GeoUniPS:
    torch.manual_seed(0)
    return GeoUniPS.from_preset("micro").eval()


def _inputs(B=1, K=3, S=48):
    g = torch.Generator().manual_seed(0)
    mask = torch.zeros(B, 1, S, S)
    mask[..., 6:40, 8:44] = 1
    return torch.rand(B, K, 3, S, S, generator=g), mask


def _stage_dtypes(model: GeoUniPS) -> tuple[dict, list]:
    seen: dict[str, torch.dtype] = {}

    def hook(path):
        def record(_module, _args, out) -> None:
            seen.setdefault(path, out.dtype)
        return record
    paths = tuple(EXPECTED_DTYPES["fp32"])
    return seen, [model.get_submodule(p).register_forward_hook(hook(p)) for p in paths]


_BF16 = torch.bfloat16
_GEO, _LIGHT = "geometry.backbone.frame_blocks.0.attn.qkv", "light.backbone.frame_blocks.0.attn.qkv"
EXPECTED_DTYPES = {  # output dtype of a product in each stage under each mode (autocast on the tensors' device)
    "fp32": {_GEO: torch.float32, _LIGHT: torch.float32, "decoder.glc_aggregation": torch.float32,
             "decoder.regressor.comm": torch.float32},
    "mixed": {_GEO: _BF16, _LIGHT: _BF16, "decoder.glc_aggregation": torch.float32,
              "decoder.regressor.comm": torch.float32},
    "bf16": {_GEO: _BF16, _LIGHT: _BF16, "decoder.glc_aggregation": _BF16, "decoder.regressor.comm": _BF16},
}


@pytest.mark.parametrize("precision", ["fp32", "mixed", "bf16"])
def test_geounips_encode_decode_forward(micro, fake_cuda, precision):
    images, mask = _inputs(B=2)
    model = copy.deepcopy(micro)
    chunks = [[torch.arange(0, 48 * 48, 3), torch.arange(1, 48 * 48, 3)]] * 2
    seen, hooks = _stage_dtypes(model)
    with fake_cuda, torch.no_grad():
        model = model.to(CUDA)
        x, m = images.to(CUDA), mask.to(CUDA)
        glc = model.encode(x, m, precision=precision)
        assert glc.device == CUDA and glc.shape == (2, 3, 32, 64, 64) and glc.dtype == torch.float32
        out = model.decode(glc, x, m, chunks=chunks, precision=precision)
        assert out.device == CUDA and out.shape == (2, 3, 48, 48) and out.dtype == torch.float32
        if precision == "fp32":
            assert model(x, m, chunks=chunks).device == CUDA
    for h in hooks:
        h.remove()
    assert seen == EXPECTED_DTYPES[precision]


def test_geounips_random_split_with_replayed_indices(micro, monkeypatch):
    """The decoder's own random split (mask -> indices -> seeded permutation -> chunks) on the fake device."""
    images, mask = _inputs(B=2)
    replay = ReplayIndices(monkeypatch, pixel_decoder_module)
    replay.record()
    with torch.no_grad():
        micro(images, mask, pixel_samples=800, generator=1)  # real CPU run: records 2 index sets
    assert len(replay.calls) == 2
    replay.replay()
    model = copy.deepcopy(micro)
    check = GeneratorCheck()
    with FakeTensorMode(allow_non_fake_inputs=True), check, torch.no_grad():
        model = model.to(CUDA)
        out = model(images.to(CUDA), mask.to(CUDA), pixel_samples=800, generator=1)
        assert out.device == CUDA and out.shape == (2, 3, 48, 48)
    assert not replay.calls
    assert len(check.draws) == 2 and not check.mismatched  # one CPU permutation per stack


@pytest.mark.parametrize("scalable", [False, True])
# the Predictor's weights key reads each tensor's data pointer, as it must on a GPU; a fake tensor warns on it
@pytest.mark.filterwarnings("ignore:Accessing the data pointer of FakeTensor:UserWarning")
def test_predictor_on_cuda(micro, fake_cuda, scalable):
    rng = np.random.default_rng(0)
    stack = rng.uniform(0.1, 1.0, (3, 70, 70, 3)).astype(np.float32)
    mask = np.zeros((70, 70), bool)
    mask[4:66, 3:67] = True
    model = copy.deepcopy(micro)
    with fake_cuda:
        model = model.to(CUDA)
        predictor = Predictor(model, max_res=64, tile_size=32, scalable=scalable, pixel_samples=5000,
                              precision="mixed")
        assert predictor.device == CUDA and predictor.precision.name == "mixed"
        predictor.set_images(stack, mask)
        normals = predictor.predict_grid(seed=0)
        assert normals.device == CUDA and normals.shape == (1, 3, 64, 64) and normals.dtype == torch.float32
    assert predictor._last_tiles == (4 if scalable else 1)
    assert len(fake_cuda.check.draws) == predictor._last_tiles  # one host permutation per tile


# without the fake_cuda fixture's patches autocast on "cuda" disables itself with a warning: this test checks
# devices, the precision modes are checked by test_geounips_encode_decode_forward
@pytest.mark.filterwarnings("ignore:CUDA is not available or torch_xla is imported:UserWarning")
def test_training_step_and_optimizer_on_cuda(micro, monkeypatch):
    """TrainingStep forward + loss with autograd on the fake device (pixel samples drawn first, on the host),
    then the optimiser and scheduler step. The backward itself needs a CUDA runtime (the autograd engine
    asks the driver for a context), so the gradients are assigned: same shapes and devices as a backward's."""
    g = torch.Generator().manual_seed(1)
    images, mask = torch.rand(2, 3, 3, 32, 32, generator=g), torch.ones(2, 1, 32, 32)
    normal = torch.nn.functional.normalize(torch.randn(2, 3, 32, 32, generator=g), dim=1)
    ids = torch.stack([sample_pixels(mask[i, 0], 64, torch.Generator().manual_seed(i)) for i in range(2)])
    cfg = TrainConfig(data=("unused",), out="unused", preset="micro", precision="mixed")
    model = copy.deepcopy(micro)
    model.precision = cfg.precision
    with FakeTensorMode(allow_non_fake_inputs=True):
        model = model.to(CUDA)
        step = TrainingStep(model).train()
        optimizer = build_optimizer(model, cfg)
        scheduler = build_scheduler(optimizer, cfg, steps_per_epoch=10)
        outputs = step(images.to(CUDA), mask.to(CUDA), ids.to(CUDA))
        loss, _ = normal_mse_loss(outputs, gather_targets(normal.to(CUDA), ids.to(CUDA)))
        assert loss.device == CUDA and loss.requires_grad and loss.grad_fn is not None
        trainable = [p for p in model.parameters() if p.requires_grad]
        assert all(not p.requires_grad for p in model.geometry.backbone.parameters())
        for p in trainable:
            p.grad = torch.ones_like(p)
        optimizer.step()
        scheduler.step()
        state = optimizer.state[trainable[0]]
        assert state["exp_avg"].device == CUDA and state["exp_avg_sq"].device == CUDA


def test_every_draw_uses_its_generators_device(monkeypatch):
    """With CUDA as the default device (``torch.set_default_device``), the pixel split and the training
    sampler still draw on their (CPU) generator's device and move the result; a draw that does not is caught."""
    g = torch.Generator().manual_seed(0)
    real_mask = torch.zeros(32, 32)
    real_mask[3:20, 5:30] = 1
    replay = ReplayIndices(monkeypatch, train_ps)
    replay.record()
    train_ps.masked_indices(real_mask)
    train_ps.masked_indices(real_mask)
    replay.replay()
    check = GeneratorCheck()
    with FakeTensorMode(allow_non_fake_inputs=True), check, torch.device(CUDA):
        ids = torch.arange(1000)
        assert ids.device == CUDA
        chunks = split_into_chunks(ids, 300, g)
        assert len(chunks) == 4 and all(c.device == CUDA for c in chunks)
        mask = real_mask.to(CUDA)
        assert sample_pixels(mask, 100, g).device == CUDA  # without replacement: randperm
        assert sample_pixels(mask, 10_000, g).device == CUDA  # with replacement: randint
        assert len(check.draws) == 3 and not check.mismatched
        torch.randperm(10, generator=g)  # the default device (cuda) with a CPU generator: caught
    assert len(check.mismatched) == 1


@pytest.fixture(scope="module")
def geometry():
    from geoprior.branches import GeometryBranch

    torch.manual_seed(0)
    return GeometryBranch.from_preset("micro")


def _devices(out) -> set:
    outs = out.values() if isinstance(out, dict) else out if isinstance(out, (list, tuple)) else [out]
    return {o.device for o in outs if isinstance(o, torch.Tensor)}


def test_uni_msps_graft_on_cuda(geometry, fake_cuda):
    from geoprior_adapters.testing import UniMSPSStandIn
    from geoprior_adapters.uni_msps import graft

    torch.manual_seed(0)
    g = torch.Generator().manual_seed(2)
    mask = torch.ones(1, 1, 32, 32, dtype=torch.bool)
    mask[..., 4:28, 6:30] = False
    images = torch.rand(1, 3, 3, 32, 32, generator=g) + 0.1
    model = graft(UniMSPSStandIn().eval(), copy.deepcopy(geometry), site="up_block3", geometry_resolution=28).eval()
    with fake_cuda, torch.no_grad():
        model = model.to(CUDA)
        assert _devices(model((images.to(CUDA), mask.to(CUDA)))) == {CUDA}


def test_lino_unips_graft_on_cuda(geometry, monkeypatch):
    import numpy as np

    import geoprior_adapters.lino_unips as lino
    from geoprior_adapters.testing import LinoUniPSStandIn

    torch.manual_seed(0)
    g = torch.Generator().manual_seed(2)
    batch = {"imgs": torch.rand(1, 3, 56, 56, 3, generator=g) + 0.1, "mask": torch.zeros(1, 1, 56, 56)}
    batch["mask"][..., 22:32, 24:34] = 1
    model = lino.graft(LinoUniPSStandIn(pixel_samples=32, patch_size=28).eval(), copy.deepcopy(geometry),
                       geometry_resolution=28).eval()
    # The host orders pixels on the host (numpy RNG over mask.cpu().numpy(), as upstream): record that order in a
    # real run, then replay it on the fake device, where a mask has no data to read.
    original, orders = LinoUniPSStandIn._pixel_order, []
    monkeypatch.setattr(LinoUniPSStandIn, "_pixel_order",
                        staticmethod(lambda mask: orders.append(original(mask)) or orders[-1]))
    np.random.seed(3)
    with torch.no_grad():
        model(batch)  # real run: one pixel order per sub-image
    assert orders
    monkeypatch.setattr(LinoUniPSStandIn, "_pixel_order", staticmethod(lambda mask: orders.pop(0)))
    fake = FakeCuda()
    with fake, torch.no_grad():
        model = model.to(CUDA)
        out = model({key: value.to(CUDA) for key, value in batch.items()})
        assert out.device == CUDA and out.shape == (1, 3, 56, 56)
    assert not orders and not fake.check.mismatched


def test_sdm_unips_graft_on_cuda(geometry, monkeypatch):
    import geoprior.baselines.sdm_unips as sdm_base
    from geoprior_adapters.sdm_unips import SDMUniPSNet, graft

    torch.manual_seed(0)
    g = torch.Generator().manual_seed(2)
    images = torch.rand(1, 3, 64, 64, 3, generator=g) + 0.1
    mask = torch.zeros(1, 1, 64, 64)
    mask[..., 24:34, 26:36] = 1
    sizes = ([[3]], [[64]], [[32]])  # nImgArray, decoder and canonical resolution, as host values
    model = graft(SDMUniPSNet(pixel_samples=48).eval(), copy.deepcopy(geometry), geometry_resolution=56).eval()
    replay = ReplayIndices(monkeypatch, sdm_base)
    replay.record()
    with torch.no_grad():
        model(images, mask, *sizes, generator=torch.Generator().manual_seed(3))
    replay.replay()
    fake = FakeCuda()
    with fake, torch.no_grad():
        model = model.to(CUDA)
        out = model(images.to(CUDA), mask.to(CUDA), *sizes, generator=torch.Generator().manual_seed(3))
        assert _devices(out) == {CUDA} and out[0].shape == (1, 3, 64, 64)
    assert not replay.calls and fake.check.draws and not fake.check.mismatched

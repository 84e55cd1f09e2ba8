"""Precision policy: named modes, accuracy bands on the demo model, defaults, and the knob at every seam."""
from __future__ import annotations

import pytest
import torch

import geoprior.precision as precision_module
from geoprior import GeoUniPS
from geoprior.cli import build_parser
from geoprior.models.pretrained import DEMO_WEIGHTS
from geoprior.precision import PrecisionPolicy, default_precision, resolve_precision
from geoprior.predict import Predictor
from geoprior.render.blob import render_blob
from geoprior.train import TrainConfig, build_model


def test_named_policies_and_errors():
    assert PrecisionPolicy.of("fp32").bf16_stages == frozenset()
    assert PrecisionPolicy.of("mixed").bf16_stages == {"geometry", "light"}
    assert PrecisionPolicy.of("bf16").bf16_stages == {"geometry", "light", "decoder", "regressor"}
    assert PrecisionPolicy({"light", "geometry"}).name == "mixed" and PrecisionPolicy({"head"}).name == "custom"
    with pytest.raises(ValueError, match="unknown precision stage"):
        PrecisionPolicy({"softmax"})
    with pytest.raises(ValueError, match="precision must be one of"):
        PrecisionPolicy.of("fp16")


@pytest.fixture(scope="module")
def demo():
    """The shipped demo model (trained weights) and a rendered blob: K = 3, 48²."""
    if not DEMO_WEIGHTS.is_file():
        pytest.skip(f"demo weights {DEMO_WEIGHTS} are absent")
    model = GeoUniPS.from_pretrained(DEMO_WEIGHTS, config="auto")
    scene = render_blob(48, 3, seed=1)
    images = torch.from_numpy(scene.images).permute(0, 3, 1, 2)[None]
    mask = torch.from_numpy(scene.mask).float()[None, None]
    with torch.inference_mode():
        ref = model(images, mask, generator=0)
    return model, images, mask, ref


def _mean_angle(a, b, mask) -> float:
    sel = mask[0, 0] > 0
    a, b = a[0][:, sel].double(), b[0][:, sel].double()
    cos = ((a * b).sum(0) / (a.norm(dim=0) * b.norm(dim=0))).clamp(-1, 1)
    return float(torch.rad2deg(torch.acos(cos)).mean())


def test_fp32_policy_is_the_plain_path(demo):
    model, images, mask, ref = demo
    with torch.inference_mode():
        assert torch.equal(model(images, mask, generator=0, precision="fp32"), ref)
        assert torch.equal(model(images, mask, generator=0, precision=PrecisionPolicy()), ref)


# Bands around the values measured on this input with the shipped demo model (docs/performance.md): mixed 0.13°
# (geometry branch 0.13°, light branch 0.003°), bf16 0.17°, model.to(bfloat16) 0.26°; the upper end of mixed is
# the 0.35°. The lower ends prove that bf16 really ran.
BANDS = {"mixed": (0.03, 0.35), "bf16": (0.04, 0.50)}


@pytest.mark.parametrize("mode", ["mixed", "bf16"])
def test_each_mode_within_its_band(demo, mode):
    model, images, mask, ref = demo
    with torch.inference_mode():
        out = model(images, mask, generator=0, precision=mode)
    assert out.dtype == torch.float32
    lo, hi = BANDS[mode]
    assert lo < _mean_angle(ref, out, mask) < hi


def test_whole_model_cast_keeps_float32_islands(demo):
    """``model.to(bfloat16)``: GLC smoothing, sampling and the unit normalisation still run in float32, the
    normals come back float32; a policy other than fp32 refuses the cast weights."""
    model, images, mask, ref = demo
    import copy

    low = copy.deepcopy(model).to(torch.bfloat16)
    with torch.inference_mode():
        out = low(images.bfloat16(), mask.bfloat16(), generator=0)
    assert out.dtype == torch.float32
    assert _mean_angle(ref, out, mask) < 0.5
    with pytest.raises(ValueError, match="needs float32 weights"):
        low(images.bfloat16(), mask.bfloat16(), precision="mixed")
    with pytest.raises(ValueError, match="needs float32 weights"):
        Predictor(model, dtype=torch.bfloat16, precision="bf16")


def test_policy_overrides_an_outer_autocast_but_fp32_leaves_it(demo):
    model, images, mask, _ = demo
    seen = []
    hook = model.decoder.regressor.comm.register_forward_hook(lambda _m, _a, out: seen.append(out.dtype))
    try:
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
            model(images, mask, generator=0, precision="mixed")
            model(images, mask, generator=0)
    finally:
        hook.remove()
    assert seen == [torch.float32, torch.bfloat16]


def test_defaults(monkeypatch):
    monkeypatch.setattr(precision_module, "cpu_has_bf16_units", lambda: False)
    assert default_precision("cpu") == "fp32" and resolve_precision("auto", "cpu").name == "fp32"
    assert default_precision("mps") == "fp32"
    if not torch.cuda.is_available():
        assert default_precision("cuda") == "fp32"
    model = GeoUniPS.from_preset("micro")
    assert model.precision.name == "fp32"
    assert Predictor(model).precision.name == "fp32"
    assert Predictor(model, dtype=torch.bfloat16).precision.name == "fp32"  # a cast model runs as cast
    monkeypatch.setattr(precision_module, "cpu_has_bf16_units", lambda: True)
    assert default_precision("cpu") == "mixed"
    assert Predictor(model.float()).precision.name == "mixed"
    assert Predictor(model, precision="bf16").precision.name == "bf16"


def test_knob_in_cli_and_training():
    parser = build_parser()
    assert parser.parse_args(["predict", "in", "-o", "out"]).precision == "auto"
    assert parser.parse_args(["eval", "d", "--method", "geounips", "--precision", "bf16"]).precision == "bf16"
    assert parser.parse_args(["train", "--data", "d", "--out", "o", "--precision", "mixed"]).precision == "mixed"
    with pytest.raises(SystemExit):
        parser.parse_args(["predict", "in", "-o", "out", "--precision", "fp16"])
    cfg = TrainConfig(data=("d",), out="o", preset="micro", precision="bf16")
    assert build_model(cfg).precision.name == "bf16"
    with pytest.raises(ValueError, match="precision"):
        TrainConfig(data=("d",), out="o", precision="half")

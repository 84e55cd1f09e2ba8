"""Behaviour of the model core beyond the golden fixtures: keys, checkpoints, freezing, determinism, batching."""
import importlib.util
import os
import pickle
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from fixtures_util import shared_file_missing

from geoprior import CheckpointError, GeometryBranch, GeoUniPS, LightBranch, get_config, list_presets
from geoprior.config import DecoderConfig
from geoprior.decoder import split_into_chunks

SPEC = Path(os.environ.get("GEOPRIOR_SPEC", Path(__file__).resolve().parents[1].parent / "shared" / "spec"))


def _inputs(B=1, K=3, H=48, W=48, seed=0):
    g = torch.Generator().manual_seed(seed)
    images = torch.rand(B, K, 3, H, W, generator=g) * 1.1
    yy, xx = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    mask = (((yy - H / 2) ** 2 + (xx - W / 2) ** 2) < (0.4 * H) ** 2).float().expand(B, 1, H, W).contiguous()
    return images, mask


@pytest.fixture(scope="module")
def micro():
    torch.manual_seed(0)
    return GeoUniPS.from_preset("micro").eval()


def test_paper_state_dict_matches_official_listing():
    listing = SPEC / "geounips_state_dict_keys.txt"
    if not listing.exists():
        shared_file_missing(f"official key listing {listing} is absent (set GEOPRIOR_SPEC)")
    expected = []
    for line in listing.read_text().splitlines():
        if line.strip():
            key, shape = line.split()
            expected.append((key, [int(s) for s in shape.strip("[]").split(",")]))
    with torch.device("meta"):
        model = GeoUniPS.from_preset("paper")
    ours = [(k, list(v.shape)) for k, v in model.state_dict().items()]
    assert ours == expected
    assert sum(p.numel() for p in model.parameters()) == 1_274_979_596


def test_presets_build_on_meta_with_consistent_widths():
    assert {"paper", "tiny", "micro", "geometry_only", "light_only", "dual", "paper_single_pixel",
            "paper_dual_pixel", "paper_dual_patch21"} <= set(list_presets())
    for name in list_presets():
        geometry = get_config(name).geometry
        if geometry is not None and geometry.timm is not None and importlib.util.find_spec("timm") is None:
            continue  # the *_timm presets need the timm extra (tests/test_branches_vit.py builds them)
        with torch.device("meta"):
            m = GeoUniPS.from_preset(name)
        glc = sum(b.out_channels for b in m.branches)
        assert m.decoder.glc_upsample.comm.enc[0].mab.fc_q.in_features == m.decoder.cfg.embed_dim + glc
    with torch.device("meta"):
        assert GeoUniPS.from_preset("geometry_only").light is None
        assert GeoUniPS.from_preset("light_only").geometry is None
        assert not hasattr(GeoUniPS.from_preset("paper_single_pixel").decoder, "regressor_base")
    with pytest.raises(ValueError, match="unknown preset"):
        get_config("nope")


def _save_official(model, path, prefix="module."):
    torch.save({prefix + k: v for k, v in model.state_dict().items()}, path)


def test_from_pretrained_roundtrip_official_and_safetensors(micro, tmp_path):
    from geoprior.checkpoint import save_safetensors

    _save_official(micro, tmp_path / "ckpt.pytmodel")
    save_safetensors(micro, tmp_path / "ckpt.safetensors")
    images, mask = _inputs()
    ref = micro(images, mask, generator=1)
    for f in ("ckpt.pytmodel", "ckpt.safetensors"):
        loaded = GeoUniPS.from_pretrained(tmp_path / f, config="micro")
        assert torch.equal(loaded(images, mask, generator=1), ref)


# the hostile pickle below is written by pickle.dump (protocol 4), and torch's weights-only reader warns on it
# before refusing it, which is what the test checks
@pytest.mark.filterwarnings("ignore:Detected pickle protocol:UserWarning")
def test_from_pretrained_fails_loudly(micro, tmp_path):
    sd = {"module." + k: v for k, v in micro.state_dict().items()}
    cases = {}
    missing = dict(sd)
    missing.pop("module.regressor.prediction_normal.regression.2.bias")
    cases["missing"] = (missing, "regressor.prediction_normal.regression.2.bias")
    extra = dict(sd)
    extra["module.extra.weight"] = torch.zeros(1)
    cases["unexpected"] = (extra, "extra.weight")
    shaped = dict(sd)
    shaped["module.img_embedding.0.weight"] = torch.zeros(5, 3)
    cases["mis-shaped"] = (shaped, "img_embedding.0.weight")
    for title, (state, key) in cases.items():
        torch.save(state, tmp_path / f"{title}.pt")
        with pytest.raises(CheckpointError, match=title) as err:
            GeoUniPS.from_pretrained(tmp_path / f"{title}.pt", config="micro")
        assert key in str(err.value)
    with pytest.raises(CheckpointError, match="mis-shaped"):  # weights of another preset
        GeoUniPS.from_pretrained(tmp_path / "missing.pt", config="tiny")
    torch.save(sd, tmp_path / "full.pt")
    data = (tmp_path / "full.pt").read_bytes()
    (tmp_path / "truncated.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated.pt"):
        GeoUniPS.from_pretrained(tmp_path / "truncated.pt", config="micro")

    class RunsCode:
        def __reduce__(self):
            return (os.system, ("echo pwned",))

    with open(tmp_path / "evil.pt", "wb") as fh:
        pickle.dump({"module.x": RunsCode()}, fh)
    with pytest.raises(CheckpointError, match="unpickle|cannot be read"):
        GeoUniPS.from_pretrained(tmp_path / "evil.pt", config="micro")
    torch.save({"aggregator.camera_token": torch.zeros(1)}, tmp_path / "vggt.pt")
    with pytest.raises(CheckpointError, match="not a GeoUniPS checkpoint"):
        GeoUniPS.from_pretrained(tmp_path / "vggt.pt", config="micro")
    with pytest.raises(FileNotFoundError):
        GeoUniPS.from_pretrained(tmp_path / "absent.pt", config="micro")


def test_geometry_branch_from_vggt_loads_aggregator_exactly(tmp_path):
    src = GeometryBranch.from_preset("micro")
    vggt = {"aggregator." + k: v.clone() for k, v in src.backbone.state_dict().items()}
    vggt["camera_head.trunk.0.weight"] = torch.zeros(3)  # heads are ignored
    vggt["depth_head.norm.weight"] = torch.zeros(3)
    torch.save(vggt, tmp_path / "model.pt")
    branch = GeometryBranch.from_vggt(tmp_path / "model.pt", preset="micro")
    for k, v in src.backbone.state_dict().items():
        assert torch.equal(branch.backbone.state_dict()[k], v), k
    vggt.pop("aggregator.frame_blocks.0.attn.qkv.weight")
    torch.save(vggt, tmp_path / "broken.pt")
    with pytest.raises(CheckpointError, match="frame_blocks.0.attn.qkv.weight"):
        GeometryBranch.from_vggt(tmp_path / "broken.pt", preset="micro")
    torch.save({"other.weight": torch.zeros(1)}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not a VGGT checkpoint"):
        GeometryBranch.from_vggt(tmp_path / "other.pt", preset="micro")


def test_geometry_branch_is_frozen():
    model = GeoUniPS.from_preset("micro")
    model.train()
    backbone = model.geometry.backbone
    assert not backbone.training and all(not m.training for m in backbone.modules())
    assert model.geometry.projector.training and model.light.training
    assert not any(p.requires_grad for p in backbone.parameters())
    images, mask = _inputs(K=2)
    glc = model.encode(images, mask)
    glc.square().mean().backward()
    assert all(p.grad is None for p in backbone.parameters())
    assert any(p.grad is not None for p in model.geometry.projector.parameters())
    assert any(p.grad is not None for p in model.light.parameters())
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad])
    in_opt = {id(p) for group in opt.param_groups for p in group["params"]}
    assert not in_opt & {id(p) for p in backbone.parameters()}


def test_frame_only_uses_same_weights_and_no_cross_image_attention():
    torch.manual_seed(0)
    branch = GeometryBranch.from_preset("micro").eval()
    images = torch.rand(1, 3, 3, 112, 112)
    calls = []
    hooks = [b.register_forward_hook(lambda *a: calls.append(1)) for b in branch.backbone.global_blocks]
    with torch.no_grad():
        full = branch(images)
        assert len(calls) == len(hooks)
        branch.frame_only = True
        fo = branch(images)
        fo_swapped = branch(images[:, [0, 2, 1]])
        fo_pair = branch(images[:, [0, 2]])
    assert len(calls) == len(hooks)  # frame_only never ran a global block
    assert fo.shape == full.shape == (1, 3, 16, 56, 56)
    assert not torch.allclose(fo, full)
    # Without global attention each image (after the first) is processed on its own.
    torch.testing.assert_close(fo_swapped, fo[:, [0, 2, 1]], rtol=0, atol=1e-6)
    torch.testing.assert_close(fo_pair[:, 1], fo[:, 2], rtol=0, atol=1e-6)


def test_same_seed_same_output_and_chunking_matters(micro):
    images, mask = _inputs()
    a = micro(images, mask, pixel_samples=200, generator=3)
    b = micro(images, mask, pixel_samples=200, generator=torch.Generator().manual_seed(3))
    c = micro(images, mask, pixel_samples=200, generator=4)
    assert torch.equal(a, b)
    assert not torch.equal(a, c)  # cross-pixel attention depends on the chunk composition
    norms = a.norm(dim=1)[mask[:, 0] > 0]
    torch.testing.assert_close(norms, torch.ones_like(norms), rtol=0, atol=1e-5)
    assert (a[:, :, mask[0, 0] == 0] == 0).all()


def test_chunks_follow_array_split():
    ids = torch.arange(20000)
    sizes = [len(c) for c in split_into_chunks(ids, 10000, torch.Generator().manual_seed(0))]
    assert sizes == [len(c) for c in np.array_split(np.arange(20000), 3)] == [6667, 6667, 6666]
    chunks = split_into_chunks(torch.arange(262144), 10000, torch.Generator().manual_seed(0))
    assert len(chunks) == 27 and {len(c) for c in chunks} == {9709, 9710}
    assert torch.equal(torch.cat(chunks).sort().values, torch.arange(262144))
    assert len(split_into_chunks(torch.arange(50), 10000)) == 1


def test_given_chunks_replace_random_split(micro):
    images, mask = _inputs()
    ids = torch.nonzero(torch.nn.functional.interpolate(mask, size=(48, 48)).flatten() > 0).squeeze(1)
    chunks = list(torch.tensor_split(ids.flip(0), 2))
    x = micro(images, mask, chunks=chunks, generator=1)
    y = micro(images, mask, chunks=chunks, generator=2)
    assert torch.equal(x, y)


def test_batch_equals_individual_and_padding_is_excluded(micro):
    images, mask = _inputs(B=2, K=3)
    chunks = [[torch.nonzero(mask[b, 0].flatten() > 0).squeeze(1)] for b in range(2)]
    both = micro(images, mask, chunks=chunks)
    for b in range(2):
        alone = micro(images[b:b + 1], mask[b:b + 1], chunks=chunks[b])
        torch.testing.assert_close(both[b:b + 1], alone, rtol=0, atol=1e-5)
    padded = images.clone()
    padded[1, 2] = 123.0  # garbage in the padding slot of stack 1
    out = micro(padded, mask, chunks=chunks, num_images=[3, 2])
    alone = micro(images[1:2, :2], mask[1:2], chunks=chunks[1])
    torch.testing.assert_close(out[1:2], alone, rtol=0, atol=1e-5)
    torch.testing.assert_close(out[:1], both[:1], rtol=0, atol=1e-5)
    with pytest.raises(ValueError, match="num_images"):
        micro(images, mask, num_images=[0, 3])


def test_encode_decode_reuse(micro):
    images, mask = _inputs()
    glc = micro.encode(images, mask)
    assert glc.shape == (1, 3, 32, 64, 64)
    torch.testing.assert_close(micro.decode(glc, images, mask, generator=5), micro(images, mask, generator=5))
    half = micro.decode(glc, images, mask, decoder_resolution=24, generator=5)
    assert half.shape == (1, 3, 24, 24)


@pytest.mark.parametrize("decoder", [DecoderConfig(scales="single", embedding="pixel"),
                                     DecoderConfig(embedding="pixel"),
                                     DecoderConfig(embedding="patch", patch_size=5)])
def test_decoder_variants_run(decoder):
    base = get_config("micro")
    cfg = replace(base, decoder=replace(decoder, **{f: getattr(base.decoder, f) for f in
                                                    ("embed_dim", "upsample_dim", "aggregate_dim", "num_heads",
                                                     "dim_feedforward", "pma_feedforward")}))
    model = GeoUniPS(cfg).eval()
    images, mask = _inputs(K=2)
    out = model(images, mask, generator=0)
    n = out.norm(dim=1)[mask[:, 0] > 0]
    torch.testing.assert_close(n, torch.ones_like(n), rtol=0, atol=1e-5)


def test_bad_inputs_raise(micro):
    images, mask = _inputs()
    with pytest.raises(ValueError, match=r"\[B, K, 3, H, W\]"):
        micro(images[0])
    with pytest.raises(ValueError, match="mask"):
        micro(images, mask[:, :, :10])
    with pytest.raises(TypeError, match="floating"):
        micro((images * 255).to(torch.uint8), mask)
    with pytest.raises(ValueError, match="pixel_samples"):
        micro(images, mask, pixel_samples=0)


def test_bfloat16_close_to_float32(micro):
    images, mask = _inputs()
    ref = micro(images, mask, generator=0)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        low = micro(images, mask, generator=0)
    sel = mask[0, 0] > 0
    cos = (ref[0, :, sel] * low[0, :, sel].float()).sum(0).clamp(-1, 1)
    assert torch.rad2deg(torch.acos(cos)).mean() < 5.0


def test_branches_from_preset():
    with torch.device("meta"):
        g = GeometryBranch.from_preset("paper")
        light = LightBranch.from_preset("paper")
    assert sum(p.numel() for p in g.backbone.parameters()) == 909_112_320
    assert sum(p.numel() for p in g.projector.parameters()) == 22_834_048
    assert sum(p.numel() for p in light.backbone.parameters()) == 302_978_048
    with pytest.raises(ValueError, match="no light branch"):
        LightBranch.from_preset("geometry_only")

"""Fixtures 1 and 2: the full official forward (tiny encoder) and the full-size decoder on a given GLC."""
import pytest
import torch
import torch.nn.functional as F
from fixtures_util import assert_probe, load_fixture, subtree

from geoprior import GeoUniPS, PixelDecoder
from geoprior.checkpoint import load_strict
from geoprior.decoder import sample_glc
from geoprior.decoder.context import gaussian_kernel, smooth_glc, smoothing_kernel_size
from geoprior.models.sidecar import filter_geounips_official

DECODER_MODULES = ("glc_upsample_base", "glc_aggregation_base", "regressor_base", "glc_upsample",
                   "glc_aggregation", "regressor", "img_embedding")


def _chunks(t, prefix):
    ids, sizes = t[f"{prefix}record/chunk_ids"], t[f"{prefix}record/chunk_sizes"]
    torch.testing.assert_close(ids, t[f"{prefix}record/masked_ids_sorted"][t[f"{prefix}record/np_permutation"]])
    return list(torch.split(ids, sizes.tolist()))


def _check_decoder(decoder, glc_smoothed, obs, chunks, t, prefix, nout):
    """Per-pixel outputs (rows in chunk order), the output map and the first-16-pixel stages."""
    outs = [decoder.decode_pixels(glc_smoothed, obs, ids) for ids in chunks]
    cat = {k: torch.cat([o[k] for o in outs]) for k in outs[0]}
    for ours, theirs in (("base_raw", "base_normal_raw"), ("base", "base_normal"), ("fine_raw", "fine_normal_raw")):
        torch.testing.assert_close(cat[ours], t[f"{prefix}expected/{theirs}"], rtol=0, atol=1e-4, msg=ours)
    torch.testing.assert_close(nout, t[f"{prefix}expected/nout"], rtol=0, atol=1e-4)
    torch.testing.assert_close(nout.flatten(2)[0].T[torch.cat(chunks)], cat["normal"], rtol=0, atol=1e-6)
    if f"{prefix}stages/glc_ids_first16" in t:
        ids16 = chunks[0][:16]
        H, W = obs.shape[-2:]
        g = sample_glc(glc_smoothed, ids16, H, W)
        o = obs.flatten(2)[:, :, ids16].permute(2, 0, 1)
        up_b = decoder.glc_upsample_base(g)
        e = decoder.img_embedding(o)
        up = decoder.glc_upsample(torch.cat((e, g), -1))
        agg = decoder.glc_aggregation(torch.cat((e, up), -1))
        stages = {"glc_ids": g, "glc_upsample_base_out": up_b,
                  "glc_aggregation_base_out": decoder.glc_aggregation_base(up_b),
                  "img_embedding_out": e, "glc_upsample_out": up, "glc_aggregation_out": agg,
                  "regressor_in": torch.cat((agg, cat["base"][:16]), -1)}
        for name, value in stages.items():
            torch.testing.assert_close(value, t[f"{prefix}stages/{name}_first16"], rtol=0, atol=1e-4, msg=name)


@torch.no_grad()
def test_fixture_decoder_full():
    meta, t = load_fixture("decoder_full")
    run = meta["run"]
    decoder = PixelDecoder(run["glc_shape"][1]).eval()
    load_strict(decoder, subtree(t, "module."), source="decoder_full")
    assert sum(p.numel() for p in decoder.parameters()) == meta["weights"]["params"] == run["num_params"]
    Hd, canon = int(t["inputs/decoder_resolution"][0, 0]), int(t["inputs/canonical_resolution"][0, 0])
    ks = smoothing_kernel_size(Hd, canon)
    assert ks == run["gauss_kernel_size"]
    torch.testing.assert_close(gaussian_kernel(ks), t["expected/gauss_kernel"], rtol=0, atol=1e-7)
    glc = smooth_glc(t["inputs/glc"], ks)
    assert_probe(glc, subtree(t, "expected/glc_smoothed/"))
    images = t["inputs/I"].permute(0, 4, 1, 2, 3)  # official [B,3,H,W,K] -> [B,K,3,H,W]
    obs = F.interpolate(images[0], size=(Hd, Hd), mode="bilinear", align_corners=False)
    mask = F.interpolate(t["inputs/M"], size=(Hd, Hd), mode="nearest")
    chunks = _chunks(t, "")
    nout = decoder(glc[None], obs[None], mask, chunks=[chunks])
    _check_decoder(decoder, glc, obs, chunks, t, "", nout)


def _tiny_model(t_geo, meta):
    _, agg = load_fixture("vggt_aggregator_tiny")
    _, dec = load_fixture("decoder_full")
    sd = {f"module.{k}": v for k, v in agg.items() if k.startswith("aggregator.")}
    sd.update({k: v for k, v in t_geo.items() if k.startswith("module.")})
    sd.update({k: v for k, v in dec.items() if k.startswith("module.")})
    assert len(sd) == meta["weights"]["assembled_keys"]
    model = GeoUniPS.from_preset("tiny").eval()
    load_strict(model, filter_geounips_official(sd), source="assembled geounips_tiny")
    assert sum(p.numel() for p in model.parameters()) == meta["weights"]["assembled_params"]
    c = meta["config"]
    assert ((model.config.encoder_resolution, model.config.glc_resolution)
            == (c["aggregator_input_resolution"], c["glc_resolution"]))
    return model


@pytest.mark.parametrize("case", ["A", "B", "C"])
@torch.no_grad()
def test_fixture_geounips_tiny(case):
    meta, t = load_fixture("geounips_tiny")
    info = meta["cases"][case]
    model = _tiny_model(t, meta)
    p = f"case{case}/"
    images = t[f"inputs/I_{info['inp']}"].permute(0, 4, 1, 2, 3)
    mask = t[f"inputs/M_{info['inp']}"]
    Hd, canon = int(t[f"{p}decoder_resolution"][0, 0]), int(t[f"{p}canonical_resolution"][0, 0])
    captured = {}
    hooks = [model.geometry.projector.register_forward_hook(lambda m, a, o: captured.__setitem__("geo", o)),
             model.light.projector.register_forward_hook(lambda m, a, o: captured.__setitem__("light", o)),
             model.geometry.register_forward_pre_hook(lambda m, a: captured.__setitem__("img", a[0])),
             model.geometry.backbone.register_forward_hook(lambda m, a, o: captured.__setitem__("geo_tok", o)),
             model.light.backbone.register_forward_hook(lambda m, a, o: captured.__setitem__("light_tok", o))]
    encode = model.encode  # the forward's own context, kept (encoding again would double the test's time)
    model.encode = lambda *args, **kwargs: captured.setdefault("glc", encode(*args, **kwargs))
    chunks = _chunks(t, p)
    nout = model(images, mask, decoder_resolution=Hd, canonical_resolution=canon,
                 pixel_samples=int(t[f"{p}pixel_samples"]), chunks=chunks)
    for h in hooks:
        h.remove()
    assert list(nout.shape) == [1, 3, Hd, Hd]
    torch.testing.assert_close(nout, t[f"{p}expected/nout"], rtol=0, atol=1e-4)
    outside = (nout.abs().sum(1) == 0).sum().item()
    assert outside == info["n_zero_outside"]
    # Encoder probes.
    if f"{p}expected/img_agg_518/stats64" in t:
        assert_probe(captured["img"][0], subtree(t, f"{p}expected/img_agg_518/"))
    for name in ("geo", "light"):
        if f"{p}expected/{name}_dpt_259/stats64" in t:
            assert_probe(captured[name][0], subtree(t, f"{p}expected/{name}_dpt_259/"))
    glc = captured["glc"]
    if f"{p}expected/geo_dpt_256/stats64" in t:
        assert_probe(glc[0, :, :128], subtree(t, f"{p}expected/geo_dpt_256/"))
        assert_probe(glc[0, :, 128:], subtree(t, f"{p}expected/light_dpt_256/"))
    if f"{p}tokens/subset_idx" in t:
        idx = t[f"{p}tokens/subset_idx"]
        layers = {"geo": captured["geo_tok"], "light": captured["light_tok"]}
        for name, used in (("geo", model.geometry.projector.layer_indices),
                           ("light", model.light.projector.layer_indices)):
            for pos, layer in enumerate(used):
                key = f"{p}tokens/{name}_layer{layer}_subset"
                torch.testing.assert_close(layers[name][pos][:, :, idx], t[key], rtol=0, atol=1e-4, msg=key)
                torch.testing.assert_close(layers[name][pos].norm(dim=-1), t[f"{p}tokens/{name}_layer{layer}_l2norm"],
                                           rtol=0, atol=1e-4)
    # Decoder.
    ks = smoothing_kernel_size(Hd, canon)
    assert ks == info["gauss_kernel_size"]
    torch.testing.assert_close(gaussian_kernel(ks), t[f"{p}expected/gauss_kernel"], rtol=0, atol=1e-7)
    glc_s = smooth_glc(glc, ks)
    assert_probe(glc_s[0], subtree(t, f"{p}expected/glc_smoothed/"))
    obs = F.interpolate(images[0], size=(Hd, Hd), mode="bilinear", align_corners=False)
    _check_decoder(model.decoder, glc_s[0], obs, chunks, t, p, nout)

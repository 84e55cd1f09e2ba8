"""Predictor: official preprocessing, subset selection, padding of rectangles, scalable tiles, uncrop.

Most checks use a per-pixel stand-in network (exact and instant); a few run the micro preset at 32 x 32.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from helpers import sphere_normals, write_sphere_object
from torch import Tensor, nn

from geoprior.data.official import list_official_images, load_official
from geoprior.io.images import read_image_native, read_mask
from geoprior.models import GeoUniPS
from geoprior.predict import Predictor, prepare_images, select_images, working_size


class PixelNet(nn.Module):
    """Stand-in with the GeoUniPS encode/decode interface: the normal of a pixel is its normalised mean
    observation (a per-pixel function, so tiling must not change it). Records the decoder grid sizes."""

    def __init__(self) -> None:
        super().__init__()
        self.scale = nn.Parameter(torch.ones(()))
        self.calls: list[tuple[int, int]] = []

    def encode(self, images: Tensor, mask: Tensor, *, precision=None) -> Tensor:
        return images.mean(dim=(-2, -1), keepdim=True)[:, :, :, :1]  # [B, K, 3, 1, 1]

    def decode(self, glc: Tensor, images: Tensor, mask: Tensor, *, decoder_resolution: int, pixel_samples: int,
               generator: torch.Generator, chunks=None, precision=None) -> Tensor:
        self.calls.append((images.shape[-2], images.shape[-1]))
        v = images.mean(dim=1) * self.scale + torch.tensor([0.0, 0.0, 0.5], dtype=images.dtype)[:, None, None]
        return v / v.norm(dim=1, keepdim=True) * (mask > 0)


def random_stack(rng: np.random.Generator, num: int, height: int, width: int, dtype=np.uint8) -> np.ndarray:
    if dtype == np.float32:
        return rng.random((num, height, width, 3), dtype=np.float32) + 0.05
    top = np.iinfo(dtype).max
    return rng.integers(1, top, size=(num, height, width, 3)).astype(dtype)


@pytest.fixture(scope="module")
def micro() -> GeoUniPS:
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        return GeoUniPS.from_preset("micro").eval()  # the Predictor no longer switches the caller's module


# --------------------------------------------------------------------------------------------- helpers


def test_select_images_is_the_official_seeded_draw() -> None:
    np.testing.assert_array_equal(select_images(5, None, seed=9), np.arange(5))
    # numpy's legacy MT19937 stream is frozen: RandomState(11).permutation(7)[:3], as numbers
    np.testing.assert_array_equal(select_images(7, 3, seed=11), [2, 5, 4])
    assert len(select_images(3, 10, seed=0)) == 3  # more than there are: all, in a random order
    for bad in (0, -2, 1.5, True):
        with pytest.raises(ValueError, match="max_images"):
            select_images(4, bad)


# The spec's rule written out (geounips.md 6.2): h = max(min(floor(max(crop) / 512) * 512, max_res), 512).
# crop -> expected h for max_res 512, 1024, 768, 4096 (note 768: not a multiple of 512 outside scalable mode).
WORKING_SIZES = {
    (100, 80): (512, 512, 512, 512),
    (513, 200): (512, 512, 512, 512),
    (1100, 1030): (512, 1024, 768, 1024),
    (2100, 900): (512, 1024, 768, 2048),
    (4000, 6000): (512, 1024, 768, 4096),
}


@pytest.mark.parametrize("crop", sorted(WORKING_SIZES))
def test_working_size_matches_the_official_rule(crop: tuple[int, int]) -> None:
    for max_res, expected in zip((512, 1024, 768, 4096), WORKING_SIZES[crop]):
        assert working_size(*crop, max_res) == expected
    assert working_size(*crop, 768, scalable=True) == 512  # floored to the tile
    assert working_size(*crop, 64, tile_size=32) == (64 if max(crop) >= 64 else 32)


def test_fixture_realdata_loader_draws_the_official_indices() -> None:
    """select_images against the official loader's recorded draws (np.random.seed(s); permutation(N)[:K])."""
    from fixtures_util import require_fixture

    root = require_fixture("realdata_loader/expected.json") / "realdata_loader"
    expected = json.loads((root / "expected.json").read_text())
    for run, cfg in sorted(expected["runs"].items()):
        order = select_images(len(cfg["sorted_files"]), cfg["max_image_num"], seed=cfg["np_seed"])
        assert order.tolist() == cfg["order"], run


# --------------------------------------------------------------------------------------------- preprocessing


@pytest.mark.parametrize("bits", [8, 16])
def test_prepare_images_equals_the_official_loader(tmp_path: Path, bits: int) -> None:
    folder = write_sphere_object(tmp_path / "obj.data", bits=bits, size=(60, 70))
    files = list_official_images(folder)
    natives = [read_image_native(f).pixels for f in files]
    official = load_official(folder, max_images=4, seed=21)
    prepared = prepare_images(natives, read_mask(folder / "mask.png"), max_images=4, seed=21)
    np.testing.assert_array_equal(prepared.indices, official.order)
    assert prepared.roi == official.roi and prepared.pad == (0, 0, 0, 0) and prepared.working_size == 512
    np.testing.assert_array_equal(prepared.mask, official.mask)
    np.testing.assert_allclose(prepared.images, official.images, rtol=0, atol=1e-6)


def test_fixture_realdata_loader_through_the_predictor_preprocessing() -> None:
    from fixtures_util import require_fixture

    root = require_fixture("realdata_loader/expected.json", "realdata_loader/expected.safetensors") / "realdata_loader"
    safetensors_numpy = pytest.importorskip("safetensors.numpy")
    expected = json.loads((root / "expected.json").read_text())
    reference = safetensors_numpy.load_file(str(root / "expected.safetensors"))
    for run, cfg in sorted(expected["runs"].items()):
        folder = root / cfg["object"]
        natives = [read_image_native(f).pixels for f in list_official_images(folder)]
        prepared = prepare_images(natives, read_mask(folder / "mask.png"), max_images=cfg["max_image_num"],
                                  seed=cfg["np_seed"], margin=expected["loader_args"]["mask_margin"])
        assert prepared.indices.tolist() == cfg["order"], run
        assert [*prepared.full_hw, *prepared.roi] == cfg["roi"], run  # objB: a squashed 194 x 167 border crop
        image = prepared.images.transpose(3, 1, 2, 0)[None]  # official [1, 3, h, h, K]
        rows = reference[f"{run}/I_grid_rows"]
        # Tolerance from the fixture README: parity within 1e-6 on every loaded value.
        np.testing.assert_allclose(image[:, :, rows][:, :, :, rows], reference[f"{run}/I_grid"], rtol=0, atol=1e-6)
        np.testing.assert_array_equal(np.packbits(prepared.mask.ravel()), reference[f"{run}/mask_packbits"])


def test_rectangle_without_mask_is_padded_not_squashed() -> None:
    rng = np.random.default_rng(0)
    images = random_stack(rng, 2, 40, 64, np.uint16)
    padded = prepare_images(images, tile_size=32, max_res=64)
    assert padded.roi == (0, 40, 0, 64) and padded.pad == (12, 12, 0, 0) and padded.working_size == 64
    # The padded band (12/64 of the height at each side) is outside the working mask.
    assert not padded.mask[:10].any() and not padded.mask[-10:].any() and padded.mask[14:50].all()
    squashed = prepare_images(images, tile_size=32, max_res=64, rectangular="squash")
    assert squashed.pad == (0, 0, 0, 0) and squashed.mask.all()
    # With a mask the official crop is kept (here a full-frame squash because the object touches the border).
    mask = np.ones((40, 64), bool)
    assert prepare_images(images, mask, tile_size=32, max_res=64).pad == (0, 0, 0, 0)
    assert prepare_images(images, mask, tile_size=32, max_res=64, rectangular="pad").pad == (12, 12, 0, 0)


def test_padded_prediction_keeps_the_geometry() -> None:
    """A per-pixel net on a padded rectangle: the full-frame result is the per-pixel answer (up to resampling);
    a squash would stretch the 40 x 72 field into a square first."""
    height, width = 40, 72
    cols = np.linspace(-0.9, 0.9, width, dtype=np.float32)
    field = np.zeros((height, width, 3), np.float32)
    field[..., 0], field[..., 2] = cols, 1.0
    images = np.stack([field + 0.01, field + 0.02])
    result = Predictor(PixelNet(), tile_size=32, max_res=64).predict(images)
    assert result.normals.shape == (height, width, 3) and result.normals.dtype == np.float32
    assert result.working_size == 64 and result.mask[2:-2].all()
    scaled = images / (images.mean(axis=3).max(axis=(1, 2))[:, None, None, None] + 1e-6)  # max normalisation
    v = scaled.mean(axis=0) + np.array([0, 0, 0.5], np.float32)
    truth = v / np.linalg.norm(v, axis=2, keepdims=True)
    np.testing.assert_allclose(result.normals[result.mask], truth[result.mask], atol=2e-2)


# --------------------------------------------------------------------------------------------- predictor


def test_predict_outputs_and_caching(micro: GeoUniPS) -> None:
    _, mask = sphere_normals(48, 56)
    rng = np.random.default_rng(1)
    images = (random_stack(rng, 5, 48, 56) * mask[None, :, :, None]).astype(np.uint8)
    predictor = Predictor(micro, max_res=32, tile_size=32, pixel_samples=2048)
    with pytest.raises(RuntimeError, match="set_images"):
        predictor.predict()
    result = predictor.predict(images, mask, seed=4, max_images=3)
    assert result.normals.shape == (48, 56, 3) and result.normals.dtype == np.float32
    assert result.mask.dtype == bool and not (result.mask & ~mask).any() and result.mask.sum() > 0.8 * mask.sum()
    np.testing.assert_allclose(np.linalg.norm(result.normals[result.mask], axis=1), 1, atol=1e-5)
    assert not result.normals[~result.mask].any()
    np.testing.assert_array_equal(result.indices, select_images(5, 3, seed=4))
    assert result.working_size == 32 and result.tiles == 1 and result.seed == 4

    # The context is cached by set_images: predicting again with the same seed gives the same map.
    again = predictor.predict(seed=4)
    np.testing.assert_array_equal(again.normals, result.normals)
    other = predictor.predict(seed=5)
    np.testing.assert_allclose(np.linalg.norm(other.normals[other.mask], axis=1), 1, atol=1e-5)


def test_predict_torch_matches_the_model(micro: GeoUniPS) -> None:
    gen = torch.Generator().manual_seed(0)
    images = torch.rand(1, 3, 3, 32, 32, generator=gen)
    mask = torch.zeros(1, 1, 32, 32)
    mask[..., 4:28, 6:26] = 1
    predictor = Predictor(micro, pixel_samples=2048)
    out = predictor.predict_torch(images, mask, generator=7)
    with torch.inference_mode():
        ref = micro(images, mask, decoder_resolution=32, pixel_samples=2048, generator=7)
    torch.testing.assert_close(out, ref)


def test_predict_torch_refuses_a_non_square_grid_at_the_entrance(micro: GeoUniPS) -> None:
    predictor = Predictor(micro, pixel_samples=2048)
    with pytest.raises(ValueError, match=r"square working grid \[B, K, 3, h, h\], got \(1, 3, 3, 32, 40\)"):
        predictor.predict_torch(torch.rand(1, 3, 3, 32, 40), torch.ones(1, 1, 32, 40))
    with pytest.raises(ValueError, match="mask must be"):
        predictor.predict_torch(torch.rand(1, 3, 3, 32, 32), torch.ones(2, 1, 32, 32))


def test_scalable_tiles_are_polyphase_and_exact() -> None:
    rng = np.random.default_rng(2)
    images = random_stack(rng, 3, 140, 150, np.float32)
    mask = np.zeros((140, 150), bool)
    mask[20:120, 30:125] = True
    whole = Predictor(PixelNet(), tile_size=32, max_res=96)
    tiled_net = PixelNet()
    tiled = Predictor(tiled_net, tile_size=32, max_res=96, scalable=True)
    a = whole.predict(images, mask)
    b = tiled.predict(images, mask)
    assert a.working_size == b.working_size == 96 and a.tiles == 1 and b.tiles == 9
    assert set(tiled_net.calls) == {(32, 32)}  # the network never sees more than one tile
    np.testing.assert_allclose(b.normals, a.normals, atol=1e-6)
    np.testing.assert_array_equal(b.mask, a.mask)


def test_one_tile_spreads_its_pixel_chunks_over_the_workers_with_the_sequential_result(micro: GeoUniPS,
                                                                                       monkeypatch) -> None:
    rng = np.random.default_rng(6)
    images = random_stack(rng, 3, 48, 48, np.float32)
    mask = np.zeros((48, 48), bool)
    mask[4:44, 6:40] = True  # 1360 pixels: 14 chunks of 100
    threads = torch.get_num_threads()
    calls: dict[str, list] = {"encode": [], "decode": []}
    try:
        torch.set_num_threads(1)  # both on one thread (as each worker runs), so that the context is the same too
        sequential = Predictor(micro, tile_size=48, max_res=48, pixel_samples=100, tile_workers=1).predict(images, mask)
        encode, decode = micro.encode, micro.decode
        monkeypatch.setattr(micro, "encode", lambda *a, **k: calls["encode"].append(1) or encode(*a, **k))
        monkeypatch.setattr(micro, "decode", lambda *a, **k: calls["decode"].append(k["chunks"]) or decode(*a, **k))
        parallel = Predictor(micro, tile_size=48, max_res=48, pixel_samples=100, tile_workers=3).predict(images, mask)
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(threads)
    assert parallel.tiles == sequential.tiles == 1
    assert len(calls["encode"]) == 1  # one context, shared by the three chunk groups
    assert sorted(len(c[0]) for c in calls["decode"]) == [4, 5, 5]  # every third of the 14 chunks
    assert sorted(int(i) for c in calls["decode"] for ids in c[0] for i in ids) == sorted(np.flatnonzero(
        Predictor(micro, tile_size=48, max_res=48).set_images(images, mask).mask).tolist())  # each pixel once
    np.testing.assert_array_equal(parallel.normals, sequential.normals)
    np.testing.assert_array_equal(parallel.mask, sequential.mask)


def test_parallel_tiles_give_the_sequential_result_and_restore_the_thread_count(micro: GeoUniPS) -> None:
    rng = np.random.default_rng(5)
    images = random_stack(rng, 3, 96, 96, np.float32)
    mask = np.zeros((96, 96), bool)
    mask[10:90, 14:80] = True
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)  # the sequential reference on one thread, as each worker runs
        sequential = Predictor(micro, tile_size=32, max_res=96, scalable=True, tile_workers=1).predict(images, mask)
    finally:
        torch.set_num_threads(threads)
    parallel_predictor = Predictor(micro, tile_size=32, max_res=96, scalable=True, tile_workers=3)
    assert parallel_predictor._workers_for(9) == 3 and parallel_predictor._workers_for(1) == 1
    parallel = parallel_predictor.predict(images, mask)
    assert torch.get_num_threads() == threads
    assert parallel.tiles == sequential.tiles == 9
    np.testing.assert_array_equal(parallel.normals, sequential.normals)
    auto = Predictor(micro, tile_size=32, max_res=96, scalable=True)
    assert auto._workers_for(9) == min(threads, 9)
    np.testing.assert_allclose(auto.predict(images, mask).normals, sequential.normals, atol=1e-5)
    with pytest.raises(ValueError, match="tile_workers"):
        Predictor(micro, tile_workers=0)


def test_alpha_channel_is_the_mask_and_dtypes() -> None:
    rng = np.random.default_rng(3)
    rgb = random_stack(rng, 2, 50, 50)
    alpha = np.zeros((2, 50, 50, 1), np.uint8)
    alpha[:, 12:38, 10:40] = 255
    predictor = Predictor(PixelNet(), tile_size=32, max_res=32, dtype=torch.float64)
    result = predictor.predict(np.concatenate([rgb, alpha], axis=3))
    assert result.mask.any() and not result.mask[:12].any() and not result.mask[:, :10].any()
    assert predictor.prepared is not None and predictor.prepared.input_mask.sum() == 26 * 30
    as_float = Predictor(PixelNet(), tile_size=32, max_res=32).predict(list(rgb.astype(np.float32) / 255))
    assert as_float.normals.shape == (50, 50, 3)


@pytest.mark.parametrize(
    ("make", "message"),
    [
        (lambda r: [], "no images"),
        (lambda r: [r[0], r[1][:30]], "different sizes"),
        (lambda r: [r[0], r[1].astype(np.uint16)], "mixed bit depths"),
        (lambda r: [r[0], np.zeros_like(r[1])], "all-black"),
        (lambda r: [r[0].astype(np.float32), np.full(r[1].shape, np.nan, np.float32)], "NaN/Inf"),
        (lambda r: [r[0][..., :2]], r"\[H, W, 3\]"),
        (lambda r: r[0], "N x H x W x 3"),
    ],
)
def test_bad_stacks_raise(make, message: str) -> None:
    stack = random_stack(np.random.default_rng(4), 2, 40, 40)
    with pytest.raises((ValueError, TypeError), match=message):
        Predictor(PixelNet(), tile_size=32).set_images(make(stack))


@pytest.mark.parametrize(
    ("mask", "kwargs", "message"),
    [
        (np.ones((30, 40), bool), {}, r"mask is \(30, 40\)"),
        (np.zeros((40, 40), bool), {}, "all zero"),
        (None, {"max_images": 0}, "max_images"),
        (None, {"max_images": -3}, "max_images"),
    ],
)
def test_bad_masks_and_counts_raise(mask, kwargs, message: str) -> None:
    stack = random_stack(np.random.default_rng(5), 2, 40, 40)
    with pytest.raises(ValueError, match=message):
        Predictor(PixelNet(), tile_size=32).set_images(stack, mask, **kwargs)


def test_constructor_checks() -> None:
    with pytest.raises(ValueError, match="pixel_samples"):
        Predictor(PixelNet(), pixel_samples=0)
    with pytest.raises(ValueError, match="tile_size"):
        Predictor(PixelNet(), tile_size=0)
    with pytest.raises(ValueError, match="rectangular"):
        prepare_images(random_stack(np.random.default_rng(6), 1, 8, 8), rectangular="stretch")


def test_uncrop_restores_the_roi() -> None:
    """An asymmetric object (an L off-centre: a red bar on top, a green foot at the bottom left): after the
    official crop, resize and un-crop each part's normals are back where that part is. The per-pixel net maps red
    to +x and green to +y, so a flip, transpose or shift of the un-crop puts the wrong direction on a part."""
    H, W = 90, 110
    top = np.zeros((H, W), bool)
    top[20:34, 25:85] = True  # the bar: 14 x 60
    foot = np.zeros((H, W), bool)
    foot[34:70, 25:45] = True  # the foot: 36 x 20, under the bar's left end
    mask = top | foot
    colour = np.zeros((H, W, 3), np.float32)
    colour[top] = (1.0, 0.0, 0.0)
    colour[foot] = (0.0, 1.0, 0.0)
    images = np.stack([colour * s for s in (0.6, 0.8, 1.0)])
    result = Predictor(PixelNet(), tile_size=32, max_res=64).predict(images, mask)
    # the spec's crop written out: rows 20..69 (49), cols 25..84 (59); rows widened by int(0.5 * 10) = 5
    assert result.roi == (20 - 5 - 8, 69 + 5 + 8, 25 - 8, 84 + 8)
    assert not (result.mask & ~mask).any()
    # per-pixel answer: max-normalised (RGB-mean max 1/3 -> x3) mean image, plus z 0.5, normalised
    expected_top = np.array([3.0, 0.0, 0.5]) / np.linalg.norm([3.0, 0.0, 0.5])
    expected_foot = np.array([0.0, 3.0, 0.5]) / np.linalg.norm([0.0, 3.0, 0.5])
    inner = np.ones((5, 5), np.uint8)
    for part, expected in ((top, expected_top), (foot, expected_foot)):
        core = cv2.erode(part.astype(np.uint8), inner) > 0
        assert result.mask[core].all()
        np.testing.assert_allclose(result.normals[core], np.broadcast_to(expected, (int(core.sum()), 3)), atol=0.05)


# --------------------------------------------------------------------------------------------- predictor state


def test_predictor_leaves_the_callers_module_as_it_was(micro: GeoUniPS, caplog: pytest.LogCaptureFixture) -> None:
    micro.train()
    micro.decoder.eval()  # a mixed state, as a partly frozen training run has
    flags = {name: m.training for name, m in micro.named_modules()}
    predictor = Predictor(micro, max_res=32, tile_size=32, pixel_samples=2048)
    stack = (random_stack(np.random.default_rng(2), 3, 32, 32) * sphere_normals(32, 32)[1][None, :, :, None])
    first = predictor.predict(stack.astype(np.uint8), seed=1)
    assert {name: m.training for name, m in micro.named_modules()} == flags  # dropout stays as the caller set it
    np.testing.assert_array_equal(predictor.predict(seed=1).normals, first.normals)  # eval mode inside: repeatable
    with caplog.at_level("WARNING"):
        Predictor(micro, dtype=torch.float64)
    assert "moving the caller's model in place" in caplog.text
    micro.float().eval()


def test_cached_context_follows_new_weights(micro: GeoUniPS) -> None:
    """Weights loaded after set_images: the prediction is the new model's, not old context + new decoder."""
    stack = (random_stack(np.random.default_rng(3), 3, 32, 32) * sphere_normals(32, 32)[1][None, :, :, None])
    stack = stack.astype(np.uint8)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(123)
        other = GeoUniPS.from_preset("micro").eval()
    model = GeoUniPS.from_preset("micro").eval()
    model.load_state_dict(micro.state_dict())
    predictor = Predictor(model, max_res=32, tile_size=32, pixel_samples=2048)
    predictor.set_images(stack)
    before = predictor.predict(seed=0).normals
    model.load_state_dict(other.state_dict())  # in place: same tensors, new values
    after = predictor.predict(seed=0).normals
    fresh = Predictor(other, max_res=32, tile_size=32, pixel_samples=2048).predict(stack, seed=0).normals
    np.testing.assert_array_equal(after, fresh)
    assert not np.array_equal(before, after)


def test_prediction_reports_the_seed_that_drew_the_indices(micro: GeoUniPS) -> None:
    stack = (random_stack(np.random.default_rng(4), 6, 32, 32) * sphere_normals(32, 32)[1][None, :, :, None])
    predictor = Predictor(micro, max_res=32, tile_size=32, pixel_samples=2048)
    predictor.set_images(stack.astype(np.uint8), max_images=3, seed=8)
    result = predictor.predict(seed=5)  # decoder seed 5; the indices were drawn with 8
    assert result.seed == 8 and result.decoder_seed == 5
    np.testing.assert_array_equal(result.indices, [int(i) for i in np.random.RandomState(8).permutation(6)[:3]])


def test_predictor_defaults_come_from_the_model() -> None:
    from geoprior.models.pretrained import default_checkpoint

    model = GeoUniPS.from_pretrained(default_checkpoint())  # config="auto" + sidecar, as the CLI
    assert model.preset == "demo"
    predictor = Predictor(model)
    settings = (predictor.max_res, predictor.tile_size, predictor.scalable, predictor.pixel_samples)
    assert settings == (512, 64, False, 1024)  # the shipped sidecar's
    assert Predictor(model, scalable=True).scalable
    assert (Predictor(PixelNet()).max_res, Predictor(PixelNet()).tile_size) == (512, 512)
    assert Predictor(PixelNet()).pixel_samples == 10000
    assert Predictor(model, max_res=128).max_res == 128

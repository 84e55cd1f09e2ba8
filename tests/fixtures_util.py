"""Access to the golden fixtures made with the official GeoUniPS code (``../shared/fixtures``)."""
from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


def fixture_dir() -> Path:
    env = os.environ.get("GEOPRIOR_FIXTURES")
    return Path(env) if env else ROOT.parent / "shared" / "fixtures"


#: Set (``.ci/run`` does) to make an absent fixture or spec file a failure instead of a skip.
REQUIRE_ENV = "GEOPRIOR_REQUIRE_FIXTURES"


def shared_file_missing(message: str) -> None:
    """Skip the test (or module) for an absent shared file; fail instead when ``GEOPRIOR_REQUIRE_FIXTURES=1``."""
    if os.environ.get(REQUIRE_ENV, "") not in ("", "0"):
        pytest.fail(f"{message} [{REQUIRE_ENV} is set: shared fixtures are required]", pytrace=False)
    pytest.skip(message, allow_module_level=True)


def require_fixture(*names: str) -> Path:
    """The fixture folder, or skip the test (fail under ``GEOPRIOR_REQUIRE_FIXTURES=1``) when a file is absent."""
    d = fixture_dir()
    for n in names:
        if not (d / n).exists():
            shared_file_missing(f"golden fixture {d / n} is absent (set GEOPRIOR_FIXTURES or place shared/ beside "
                                "the repo)")
    return d


def load_fixture(stem: str) -> tuple[dict, dict[str, torch.Tensor]]:
    """(JSON description, tensors) of a fixture; float16 weights are upcast to float32 exactly."""
    from safetensors.torch import load_file

    d = require_fixture(f"{stem}.json", f"{stem}.safetensors")
    meta = json.loads((d / f"{stem}.json").read_text())
    tensors = load_file(str(d / f"{stem}.safetensors"))
    return meta, {k: (v.float() if v.dtype == torch.float16 else v) for k, v in tensors.items()}


def subtree(tensors: dict[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    return {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}


def assert_probe(x: torch.Tensor, probe: dict[str, torch.Tensor], atol: float = 1e-4, rtol_sq: float = 1e-5) -> None:
    """Compare a full map x [N, C, H, W] with its stored probe (stats64, grid, crops)."""
    x64 = x.double()
    stats = probe["stats64"]
    sums, sq, mx = x64.sum((-2, -1)), (x64**2).sum((-2, -1)), x64.abs().amax((-2, -1))
    torch.testing.assert_close(sq, stats[..., 1], rtol=rtol_sq, atol=1e-8)
    # Plain sums can cancel: bound their error by sqrt(sum of squares) (float32 rounding of smooth maps
    # is correlated between neighbouring pixels, so the measured ratio reaches ~1e-4).
    assert bool(((sums - stats[..., 0]).abs() <= 3e-4 * stats[..., 1].sqrt() + 1e-6).all()), "probe sums differ"
    torch.testing.assert_close(mx, stats[..., 2], rtol=0, atol=atol)
    if "grid" in probe:
        grid = x[:, :, probe["grid_rows"]][:, :, :, probe["grid_cols"]]
        torch.testing.assert_close(grid, probe["grid"], rtol=0, atol=atol)
    if "crop_tl" in probe:
        ch = probe["crop_channels"]
        k = probe["crop_tl"].shape[-1]
        torch.testing.assert_close(x[:, ch, :k, :k], probe["crop_tl"], rtol=0, atol=atol)
        torch.testing.assert_close(x[:, ch, -k:, -k:], probe["crop_br"], rtol=0, atol=atol)


def aggregator_from_fixture(c: dict):
    """An :class:`~geoprior.Aggregator` built from a fixture's aggregator config block."""
    from geoprior import Aggregator

    pe = c["patch_embed"]
    dinov2 = pe["type"] != "conv"
    return Aggregator(
        embed_dim=c["embed_dim"], depth=c["depth"], num_heads=c["num_heads"], mlp_ratio=c["mlp_ratio"],
        num_register_tokens=c["num_register_tokens"], second_axis=c["aa_order"][1],
        tokenizer="dinov2" if dinov2 else "conv", tokenizer_depth=pe.get("depth", 0),
        tokenizer_heads=pe.get("num_heads"), patch_size=c["patch_size"], img_size=c["img_size"],
        qk_norm=c["qk_norm"], rope_freq=c["rope_freq"],
    )


def fixture_frames(folder, tag, H, W, S):
    imgs = []
    for s in range(S):
        bgr = cv2.imread(str(folder / f"{tag}_{H}x{W}_frame{s}.png"), cv2.IMREAD_COLOR)
        imgs.append(torch.from_numpy(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).astype(np.float32) / 255).permute(2, 0, 1))
    return torch.stack(imgs)[None]


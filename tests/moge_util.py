"""Helpers shared by the MoGe tests: fixture-sized configs and ``model.pt`` files laid out like MoGe's."""
from __future__ import annotations

from pathlib import Path

import torch

from geoprior.baselines.moge import MoGe1, MoGe2

TINY_SIZES = {"embed_dim": 64, "depth": 8, "num_heads": 4}


def write_moge_file(path: Path, model_config: dict, state_dict: dict[str, torch.Tensor]) -> Path:
    """A ``model.pt`` as MoGe's training script saves it: ``{'model_config': dict, 'model': state_dict}``."""
    torch.save({"model_config": model_config, "model": {k: v.clone() for k, v in state_dict.items()}}, path)
    return path


def fixture_file(tmp_path: Path, version: int) -> tuple[Path, dict, dict[str, torch.Tensor]]:
    """(model.pt with the moge_tiny weights of ``version``, fixture JSON, fixture tensors)."""
    from fixtures_util import load_fixture, subtree

    meta, t = load_fixture("moge_tiny")
    sd = subtree(t, f"moge{version}/")
    path = write_moge_file(tmp_path / f"moge{version}.pt", meta["config"][f"v{version}"], sd)
    return path, meta, t


SMALL = {"embed_dim": 32, "depth": 4, "num_heads": 2}


V1_CONFIG = {"encoder": "dinov2_vitl14", "intermediate_layers": 4, "dim_proj": 16, "dim_upsample": [16, 8, 8],
             "dim_times_res_block_hidden": 2, "num_res_blocks": 1, "last_conv_channels": 8, "output_mask": True}


def _stack(conf: dict, widths: list[int], out: list) -> dict:
    return {"dim_in": conf, "dim_res_blocks": widths, "dim_out": out, "num_res_blocks": [0, 1, 1, 1, 0],
            "resamplers": ["conv_transpose"] * 3 + ["bilinear"], "res_block_in_norm": "none",
            "res_block_hidden_norm": "none"}


W = [16, 8, 8, 8, 8]


V2_CONFIG = {"encoder": {"backbone": "dinov2_vitl14", "intermediate_layers": [0, 1, 2, 3], "dim_out": 16},
             "neck": _stack([18, 2, 2, 2, 2], W, None), "points_head": _stack(W, W, [None] * 4 + [3]),
             "mask_head": _stack(W, W, [None] * 4 + [1]), "normal_head": _stack(W, W, [None] * 4 + [3]),
             "scale_head": {"dims": [32, 16, 1]}}


def random_moge_file(tmp_path: Path, version: int, seed: int = 0) -> tuple[Path, torch.nn.Module]:
    torch.manual_seed(seed)
    model = (MoGe1(**V1_CONFIG, backbone_sizes=SMALL) if version == 1 else MoGe2(**V2_CONFIG, backbone_sizes=SMALL))
    for p in model.parameters():
        torch.nn.init.normal_(p, std=0.2)
    sd = dict(model.state_dict())
    prefix = "" if version == 1 else "encoder."
    sd[prefix + "image_mean"] = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    sd[prefix + "image_std"] = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    config = V1_CONFIG if version == 1 else V2_CONFIG
    return write_moge_file(tmp_path / f"v{version}.pt", config, sd), model


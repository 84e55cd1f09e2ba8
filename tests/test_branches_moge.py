"""MoGe as a geometry backbone: the TokenBackbone seam, strict loading of MoGe files, presets, training."""
from __future__ import annotations

import os
import re
from pathlib import Path

import pytest
import torch
from fixtures_util import shared_file_missing
from moge_util import SMALL, V1_CONFIG, V2_CONFIG, _stack, random_moge_file, write_moge_file

from geoprior import CheckpointError, GeometryBranch, GeoUniPS, MoGeBackbone, MoGeConfig, TokenBackbone
from geoprior.baselines.moge import MoGe1, MoGe2, load_moge
from geoprior.branches.aggregator import standardize
from geoprior.branches.moge import default_moge_layers, moge_variant
from geoprior.train import load_init

SPEC = Path(os.environ.get("GEOPRIOR_SPEC", Path(__file__).resolve().parents[1].parent / "shared" / "spec")) \
    / "moge_state_dict_keys.txt"


def _edited(tmp_path: Path, src: Path, edit) -> Path:
    obj = torch.load(src, weights_only=True)
    edit(obj["model"])
    torch.save(obj, tmp_path / "edited.pt")
    return tmp_path / "edited.pt"


# --------------------------------------------------------------------------------------------------- the seam


def test_backbones_expose_the_protocol():
    branch = GeometryBranch.from_preset("micro")
    moge = GeometryBranch.from_preset("micro_moge")
    for b in (branch.backbone, moge.backbone):
        assert isinstance(b, TokenBackbone)
    assert (branch.backbone.token_dim, branch.backbone.patch_start_idx, branch.backbone.mixes_frames) == (64, 5, True)
    assert (moge.backbone.token_dim, moge.backbone.patch_start_idx, moge.backbone.mixes_frames) == (32, 1, False)
    assert moge.projector.norm.normalized_shape == (32,) and moge.frame_only and moge.layers == (0, 1, 2, 3)
    with pytest.raises(ValueError, match="cannot mix frames"):
        moge.frame_only = False


def test_branch_rejects_a_projector_of_the_wrong_width_or_depth():
    moge = GeometryBranch.from_preset("micro_moge")
    vggt = GeometryBranch.from_preset("micro")
    with pytest.raises(ValueError, match="64-wide tokens but MoGeBackbone gives 32"):
        GeometryBranch(moge.backbone, vggt.projector)
    with pytest.raises(TypeError, match="not a TokenBackbone"):
        GeometryBranch(torch.nn.Identity(), moge.projector)


def test_moge_branch_is_per_image_frozen_and_shaped():
    torch.manual_seed(0)
    branch = GeometryBranch.from_preset("micro_moge").train()
    assert not branch.backbone.training and all(not p.requires_grad for p in branch.backbone.parameters())
    images = torch.rand(1, 3, 3, 112, 112)
    out = branch(images)
    assert out.shape == (1, 3, 16, 56, 56)
    out.square().mean().backward()
    assert all(p.grad is None for p in branch.backbone.parameters())
    assert any(p.grad is not None for p in branch.projector.parameters())
    with torch.no_grad():  # no cross-frame mixing: image 0 alone gives the same map
        torch.testing.assert_close(branch(images[:, :1]), out[:, :1].detach(), rtol=0, atol=1e-6)


def test_named_variants_and_default_taps():
    assert default_moge_layers(24) == (4, 11, 17, 23) and default_moge_layers(12) == (2, 5, 8, 11)
    b = moge_variant("moge2_vitb")
    assert (b.version, b.embed_dim, b.depth, b.num_heads) == (2, 768, 12, 12)
    with pytest.raises(ValueError, match="unknown MoGe variant"):
        moge_variant("moge3")


def _spec_section(letter: str) -> dict[str, list[int]]:
    if not SPEC.exists():
        shared_file_missing(f"MoGe key listing {SPEC} is absent (set GEOPRIOR_SPEC or place shared/ beside the repo)")
    text = SPEC.read_text().split("# === Section ")
    body = next(s for s in text if s.startswith(letter + ":"))
    return {m[1]: [int(d) for d in m[2].split(",")] for m in re.finditer(r"^(\S+) \[([\d,]+)\]$", body, re.M)}


def test_vitl_models_match_the_released_key_listings():
    """MoGe-1 ViT-L and MoGe-2-normal ViT-L built on meta: every key and shape of the spec's listing (sections A, B)
    except the two ImageNet buffers, which the loader checks and drops."""
    v1_cfg = {"encoder": "dinov2_vitl14", "intermediate_layers": 4, "dim_upsample": [256, 128, 64],
              "dim_times_res_block_hidden": 2, "num_res_blocks": 2, "last_conv_channels": 32}
    full = dict(V2_CONFIG)
    full["encoder"] = {"backbone": "dinov2_vitl14", "intermediate_layers": [5, 11, 17, 23], "dim_out": 1024}
    widths = [1024, 256, 128, 64, 32]
    full["neck"] = _stack([1026, 2, 2, 2, 2], widths, None) | {"num_res_blocks": [0, 2, 2, 2, 0]}
    for head, c in (("points_head", 3), ("mask_head", 1), ("normal_head", 3)):
        full[head] = _stack(widths, widths, [None] * 4 + [c])
    full["scale_head"] = {"dims": [1024, 1024, 1024, 1]}
    with torch.device("meta"):
        models = {"A": MoGe1(**v1_cfg), "B": MoGe2(**full)}
    for letter, model in models.items():
        expected = {k: v for k, v in _spec_section(letter).items() if not k.endswith(("image_mean", "image_std"))}
        ours = {k: list(v.shape) for k, v in model.state_dict().items()}
        assert ours == expected


def test_moge_presets_build_on_meta_with_the_right_projector():
    with torch.device("meta"):
        single = GeoUniPS.from_preset("geometry_only_moge")
        dual = GeoUniPS.from_preset("dual_moge")
    assert single.light is None and single.config.decoder.scales == "single"
    assert single.config.decoder.embedding == "pixel" and dual.light is not None
    assert sum(p.numel() for p in single.geometry.projector.parameters()) == 19_948_416  # spec section 1.5, A
    assert sum(p.numel() for p in single.geometry.backbone.parameters()) == 304_368_640  # spec section 1.4


# --------------------------------------------------------------------------------------------------- strict loads


@pytest.mark.parametrize("version", [1, 2])
def test_from_moge_reads_the_backbone_strictly(tmp_path, version):
    path, model = random_moge_file(tmp_path, version)
    enc = MoGeConfig(version=version, **SMALL)
    branch = GeometryBranch.from_moge(path, layers=(0, 1, 2, 3), encoder=enc)
    src = model.backbone if version == 1 else model.encoder.backbone
    assert branch.backbone.backbone.state_dict().keys() == src.state_dict().keys()
    for k, v in src.state_dict().items():
        assert torch.equal(branch.backbone.backbone.state_dict()[k], v), k
    images = torch.rand(1, 2, 3, 56, 70)
    with torch.no_grad():
        ours = branch.tokens(images)
        ref = src.intermediate_layers(standardize(images[0]), [0, 1, 2, 3])
    for a, b in zip(ours, ref):
        torch.testing.assert_close(a[0], b)


def test_from_moge_names_key_problems(tmp_path):
    path, _ = random_moge_file(tmp_path, 1)
    enc = MoGeConfig(version=1, **SMALL)
    with pytest.raises(CheckpointError, match=r"asked for MoGe-2, but the file is MoGe-1"):
        GeometryBranch.from_moge(path, version=2, encoder=enc)
    missing = _edited(tmp_path, path, lambda sd: sd.pop("backbone.blocks.2.ls1.gamma"))
    with pytest.raises(CheckpointError, match=r"missing \(1\): blocks\.2\.ls1\.gamma"):
        GeometryBranch.from_moge(missing, encoder=enc)
    extra = _edited(tmp_path, path, lambda sd: sd.__setitem__("backbone.register_tokens", torch.zeros(1, 4, 32)))
    with pytest.raises(CheckpointError, match=r"unexpected \(1\): register_tokens"):
        GeometryBranch.from_moge(extra, encoder=enc)
    with pytest.raises(CheckpointError, match=r"mis-shaped .*cls_token: file \[1, 1, 32\] vs model \[1, 1, 1024\]"):
        GeometryBranch.from_moge(path)  # the config says ViT-L, the tensors are 32 wide
    head_gone = _edited(tmp_path, path, lambda sd: sd.pop("head.projects.0.bias"))
    GeometryBranch.from_moge(head_gone, encoder=enc)  # the branch never reads the head
    with pytest.raises(CheckpointError, match=r"missing \(1\): head\.projects\.0\.bias"):
        load_moge(head_gone, backbone_sizes=SMALL)  # the whole model does, strictly


def test_load_moge2_is_strict_where_upstream_is_not(tmp_path):
    path, model = random_moge_file(tmp_path, 2)
    loaded = load_moge(path, backbone_sizes=SMALL)
    image = torch.rand(1, 3, 40, 60)
    with torch.no_grad():
        a, b = loaded(image, 12), model.eval()(image, 12)
    torch.testing.assert_close(a.normal, b.normal)
    assert a.normal.shape == (1, 40, 60, 3) and a.metric_scale.shape == (1,)
    gone = _edited(tmp_path, path, lambda sd: sd.pop("normal_head.output_blocks.4.weight"))
    with pytest.raises(CheckpointError, match=r"normal_head\.output_blocks\.4\.weight"):
        load_moge(gone, backbone_sizes=SMALL)
    wrong = _edited(tmp_path, path, lambda sd: sd["encoder.image_std"].fill_(1.0))
    with pytest.raises(CheckpointError, match="is not the ImageNet std"):
        load_moge(wrong, backbone_sizes=SMALL)


def test_training_init_from_a_moge_file(tmp_path):
    torch.manual_seed(0)
    model = GeoUniPS.from_preset("micro_moge")
    src = MoGe1(**(V1_CONFIG | {"dim_proj": 8}), backbone_sizes=SMALL)
    sd = dict(src.state_dict()) | {"image_mean": torch.zeros(1, 3, 1, 1), "image_std": torch.ones(1, 3, 1, 1)}
    path = write_moge_file(tmp_path / "m.pt", V1_CONFIG, sd)
    load_init(model, path)
    assert torch.equal(model.geometry.backbone.backbone.blocks[3].mlp.fc2.weight, src.backbone.blocks[3].mlp.fc2.weight)
    with pytest.raises(CheckpointError, match="not a MoGe backbone"):
        load_init(GeoUniPS.from_preset("micro"), path)


def test_micro_moge_trains_with_the_existing_loop(tmp_path):
    from helpers import preserved_global_state, tiny_config, write_perp_scenes

    from geoprior.train import build_model, train

    data = write_perp_scenes(tmp_path / "data", 3)
    cfg = tiny_config(data, tmp_path / "run", preset="micro_moge", steps=2, val_every=0, ckpt_every=2)
    with preserved_global_state():
        torch.manual_seed(cfg.seed)  # train() seeds with cfg.seed before building the model
        fresh = build_model(cfg)
        result = train(cfg)
    trained = result.model
    assert isinstance(trained.geometry.backbone, MoGeBackbone)
    for a, b in zip(fresh.geometry.backbone.parameters(), trained.geometry.backbone.parameters()):
        assert torch.equal(a, b)  # frozen
    assert any(not torch.equal(a, b) for a, b in zip(fresh.geometry.projector.parameters(),
                                                     trained.geometry.projector.parameters()))

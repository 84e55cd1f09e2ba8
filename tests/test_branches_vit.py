"""A timm ViT as the frozen geometry backbone: timm's DINOv2 ViT/14-reg4 equals our DinoV2 to 0.0 with weights
converted either way (position-embedding resampling included), the real ViT-L key lists convert, files of every
kind load, and timm is imported only when such a backbone is built."""
import subprocess
import sys

import pytest
import torch

from geoprior import DPTConfig, GeometryBranch, GeoUniPS, TimmBackbone, TimmConfig
from geoprior.branches import Aggregator, DinoV2, DinoV2Backbone
from geoprior.branches.vit import TIMM_DINOV2, dinov2_to_timm, timm_state_dict, timm_to_dinov2
from geoprior.checkpoint import CheckpointError, check_state_dict, save_safetensors
from geoprior.models import infer_preset, match_presets

timm = pytest.importorskip("timm")

DIM, DEPTH, HEADS, IMG = 64, 4, 4, 112  # grid 8x8: small, and the same architecture as ViT-L/14-reg4
SIZES = [(112, 112), (112, 84), (70, 126)]  # the trained grid, then two resampled position embeddings
TAPS = [3, 0, 1, 1]


def _random_(module: torch.nn.Module, seed: int) -> torch.nn.Module:
    """Every parameter random and O(1) (cls, registers, pos-embed, LayerScale, norms), as the fixtures draw them."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * 0.3 + (1.0 if p.ndim == 1 and p.shape[0] == DIM else 0.0))
    return module.eval()


def _ours(seed: int | None = 0) -> DinoV2:
    dino = DinoV2(DIM, DEPTH, HEADS, img_size=IMG)
    return _random_(dino, seed) if seed is not None else dino.eval()


def _timm(seed: int | None = None) -> TimmBackbone:
    backbone = TimmBackbone(TimmConfig(img_size=IMG, overrides=(("depth", DEPTH), ("embed_dim", DIM),
                                                                 ("num_heads", HEADS))))
    return _random_(backbone, seed) if seed is not None else backbone.eval()


def _images(H: int, W: int, K: int = 2) -> torch.Tensor:
    return torch.rand(2, K, 3, H, W, generator=torch.Generator().manual_seed(H * W))


@torch.no_grad()
def test_timm_dinov2_equals_ours_with_our_weights_converted():
    ours = DinoV2Backbone(_ours())
    theirs = _timm()
    theirs.load_weights(ours.backbone.state_dict())
    assert (theirs.patch_start_idx, theirs.token_dim, theirs.depth, theirs.patch_size) == (5, DIM, DEPTH, 14)
    for H, W in SIZES:
        a, b = ours(_images(H, W), TAPS), theirs(_images(H, W), TAPS)
        assert len(a) == len(b) == len(TAPS)
        for x, y in zip(a, b):
            assert x.shape == (2, 2, 5 + (H // 14) * (W // 14), DIM)
            assert (x - y).abs().max().item() == 0.0, (H, W)
    assert not torch.equal(a[0], a[1])  # the taps differ: the comparison is not vacuous


@torch.no_grad()
def test_ours_equals_timm_dinov2_with_timm_weights_converted():
    theirs = _timm(seed=1)
    ours = DinoV2Backbone(_ours(seed=None))
    ours.backbone.load_state_dict(timm_to_dinov2(theirs.vit.state_dict()), strict=True)
    for H, W in SIZES:
        for x, y in zip(ours(_images(H, W), TAPS), theirs(_images(H, W), TAPS)):
            assert (x - y).abs().max().item() == 0.0, (H, W)
    back = dinov2_to_timm(timm_to_dinov2(theirs.vit.state_dict()))
    assert all(torch.equal(back[k], v) for k, v in theirs.vit.state_dict().items()) and back.keys() == \
        theirs.vit.state_dict().keys()


@torch.no_grad()
def test_without_registers_the_cls_keeps_its_position_entry():
    ours = DinoV2Backbone(_random_(DinoV2(DIM, 2, HEADS, num_register_tokens=0, img_size=IMG), seed=5))
    theirs = TimmBackbone(TimmConfig("vit_small_patch14_dinov2", img_size=IMG,
                                     overrides=(("depth", 2), ("embed_dim", DIM), ("num_heads", HEADS))))
    theirs.load_weights(ours.backbone.state_dict())
    assert theirs.vit.pos_embed.shape == (1, 1 + 8 * 8, DIM) and theirs.patch_start_idx == 1
    x = _images(70, 126)
    assert (ours(x, [1])[0] - theirs(x, [1])[0]).abs().max().item() == 0.0
    assert torch.equal(timm_to_dinov2(theirs.vit.state_dict())["pos_embed"], ours.backbone.pos_embed)


def test_geometry_branch_with_timm_backbone_equals_our_dinov2_branch(tmp_path):
    dino = _ours(seed=2)
    save_safetensors(dino, tmp_path / "dinov2.safetensors")  # Meta's DINOv2 key names
    branch = GeometryBranch.from_timm(TIMM_DINOV2, weights=tmp_path / "dinov2.safetensors", img_size=IMG,
                                      dpt=DPTConfig(features=16, out_channels=(8, 16, 32, 32)),
                                      depth=DEPTH, embed_dim=DIM, num_heads=HEADS)
    assert isinstance(branch.backbone, TimmBackbone) and branch.layers == (0, 1, 2, 3) and branch.frame_only
    reference = GeometryBranch(DinoV2Backbone(dino), branch.projector)
    images = _images(112, 84, K=2)
    with torch.no_grad():
        out = branch(images)
        assert out.shape == (2, 2, 16, 56, 42)
        assert (out - reference(images)).abs().max().item() == 0.0
    # frozen: no gradient reaches the backbone, and it stays in eval mode
    branch.train()
    assert not branch.backbone.training and not any(p.requires_grad for p in branch.backbone.parameters())
    branch(images).sum().backward()
    assert all(p.grad is None for p in branch.backbone.parameters())
    assert any(p.grad is not None for p in branch.projector.parameters())


def test_real_vit_l_key_lists_convert_both_ways():
    with torch.device("meta"):
        ours = DinoV2()  # VGGT's tokenizer: ViT-L/14, 4 registers, 518² (37x37 pos-embed grid)
        theirs = timm.create_model(TIMM_DINOV2, pretrained=False, num_classes=0, dynamic_img_size=True)
    assert check_state_dict(theirs, dinov2_to_timm(ours.state_dict())) == ([], [], [])
    assert check_state_dict(ours, timm_to_dinov2(theirs.state_dict())) == ([], [], [])
    assert len(ours.state_dict()) == 344 and len(theirs.state_dict()) == 343  # mask_token is ours alone


@torch.no_grad()
def test_a_vggt_file_gives_its_tokenizer_to_the_timm_backbone():
    agg = Aggregator(embed_dim=DIM, depth=2, num_heads=HEADS, tokenizer_depth=DEPTH, img_size=IMG)
    _random_(agg, seed=3)
    theirs = _timm()
    theirs.load_weights({f"aggregator.{k}": v for k, v in agg.state_dict().items()} | {"camera_head.x": torch.ones(1)})
    x = _images(84, 112)
    patches = agg.patch_embed(agg.standardize(x).flatten(0, 1))  # the aggregator's normed DINOv2 patch tokens
    assert (theirs(x, [DEPTH - 1])[0][:, :, 5:].flatten(0, 1) - patches).abs().max().item() == 0.0


def test_conversions_refuse_the_other_format():
    with pytest.raises(CheckpointError, match="not a DINOv2 state dict"):
        dinov2_to_timm(_timm().vit.state_dict())
    with pytest.raises(CheckpointError, match="not a timm ViT state dict"):
        timm_to_dinov2(_ours().state_dict())
    sd = _timm().vit.state_dict()
    assert timm_state_dict({f"module.{k}": v for k, v in sd.items()}).keys() == sd.keys()
    with pytest.raises(ValueError, match="out of range for depth 4"):
        _timm()(_images(28, 28), [4])
    with pytest.raises(ValueError, match="not a multiple of the patch size 14"):
        _timm()(_images(28, 30), [0])


def test_timm_presets_build_and_run(tmp_path):
    model = GeoUniPS.from_preset("micro_timm").eval()
    assert isinstance(model.geometry.backbone, TimmBackbone) and model.geometry.backbone.depth == 4
    images, mask = torch.rand(1, 2, 3, 64, 64), torch.ones(1, 1, 64, 64)
    with torch.no_grad():
        normals = model(images, mask, generator=0)
    assert normals.shape == (1, 3, 64, 64) and torch.isfinite(normals).all()
    paper = GeoUniPS.from_preset("geometry_only_timm", device="meta")  # ViT-L: no memory, no init
    assert paper.geometry.backbone.vit.pos_embed.is_meta and paper.light is None
    assert paper.geometry.backbone.vit.pos_embed.shape == (1, 37 * 37, 1024)
    assert infer_preset(model.state_dict()) == "micro_timm"
    matches, problems = match_presets(GeoUniPS.from_preset("micro", device="meta").state_dict())
    assert matches == ["micro"] and not any(name.endswith("_timm") for name in problems)


def test_train_init_loads_a_dinov2_file_into_a_timm_preset(tmp_path):
    from geoprior.train.model_setup import load_init

    model = GeoUniPS.from_preset("micro_timm")
    dino = _random_(DinoV2(32, 4, 2, img_size=112), seed=4)
    torch.save(dino.state_dict(), tmp_path / "dinov2_vits14_reg4_pretrain.pth")
    load_init(model, tmp_path / "dinov2_vits14_reg4_pretrain.pth")
    assert torch.equal(model.geometry.backbone.vit.reg_token, dino.register_tokens)
    assert torch.equal(model.geometry.backbone.vit.blocks[3].ls2.gamma, dino.blocks[3].ls2.gamma)


_WITHOUT_TIMM = """
import sys
import geoprior.cli, geoprior.branches.vit
from geoprior import GeoUniPS
print("timm imported:", "timm" in sys.modules)
sys.modules["timm"] = None  # from here on as on an install without the extra
from geoprior.models import infer_preset
micro = GeoUniPS.from_preset("micro")  # other presets never need it, nor does finding a checkpoint's preset
assert infer_preset(micro.state_dict()) == "micro"
try:
    GeoUniPS.from_preset("micro_timm")
except geoprior.extras.MissingExtra as err:
    print(err)
"""


def test_timm_is_imported_only_for_a_timm_backbone():
    done = subprocess.run([sys.executable, "-c", _WITHOUT_TIMM], capture_output=True, text=True, check=True)
    assert "timm imported: False" in done.stdout
    assert "a timm backbone (vit_large_patch14_reg4_dinov2) needs the optional package timm: pip install " \
           "'geoprior[timm]'" in done.stdout

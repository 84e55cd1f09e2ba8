"""Named configurations (presets) of GeoUniPS, kept as data. Below the branches (it needs only :mod:`geoprior.config`),
so a branch can build itself from a preset name without an import cycle."""
from __future__ import annotations

from dataclasses import replace

from .config import AggregatorConfig, BranchConfig, DecoderConfig, DPTConfig, GeoUniPSConfig, MoGeConfig, TimmConfig
from .registry import Registry

__all__ = ["register_preset", "get_config", "list_presets"]

_PRESETS: Registry[GeoUniPSConfig] = Registry("preset")


def register_preset(name: str, config: GeoUniPSConfig) -> GeoUniPSConfig:
    """Add ``config`` under ``name`` (ValueError if the name is taken); returns it."""
    return _PRESETS.add(name, config)


def get_config(name: str | GeoUniPSConfig) -> GeoUniPSConfig:
    """The configuration of a preset (a config object passes through)."""
    return name if isinstance(name, GeoUniPSConfig) else _PRESETS.get(name)


def list_presets() -> list[str]:
    """The preset names, sorted."""
    return _PRESETS.names()


PAPER = register_preset("paper", GeoUniPSConfig())

_TINY_AGG = dict(embed_dim=64, num_heads=4)
_TINY_DPT = dict(out_channels=(16, 32, 64, 64))
register_preset("tiny", GeoUniPSConfig(
    geometry=BranchConfig(AggregatorConfig(depth=4, tokenizer_depth=2, **_TINY_AGG),
                          DPTConfig(layer_indices=(0, 1, 2, 3), **_TINY_DPT)),
    light=BranchConfig(AggregatorConfig(depth=2, second_axis="light", tokenizer="conv", **_TINY_AGG),
                       DPTConfig(layer_indices=(0, 0, 1, 1), **_TINY_DPT)),
))

# Encoder ablations (paper Table 4).
register_preset("dual", PAPER)
register_preset("geometry_only", replace(PAPER, light=None))
register_preset("light_only", replace(PAPER, geometry=None))

# Decoder variants (paper supplementary Table 1).
register_preset("paper_single_pixel", replace(PAPER, decoder=DecoderConfig(scales="single", embedding="pixel")))
register_preset("paper_dual_pixel", replace(PAPER, decoder=DecoderConfig(embedding="pixel")))
register_preset("paper_dual_patch21", replace(PAPER, decoder=DecoderConfig(embedding="patch", patch_size=21)))

# A few-hundred-thousand-parameter model for unit tests, demos and CPU training runs.
_MICRO_AGG = dict(embed_dim=32, num_heads=2, img_size=112)
_MICRO_DPT = dict(features=16, out_channels=(8, 16, 32, 32))
register_preset("micro", GeoUniPSConfig(
    geometry=BranchConfig(AggregatorConfig(depth=2, tokenizer_depth=1, **_MICRO_AGG),
                          DPTConfig(layer_indices=(0, 0, 1, 1), **_MICRO_DPT)),
    light=BranchConfig(AggregatorConfig(depth=2, second_axis="light", tokenizer="conv", **_MICRO_AGG),
                       DPTConfig(layer_indices=(0, 0, 1, 1), **_MICRO_DPT)),
    decoder=DecoderConfig(embed_dim=32, upsample_dim=32, aggregate_dim=48, num_heads=4, dim_feedforward=64,
                          pma_feedforward=64),
    encoder_resolution=112, glc_resolution=64, canonical_resolution=64,
))

# The demo model's family (docs/demo_model.md): micro light branch and decoder, a larger geometry branch whose
# backbone is pretrained on the geometry task (``geoprior train --task geometry``) and then frozen.
_DEMO_GEOMETRY = BranchConfig(AggregatorConfig(depth=4, tokenizer_depth=2, embed_dim=64, num_heads=4, img_size=112),
                              DPTConfig(layer_indices=(0, 1, 2, 3), features=16, out_channels=(16, 32, 64, 64)))
DEMO = register_preset("demo", replace(get_config("micro"), geometry=_DEMO_GEOMETRY))
register_preset("demo_light_only", replace(DEMO, geometry=None))

# MoGe as the frozen geometry backbone (paper Table 4, "Encoder_Geo w/ MoGe"): MoGe-1 ViT-L, taps 4/11/17/23,
# a DPT projector reading its 1024-wide tokens. Initialise the backbone with GeometryBranch.from_moge / --init.
_MOGE_GEOMETRY = BranchConfig(dpt=DPTConfig(layer_indices=(4, 11, 17, 23)), moge=MoGeConfig(version=1))
register_preset("geometry_only_moge", GeoUniPSConfig(
    geometry=_MOGE_GEOMETRY, light=None, decoder=DecoderConfig(scales="single", embedding="pixel")))
register_preset("dual_moge", replace(PAPER, geometry=_MOGE_GEOMETRY))
register_preset("micro_moge", replace(
    get_config("micro"),
    geometry=BranchConfig(dpt=DPTConfig(layer_indices=(0, 1, 2, 3), **_MICRO_DPT),
                          moge=MoGeConfig(embed_dim=32, depth=4, num_heads=2))))

# A timm ViT as the frozen geometry backbone (the timm extra), by default DINOv2 ViT-L/14-reg4 (VGGT's own tokenizer,
# alone: no frame or global attention), taps 4/11/17/23; another timm ViT: replace(..., timm=TimmConfig(name=...)) or
# GeometryBranch.from_timm(name). Initialise the backbone with --init (a DINOv2, VGGT-1B or timm file).
_TIMM_GEOMETRY = BranchConfig(dpt=DPTConfig(layer_indices=(4, 11, 17, 23)), timm=TimmConfig())
register_preset("geometry_only_timm", GeoUniPSConfig(
    geometry=_TIMM_GEOMETRY, light=None, decoder=DecoderConfig(scales="single", embedding="pixel")))
register_preset("dual_timm", replace(PAPER, geometry=_TIMM_GEOMETRY))
register_preset("micro_timm", replace(
    get_config("micro"),
    geometry=BranchConfig(dpt=DPTConfig(layer_indices=(0, 1, 2, 3), **_MICRO_DPT), timm=TimmConfig(
        img_size=112, overrides=(("depth", 4), ("embed_dim", 32), ("num_heads", 2))))))

"""Configurations as data: one frozen dataclass per component, nested in :class:`GeoUniPSConfig`."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

__all__ = ["AggregatorConfig", "MoGeConfig", "TimmConfig", "DPTConfig", "BranchConfig", "DecoderConfig",
           "GeoUniPSConfig", "InferenceDefaults"]


@dataclass(frozen=True)
class AggregatorConfig:
    """Alternating-attention transformer (VGGT aggregator or the light aggregator)."""

    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    num_register_tokens: int = 4
    second_axis: Literal["global", "light"] = "global"
    tokenizer: Literal["dinov2", "conv"] = "dinov2"
    tokenizer_depth: int = 24
    tokenizer_heads: int | None = None
    patch_size: int = 14
    img_size: int = 518
    qk_norm: bool = True
    rope_freq: float = 100.0
    init_values: float = 0.01


@dataclass(frozen=True)
class MoGeConfig:
    """MoGe's DINOv2 encoder as a frozen backbone (no registers, MoGe's pos-embed resampling, one image at a time).

    ``version`` 1 or 2 says where the file keeps it (``backbone.*`` / ``encoder.backbone.*``); ``norm_taps``
    passes every tapped block through the final LayerNorm, as MoGe's own heads read them.
    """

    version: int = 1
    embed_dim: int = 1024
    depth: int = 24
    num_heads: int = 16
    mlp_ratio: float = 4.0
    patch_size: int = 14
    img_size: int = 518
    norm_taps: bool = True

    def __post_init__(self) -> None:
        if self.version not in (1, 2):
            raise ValueError(f"MoGe version must be 1 or 2, got {self.version!r}")


@dataclass(frozen=True)
class TimmConfig:
    """A timm ViT, made by name, as the frozen geometry backbone (one image at a time; the ``timm`` extra).

    ``name``: a timm model (default DINOv2 ViT-L/14 with 4 registers; its keys convert exactly to and from
    ours, :mod:`geoprior.branches.vit`). ``pretrained``: let timm fetch its own weights (needs the network;
    otherwise load a file: ``GeometryBranch.from_timm(weights=...)`` or ``geoprior train --init``).
    ``img_size``: the size the position embedding is laid out for (other sizes resample it; None: the model's
    own, 518 for timm's DINOv2). ``norm_taps``:
    pass every tapped block through the final LayerNorm. ``overrides``: more ``timm.create_model`` keywords as
    (name, value) pairs, e.g. ``(("depth", 4), ("embed_dim", 64), ("num_heads", 4))`` for a small model.
    """

    name: str = "vit_large_patch14_reg4_dinov2"
    pretrained: bool = False
    img_size: int | None = None
    norm_taps: bool = True
    overrides: tuple[tuple[str, object], ...] = ()


@dataclass(frozen=True)
class DPTConfig:
    """Feature-only DPT projector; ``layer_indices`` pick the aggregator layers it reads.

    ``frames_chunk_size`` images are projected at a time (the official code uses 8; the result does not
    depend on it, only the memory does).
    """

    features: int = 128
    out_channels: tuple[int, int, int, int] = (256, 512, 1024, 1024)
    layer_indices: tuple[int, int, int, int] = (4, 11, 17, 23)
    down_ratio: int = 2
    frames_chunk_size: int = 2


@dataclass(frozen=True)
class BranchConfig:
    """A feature branch: backbone tokens -> DPT map. ``frame_only`` skips global attention.

    The backbone is the aggregator, unless ``moge`` or ``timm`` is set (not both): then it is that MoGe encoder
    or timm ViT (geometry branch only) and ``aggregator`` is unused.
    """

    aggregator: AggregatorConfig = field(default_factory=AggregatorConfig)
    dpt: DPTConfig = field(default_factory=DPTConfig)
    frame_only: bool = False
    moge: MoGeConfig | None = None
    timm: TimmConfig | None = None

    def __post_init__(self) -> None:
        if self.moge is not None and self.timm is not None:
            raise ValueError("a branch has one backbone: set moge or timm, not both")


@dataclass(frozen=True)
class DecoderConfig:
    """SDM-UniPS-style pixel decoder.

    ``scales``: "dual" (base pass on the GLC, fine pass conditioned on the base normal; official) or
    "single" (fine pass only). ``embedding`` of the raw observations: "mlp" (3->32->256, official),
    "pixel" (one linear layer on the pixel's RGB) or "patch" (one linear layer on a ``patch_size``²
    RGB neighbourhood).
    """

    scales: Literal["dual", "single"] = "dual"
    embedding: Literal["mlp", "pixel", "patch"] = "mlp"
    patch_size: int = 21
    embed_dim: int = 256
    upsample_dim: int = 256
    aggregate_dim: int = 384
    num_heads: int = 8
    dim_feedforward: int = 1024
    pma_feedforward: int = 512
    dropout: float = 0.1


@dataclass(frozen=True)
class GeoUniPSConfig:
    """The whole model. Either branch may be None (encoder ablations), not both."""

    geometry: BranchConfig | None = field(default_factory=BranchConfig)
    light: BranchConfig | None = field(
        default_factory=lambda: BranchConfig(
            AggregatorConfig(depth=12, second_axis="light", tokenizer="conv"),
            DPTConfig(layer_indices=(2, 5, 8, 11)),
        )
    )
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    encoder_resolution: int = 518
    glc_resolution: int = 256
    canonical_resolution: int = 256
    glc_smoothing: bool = True
    smoothing_sigma: float = 1.0

    def __post_init__(self) -> None:
        if self.geometry is None and self.light is None:
            raise ValueError("GeoUniPSConfig needs at least one of the geometry and light branches")


@dataclass(frozen=True)
class InferenceDefaults:
    """Working-resolution defaults a model is best run at (:class:`~geoprior.Predictor` uses them when not told
    otherwise): the official 512 / 512 / 10000, or what a checkpoint's sidecar ``"inference"`` entry says.
    ``scalable``: a model trained on small tiles runs at full resolution in polyphase tiles (sidecar
    ``"scalable": true``). ``pixel_samples``: the decoder's chunk (its cross-pixel attention grows with its square)."""

    max_res: int = 512
    tile_size: int = 512
    scalable: bool = False
    pixel_samples: int = 10000

    @classmethod
    def from_sidecar(cls, sidecar: dict) -> InferenceDefaults:
        values = sidecar.get("inference") or {}
        return cls(**{k: int(values[k]) for k in ("max_res", "tile_size", "pixel_samples") if k in values},
                   scalable=bool(values.get("scalable", False)))

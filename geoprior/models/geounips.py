"""GeoUniPS: geometry + light branches -> global lighting context -> pixel decoder -> normals."""
from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..branches import GeometryBranch, LightBranch
from ..checkpoint import CheckpointError, check_state_dict, load_strict
from ..config import GeoUniPSConfig, InferenceDefaults
from ..decoder import PixelDecoder
from ..decoder.context import build_glc, smooth_glc, smoothing_kernel_size
from ..precision import PrecisionLike, PrecisionPolicy, at_least_float32
from ..presets import get_config, list_presets
from .sidecar import Problems, closest_preset, problem_summary, read_geounips_state_dict, read_sidecar

if TYPE_CHECKING:
    from ..hub import KnownWeights

__all__ = ["GeoUniPS", "PretrainedFile", "encoder_input", "infer_preset", "match_presets", "read_pretrained"]

# Our module path -> official checkpoint prefix; state_dict() speaks the official names, in the official order.
_OFFICIAL_NAMES = (
    ("geometry.backbone.", "aggregator."),
    ("light.backbone.", "light_aggregator."),
    ("geometry.projector.", "geometric_extractor."),
    ("light.projector.", "photometric_extractor."),
    ("decoder.", ""),
)


def _to_official(key: str) -> tuple[int, str]:
    for rank, (ours, official) in enumerate(_OFFICIAL_NAMES):
        if key.startswith(ours):
            return rank, official + key[len(ours):]
    return len(_OFFICIAL_NAMES), key


def _from_official(key: str) -> str:
    if key.startswith(tuple(ours for ours, _ in _OFFICIAL_NAMES)):
        return key
    for ours, official in _OFFICIAL_NAMES[:-1]:
        if key.startswith(official):
            return ours + key[len(official):]
    return "decoder." + key


def _state_dict_hook(module: nn.Module, state_dict: dict, prefix: str, local_metadata) -> None:
    items = list(state_dict.items())
    state_dict.clear()
    ranked = []
    for i, (k, v) in enumerate(items):
        rank, name = _to_official(k[len(prefix):]) if k.startswith(prefix) else (-1, k[len(prefix):])
        ranked.append((rank, i, (prefix + name) if k.startswith(prefix) else k, v))
    for _, _, k, v in sorted(ranked, key=lambda r: (r[0], r[1])):
        state_dict[k] = v


def _load_hook(module, state_dict, prefix, local_metadata, strict, missing, unexpected, errors) -> None:
    for k in [k for k in state_dict if k.startswith(prefix)]:
        state_dict[prefix + _from_official(k[len(prefix):])] = state_dict.pop(k)


def _as_generator(generator: torch.Generator | int | None) -> torch.Generator | None:
    if isinstance(generator, int):
        return torch.Generator().manual_seed(generator)
    return generator


def encoder_input(images: Tensor, mask: Tensor, resolution: int) -> Tensor:
    """What the branches see: images [B, K, 3, H, W] masked by mask [B, 1, H, W] and resized (bilinear) to
    [B, K, 3, r, r], r = ``resolution``."""
    B, K = images.shape[:2]
    x = (images * mask[:, None]).flatten(0, 1)
    return F.interpolate(x, size=(resolution, resolution), mode="bilinear", align_corners=False).unflatten(0, (B, K))


class GeoUniPS(nn.Module):
    """Universal photometric stereo with a frozen geometric prior.

    ``state_dict()`` / ``load_state_dict()`` use the official checkpoint names (``aggregator.*``,
    ``light_aggregator.*``, ``geometric_extractor.*``, ``photometric_extractor.*``, decoder modules at the
    top level); the module tree itself reads ``geometry``, ``light``, ``decoder``.

    ``precision`` ("fp32", "mixed", "bf16" or a :class:`~geoprior.precision.PrecisionPolicy`) says which
    stages run in bfloat16; it is an attribute (default "fp32") and a keyword of ``forward``/``encode``/``decode``.
    """

    def __init__(self, config: GeoUniPSConfig = GeoUniPSConfig(), *, device=None, dtype=None) -> None:
        super().__init__()
        self.config = config
        f = {"device": device, "dtype": dtype}
        self.geometry = GeometryBranch.from_config(config.geometry, **f) if config.geometry else None
        self.light = LightBranch.from_config(config.light, **f) if config.light else None
        glc_dim = sum(b.out_channels for b in self.branches)
        self.decoder = PixelDecoder(glc_dim, config.decoder, **f)
        #: Preset name when built by name or inferred by :meth:`from_pretrained`; None for a bare config.
        self.preset: str | None = None
        #: Settings :class:`~geoprior.Predictor` defaults to (a checkpoint's sidecar may change them).
        self.inference_defaults = InferenceDefaults()
        #: What the weights file said about itself when :meth:`from_pretrained` loaded it (its header's settings
        #: over its sidecar's: ``preset``, ``inference``, notes); {} for fresh weights.
        self.pretrained_settings: dict[str, Any] = {}
        #: The local file :meth:`from_pretrained` read (a name or repo id resolved); None for fresh weights.
        self.pretrained_path: Path | None = None
        self.register_state_dict_post_hook(_state_dict_hook)
        self.register_load_state_dict_pre_hook(_load_hook)
        self.precision = "fp32"

    @property
    def precision(self) -> PrecisionPolicy:
        """Default precision policy of forward/encode/decode (set with a mode name or a policy)."""
        return self._precision

    @precision.setter
    def precision(self, value: PrecisionLike) -> None:
        self._precision = PrecisionPolicy.of(value)

    def _policy(self, precision: PrecisionLike | None) -> PrecisionPolicy:
        policy = self._precision if precision is None else PrecisionPolicy.of(precision)
        if policy.bf16_stages:
            dtype = next((p.dtype for p in self.decoder.parameters()), torch.float32)
            if dtype != torch.float32:
                raise ValueError(f"precision {policy.name!r} runs bf16 by autocast and needs float32 weights, the "
                                 f"model's are {dtype}; keep the weights float32 (or use precision 'fp32')")
        return policy

    # ----------------------------------------------------------------- construction
    @property
    def branches(self) -> list[nn.Module]:
        return [b for b in (self.geometry, self.light) if b is not None]

    @classmethod
    def from_preset(cls, name: str = "paper", *, device=None, dtype=None) -> "GeoUniPS":
        """Fresh weights for a named preset (see :func:`geoprior.list_presets`); works on ``meta``."""
        model = cls(get_config(name), device=device, dtype=dtype)
        model.preset = name
        return model

    @classmethod
    def from_pretrained(cls, name_or_path: str | Path, config: str | GeoUniPSConfig = "auto", *,
                        filename: str | None = None, revision: str | None = None, sha256: str | None = None,
                        device=None, dtype=None) -> "GeoUniPS":
        """Official ``ckpt.pytmodel`` (keys may carry ``module.``) or our ``.safetensors``, loaded strictly: the one
        road for GeoUniPS weights (``geoprior predict`` / ``eval`` / ``demo``, ``convert``, ``ablation`` and
        ``train --init`` load through it).

        ``name_or_path``: a file, a folder, a known name (``"geounips"``) or a Hub repo id
        (``"marcotam2002/geounips"``, ``org/name@rev/file``), see :func:`geoprior.hub.locate_weights`.
        ``config="auto"``: a known file's preset and key filter come from its :data:`~geoprior.hub.KNOWN_WEIGHTS`
        entry; another file's preset is the one it names if that fits, else inferred from its keys and shapes
        (:func:`infer_preset`); :func:`read_pretrained` finds all this. What the file says about itself
        (:func:`~geoprior.models.sidecar.read_sidecar`: its safetensors header over its sidecar ``<stem>.json``) is
        kept as :attr:`pretrained_settings` (the file read: :attr:`pretrained_path`) and sets
        :attr:`inference_defaults` (e.g. the demo model's 64 / 64), which :class:`~geoprior.Predictor` uses.
        One copy of the weights: the model is built with its parameters on the meta device and takes the
        file's (memory-mapped) tensors, each converted alone when ``dtype`` / ``device`` differ.
        """
        from ..checkpoint import parameters_on_meta

        found = read_pretrained(name_or_path, config, filename=filename, revision=revision, sha256=sha256)
        with parameters_on_meta():
            model = cls(get_config(found.config))
        load_strict(model, found.state_dict, source=str(found.path), dtype=dtype, device=device)
        model.preset = found.preset
        model.pretrained_path, model.pretrained_settings = found.path, found.settings
        model.inference_defaults = InferenceDefaults.from_sidecar(found.settings)
        return model.to(device=device, dtype=dtype).eval()

    # ----------------------------------------------------------------- inference
    @staticmethod
    def _check_inputs(images: Tensor, mask: Tensor | None) -> Tensor:
        if images.ndim != 5 or images.shape[2] != 3:
            raise ValueError(f"images must be [B, K, 3, H, W], got {tuple(images.shape)}")
        if not images.is_floating_point():
            raise TypeError(f"images must be floating point (max-normalised), got {images.dtype}")
        B, _, _, H, W = images.shape
        if mask is None:
            return images.new_ones(B, 1, H, W)
        if mask.shape != (B, 1, H, W):
            raise ValueError(f"mask must be [B, 1, H, W] = {[B, 1, H, W]}, got {list(mask.shape)}")
        return mask.to(images.dtype)

    def encode(self, images: Tensor, mask: Tensor | None = None, *, precision: PrecisionLike | None = None) -> Tensor:
        """Global lighting context before smoothing.

        images [B, K, 3, H, W], mask [B, 1, H, W] -> GLC [B, K, C, g, g] (g = glc_resolution, C = 256
        for the paper: geometry channels first). Images are masked and resized to encoder_resolution².
        A branch run in bf16 (``precision``) hands float32 maps to the GLC.
        """
        policy = self._policy(precision)
        mask = self._check_inputs(images, mask)
        x = encoder_input(images, mask, self.config.encoder_resolution)
        maps = []
        for stage, branch in (("geometry", self.geometry), ("light", self.light)):
            if branch is not None:
                with policy.region(stage, x):
                    out = branch(x)
                maps.append(at_least_float32(out) if policy.is_bf16(stage) else out)
        with policy.region("context", x):
            if policy.is_bf16("context"):
                maps = [m.to(torch.bfloat16) for m in maps]
            return build_glc(maps, self.config.glc_resolution)

    def decode(self, glc: Tensor, images: Tensor, mask: Tensor | None = None, *,
               decoder_resolution: int | None = None, canonical_resolution: int | None = None,
               pixel_samples: int = 10000, generator: torch.Generator | int | None = None,
               chunks: Sequence[Sequence[Tensor]] | Sequence[Tensor] | None = None,
               precision: PrecisionLike | None = None) -> Tensor:
        """Normals from a context (:meth:`encode`) and the unmasked observations.

        glc [B, K, C, g, g], images [B, K, 3, H, W], mask [B, 1, H, W] -> unit normals [B, 3, Hd, Hd]
        (zeros outside the mask). The decoder grid is square, Hd = ``decoder_resolution`` (default H).
        ``chunks``: flat indices into the Hd×Hd grid replacing the random split (a list per stack, or one
        list when B = 1); ``generator`` (or an int seed) drives the random split. The GLC is smoothed and
        sampled in (at least) float32 unless a custom ``precision`` puts stage "context" in bf16.
        """
        policy = self._policy(precision)
        mask = self._check_inputs(images, mask)
        B, K, _, H, W = images.shape
        Hd = int(decoder_resolution or H)
        obs = F.interpolate(images.flatten(0, 1), size=(Hd, Hd), mode="bilinear", align_corners=False)
        mask_dec = F.interpolate(mask, size=(Hd, Hd), mode="nearest")
        glc = self._smooth_context(glc, Hd, canonical_resolution, policy)
        if chunks is not None and len(chunks) and isinstance(chunks[0], Tensor) and chunks[0].ndim == 1 and B == 1:
            chunks = [chunks]
        return self.decoder(glc, obs.unflatten(0, (B, K)), mask_dec, pixel_samples=pixel_samples,
                            generator=_as_generator(generator), chunks=chunks, precision=policy)

    def decode_pixels(self, glc: Tensor, images: Tensor, pixel_ids: Tensor, *,
                      canonical_resolution: int | None = None,
                      precision: PrecisionLike | None = None) -> dict[str, Tensor]:
        """Decoder outputs at chosen pixels of each stack, all stacks in one pass (the training forward).

        glc [B, K, C, g, g] (:meth:`encode`), images [B, K, 3, H, H] (the observations on the square decoder
        grid), pixel_ids [B, N] flat indices into H×H -> dict of [B, N, 3]: ``normal`` (unit), ``fine_raw`` and,
        for the dual decoder, ``base`` (unit) and ``base_raw``. The GLC is smoothed and sampled as in
        :meth:`decode`; there the pixels are the mask's, chunk by chunk, here the regressors attend across the N.
        """
        B, _, _, H, W = images.shape
        if H != W:
            raise ValueError(f"the decoder grid is square: images must be [B, K, 3, H, H], got {H}x{W}")
        if pixel_ids.shape[0] != B:
            raise ValueError(f"pixel_ids has {pixel_ids.shape[0]} rows for {B} stacks")
        policy = self._policy(precision)
        glc = self._smooth_context(glc, H, canonical_resolution, policy)
        return self.decoder.decode_pixel_sets(glc, images, pixel_ids, precision=policy)

    def _smooth_context(self, glc: Tensor, decoder_size: int, canonical_resolution: int | None,
                        policy: PrecisionPolicy) -> Tensor:
        """The GLC the decoder samples: [B, K, C, g, g] in (at least) float32, smoothed for a decoder grid of side
        ``decoder_size`` (stage "context": bf16 only in a custom policy)."""
        with policy.region("context", glc):
            glc = glc.to(torch.bfloat16) if policy.is_bf16("context") else at_least_float32(glc)
            if self.config.glc_smoothing:
                canon = int(canonical_resolution or self.config.canonical_resolution)
                glc = smooth_glc(glc, smoothing_kernel_size(decoder_size, canon), self.config.smoothing_sigma)
        return glc

    def forward(self, images: Tensor, mask: Tensor | None = None, *, decoder_resolution: int | None = None,
                pixel_samples: int = 10000, generator: torch.Generator | int | None = None,
                chunks: Sequence[Sequence[Tensor]] | Sequence[Tensor] | None = None,
                canonical_resolution: int | None = None, num_images: Sequence[int] | Tensor | None = None,
                precision: PrecisionLike | None = None) -> Tensor:
        """images [B, K, 3, H, W] (max-normalised), mask [B, 1, H, W] -> unit normals [B, 3, Hd, Hd].

        ``num_images[b]`` < K marks images ``num_images[b]:`` of stack b as padding: they are excluded
        from every attention (each such stack runs on its valid images alone). ``precision``: see the class doc.
        Returns float32 normals for float32 or bfloat16 images (float64 for float64).
        """
        policy = self._policy(precision)
        mask = self._check_inputs(images, mask)
        K = images.shape[1]
        kw = dict(decoder_resolution=decoder_resolution or images.shape[-2], pixel_samples=pixel_samples,
                  canonical_resolution=canonical_resolution, precision=policy)
        if num_images is not None:
            counts = [int(n) for n in torch.as_tensor(num_images).flatten()]
            if len(counts) != images.shape[0] or any(not 1 <= n <= K for n in counts):
                raise ValueError(f"num_images must give 1..{K} per stack, got {counts}")
            if any(n < K for n in counts):
                gen = _as_generator(generator)
                return torch.cat([
                    self(images[b:b + 1, :n], mask[b:b + 1], generator=gen,
                         chunks=None if chunks is None else [chunks[b]], **kw)
                    for b, n in enumerate(counts)])
        return self.decode(self.encode(images, mask, precision=policy), images, mask, generator=generator,
                           chunks=chunks, **kw)


# ----------------------------------------------------------------------------------------------------- presets


@cache
def _preset_shapes(name: str) -> dict[str, tuple[int, ...]]:
    model = GeoUniPS.from_preset(name, device="meta")
    return {k: tuple(v.shape) for k, v in model.state_dict().items()}


class _ShapeOnly:
    """Stand-in module for :func:`check_state_dict`: only ``state_dict()`` is read."""

    def __init__(self, shapes: Mapping[str, tuple[int, ...]]) -> None:
        self._sd = {k: torch.empty(s, device="meta") for k, s in shapes.items()}

    def state_dict(self) -> dict[str, Tensor]:
        return self._sd


#: Where a timm geometry backbone's tensors sit in a GeoUniPS state dict (the geometry backbone is ``aggregator``).
_TIMM_KEYS = "aggregator.vit."


def _may_match(name: str, state_dict: Mapping[str, Tensor]) -> bool:
    """False for a preset with a timm geometry backbone when the state dict has no timm tensors: it cannot match,
    and building it would import timm (seconds) in every command that reads a checkpoint."""
    geometry = get_config(name).geometry
    return geometry is None or geometry.timm is None or any(k.startswith(_TIMM_KEYS) for k in state_dict)


def match_presets(state_dict: Mapping[str, Tensor], presets: Sequence[str] | None = None
                  ) -> tuple[list[str], Problems]:
    """(presets whose keys and shapes the state dict matches exactly, {preset: (missing, unexpected, mis-shaped)}).

    Without ``presets`` every preset is checked, except those with a timm geometry backbone when the state dict
    holds no timm tensors (``aggregator.vit.*``): they cannot match and are left out of the problems too."""
    problems: Problems = {}
    for name in presets or [n for n in list_presets() if _may_match(n, state_dict)]:
        problems[name] = check_state_dict(_ShapeOnly(_preset_shapes(name)), state_dict)  # type: ignore[arg-type]
    matches = [n for n, (a, b, c) in problems.items() if not (a or b or c)]
    return matches, problems


@dataclass(frozen=True)
class PretrainedFile:
    """What :meth:`GeoUniPS.from_pretrained` reads before it builds: the local file, its GeoUniPS tensors (official
    names, through the key filter), the ``config`` they are (a preset name, or the config given), what the file says
    about itself (:func:`~geoprior.models.sidecar.read_sidecar`) and its :data:`~geoprior.hub.KNOWN_WEIGHTS` entry
    (None: not a published file)."""

    path: Path
    state_dict: dict[str, Tensor]
    config: str | GeoUniPSConfig
    settings: dict[str, Any]
    known: KnownWeights | None = None

    @property
    def preset(self) -> str | None:
        return self.config if isinstance(self.config, str) else None


def read_pretrained(name_or_path: str | Path, config: str | GeoUniPSConfig = "auto", *, filename: str | None = None,
                    revision: str | None = None, sha256: str | None = None) -> PretrainedFile:
    """Weights named as :meth:`GeoUniPS.from_pretrained` takes them, identified once: the file found
    (:func:`geoprior.hub.locate_weights`), its tensors, its preset and its settings, nothing built or loaded.
    ``from_pretrained`` loads what this returns; ``geoprior convert`` writes it and ``train --init`` copies it into a
    model it already has. ``config``: as :meth:`GeoUniPS.from_pretrained`."""
    from ..hub import known_weights, locate_weights

    def refuse_another_network(label: object, known: KnownWeights | None) -> None:
        if known is not None and known.preset is None:
            raise CheckpointError(f"{label}: known weights {known.name!r} are not a GeoUniPS model "
                                  f"({known.description}); load them with {known.loader}")

    text = os.fspath(name_or_path)
    named = None if Path(text).expanduser().exists() else known_weights(text)
    if named is not None and filename in (None, named.filename):  # the entry's own file: refused with no download
        refuse_another_network(text, named)
    path, known = locate_weights(name_or_path, filename=filename, revision=revision, sha256=sha256)
    refuse_another_network(path, known)  # a Hub spec of a known file ('org/name/file')
    sd = read_geounips_state_dict(path, key_filter=known.load_key_filter() if known else None)
    settings = read_sidecar(path)
    if known is not None and config == "auto":
        config = known.preset  # the published file's architecture, not a match against every preset
    elif isinstance(config, str):  # "auto" infers; a name is checked first, for an error naming the preset
        config = infer_preset(sd, preset=None if config == "auto" else config, prefer=settings.get("preset"),
                              source=str(path))
    return PretrainedFile(path, sd, config, settings, known)


def infer_preset(state_dict: Mapping[str, Tensor], *, preset: str | None = None, prefer: str | None = None,
                 source: str = "state dict") -> str:
    """The preset a state dict (official names) belongs to, from its keys and shapes.

    ``preset``: check only that one. ``prefer`` (e.g. the preset a file names) is checked first, alone: when it
    matches, it is the answer and no other preset is built. Several presets can share one architecture ("paper" and
    "dual"); then "paper" wins, else the first by name. Raises :class:`CheckpointError` naming the closest preset
    and what differs.
    """
    if preset is None and prefer is not None and prefer in list_presets() and _may_match(prefer, state_dict) \
            and match_presets(state_dict, [prefer])[0]:
        return prefer
    matches, problems = match_presets(state_dict, [preset] if preset else None)
    if matches:
        return "paper" if "paper" in matches else matches[0]
    name = preset or closest_preset(problems)
    what = f"preset {preset!r}" if preset else f"any preset (closest: {name})"
    raise CheckpointError(f"{source}: does not match {what}:\n  " + problem_summary(name, problems[name]))

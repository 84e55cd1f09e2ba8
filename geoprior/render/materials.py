"""Materials: random principled BSDFs with optional procedural textures, and the Mitsuba dicts that build them.

A :class:`Material` is plain data (JSON-ready); :func:`material_dict` turns it into a Mitsuba BSDF dict. Procedural
textures are regenerated from their own integer seed, so ``scene.json`` fully describes them. Colours are linear RGB.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np

__all__ = ["TEXTURE_KINDS", "Material", "Texture", "material_dict", "sample_material", "texture_image"]

TEXTURE_KINDS = ("noise", "checker", "stripes", "dots")


@dataclass(frozen=True)
class Texture:
    """Procedural texture: ``kind`` in TEXTURE_KINDS blends ``colour_a`` and ``colour_b`` by a pattern in [0, 1].

    ``scale`` is the number of pattern periods across the UV square; ``seed`` drives the noise and jitter.
    """

    kind: str
    colour_a: tuple[float, float, float]
    colour_b: tuple[float, float, float]
    scale: float
    seed: int
    resolution: int = 256


@dataclass(frozen=True)
class Material:
    """BSDF parameters. ``kind="principled"`` uses every field; ``kind="diffuse"`` (Lambertian) only base colour.

    roughness, metallic, specular, clearcoat in [0, 1]; ``base_texture`` replaces ``base_color`` when set and
    ``roughness_texture`` (grey, its colours' first channel) modulates roughness."""

    kind: Literal["principled", "diffuse"] = "principled"
    base_color: tuple[float, float, float] = (0.8, 0.8, 0.8)
    roughness: float = 0.5
    metallic: float = 0.0
    specular: float = 0.5
    clearcoat: float = 0.0
    base_texture: Texture | None = None
    roughness_texture: Texture | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """JSON-ready dict (``kind`` written as ``"type"``; textures nested as dicts or None)."""
        return {("type" if k == "kind" else k): v for k, v in asdict(self).items()}


def _value_noise(rng: np.random.Generator, size: int, scale: float, octaves: int = 4) -> np.ndarray:
    """Tileable multi-octave value noise [size, size] in [0, 1] (bilinear lattice, period 1 in UV)."""
    out = np.zeros((size, size))
    total = 0.0
    for octave in range(octaves):
        cells = max(1, round(scale * 2**octave))
        lattice = rng.uniform(size=(cells, cells))
        x = np.arange(size) / size * cells
        i0 = np.floor(x).astype(int)
        f = x - i0
        f = f * f * (3 - 2 * f)  # smoothstep
        i1 = (i0 + 1) % cells
        rows = lattice[i0][:, i0] * (1 - f)[None, :] + lattice[i0][:, i1] * f[None, :]
        rows1 = lattice[i1][:, i0] * (1 - f)[None, :] + lattice[i1][:, i1] * f[None, :]
        layer = rows * (1 - f)[:, None] + rows1 * f[:, None]
        weight = 0.5**octave
        out += weight * layer
        total += weight
    return out / total


def texture_image(texture: Texture) -> np.ndarray:
    """Render a :class:`Texture` to float32 [R, R, 3] linear RGB (R = texture.resolution)."""
    size = texture.resolution
    rng = np.random.default_rng(texture.seed)
    v, u = np.meshgrid(np.arange(size) / size, np.arange(size) / size, indexing="ij")
    if texture.kind == "noise":
        t = _value_noise(rng, size, texture.scale)
        t = np.clip((t - t.min()) / max(float(np.ptp(t)), 1e-6), 0, 1)
    elif texture.kind == "checker":
        t = ((np.floor(u * texture.scale) + np.floor(v * texture.scale)) % 2).astype(np.float64)
    elif texture.kind == "stripes":
        angle = rng.uniform(0, np.pi)
        phase = texture.scale * (np.cos(angle) * u + np.sin(angle) * v)
        t = (np.sin(2 * np.pi * phase) > rng.uniform(-0.5, 0.5)).astype(np.float64)
    elif texture.kind == "dots":
        cells = max(1, round(texture.scale))
        cu, cv = (u * cells) % 1 - 0.5, (v * cells) % 1 - 0.5
        t = (np.hypot(cu, cv) < rng.uniform(0.15, 0.45)).astype(np.float64)
    else:
        raise ValueError(f"unknown texture kind {texture.kind!r}; expected one of {TEXTURE_KINDS}")
    a, b = np.asarray(texture.colour_a), np.asarray(texture.colour_b)
    return np.float32(a * (1 - t[..., None]) + b * t[..., None])


def _random_colour(rng: np.random.Generator) -> tuple[float, float, float]:
    """Random linear-RGB albedo: uniform hue, saturation in [0, 1], value in [0.15, 0.95], never pure black."""
    hue, saturation, value = rng.uniform(), rng.uniform(), rng.uniform(0.15, 0.95)
    k = (np.array([5.0, 3.0, 1.0]) + hue * 6) % 6
    rgb = value * (1 - saturation * np.clip(np.minimum(k, 4 - k), 0, 1))  # HSV -> RGB
    return tuple(float(c) for c in np.clip(rgb**2.2, 0.02, 0.95))  # display-like values to linear


def _random_texture(rng: np.random.Generator, base: tuple[float, float, float]) -> Texture:
    return Texture(
        kind=str(rng.choice(TEXTURE_KINDS)),
        colour_a=base,
        colour_b=_random_colour(rng),
        scale=float(rng.uniform(2, 12)),
        seed=int(rng.integers(2**31)),
    )


def sample_material(rng: np.random.Generator, *, texture_prob: float = 0.5) -> Material:
    """Random principled material: base colour, roughness in [0.05, 1], metallic (30 % metals in [0.6, 1], else
    [0, 0.2]), specular in [0, 1], occasional clearcoat; base-colour texture with probability ``texture_prob`` and a
    roughness texture with probability ``texture_prob / 3``."""
    base = _random_colour(rng)
    metallic = float(rng.uniform(0.6, 1.0)) if rng.uniform() < 0.3 else float(rng.uniform(0.0, 0.2))
    roughness = float(rng.uniform(0.05, 1.0))
    specular = float(rng.uniform(0.0, 1.0))
    clearcoat = float(rng.uniform(0.0, 1.0)) if rng.uniform() < 0.15 else 0.0
    base_texture = _random_texture(rng, base) if rng.uniform() < texture_prob else None
    roughness_texture = None
    if rng.uniform() < texture_prob / 3:
        lo, hi = sorted(float(x) for x in rng.uniform(0.05, 1.0, size=2))
        roughness_texture = Texture("noise", (lo,) * 3, (hi,) * 3, float(rng.uniform(2, 8)), int(rng.integers(2**31)))
    return Material("principled", base, roughness, metallic, specular, clearcoat, base_texture, roughness_texture)


def _bitmap(image: np.ndarray, *, raw: bool) -> dict[str, Any]:
    import mitsuba as mi  # lazy

    return {"type": "bitmap", "bitmap": mi.Bitmap(np.ascontiguousarray(image, dtype=np.float32)), "raw": raw,
            "filter_type": "bilinear", "wrap_mode": "repeat"}


def material_dict(material: Material) -> dict[str, Any]:
    """Mitsuba BSDF dict for ``material`` (two-sided for diffuse so open meshes render from both sides)."""
    if material.base_texture is not None:
        base: dict[str, Any] = _bitmap(texture_image(material.base_texture), raw=False)
    else:
        base = {"type": "rgb", "value": list(material.base_color)}
    if material.kind == "diffuse":
        return {"type": "twosided", "bsdf": {"type": "diffuse", "reflectance": base}}
    if material.kind != "principled":
        raise ValueError(f"unknown material kind {material.kind!r}; expected 'principled' or 'diffuse'")
    roughness: Any = material.roughness
    if material.roughness_texture is not None:
        roughness = _bitmap(texture_image(material.roughness_texture)[:, :, :1], raw=True)
    bsdf: dict[str, Any] = {
        "type": "principled",
        "base_color": base,
        "roughness": roughness,
        "metallic": material.metallic,
        "specular": material.specular,
    }
    if material.clearcoat > 0:
        bsdf["clearcoat"] = material.clearcoat
    return bsdf

"""Pixel decoder: GLC + raw observations at sampled pixels -> surface normals (SDM-UniPS style)."""
from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from ..config import DecoderConfig
from ..precision import PrecisionPolicy, at_least_float32
from .sampling import gather_pixels, masked_indices, sample_glc, split_into_chunks
from .stages import GLCAggregation, GLCUpsample, NormalRegressor, unit

__all__ = ["PixelDecoder"]

_FP32 = PrecisionPolicy()


def _observation_embedding(cfg: DecoderConfig, factory: dict) -> nn.Module:
    if cfg.embedding == "mlp":
        return nn.Sequential(nn.Linear(3, 32, **factory), nn.LeakyReLU(0.01), nn.Linear(32, cfg.embed_dim, **factory))
    if cfg.embedding == "pixel":
        return nn.Linear(3, cfg.embed_dim, **factory)
    if cfg.embedding == "patch":
        if cfg.patch_size % 2 == 0:
            raise ValueError(f"patch embedding needs an odd patch_size, got {cfg.patch_size}")
        return nn.Linear(3 * cfg.patch_size**2, cfg.embed_dim, **factory)
    raise ValueError(f"unknown embedding {cfg.embedding!r}; expected 'mlp', 'pixel' or 'patch'")


class PixelDecoder(nn.Module):
    """Dual-scale (official) or single-scale decoder over sampled pixels.

    Base pass (dual only): GLC at the pixel -> set attention over K -> PMA -> attention across the
    pixels of a chunk -> base normal. Fine pass: embedded observations e, then
    ``glc_upsample([e, glc]) -> glc_aggregation([e, up]) -> regressor([x, base normal])``.
    Keys (official names): glc_upsample_base, glc_aggregation_base, regressor_base, glc_upsample,
    glc_aggregation, regressor, img_embedding.
    """

    def __init__(self, glc_dim: int, cfg: DecoderConfig = DecoderConfig(), *, device=None, dtype=None) -> None:
        super().__init__()
        if cfg.scales not in ("dual", "single"):
            raise ValueError(f"unknown scales {cfg.scales!r}; expected 'dual' or 'single'")
        f = {"device": device, "dtype": dtype}
        common = dict(num_heads=cfg.num_heads, dim_feedforward=cfg.dim_feedforward, dropout=cfg.dropout, **f)
        agg = dict(common, pma_feedforward=cfg.pma_feedforward)
        self.cfg = cfg
        self.glc_dim = glc_dim
        self.dual = cfg.scales == "dual"
        if self.dual:
            self.glc_upsample_base = GLCUpsample(glc_dim, cfg.upsample_dim, **common)
            self.glc_aggregation_base = GLCAggregation(cfg.upsample_dim, cfg.aggregate_dim, **agg)
            self.regressor_base = NormalRegressor(cfg.aggregate_dim, cfg.aggregate_dim, **common)
        self.glc_upsample = GLCUpsample(cfg.embed_dim + glc_dim, cfg.upsample_dim, **common)
        self.glc_aggregation = GLCAggregation(cfg.embed_dim + cfg.upsample_dim, cfg.aggregate_dim, **agg)
        self.regressor = NormalRegressor(cfg.aggregate_dim + (3 if self.dual else 0), cfg.aggregate_dim, **common)
        self.img_embedding = _observation_embedding(cfg, f)

    @property
    def observation_patch(self) -> int:
        return self.cfg.patch_size if self.cfg.embedding == "patch" else 1

    #: per-pixel stages run on at most this many (pixel, image) rows at a time; exact, it only bounds memory
    rows_per_batch: int = 4096

    def _per_pixel(self, glc: Tensor, observations: Tensor) -> tuple[Tensor | None, Tensor]:
        """Set attention over the K images of each pixel, both passes.

        [M, K, C] -> ([M, D] base | None, [M, D] fine)."""
        base = self.glc_aggregation_base(self.glc_upsample_base(glc)) if self.dual else None
        e = self.img_embedding(observations)
        up = self.glc_upsample(torch.cat((e, glc), dim=-1))
        return base, self.glc_aggregation(torch.cat((e, up), dim=-1))

    def _regress(self, regressor: NormalRegressor, x: Tensor, policy: PrecisionPolicy) -> Tensor:
        """Cross-pixel attention (stage "regressor"), then the final MLP (stage "head"). [G, N, D] -> [G, N, 3]."""
        with policy.region("regressor", x):
            h = regressor.comm(x)
        h = at_least_float32(h) if policy.is_bf16("regressor") else h
        with policy.region("head", h):
            raw = regressor.prediction_normal.regression(h)
        return at_least_float32(raw) if policy.is_bf16("head") else raw

    def decode_features(self, glc_ids: Tensor, observations: Tensor, *,
                        precision: PrecisionPolicy | None = None) -> dict[str, Tensor]:
        """Normals of G pixel sets of N pixels each.

        Shapes: glc_ids [G, N, K, C_glc], observations [G, N, K, C_obs] -> dict of [G, N, 3]:
        ``normal`` (unit), ``fine_raw`` and, for the dual decoder, ``base`` (unit) and ``base_raw``.
        The per-pixel stages run in slices of ``rows_per_batch`` rows; the regressors attend across all N pixels.
        ``precision``: the stages "decoder", "regressor" and "head" of a :class:`PrecisionPolicy` (default fp32);
        the unit normalisation always runs in (at least) float32.
        """
        policy = precision or _FP32
        G, N, K = glc_ids.shape[:3]
        glc = glc_ids.reshape(G * N, K, -1)
        obs = observations.reshape(G * N, K, -1)
        step = max(1, self.rows_per_batch // K)
        with policy.region("decoder", glc):
            parts = [self._per_pixel(glc[i:i + step], obs[i:i + step]) for i in range(0, G * N, step)]
            x = torch.cat([p[1] for p in parts]).view(G, N, -1)
            pooled = torch.cat([p[0] for p in parts]).view(G, N, -1) if self.dual else None
        del parts
        if policy.is_bf16("decoder"):
            x = at_least_float32(x)
            pooled = None if pooled is None else at_least_float32(pooled)
        out: dict[str, Tensor] = {}
        if pooled is not None:
            out["base_raw"] = self._regress(self.regressor_base, pooled, policy)
            out["base"] = unit(out["base_raw"])
            x = torch.cat((x, out["base"].to(x.dtype)), dim=-1)
        out["fine_raw"] = self._regress(self.regressor, x, policy)
        out["normal"] = unit(out["fine_raw"])
        return out

    def decode_pixel_sets(self, glc: Tensor, images: Tensor, ids: Tensor, *,
                          precision: PrecisionPolicy | None = None) -> dict[str, Tensor]:
        """One pixel set per stack, decoded together. glc [G, K, C, h, w] (smoothed), images [G, K, 3, Hd, Wd],
        ids [G, N] flat indices into Hd×Wd -> dict of [G, N, 3] (see :meth:`decode_features`).

        GLC values are sampled at the glc's dtype (stage "sampling": bf16 only in a custom policy), then cast to
        the observations' dtype.
        """
        policy = precision or _FP32
        H, W = images.shape[-2:]
        patch = self.observation_patch
        with policy.region("sampling", glc):
            src = glc.to(torch.bfloat16) if policy.is_bf16("sampling") else glc
            values = torch.stack([sample_glc(src[g], ids[g], H, W) for g in range(len(ids))]).to(images.dtype)
        observations = torch.stack([gather_pixels(images[g], ids[g], patch) for g in range(len(ids))])
        return self.decode_features(values, observations, precision=policy)

    def decode_pixels(self, glc: Tensor, images: Tensor, ids: Tensor, *,
                      precision: PrecisionPolicy | None = None) -> dict[str, Tensor]:
        """One pixel set of one stack. glc [K, C, h, w] (smoothed), images [K, 3, Hd, Wd], ids [N] -> dict of [N, 3]
        (:meth:`decode_pixel_sets` of one stack)."""
        out = self.decode_pixel_sets(glc[None], images[None], ids[None], precision=precision)
        return {k: v[0] for k, v in out.items()}

    def forward(self, glc: Tensor, images: Tensor, mask: Tensor, *, pixel_samples: int = 10000,
                generator: torch.Generator | None = None,
                chunks: Sequence[Sequence[Tensor]] | None = None,
                precision: PrecisionPolicy | None = None) -> Tensor:
        """Normals on the decoder grid, chunk by chunk.

        Shapes: glc [B, K, C, h, w] (smoothed), images [B, K, 3, Hd, Wd] (unmasked observations),
        mask [B, 1, Hd, Wd] -> unit normals [B, 3, Hd, Wd] (float32, or float64 for float64 images), exact
        zeros outside the mask.
        ``chunks[b]`` (flat pixel indices) replaces the random split of stack b.
        """
        B, K, _, H, W = images.shape
        normals = images.new_zeros(B, H * W, 3, dtype=torch.promote_types(images.dtype, torch.float32))
        for b in range(B):
            if chunks is not None:
                parts = [torch.as_tensor(c, device=images.device, dtype=torch.long) for c in chunks[b]]
            else:
                parts = split_into_chunks(masked_indices(mask[b, 0]), pixel_samples, generator)
            for ids in parts:
                if len(ids):
                    out = self.decode_pixels(glc[b], images[b], ids, precision=precision)
                    normals[b, ids] = out["normal"].to(normals.dtype)
        return normals.permute(0, 2, 1).reshape(B, 3, H, W)

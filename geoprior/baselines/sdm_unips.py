"""An SDM-UniPS network (Ikehata, CVPR 2023) written for geoprior, state-dict compatible with the official ``Net``.

Module tree and key names follow the official model (``shared/spec/sdm_unips_state_dict_keys.txt``: 373
entries for ``output="normal"``, 385 for ``"brdf"``), so its checkpoints load strictly after the DataParallel
``module.`` prefix is stripped (:func:`filter_sdm_unips`)::

    image_encoder.backbone.backbone.0   ConvNeXt-T (in 4 = masked RGB + mask), per-stage output LayerNorms
    image_encoder.fusion.comm.{0,1,2}   set attention across the images at each location (stages 2-4)
    image_encoder.fusion.fusion         UPerHead (PPM + FPN) -> GLC [sum N, 256, c/4, c/4]
    glc_upsample, glc_aggregation       set attention over the images of a pixel (259 = RGB + GLC in)
    regressor                           attention across the sampled pixels, then MLP heads

Differences from the official code, none of which changes a weight: no device is hard-coded, nothing is
detached or run under ``no_grad`` (so it can be fine-tuned), the pixel permutation comes from an optional
``torch.Generator`` instead of numpy's global RNG, and the GLC smoothing is geoprior's separable Gaussian.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..decoder import GLCAggregation, GLCUpsample, gather_pixels, masked_indices, sample_glc, split_into_chunks
from ..decoder.context import smooth_glc, smoothing_kernel_size
from ..layers import CommunicationBlock

__all__ = ["SDMUniPSNet", "ConvNeXt", "UPerHead", "divide_polyphase", "merge_polyphase", "filter_sdm_unips"]

_SENTINELS = ("image_encoder.backbone.backbone.0.downsample_layers.0.0.weight",
              "glc_upsample.comm.enc.0.mab.fc_q.weight")


def _scalar(x: Tensor | int) -> int:
    """Official resolution arguments are [B, 1] tensors of which only [0, 0] is read; ints pass through."""
    return int(torch.as_tensor(x).flatten()[0])


def divide_polyphase(x: Tensor, block: int) -> Tensor:
    """Polyphase split ('tile_stride'): x [B, C, H, W] (H = W = s * block) -> [B, s², C, block, block].

    Sub-image k = i * s + j holds the pixels (i::s, j::s).
    """
    B, C, H, W = x.shape
    if H != W or H % block:
        raise ValueError(f"expected a square input whose side is a multiple of {block}, got {H}x{W}")
    s = H // block
    return x.view(B, C, block, s, block, s).permute(0, 3, 5, 1, 2, 4).reshape(B, s * s, C, block, block)


def merge_polyphase(x: Tensor) -> Tensor:
    """Inverse of :func:`divide_polyphase`: [B, s², C, h, w] -> [B, C, s h, s w]."""
    B, K, C, h, w = x.shape
    s = int(round(K**0.5))
    if s * s != K:
        raise ValueError(f"the number of sub-images must be a square, got {K}")
    return x.view(B, s, s, C, h, w).permute(0, 3, 4, 1, 5, 2).reshape(B, C, h * s, w * s)


class LayerNorm2d(nn.LayerNorm):
    """LayerNorm over the channels of [B, C, H, W] (ConvNeXt's ``channels_first``); keys weight, bias."""

    def forward(self, x: Tensor) -> Tensor:
        return super().forward(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)


class ConvNeXtBlock(nn.Module):
    """dwconv 7x7 -> LN -> pwconv1 (4x) -> GELU -> pwconv2 -> gamma, residual. Shapes: [B, C, H, W] -> same."""

    def __init__(self, dim: int, *, layer_scale_init: float = 1e-6, device=None, dtype=None) -> None:
        super().__init__()
        f = {"device": device, "dtype": dtype}
        self.dwconv = nn.Conv2d(dim, dim, 7, padding=3, groups=dim, **f)
        self.norm = nn.LayerNorm(dim, eps=1e-6, **f)
        self.pwconv1 = nn.Linear(dim, 4 * dim, **f)
        self.act = nn.GELU()
        self.pwconv2 = nn.Linear(4 * dim, dim, **f)
        self.gamma = nn.Parameter(torch.full((dim,), layer_scale_init, **f))

    def forward(self, x: Tensor) -> Tensor:
        y = self.pwconv2(self.act(self.pwconv1(self.norm(self.dwconv(x).permute(0, 2, 3, 1)))))
        return x + (self.gamma * y).permute(0, 3, 1, 2)


class ConvNeXt(nn.Module):
    """ConvNeXt with the original (not timm) key names and per-stage output norms ``norm0..norm3``.

    Shapes: [B, in_chans, H, W] (H, W multiples of 32) -> 4 maps [B, dims[i], H / 2^(i+2), W / 2^(i+2)].
    """

    def __init__(self, in_chans: int = 4, depths: Sequence[int] = (3, 3, 9, 3),
                 dims: Sequence[int] = (96, 192, 384, 768), *, device=None, dtype=None) -> None:
        super().__init__()
        f = {"device": device, "dtype": dtype}
        self.dims = tuple(dims)
        self.downsample_layers = nn.ModuleList([nn.Sequential(nn.Conv2d(in_chans, dims[0], 4, stride=4, **f),
                                                              LayerNorm2d(dims[0], eps=1e-6, **f))])
        for a, b in zip(dims[:-1], dims[1:]):
            self.downsample_layers.append(nn.Sequential(LayerNorm2d(a, eps=1e-6, **f),
                                                        nn.Conv2d(a, b, 2, stride=2, **f)))
        self.stages = nn.ModuleList(nn.Sequential(*(ConvNeXtBlock(d, **f) for _ in range(n)))
                                    for d, n in zip(dims, depths))
        for i, d in enumerate(dims):
            self.add_module(f"norm{i}", LayerNorm2d(d, eps=1e-6, **f))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.Linear)) and not m.weight.is_meta:
                nn.init.trunc_normal_(m.weight, std=0.02)
                nn.init.zeros_(m.bias)

    def forward(self, x: Tensor) -> list[Tensor]:
        outs = []
        for i, (down, stage) in enumerate(zip(self.downsample_layers, self.stages)):
            x = stage(down(x))
            outs.append(getattr(self, f"norm{i}")(x))
        return outs


def _conv_relu(cin: int, cout: int, k: int, f: dict) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, padding=k // 2, **f), nn.ReLU())


class UPerHead(nn.Module):
    """UPerNet head without norms (as in SDM-UniPS): PPM on the coarsest map, FPN, fused at the finest scale.

    Shapes: 4 maps [B, in_channels[i], h_i, w_i] -> [B, channels, h_0, w_0].
    """

    def __init__(self, in_channels: Sequence[int] = (96, 192, 384, 768), channels: int = 256,
                 pool_scales: Sequence[int] = (1, 2, 3, 6), *, device=None, dtype=None) -> None:
        super().__init__()
        f = {"device": device, "dtype": dtype}
        top = in_channels[-1]
        self.psp_modules = nn.ModuleList(
            nn.Sequential(nn.AdaptiveAvgPool2d(s), nn.Conv2d(top, channels, 1, **f), nn.ReLU()) for s in pool_scales)
        self.bottleneck = _conv_relu(top + len(pool_scales) * channels, channels, 3, f)
        self.lateral_convs = nn.ModuleList(_conv_relu(c, channels, 1, f) for c in in_channels[:-1])
        self.fpn_convs = nn.ModuleList(_conv_relu(channels, channels, 3, f) for _ in in_channels[:-1])
        self.fpn_bottleneck = _conv_relu(len(in_channels) * channels, channels, 3, f)

    @staticmethod
    def _resize(x: Tensor, size) -> Tensor:
        return F.interpolate(x, size=size, mode="bilinear", align_corners=False)

    def forward(self, feats: Sequence[Tensor]) -> Tensor:
        top = feats[-1]
        psp = [top] + [self._resize(m(top), top.shape[2:]) for m in self.psp_modules]
        laterals = [conv(x) for conv, x in zip(self.lateral_convs, feats)] + [self.bottleneck(torch.cat(psp, 1))]
        for i in range(len(laterals) - 1, 0, -1):  # top-down path
            laterals[i - 1] = laterals[i - 1] + self._resize(laterals[i], laterals[i - 1].shape[2:])
        outs = [conv(x) for conv, x in zip(self.fpn_convs, laterals[:-1])] + [laterals[-1]]
        size = outs[0].shape[2:]
        return self.fpn_bottleneck(torch.cat([outs[0]] + [self._resize(o, size) for o in outs[1:]], 1))


class ImageFeatureExtractor(nn.Module):
    """``backbone`` = Sequential(ConvNeXt) (the official nesting, hence the ``backbone.backbone.0`` keys)."""

    def __init__(self, input_nc: int = 4, *, device=None, dtype=None, **convnext) -> None:
        super().__init__()
        self.backbone = nn.Sequential(ConvNeXt(input_nc, device=device, dtype=dtype, **convnext))
        self.out_channels = self.backbone[0].dims

    def forward(self, x: Tensor) -> list[Tensor]:
        return self.backbone(x)


class ImageFeatureFusion(nn.Module):
    """Cross-image attention on stages 2-4 (``comm``), then the UPerHead (``fusion``).

    Shapes: 4 maps [S * sum N, C_i, h_i, w_i] (S sub-images, images of all objects) -> [S * sum N, 256, h_0, w_0].
    """

    def __init__(self, in_channels: Sequence[int], num_comm_enc: Sequence[int] = (0, 1, 2, 4), *,
                 device=None, dtype=None) -> None:
        super().__init__()
        f = {"device": device, "dtype": dtype}
        self.num_comm_enc = tuple(num_comm_enc)
        self.fusion = UPerHead(in_channels, **f)
        self.comm = nn.Sequential(*(CommunicationBlock(c, c, num_enc_sab=n, num_heads=8, dim_feedforward=c,
                                                       scale="full_width", **f)
                                    for c, n in zip(in_channels, self.num_comm_enc) if n > 0))

    @staticmethod
    def _across_images(block: nn.Module, x: Tensor, counts: list[int]) -> Tensor:
        total = sum(counts)
        SN, C, h, w = x.shape
        seq = x.view(SN // total, total, C, h * w).permute(0, 3, 1, 2).reshape(-1, total, C)  # [S*h*w, sum N, C]
        seq = torch.cat([block(part) for part in seq.split(counts, dim=1)], dim=1)
        return seq.view(SN // total, h * w, total, C).permute(0, 2, 3, 1).reshape(SN, C, h, w)

    def forward(self, feats: Sequence[Tensor], counts: list[int]) -> Tensor:
        out, blocks = [], iter(self.comm)
        for x, n in zip(feats, self.num_comm_enc):
            out.append(self._across_images(next(blocks), x, counts) if n > 0 else x)
        return self.fusion(out)


class SpatialLightImageEncoder(nn.Module):
    """Scale-invariant spatial-light encoder: canonical-resolution pass + polyphase sub-image pass, summed.

    Shapes: data [sum N, 4, H, W] (H = W, a multiple of ``canonical_resolution`` c, itself a multiple of 32),
    nImgArray (images per object) -> GLC [sum N, 256, H/4, W/4].
    """

    feat_dim = 256

    def __init__(self, input_nc: int = 4, *, device=None, dtype=None, **convnext) -> None:
        super().__init__()
        self.backbone = ImageFeatureExtractor(input_nc, device=device, dtype=dtype, **convnext)
        self.fusion = ImageFeatureFusion(self.backbone.out_channels, device=device, dtype=dtype)

    def _encode(self, x: Tensor, counts: list[int]) -> Tensor:
        return self.fusion(self.backbone(x), counts)

    def forward(self, data: Tensor, nImgArray, canonical_resolution) -> Tensor:
        N, C, H, W = data.shape
        c = _scalar(canonical_resolution)
        counts = [int(n) for n in torch.as_tensor(nImgArray).flatten().tolist()]
        resized = F.interpolate(data, size=(c, c), mode="bilinear", align_corners=True)
        glc = F.interpolate(self._encode(resized, counts), size=(H // 4, W // 4), mode="bilinear", align_corners=True)
        grid = divide_polyphase(data, c)  # [N, K, C, c, c]
        K = grid.shape[1]
        feats = self._encode(grid.transpose(0, 1).reshape(K * N, C, c, c), counts)  # sub-image-major batch
        return glc + merge_polyphase(feats.view(K, N, *feats.shape[1:]).transpose(0, 1))


class PredictionHead(nn.Module):
    """``regression`` = Linear(d, d/2), ReLU, Linear(d/2, out). Shapes: [..., d] -> [..., out]."""

    def __init__(self, dim: int, out: int, *, device=None, dtype=None) -> None:
        super().__init__()
        f = {"device": device, "dtype": dtype}
        self.regression = nn.Sequential(nn.Linear(dim, dim // 2, **f), nn.ReLU(), nn.Linear(dim // 2, out, **f))

    def forward(self, x: Tensor) -> Tensor:
        return self.regression(x)


class SDMRegressor(nn.Module):
    """Pixel-sampling transformer (head-width attention across the pixels of a set) + prediction heads.

    forward(x [m, d], num_sample_set) -> (normal [m, 3], () or (base [m, 3], rough [m, 1], metal [m, 1])).
    """

    def __init__(self, dim: int = 384, output: str = "normal", *, device=None, dtype=None) -> None:
        super().__init__()
        f = {"device": device, "dtype": dtype}
        self.target = output
        self.comm = CommunicationBlock(dim, dim, num_enc_sab=1, num_heads=8, dim_feedforward=1024,
                                       scale="head_width", **f)
        self.prediction_normal = PredictionHead(dim, 3, **f)
        if output == "brdf":
            self.prediction_base = PredictionHead(dim, 3, **f)
            self.prediction_rough = PredictionHead(dim, 1, **f)
            self.prediction_metal = PredictionHead(dim, 1, **f)

    def forward(self, x: Tensor, num_sample_set: int) -> tuple[Tensor, tuple[Tensor, ...]]:
        m, d = x.shape
        full = (m // num_sample_set) * num_sample_set
        parts = []
        if full:
            parts.append(self.comm(x[:full].reshape(-1, num_sample_set, d)).reshape(-1, d))
        if full < m:
            parts.append(self.comm(x[full:][None])[0])
        x = torch.cat(parts) if len(parts) > 1 else parts[0]
        brdf = ((self.prediction_base(x), self.prediction_rough(x), self.prediction_metal(x))
                if self.target == "brdf" else ())
        return self.prediction_normal(x), brdf


class SDMUniPSNet(nn.Module):
    """SDM-UniPS ``Net`` with the official module tree, keys and forward signature.

    forward(I [B, 3, H, W, Nmax] normalised images, M [B, 1, H, W] mask in {0, 1}, nImgArray [B, 1] valid
    images per object, decoder_resolution, canonical_resolution ([B, 1] tensors or ints; H = W must be a
    multiple of the canonical resolution)) -> (normal [B, 3, Hd, Wd] unit vectors, zero outside the mask;
    base colour [B, 3, Hd, Wd], roughness, metallic [B, 1, Hd, Wd], zeros unless ``output="brdf"``).
    ``generator`` (keyword only, not in the official signature) fixes the random pixel split.
    """

    def __init__(self, pixel_samples: int = 10000, output: str = "normal", *, glc_smoothing: bool = True,
                 device=None, dtype=None, **convnext) -> None:
        super().__init__()
        if output not in ("normal", "brdf"):
            raise ValueError(f"output must be 'normal' or 'brdf', got {output!r}")
        f = {"device": device, "dtype": dtype}
        self.pixel_samples, self.target, self.glc_smoothing = pixel_samples, output, glc_smoothing
        self.image_encoder = SpatialLightImageEncoder(4, **f, **convnext)
        glc_dim = SpatialLightImageEncoder.feat_dim
        self.glc_upsample = GLCUpsample(glc_dim + 3, 256, num_heads=8, dim_feedforward=1024, **f)
        self.glc_aggregation = GLCAggregation(glc_dim + 3, 384, num_heads=8, dim_feedforward=1024,
                                              pma_feedforward=512, **f)
        self.regressor = SDMRegressor(384, output, **f)

    def decode_pixels(self, glc: Tensor, images: Tensor, ids: Tensor) -> tuple[Tensor, tuple[Tensor, ...]]:
        """One pixel set of one object: glc [n, C, h, w] (smoothed), images [n, 3, Hd, Wd], ids [m] -> heads [m, .]."""
        Hd, Wd = images.shape[-2:]
        o = gather_pixels(images, ids)  # [m, n, 3]
        x = torch.cat((o, sample_glc(glc, ids, Hd, Wd)), dim=2)
        x = torch.cat((o, self.glc_upsample(x)), dim=2)
        return self.regressor(self.glc_aggregation(x), len(ids))

    # I, M, nImgArray: upstream SDM-UniPS's argument names (callers may pass them by keyword)
    def forward(self, I: Tensor, M: Tensor, nImgArray, decoder_resolution, canonical_resolution, *,  # noqa: E741
                generator: torch.Generator | None = None) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        B, C, H, W, Nmax = I.shape
        if C != 3 or M.shape != (B, 1, H, W):
            raise ValueError(f"expected I [B, 3, H, W, Nmax] and M [B, 1, H, W], "
                             f"got {tuple(I.shape)} and {tuple(M.shape)}")
        dec, canon = _scalar(decoder_resolution), _scalar(canonical_resolution)
        counts = [int(n) for n in torch.as_tensor(nImgArray).flatten().tolist()]
        # The valid (stack, image) pairs as host-side indices: no boolean indexing (a device sync, and a
        # data-dependent shape).
        valid = torch.tensor([b * Nmax + k for b, n in enumerate(counts) for k in range(n)], device=I.device)
        images = I.permute(0, 4, 1, 2, 3).flatten(0, 1)[valid]  # [sum N, 3, H, W]
        mask = M[:, None].expand(-1, Nmax, -1, -1, -1).flatten(0, 1)[valid]
        glc = self.image_encoder(torch.cat((images * mask, mask), dim=1), nImgArray, canon)
        if self.glc_smoothing:
            glc = smooth_glc(glc, smoothing_kernel_size(dec, canon), 1.0)
        img_dec = F.interpolate(images, size=(dec, dec), mode="bilinear", align_corners=False)
        mask_dec = F.interpolate(M, size=(dec, dec), mode="nearest")
        nout = I.new_zeros(B, dec * dec, 3)
        bout, rout, mout = I.new_zeros(B, dec * dec, 3), I.new_zeros(B, dec * dec, 1), I.new_zeros(B, dec * dec, 1)
        start = 0
        for b, n in enumerate(counts):
            target = slice(start, start + n)
            start += n
            for ids in split_into_chunks(masked_indices(mask_dec[b, 0]), self.pixel_samples, generator):
                if not len(ids):
                    continue
                x_n, brdf = self.decode_pixels(glc[target], img_dec[target], ids)
                nout[b, ids] = F.normalize(x_n, dim=1, p=2)
                if brdf:
                    bout[b, ids], rout[b, ids], mout[b, ids] = (torch.relu(t) for t in brdf)

        def image(t: Tensor) -> Tensor:
            return t.permute(0, 2, 1).reshape(B, t.shape[2], dec, dec)

        return image(nout), image(bout), image(rout), image(mout)


def filter_sdm_unips(state_dict: dict[str, Tensor]) -> dict[str, Tensor]:
    """Official SDM-UniPS checkpoint (DataParallel ``module.`` keys, optionally wrapped)
    -> :class:`SDMUniPSNet` keys."""
    from ..checkpoint import CheckpointError, strip_prefix

    for wrapper in ("state_dict", "model"):
        if wrapper in state_dict and isinstance(state_dict[wrapper], dict):
            state_dict = state_dict[wrapper]
    sd = strip_prefix(state_dict)
    missing = [k for k in _SENTINELS if k not in sd]
    if missing:
        raise CheckpointError(f"not an SDM-UniPS checkpoint: {missing} missing")
    return sd

"""A faithful minimal stand-in for LINO-UniPS, for testing grafts without the upstream code; not the network.

:class:`LinoUniPSStandIn` is not LINO-UniPS: its decoder (``glc_upsample``, ``glc_aggregation``,
``img_embedding``, ``regressor``) has LINO's module tree and key names/shapes
(``shared/spec/lino_unips_state_dict_keys.txt``) and ``model_step`` follows upstream's, while its
``image_encoder`` is two convolutions standing in for the 74M-parameter VGGT-style encoder (same call
signature, output structure, dtype and memory layout). What each piece mirrors is said where it is done.
Its class sets ``encoder_is_stand_in``, so :func:`geoprior_adapters.lino_unips.load_lino_unips` skips a file's
``image_encoder.*`` by default (the file's encoder is not this one).
"""
from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from geoprior.baselines.sdm_unips import divide_polyphase, merge_polyphase
from geoprior.decoder import GLCAggregation, GLCUpsample
from geoprior.decoder.context import gaussian_kernel, smoothing_kernel_size
from geoprior.layers import CommunicationBlock

__all__ = ["LinoUniPSStandIn"]


def _haar_filters(channels: int, dtype: torch.dtype, device) -> Tensor:
    """Orthonormal 2-D Haar filters (LL, LH, HL, HH) per channel: [4 * channels, 1, 2, 2]. Used as a grouped
    stride-2 conv2d they split an image into 4 sub-bands; as a grouped conv_transpose2d they invert the split."""
    lo, hi = torch.tensor([1.0, 1.0]) / math.sqrt(2), torch.tensor([1.0, -1.0]) / math.sqrt(2)
    bands = torch.stack([torch.outer(a, b) for a in (lo, hi) for b in (lo, hi)])  # [4, 2, 2]
    return bands[:, None].repeat(channels, 1, 1, 1).to(device=device, dtype=dtype)


class _StandInEncoder(nn.Module):
    """Stand-in for LINO's encoder: data [N, 3, P, P] -> (GLC [N, 256, P, P], light tokens [N, 0]).

    Mirrors upstream ``ScaleInvariantSpatialLightImageEncoder.forward`` in structure, dtype and layout:
    (1) canonical pass: bilinear (align_corners=True, computed in float32, cast back, as upstream) to
    c = P/2, features, bilinear back to P ("resized grid"); (2) Haar DWT of the input into 4 sub-bands at P/2,
    features of every band, inverse Haar as a *grouped conv_transpose2d*; (3) GLC = resized grid + IWT output.
    Upstream's fusion output is channels-last on CPU, so its GLC is channels-last (strides (C·H·W, 1, W·C, C),
    measured on the real encoder in issue 8); the stand-in makes its features channels-last so that the resized
    grid, hence the sum, has that layout. The features mix the images of each object (a mean), so the GLC
    depends on the whole stack like the real one.
    """

    def __init__(self, dim: int = 256, hidden: int = 16, *, device=None, dtype=None) -> None:
        super().__init__()
        f = {"device": device, "dtype": dtype}
        self.dim = dim
        self.stem = nn.Conv2d(3, hidden, 3, padding=1, **f)
        self.proj = nn.Conv2d(2 * hidden, dim, 1, **f)

    def _features(self, x: Tensor, group: int) -> Tensor:
        """[n * group, 3, h, w] -> [n * group, dim, h, w], channels-last; context = mean over each group."""
        h = F.gelu(self.stem(x))
        ctx = torch.cat([p.mean(0, keepdim=True).expand_as(p) for p in h.split(group)])
        return self.proj(torch.cat((h, ctx), dim=1)).contiguous(memory_format=torch.channels_last)

    def forward(self, data: Tensor, nImgArray, canonical_resolution) -> tuple[Tensor, Tensor]:
        N, C, H, W = data.shape
        n = int(np.asarray(nImgArray).flatten()[0])  # upstream: nImgArray = [Nmax] for every object
        c = int(canonical_resolution)
        resized = F.interpolate(data.float(), size=(c, c), mode="bilinear", align_corners=True).to(data.dtype)
        grid = F.interpolate(self._features(resized, n).float(), size=(H, W), mode="bilinear",
                             align_corners=True).to(data.dtype)
        bands = F.conv2d(data, _haar_filters(C, data.dtype, data.device), stride=2, groups=C)  # [N, 4C, H/2, W/2]
        bands = bands.unflatten(1, (C, 4)).transpose(1, 2).flatten(0, 1)  # [4N, C, H/2, W/2], 4 frames per image
        feats = self._features(bands, 4 * n).unflatten(0, (N, 4)).transpose(1, 2)  # [N, dim, 4, H/2, W/2]
        x = F.conv_transpose2d(feats.reshape(N, 4 * self.dim, H // 2, W // 2),
                               _haar_filters(self.dim, data.dtype, data.device), stride=2, groups=self.dim)
        return grid + x, data.new_zeros(N, 0)


class _LinoPredictionHead(nn.Module):
    """``regression`` (Linear d -> d/2, ReLU), ``out_layer`` (-> 3), ``confi_layer`` (-> 1, sigmoid)."""

    def __init__(self, dim: int = 384, *, device=None, dtype=None) -> None:
        super().__init__()
        f = {"device": device, "dtype": dtype}
        self.regression = nn.Sequential(nn.Linear(dim, dim // 2, **f), nn.ReLU())
        self.out_layer = nn.Linear(dim // 2, 3, **f)
        self.confi_layer = nn.Linear(dim // 2, 1, **f)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        h = self.regression(x)
        return self.out_layer(h), torch.sigmoid(self.confi_layer(h))


class _LinoRegressor(nn.Module):
    """Attention across the m pixels of a set, then normal + confidence.

    [m, d] -> ([1, m, 3], None, None, [1, m, 1]).
    """

    def __init__(self, dim: int = 384, *, device=None, dtype=None) -> None:
        super().__init__()
        f = {"device": device, "dtype": dtype}
        self.comm = CommunicationBlock(dim, dim, num_enc_sab=1, num_heads=8, dim_feedforward=1024,
                                       scale="head_width", **f)
        self.prediction_normal = _LinoPredictionHead(dim, **f)

    def forward(self, x: Tensor, num_sample_set: int):
        normal, conf = self.prediction_normal(self.comm(x[None]))
        return normal, None, None, conf


class LinoUniPSStandIn(nn.Module):
    """Minimal LINO-UniPS with the real decoder anatomy (see the module docstring for what is stood in).

    ``model_step(batch)`` / ``forward(batch)``: batch ``{"imgs": I [B, 3, H, W, N], "mask": M [B, 1, H, W]}`` ->
    unit normals [B, 3, H, W] in the images' dtype (zeros outside the mask), like upstream's ``model_step``
    (upstream's ``forward`` adds the crop/uncrop of ``predict_step``, which a graft does not touch).
    Mirrored upstream behaviours: polyphase split into ``patch_size``² sub-images, encoder + pixel decoder per
    sub-image at canonical resolution ``patch_size // 2``; the GLC smoothed by a depthwise 2-D Gaussian conv in
    its own dtype, 16 images at a time (upstream ``gauss_filter``); the mask pixels permuted *twice* with the
    global numpy RNG and split by ``np.array_split`` into ``len // pixel_samples + 1`` sets (seed numpy to fix
    the result); bfloat16 when the model and the inputs are cast (upstream's Predictor does so when the device
    allows); parameters left trainable (upstream inference only wraps the call in ``torch.no_grad()``).
    """

    #: Its encoder is not LINO's: a ``lino.pth``'s ``image_encoder.*`` does not fit it (the loader's default).
    encoder_is_stand_in = True

    def __init__(self, pixel_samples: int = 2048, patch_size: int = 512, *, device=None, dtype=None) -> None:
        super().__init__()
        f = {"device": device, "dtype": dtype}
        self.pixel_samples, self.patch_size = pixel_samples, patch_size
        self.image_encoder = _StandInEncoder(256, **f)
        self.glc_upsample = GLCUpsample(256, 256, num_heads=8, dim_feedforward=1024, **f)
        self.glc_aggregation = GLCAggregation(256, 384, num_heads=8, dim_feedforward=1024, pma_feedforward=512, **f)
        self.img_embedding = nn.Sequential(nn.Linear(3, 32, **f), nn.LeakyReLU(), nn.Linear(32, 256, **f))
        self.regressor = _LinoRegressor(384, **f)

    @staticmethod
    def _smooth(glc: Tensor, kernel_size: int) -> Tensor:
        """Upstream ``gauss_filter``: one depthwise conv2d with the 2-D kernel, channels from ``glc.shape[1]``."""
        C = glc.shape[1]
        weight = gaussian_kernel(kernel_size, 1.0, glc.device).to(glc.dtype).expand(C, 1, -1, -1)
        return F.conv2d(glc, weight, groups=C, padding=kernel_size // 2)

    @staticmethod
    def _pixel_order(mask: Tensor) -> np.ndarray:
        """Upstream's pixel order: the ids of the masked pixels, shuffled twice with the global numpy RNG."""
        ids = np.nonzero(mask.reshape(-1).float().cpu().numpy() > 0)[0]
        ids = ids[np.random.permutation(len(ids))]
        return ids[np.random.permutation(len(ids))]

    def _decode_patch(self, images: Tensor, mask: Tensor) -> Tensor:
        """images [N, 3, P, P], mask [1, P, P] -> normals [3, P, P] for one object's sub-image."""
        N, C, H, W = images.shape
        canonical = self.patch_size // 2
        glc, _ = self.image_encoder(images * mask, np.array([N]), canonical)
        k = smoothing_kernel_size(H, canonical)
        glc = torch.cat([self._smooth(part, k) for part in torch.split(glc, 16, dim=0)], dim=0)
        img_dec = F.interpolate(images.float(), size=(H, W), mode="bilinear", align_corners=False).to(images.dtype)
        ids = self._pixel_order(mask)
        o_all = img_dec.reshape(N, C, H * W).permute(2, 0, 1)  # [H W, N, 3]
        glc_all = glc.permute(2, 3, 0, 1).flatten(0, 1)  # [H W, N, 256] (direct indexing, no grid_sample)
        nout = images.new_zeros(H * W, 3)
        for chunk in np.array_split(ids, len(ids) // self.pixel_samples + 1):
            if not len(chunk):
                continue
            sel = torch.as_tensor(chunk, device=images.device)
            o = self.img_embedding(o_all[sel])  # [m, N, 256]
            x = o + glc_all[sel]
            x = o + self.glc_upsample(x)
            x_n, _, _, _ = self.regressor(self.glc_aggregation(x), len(chunk))
            nout[sel] = F.normalize(x_n[0], p=2, dim=-1).to(nout.dtype)
        return nout.T.reshape(3, H, W)

    def model_step(self, batch: Mapping[str, Tensor]) -> Tensor:
        images, M = batch["imgs"], batch["mask"]
        B, C, H, W, N = images.shape
        P = self.patch_size
        out = []
        for b in range(B):
            imgs = divide_polyphase(images[b].permute(3, 0, 1, 2), P)  # [N, S, 3, P, P]
            masks = divide_polyphase(M[b : b + 1], P)[0]  # [S, 1, P, P]
            patches = [self._decode_patch(imgs[:, s], masks[s]) for s in range(masks.shape[0])]
            out.append(merge_polyphase(torch.stack(patches)[None])[0])
        return torch.stack(out)

    def forward(self, batch: Mapping[str, Tensor]) -> Tensor:
        return self.model_step(batch)

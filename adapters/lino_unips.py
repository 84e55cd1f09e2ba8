"""LINO-UniPS adapter: concatenate geometry into the additive decoder (baselines.md §2.3, attachments A and B).

LINO's decoder *adds* the pixel-RGB embedding to the GLC (256 + 256, not a concat)::

    x = img_embedding(rgb) + glc_ids -> glc_upsample -> x = img_embedding(rgb) + up -> glc_aggregation

The graft keeps that forward and makes the sums carry C extra channels with hooks:
* ``image_encoder`` output GLC [N, 256, H, W] -> [N, 256 + C, H, W] (geometry of each 512² polyphase
  sub-image, at its full resolution: LINO's GLC is not downsampled);
* ``img_embedding`` output [m, N, 256] -> [m, N, 256 + C] with zeros, so ``emb + glc = [emb + GLC, geometry]``
  (attachment A) and ``glc_upsample.comm.enc.0.mab`` grows 256 -> 256 + C;
* ``glc_upsample`` output [m, N, 256] -> [m, N, 256 + C]: with ``widen_aggregation`` its geometry slice is
  passed on, ``emb + up = [emb + up, geometry]`` (attachment B) and ``glc_aggregation.aggregation.enc.0.mab``
  grows too; otherwise zeros are appended and a pre-hook on ``glc_aggregation`` drops them again (A only).

:class:`LinoUniPSStandIn` is a *faithful minimal stand-in*, not LINO-UniPS: its decoder (``glc_upsample``,
``glc_aggregation``, ``img_embedding``, ``regressor``) has LINO's module tree and key names/shapes
(``shared/spec/lino_unips_state_dict_keys.txt``) and its forward follows LINO's ``model_step``, but its
``image_encoder`` is a two-layer convolution standing in for the 74M-parameter VGGT-style encoder (same call
signature and output structure). Grafts work the same way on the real ``LiNo_UniPS`` object.
"""
from __future__ import annotations

import copy
from collections.abc import Mapping
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from geoprior.baselines.sdm_unips import divide_polyphase, merge_polyphase
from geoprior.checkpoint import CheckpointError, load_strict, read_state_dict, strip_prefix
from geoprior.context import smooth_glc, smoothing_kernel_size
from geoprior.decoder import GLCAggregation, GLCUpsample, gather_pixels, masked_indices, split_into_chunks
from geoprior.layers import CommunicationBlock

from .grafting import AGGREGATION_BLOCK, UPSAMPLE_BLOCK, GraftedNetwork, widen_glc_consumers

__all__ = ["LinoUniPSStandIn", "GraftedLinoUniPS", "graft", "filter_lino_unips", "load_lino_unips",
           "UPSAMPLE_BLOCK", "AGGREGATION_BLOCK", "DECODER_PREFIXES"]

DECODER_PREFIXES = ("glc_upsample.", "glc_aggregation.", "img_embedding.", "regressor.")
_REQUIRED = ("image_encoder", "img_embedding", "glc_upsample", "glc_aggregation", "regressor", UPSAMPLE_BLOCK,
             AGGREGATION_BLOCK)


class _StandInEncoder(nn.Module):
    """Stand-in for LINO's encoder (documented as such): data [N, 3, H, W] -> (GLC [N, 256, H, W], light tokens [N, 0]).

    A canonical-resolution path plus a full-resolution path, mixed across the images of each object by a mean,
    so the GLC depends on the whole stack like the real one.
    """

    def __init__(self, dim: int = 256, hidden: int = 16, *, device=None, dtype=None) -> None:
        super().__init__()
        f = {"device": device, "dtype": dtype}
        self.stem = nn.Conv2d(3, hidden, 3, padding=1, **f)
        self.proj = nn.Conv2d(2 * hidden, dim, 1, **f)

    def _features(self, x: Tensor, counts: list[int]) -> Tensor:
        h = F.gelu(self.stem(x))
        ctx = torch.cat([p.mean(0, keepdim=True).expand_as(p) for p in h.split(counts)])
        return self.proj(torch.cat((h, ctx), dim=1))

    def forward(self, data: Tensor, nImgArray, canonical_resolution) -> tuple[Tensor, Tensor]:
        N, _, H, W = data.shape
        counts = [int(n) for n in torch.as_tensor(nImgArray).flatten().tolist()]
        c = int(canonical_resolution)
        low = F.interpolate(data, size=(c, c), mode="bilinear", align_corners=False)
        glc = F.interpolate(self._features(low, counts), size=(H, W), mode="bilinear", align_corners=False)
        return glc + self._features(data, counts), data.new_zeros(N, 0)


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
    """Attention across the m pixels of a set, then normal + confidence. [m, d] -> ([1, m, 3], None, None, [1, m, 1])."""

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

    forward(I [B, 3, H, W, N] images, M [B, 1, H, W] mask, generator=None) -> unit normals [B, 3, H, W]
    (zeros outside the mask), like LINO's ``model_step``: polyphase split into ``patch_size``² sub-images,
    encoder and pixel decoder per sub-image (canonical resolution ``patch_size // 2``), re-interleaved.
    """

    def __init__(self, pixel_samples: int = 2048, patch_size: int = 512, *, device=None, dtype=None) -> None:
        super().__init__()
        f = {"device": device, "dtype": dtype}
        self.pixel_samples, self.patch_size = pixel_samples, patch_size
        self.image_encoder = _StandInEncoder(256, **f)
        self.glc_upsample = GLCUpsample(256, 256, num_heads=8, dim_feedforward=1024, **f)
        self.glc_aggregation = GLCAggregation(256, 384, num_heads=8, dim_feedforward=1024, pma_feedforward=512, **f)
        self.img_embedding = nn.Sequential(nn.Linear(3, 32, **f), nn.LeakyReLU(), nn.Linear(32, 256, **f))
        self.regressor = _LinoRegressor(384, **f)

    def _decode_patch(self, images: Tensor, mask: Tensor, generator: torch.Generator | None) -> Tensor:
        """images [N, 3, P, P], mask [1, P, P] -> normals [3, P, P] for one object's sub-image."""
        N, C, H, W = images.shape
        canonical = self.patch_size // 2
        glc, _ = self.image_encoder(images * mask, torch.tensor([N]), canonical)
        glc = smooth_glc(glc, smoothing_kernel_size(H, canonical), 1.0)
        nout = images.new_zeros(H * W, 3)
        for ids in split_into_chunks(masked_indices(mask[0]), self.pixel_samples, generator):
            if not len(ids):
                continue
            o = self.img_embedding(gather_pixels(images, ids))  # [m, N, 256]
            glc_ids = glc.flatten(2)[:, :, ids].permute(2, 0, 1)  # direct indexing, no grid_sample
            x = o + glc_ids
            x = o + self.glc_upsample(x)
            x_n, _, _, _ = self.regressor(self.glc_aggregation(x), len(ids))
            nout[ids] = F.normalize(x_n[0], p=2, dim=-1)
        return nout.T.reshape(3, H, W)

    def forward(self, I: Tensor, M: Tensor, *, generator: torch.Generator | None = None) -> Tensor:
        B, C, H, W, N = I.shape
        P = self.patch_size
        out = []
        for b in range(B):
            imgs = divide_polyphase(I[b].permute(3, 0, 1, 2), P)  # [N, S, 3, P, P]
            masks = divide_polyphase(M[b : b + 1], P)[0]  # [S, 1, P, P]
            patches = [self._decode_patch(imgs[:, s], masks[s], generator) for s in range(masks.shape[0])]
            out.append(merge_polyphase(torch.stack(patches)[None])[0])
        return torch.stack(out)


class GraftedLinoUniPS(GraftedNetwork):
    """LINO-UniPS (real ``LiNo_UniPS`` or the stand-in) + geometry branch; ``forward`` is the host's.

    New keys: ``host.glc_upsample.comm.enc.0.mab.{fc_q,fc_k,fc_v}.weight_extra``, ``...ln0.{weight,bias}_extra``
    (and under ``glc_aggregation`` with ``widen_aggregation``).
    """

    def __init__(self, net: nn.Module, geometry: nn.Module, *, geometry_resolution: int | tuple[int, int] = 518,
                 widen_aggregation: bool = False, train_baseline: bool = False, input_scaling: str = "max") -> None:
        base_in = widen_glc_consumers(net, _REQUIRED, int(geometry.out_channels), widen_aggregation=widen_aggregation)
        super().__init__(net, geometry, geometry_resolution=geometry_resolution, train_baseline=train_baseline,
                         input_scaling=input_scaling)
        self.base_in, self.widen_aggregation = base_in, widen_aggregation
        self._hook(net.image_encoder, self._append_geometry)
        self._hook(net.img_embedding, self._pad_embedding)
        self._hook(net.glc_upsample, self._after_upsample)
        if not widen_aggregation:
            self._hook(net.glc_aggregation, self._drop_extra, pre=True)

    def _pad(self, x: Tensor) -> Tensor:
        return torch.cat((x, x.new_zeros(*x.shape[:-1], self.geometry_channels)), dim=-1)

    def _append_geometry(self, module, args: tuple, kwargs: dict, out):
        data = args[0] if args else next(iter(kwargs.values()))
        glc, rest = (out[0], tuple(out[1:])) if isinstance(out, (tuple, list)) else (out, None)
        counts = [int(n) for n in torch.as_tensor(args[1] if len(args) > 1 else data.shape[0]).flatten().tolist()]
        if sum(counts) != data.shape[0]:  # LINO passes nImgArray = [Nmax] for every object of the batch
            counts = [counts[0]] * (data.shape[0] // counts[0])
        maps = torch.cat([self.geometry_maps(p[None, :, :3], glc.shape[-2:])[0] for p in data.split(counts)])
        glc = torch.cat((glc, maps.to(glc.dtype)), dim=1)
        return glc if rest is None else (glc, *rest)

    def _pad_embedding(self, module, args: tuple, kwargs: dict, out: Tensor) -> Tensor:
        return self._pad(out)

    def _after_upsample(self, module, args: tuple, kwargs: dict, out: Tensor) -> Tensor:
        if self.widen_aggregation:
            x = args[0] if args else next(iter(kwargs.values()))
            return torch.cat((out, x[..., self.base_in:]), dim=-1)
        return self._pad(out)

    def _drop_extra(self, module, args: tuple, kwargs: dict):
        return (args[0][..., : self.base_in], *args[1:]), kwargs


def graft(net: nn.Module, branch: nn.Module, *, geometry_resolution: int | tuple[int, int] = 518,
          widen_aggregation: bool = False, train_baseline: bool = False, input_scaling: str = "max",
          inplace: bool = False) -> GraftedLinoUniPS:
    """Graft ``branch`` onto a LINO-UniPS ``net`` (attachment A, or A + B with ``widen_aggregation``).

    Each polyphase sub-image is resized to ``geometry_resolution`` (a multiple of 14) for the branch and its
    geometry map resized back to the sub-image's full resolution. ``inplace=False`` deep-copies ``net``.
    """
    return GraftedLinoUniPS(net if inplace else copy.deepcopy(net), branch, geometry_resolution=geometry_resolution,
                            widen_aggregation=widen_aggregation, train_baseline=train_baseline,
                            input_scaling=input_scaling)


def filter_lino_unips(state_dict: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """LINO-UniPS ``lino.pth`` (plain, Lightning ``state_dict`` or DataParallel keys) -> module keys.

    Metric states (``test_mae.*``, ``test_loss.*``) are dropped; raises on another model's file.
    """
    sd = state_dict
    if "state_dict" in sd and isinstance(sd["state_dict"], Mapping):
        sd = sd["state_dict"]
    sd = {k: v for k, v in strip_prefix(sd).items() if not k.startswith(("test_mae.", "test_loss."))}
    if "img_embedding.0.weight" not in sd or "glc_upsample.comm.enc.0.mab.fc_q.weight" not in sd:
        raise CheckpointError("not a LINO-UniPS checkpoint: 'img_embedding.0.weight' / 'glc_upsample.*' missing")
    return sd


def load_lino_unips(model: nn.Module, path_or_state: str | Path | Mapping[str, Tensor]) -> nn.Module:
    """Load LINO-UniPS weights strictly. Into the stand-in (plain or grafted) only the decoder keys apply:
    the file's ``image_encoder.*`` is skipped because the stand-in's encoder is not LINO's."""
    raw = dict(path_or_state) if isinstance(path_or_state, Mapping) else read_state_dict(path_or_state)
    sd = filter_lino_unips(raw)
    host = model.host if isinstance(model, GraftedNetwork) else model
    stand_in = isinstance(host, LinoUniPSStandIn)
    if isinstance(model, GraftedNetwork):
        return model.load_baseline_state_dict(sd, ignore_prefixes=("image_encoder.",) if stand_in else ())
    if stand_in:
        sd = {k: v for k, v in sd.items() if k.startswith(DECODER_PREFIXES)}
        sd.update({k: v for k, v in model.state_dict().items() if k.startswith("image_encoder.")})
    return load_strict(model, sd, source="LINO-UniPS checkpoint")

"""LINO-UniPS adapter: concatenate geometry into the additive decoder (baselines.md §2.3, attachments A and B).

LINO's decoder *adds* the pixel-RGB embedding to the GLC (256 + 256, not a concat)::

    x = img_embedding(rgb) + glc_ids -> glc_upsample -> x = img_embedding(rgb) + up -> glc_aggregation

The graft keeps that forward and makes the sums carry C extra channels with hooks:
* ``image_encoder`` output GLC [N, 256, H, W] -> [N, 256 + C, H, W] (geometry of each 512² polyphase
  sub-image, at its full resolution: LINO's GLC is not downsampled), in the GLC's dtype and memory format;
* ``img_embedding`` output [m, N, 256] -> [m, N, 256 + C] with zeros, so ``emb + glc = [emb + GLC, geometry]``
  (attachment A) and ``glc_upsample.comm.enc.0.mab`` grows 256 -> 256 + C;
* ``glc_upsample`` output [m, N, 256] -> [m, N, 256 + C]: with ``widen_aggregation`` its geometry slice is
  passed on, ``emb + up = [emb + up, geometry]`` (attachment B) and ``glc_aggregation.aggregation.enc.0.mab``
  grows too; otherwise zeros are appended and a pre-hook on ``glc_aggregation`` drops them again (A only),
  handing the aggregation a dense tensor laid out like the host's own.

Exactness: the grafted host's normals equal the host's own (``torch.equal``) at step 0, in float32 and in
bfloat16 (upstream's precision), both widening modes, with the host's ``requires_grad`` flags as the user left
them. Upstream's own loop (``LiNo_UniPS.model_step``) calls every hooked submodule through ``__call__``.
The tests graft :class:`geoprior_adapters.testing.LinoUniPSStandIn`, a faithful minimal stand-in with LINO's
decoder (the test support module says what it mirrors); its old path here warns (``CHANGELOG.md``).

Checkpoints (:func:`load_lino_unips`), strict, key problems named. Supported layouts:
* ``lino.pth`` as published on Hugging Face (``houyuanchen/lino``): a plain ``LiNo_UniPS.state_dict()``
  (605 entries, keys of the spec listing), which upstream loads with ``strict=False``;
* the same wrapped as a Lightning checkpoint (``{"state_dict": {...}}``) or with DataParallel ``module.``
  prefixes; torchmetrics states (``test_mae.*``, ``test_loss.*``) are dropped.
Into the real ``LiNo_UniPS`` every key must match; into a host whose class sets ``encoder_is_stand_in`` (the
stand-in) the file's ``image_encoder.*`` is skipped (its encoder is not LINO's) unless ``skip_encoder=False``.
"""
from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import torch
from torch import Tensor, nn

from geoprior._moved import moved_names
from geoprior.checkpoint import CheckpointError, strip_prefix

from .glc_graft import AGGREGATION_BLOCK, UPSAMPLE_BLOCK, GLCGraft
from .grafting import GraftedNetwork, build_graft, load_baseline_weights
from .widen import concat_like, dense_like

__all__ = ["GraftedLinoUniPS", "graft", "filter_lino_unips", "load_lino_unips", "UPSAMPLE_BLOCK", "AGGREGATION_BLOCK",
           "DECODER_PREFIXES"]

DECODER_PREFIXES = ("glc_upsample.", "glc_aggregation.", "img_embedding.", "regressor.")

#: The test stand-in that lived here (deprecated: geoprior._moved, CHANGELOG.md).
__getattr__ = moved_names(__name__)


class GraftedLinoUniPS(GLCGraft):
    """LINO-UniPS (real ``LiNo_UniPS`` or the stand-in) + geometry branch; ``forward`` is the host's.

    New keys: ``host.glc_upsample.comm.enc.0.mab.{fc_q,fc_k,fc_v}.weight_extra``, ``...ln0.{weight,bias}_extra``
    (and under ``glc_aggregation`` with ``widen_aggregation``).
    """

    REQUIRED = ("image_encoder", "img_embedding", "glc_upsample", "glc_aggregation", "regressor", UPSAMPLE_BLOCK,
                AGGREGATION_BLOCK)

    def _image_counts(self, args: tuple, kwargs: dict, total: int) -> list[int]:
        num = args[1] if len(args) > 1 else kwargs.get("nImgArray", [total])
        counts = [int(n) for n in torch.as_tensor(num).flatten().tolist()]
        if sum(counts) != total and len(counts) == 1 and counts[0] and total % counts[0] == 0:
            counts = counts * (total // counts[0])  # LINO passes nImgArray = [Nmax] for every object of the batch
        if sum(counts) != total:
            raise ValueError(f"nImgArray {counts} does not split the encoder's {total} images")
        return counts

    def _add_decoder_hooks(self, net: nn.Module) -> None:
        self._hook(net.img_embedding, self._pad_embedding)
        if self.widen_aggregation:
            self._hook(net.glc_upsample, self._pass_geometry_on)
        else:
            self._hook(net.glc_upsample, self._pad_embedding)
            self._hook(net.glc_aggregation, self._drop_extra, pre=True)

    def _pad_embedding(self, module, args: tuple, kwargs: dict, out: Tensor) -> Tensor:
        """[m, N, 256] -> [m, N, 256 + C] with zeros, laid out like ``out``."""
        return concat_like(out, out.new_zeros(*out.shape[:-1], self.geometry_channels), dim=-1)

    def _drop_extra(self, module, args: tuple, kwargs: dict):
        """glc_aggregation gets [m, N, 256] again: a dense copy in the layout the host's own sum would have."""
        x = args[0]
        return (dense_like(x[..., : self.base_in], x), *args[1:]), kwargs


def graft(net: nn.Module, branch: nn.Module, *, geometry_resolution: int | tuple[int, int] = 518,
          widen_aggregation: bool = False, train_baseline: bool = False, input_scaling: str = "max",
          inplace: bool = False) -> GraftedLinoUniPS:
    """Graft ``branch`` onto a LINO-UniPS ``net`` (attachment A, or A + B with ``widen_aggregation``).

    Each polyphase sub-image is resized to ``geometry_resolution`` (a multiple of 14) for the branch and its
    geometry map resized back to the sub-image's full resolution. ``inplace=False`` deep-copies ``net``. The
    host's ``requires_grad`` flags are left as they are (see :class:`~geoprior_adapters.GraftedNetwork`).
    """
    return build_graft(GraftedLinoUniPS, net, branch, inplace=inplace,  # type: ignore[return-value]
                       geometry_resolution=geometry_resolution, input_scaling=input_scaling,
                       widen_aggregation=widen_aggregation, train_baseline=train_baseline)


def filter_lino_unips(state_dict: Mapping[str, Tensor]) -> dict[str, Tensor]:
    """LINO-UniPS ``lino.pth`` (plain, Lightning ``{"state_dict": ...}`` or DataParallel keys) -> module keys.

    Metric states (``test_mae.*``, ``test_loss.*``) are dropped; raises on another model's file.
    """
    sd = state_dict
    if "state_dict" in sd and isinstance(sd["state_dict"], Mapping):
        sd = sd["state_dict"]
    sd = {k: v for k, v in strip_prefix(sd).items() if not k.startswith(("test_mae.", "test_loss."))}
    sentinels = ("img_embedding.0.weight", "glc_upsample.comm.enc.0.mab.fc_q.weight")
    missing = [k for k in sentinels if k not in sd]
    if missing:
        raise CheckpointError(f"not a LINO-UniPS checkpoint: {missing} missing")
    return sd


def load_lino_unips(model: nn.Module, path_or_state: str | Path | Mapping[str, Tensor] = "lino-unips", *,
                    skip_encoder: bool | None = None, filename: str | None = None, revision: str | None = None,
                    sha256: str | None = None) -> nn.Module:
    """Load LINO-UniPS weights (a path to ``lino.pth`` or a state dict; layouts in the module docstring) strictly
    into a plain or grafted host; the graft's new ``*_extra`` tensors keep their values.

    ``skip_encoder`` (default: the host class's ``encoder_is_stand_in``, True for the stand-in of
    :mod:`geoprior_adapters.testing`, absent, so False, on the real network) skips the file's
    ``image_encoder.*`` and keeps the host's. Any other missing, unexpected or mis-shaped key raises
    :class:`~geoprior.checkpoint.CheckpointError` naming the keys.
    Default: ``"lino-unips"`` (``houyuanchen/lino``, ``lino.pth``).
    ``path_or_state`` and the Hub options: see :func:`~geoprior_adapters.grafting.load_baseline_weights`.
    """
    host = model.host if isinstance(model, GraftedNetwork) else model
    if skip_encoder is None:
        skip_encoder = getattr(host, "encoder_is_stand_in", False)
    return load_baseline_weights(model, path_or_state, label="LINO-UniPS", filter_fn=filter_lino_unips,
                                 ignore_prefixes=("image_encoder.",) if skip_encoder else (), filename=filename,
                                 revision=revision, sha256=sha256)

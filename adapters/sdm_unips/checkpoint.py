"""SDM-UniPS weights: the official checkpoint (DataParallel keys) into our net or into a grafted one."""
from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from torch import Tensor, nn

from geoprior.baselines.sdm_unips import filter_sdm_unips

from ..grafting import load_baseline_weights

__all__ = ["filter_sdm_unips", "load_sdm_unips"]


def load_sdm_unips(model: nn.Module, path_or_state: str | Path | Mapping[str, Tensor], *,
                   filename: str | None = None, revision: str | None = None, sha256: str | None = None) -> nn.Module:
    """Load an official SDM-UniPS checkpoint (``module.`` keys or plain) strictly into our net or a graft of it.

    Into a plain network every key must match; into a :class:`GraftedNetwork` the host gets every baseline
    tensor and only the graft's new ``*_extra`` tensors keep their (zero / unit) initialisation. ``path_or_state``
    and the Hub options: see :func:`~geoprior_adapters.grafting.load_baseline_weights`.
    """
    return load_baseline_weights(model, path_or_state, label="SDM-UniPS", filter_fn=filter_sdm_unips,
                                 filename=filename, revision=revision, sha256=sha256)

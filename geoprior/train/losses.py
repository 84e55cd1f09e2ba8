"""Training losses on decoder outputs at sampled pixels."""
from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch.nn.functional as F
from torch import Tensor

__all__ = ["NORMAL_SCALES", "normal_mse_loss"]

#: Decoder outputs supervised by default: the base (coarse) and fine unit normals of the dual-scale decoder.
NORMAL_SCALES: tuple[str, ...] = ("base", "normal")


def normal_mse_loss(outputs: Mapping[str, Tensor], target: Tensor,
                    scales: Sequence[str] = NORMAL_SCALES) -> tuple[Tensor, dict[str, Tensor]]:
    """Sum over scales of the mean squared error between predicted and GT unit normals (the paper's loss).

    outputs: decoder dict (``decode_features``) of [G, N, 3]; target [G, N, 3] GT unit normals. Scales missing
    from ``outputs`` are skipped (the single-scale decoder has no ``base``). Returns (total, per-scale losses),
    computed in float32.
    """
    present = [s for s in scales if s in outputs]
    if not present:
        raise KeyError(f"none of the scales {list(scales)} is in the decoder outputs {sorted(outputs)}")
    parts: dict[str, Tensor] = {}
    for scale in present:
        pred = outputs[scale]
        if pred.shape != target.shape:
            raise ValueError(f"'{scale}' is {list(pred.shape)} but the target is {list(target.shape)}")
        parts[scale] = F.mse_loss(pred.float(), target.float())
    total = sum(parts.values())  # type: ignore[arg-type]
    return total, parts

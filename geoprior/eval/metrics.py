"""Angular-error metrics for normal maps (pure numpy) and a per-object table formatter.

Protocols for :func:`mean_angular_error` (spec datasets.md 1.3 and geounips.md 6.4):

* ``"mask"``: DiLiGenT's official ``normalAngleEval.m``: average over the pixels of the object mask (e.g.
  ``mask.png``). A GT or predicted normal that is zero there counts as 90 deg.
* ``"gt_valid"``: the UniPS family (SDM-UniPS, GeoUniPS, LINO): average over pixels whose GT has
  |1 - |n_gt|| < 0.5 (non-zero GT), intersected with ``mask`` if one is given (LINO multiplies the GT by
  ``mask.png``; GeoUniPS passes no mask). Pixels outside the prediction's roi or invalid in it are zero, so
  they count as 90 deg, as in the official driver.

``"mask"`` normalises exactly and clips the cosine to [-1, 1] (MATLAB's ``real(acos(.))``); ``"gt_valid"`` divides
by (|n| + 1e-12) and clips to +-(1 - 1e-12) like the official GeoUniPS code (a perfect pixel then scores ~1e-4
deg). NaN/Inf normals are treated as zero, i.e. 90 deg.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping
from typing import Literal

import numpy as np

__all__ = ["angular_error_map", "format_error_table", "gt_valid_mask", "mean_angular_error"]

Protocol = Literal["mask", "gt_valid"]

_COS_CLIP = 1.0 - 1.0e-12


def _unit(normals: np.ndarray, label: str, eps: float) -> np.ndarray:
    """Normalise [H, W, 3]; NaN/Inf pixels and zero vectors become 0. eps > 0: divide by (|n| + eps)."""
    normals = np.asarray(normals, dtype=np.float64)
    if normals.ndim != 3 or normals.shape[2] != 3:
        raise ValueError(f"{label} must be [H, W, 3], got {normals.shape}")
    normals = np.where(np.isfinite(normals).all(axis=2, keepdims=True), normals, 0.0)
    norm = np.linalg.norm(normals, axis=2, keepdims=True)
    if eps > 0:
        return normals / (norm + eps)
    return np.divide(normals, norm, out=np.zeros_like(normals), where=norm > 0)


def _error_deg(pred: np.ndarray, gt: np.ndarray, *, official_unips: bool) -> np.ndarray:
    """[H, W] angle in degrees; ``official_unips`` uses GeoUniPS's (|n| + 1e-12) and +-(1 - 1e-12) clip."""
    eps, clip = (1.0e-12, _COS_CLIP) if official_unips else (0.0, 1.0)
    pred_u, gt_u = _unit(pred, "pred", eps), _unit(gt, "gt", eps)
    if pred_u.shape != gt_u.shape:
        raise ValueError(f"pred {pred_u.shape} and gt {gt_u.shape} differ in shape")
    return np.degrees(np.arccos(np.clip(np.sum(pred_u * gt_u, axis=2), -clip, clip)))


def gt_valid_mask(gt: np.ndarray) -> np.ndarray:
    """[H, W, 3] -> [H, W] bool: GT normals within 0.5 of unit length (the UniPS-family "non-zero GT")."""
    gt = np.nan_to_num(np.asarray(gt, dtype=np.float64))
    return np.abs(1.0 - np.linalg.norm(gt, axis=2)) < 0.5


def angular_error_map(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Per-pixel angle between pred and gt [H, W, 3] in degrees -> float64 [H, W] in [0, 180].

    Both maps are renormalised exactly; a zero (or NaN) normal on either side gives 90 deg. Pixels outside ``mask``
    ([H, W] bool; None: every pixel) are 0.
    """
    err = _error_deg(pred, gt, official_unips=False)
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != err.shape:
            raise ValueError(f"mask {mask.shape} does not match the normal maps {err.shape}")
        err = np.where(mask, err, 0.0)
    return err


def mean_angular_error(
    pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None, *, protocol: Protocol = "mask"
) -> float:
    """Mean angular error in degrees of pred vs gt [H, W, 3] under ``protocol`` (see the module docstring).

    ``"mask"`` needs ``mask`` [H, W] bool; ``"gt_valid"`` uses the GT's valid pixels (and ``mask`` if given).
    """
    if protocol == "mask":
        if mask is None:
            raise ValueError("protocol 'mask' needs a mask; use protocol='gt_valid' to average over valid GT")
        pixels = np.asarray(mask, dtype=bool)
    elif protocol == "gt_valid":
        pixels = gt_valid_mask(gt)
        if mask is not None:
            pixels = pixels & np.asarray(mask, dtype=bool)
    else:
        raise ValueError(f"unknown protocol {protocol!r}; expected 'mask' or 'gt_valid'")
    if pixels.shape != np.shape(gt)[:2]:
        raise ValueError(f"mask {pixels.shape} does not match the normal maps {np.shape(gt)[:2]}")
    if not pixels.any():
        raise ValueError("no pixel to average over (empty mask / no valid GT)")
    err = _error_deg(pred, gt, official_unips=protocol == "gt_valid")
    return float(err[pixels].mean())


def format_error_table(
    results: Mapping[str, float] | Mapping[str, Mapping[str, float]],
    *,
    fmt: Literal["markdown", "csv"] = "markdown",
    digits: int = 2,
    mean_row: bool = True,
    value_name: str = "MAE",
) -> str:
    """Format per-object errors as a Markdown or CSV table, one row per object plus a ``mean`` row.

    ``results`` maps object name -> value, or object name -> {column (e.g. method) -> value}; missing entries
    are blank and the mean of a column skips them.
    """
    rows: dict[str, Mapping[str, float]] = {
        name: value if isinstance(value, Mapping) else {value_name: value} for name, value in results.items()
    }
    columns: list[str] = []
    for values in rows.values():
        columns += [c for c in values if c not in columns]
    table = {name: [values.get(c) for c in columns] for name, values in rows.items()}
    if mean_row and rows:
        means = []
        for j in range(len(columns)):
            present = [row[j] for row in table.values() if row[j] is not None and math.isfinite(row[j])]
            means.append(sum(present) / len(present) if present else None)
        table["mean"] = means

    def cell(value: float | None) -> str:
        return "" if value is None else f"{value:.{digits}f}"

    header = ["object", *columns]
    if fmt == "csv":
        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator="\n")
        writer.writerow(header)
        for name, values in table.items():
            writer.writerow([name, *map(cell, values)])
        return buffer.getvalue()
    if fmt != "markdown":
        raise ValueError(f"unknown table format {fmt!r}; expected 'markdown' or 'csv'")
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] + ["---:"] * len(columns)) + "|"]
    for name, values in table.items():
        lines.append("| " + " | ".join([name, *map(cell, values)]) + " |")
    return "\n".join(lines) + "\n"

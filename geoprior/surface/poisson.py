"""DCT Poisson integration (the ``"fft"`` method): least squares on a full rectangle in one transform.

On a rectangle, minimising ``sum (y[q] - y[p] - g_e)^2`` over all 4-neighbour edges (``g_e`` the mean of the two
pixels' gradients) gives the Neumann Laplacian ``L y = D^T g``, which the type-II DCT diagonalises (eigenvalues
``2 - 2 cos(pi k / W) + 2 - 2 cos(pi l / H)``). Each connected component is solved on its bounding box with zero
gradients outside it: exact for a fully masked rectangle, an approximation (a flat apron) for other shapes.
"""

from __future__ import annotations

import numpy as np

from geoprior.surface.grid import PixelGraph
from geoprior.surface.normals import GradientField

__all__ = ["MIN_FACING", "dct_poisson", "solve_fft"]

#: Facing values are clamped to this before dividing (slopes at most 1 / MIN_FACING).
MIN_FACING = 0.02


def dct_poisson(g_u: np.ndarray, g_v: np.ndarray) -> np.ndarray:
    """Least-squares surface [h, w] from edge gradients g_u [h, w-1] (y[:, j+1] - y[:, j]) and g_v [h-1, w]
    (y[i+1] - y[i]), mean zero."""
    from scipy import fft

    h = g_v.shape[0] + 1
    w = g_u.shape[1] + 1
    rhs = np.zeros((h, w))
    rhs[:, 1:] += g_u
    rhs[:, :-1] -= g_u
    rhs[1:, :] += g_v
    rhs[:-1, :] -= g_v
    # L y = -rhs with L the (negative semi-definite) Neumann Laplacian; its DCT-II eigenvalues are below
    lam_u = 2 * np.cos(np.pi * np.arange(w) / w) - 2
    lam_v = 2 * np.cos(np.pi * np.arange(h) / h) - 2
    denom = lam_v[:, None] + lam_u[None, :]
    denom[0, 0] = 1.0
    spectrum = fft.dctn(-rhs, type=2, norm="ortho") / denom
    spectrum[0, 0] = 0.0
    return fft.idctn(spectrum, type=2, norm="ortho")


def solve_fft(graph: PixelGraph, field: GradientField) -> tuple[np.ndarray, float]:
    """(y [N] per masked pixel, least-squares energy over the masked edges), one DCT per component."""
    facing = np.maximum(field.facing, MIN_FACING)
    grad_u = field.b_u / facing
    grad_v = field.b_v / facing
    y = np.zeros(graph.num_pixels)
    energy = 0.0
    full = graph.num_components == 1 and graph.num_pixels == graph.mask.size
    labels = None if full else np.zeros(graph.shape, np.int32)
    if labels is not None:
        labels[graph.rows, graph.cols] = graph.labels
    for c in range(1, graph.num_components + 1):
        if full:  # the whole rectangle: no masking, no gathers
            gu, gv, inside = grad_u, grad_v, None
            box_rows = box_cols = slice(None)
        else:
            members = graph.labels == c
            r, s = graph.rows[members], graph.cols[members]
            box_rows, box_cols = slice(r.min(), r.max() + 1), slice(s.min(), s.max() + 1)
            inside = labels[box_rows, box_cols] == c
            if inside.size == 1:
                continue
            gu = np.where(inside, grad_u[box_rows, box_cols], 0.0)
            gv = np.where(inside, grad_v[box_rows, box_cols], 0.0)
        target_u, target_v = (gu[:, 1:] + gu[:, :-1]) / 2, (gv[1:, :] + gv[:-1, :]) / 2
        box = dct_poisson(target_u, target_v)
        miss_u = (box[:, 1:] - box[:, :-1] - target_u) ** 2
        miss_v = (box[1:, :] - box[:-1, :] - target_v) ** 2
        if inside is None:
            y[:] = box.ravel()
            energy += float(miss_u.sum() + miss_v.sum())
        else:
            y[members] = box[r - box_rows.start, s - box_cols.start]
            energy += float(miss_u[inside[:, 1:] & inside[:, :-1]].sum() + miss_v[inside[1:, :] & inside[:-1, :]].sum())
    return y, energy

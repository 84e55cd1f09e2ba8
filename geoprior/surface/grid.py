"""The masked pixel grid as a graph: pixel indices, 4-neighbour edges, connected components, Laplacian pattern.

Edges join 4-neighbours that are both in the mask; ``axis`` 0 edges run along u (p left of q), ``axis`` 1 along v
(p above q). A weighted graph Laplacian ``L = sum_e s_e (e_q - e_p)(e_q - e_p)^T`` keeps one sparsity pattern
for the whole solve, so re-weighting only rewrites its values.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["PixelGraph", "label_components"]


def label_components(mask: np.ndarray) -> tuple[np.ndarray, int]:
    """4-connected components of ``mask`` [H, W]: (labels [H, W] int32, 0 outside and 1..C inside; C)."""
    count, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=4)
    return labels.astype(np.int32), int(count) - 1


class PixelGraph:
    """Masked pixels of an [H, W] grid.

    mask: [H, W] bool. index: [H, W] int64, 0..N-1 row-major inside the mask, -1 outside. rows, cols: [N] pixel
    coordinates. labels: [N] component 1..C of each pixel; num_components: C. Edges (built on first use): p, q [E]
    endpoints of every edge (u edges first, then v edges); axis: [E] 0 (along u) or 1 (along v); num_u: number
    of u edges.
    """

    def __init__(self, mask: np.ndarray) -> None:
        self.mask = np.asarray(mask, dtype=bool)
        self.shape: tuple[int, int] = self.mask.shape  # type: ignore[assignment]
        flat = np.flatnonzero(self.mask)
        self.rows, self.cols = np.divmod(flat, self.shape[1])
        self.index = np.full(self.shape, -1, dtype=np.int64)
        self.index.flat[flat] = np.arange(flat.size)
        if self.mask.all():
            self.labels, self.num_components = np.ones(flat.size, np.int32), 1
        else:
            labels, self.num_components = label_components(self.mask)
            self.labels = labels.flat[flat]
        self._edges: tuple[np.ndarray, np.ndarray, int] | None = None

    @classmethod
    def from_mask(cls, mask: np.ndarray) -> PixelGraph:
        return cls(mask)

    def _build_edges(self) -> tuple[np.ndarray, np.ndarray, int]:
        if self._edges is None:
            mask, index = self.mask, self.index
            along_u = mask[:, :-1] & mask[:, 1:]
            along_v = mask[:-1, :] & mask[1:, :]
            p = np.concatenate([index[:, :-1][along_u], index[:-1, :][along_v]])
            q = np.concatenate([index[:, 1:][along_u], index[1:, :][along_v]])
            self._edges = (p, q, int(along_u.sum()))
        return self._edges

    @property
    def p(self) -> np.ndarray:
        return self._build_edges()[0]

    @property
    def q(self) -> np.ndarray:
        return self._build_edges()[1]

    @property
    def num_u(self) -> int:
        return self._build_edges()[2]

    @property
    def num_edges(self) -> int:
        """E, without building the edge lists: 4-neighbour pairs inside the mask."""
        if self._edges is not None:
            return int(self._edges[0].size)
        m = self.mask
        return int((m[:, :-1] & m[:, 1:]).sum() + (m[:-1, :] & m[1:, :]).sum())

    @property
    def num_pixels(self) -> int:
        return int(self.rows.size)

    @property
    def axis(self) -> np.ndarray:
        return (np.arange(self.p.size) >= self.num_u).astype(np.int8)

    def edge_maps(self, values: np.ndarray, fill=False) -> tuple[np.ndarray, np.ndarray]:
        """Per-edge values [E] -> (along-u map [H, W-1], along-v map [H-1, W]), ``fill`` where there is no edge."""
        H, W = self.shape
        dtype = np.asarray(values).dtype
        maps_u = np.full((H, max(W - 1, 0)), fill, dtype=dtype)
        maps_v = np.full((max(H - 1, 0), W), fill, dtype=dtype)
        pu, pv = self.p[: self.num_u], self.p[self.num_u :]
        maps_u[self.rows[pu], self.cols[pu]] = values[: self.num_u]
        maps_v[self.rows[pv], self.cols[pv]] = values[self.num_u :]
        return maps_u, maps_v

    def laplacian(self):
        """A :class:`Laplacian` with this graph's pattern (values set by :meth:`Laplacian.set`)."""
        return Laplacian(self)


class Laplacian:
    """Weighted graph Laplacian [N, N] (CSR) with a fixed pattern; ``set(s, shift)`` writes new edge weights."""

    def __init__(self, graph: PixelGraph) -> None:
        from scipy import sparse

        N, E = graph.num_pixels, graph.p.size
        rows = np.concatenate([np.arange(N), graph.p, graph.q])
        cols = np.concatenate([np.arange(N), graph.q, graph.p])
        pattern = sparse.coo_matrix((np.arange(N + 2 * E, dtype=np.float64), (rows, cols)), shape=(N, N)).tocsr()
        self._order = pattern.data.astype(np.int64)  # position of every stored entry in (diag, -s, -s)
        self.matrix = pattern
        self._graph = graph

    def set(self, weights: np.ndarray, shift: float = 0.0):
        """Edge weights [E] (>= 0) -> the matrix (diagonal + ``shift``); returns the CSR matrix (shared, in place)."""
        N = self._graph.num_pixels
        diag = np.bincount(self._graph.p, weights, N) + np.bincount(self._graph.q, weights, N) + shift
        values = np.concatenate([diag, -weights, -weights])
        self.matrix.data[:] = values[self._order]
        return self.matrix

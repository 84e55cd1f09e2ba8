"""Triangle meshes of integrated surfaces: one vertex per masked pixel, faces only inside the mask and never across a
detected discontinuity, plus normals of the integrated geometry (for the normals -> depth -> normals round trip).

Each 2 x 2 block of pixels a b / c d gives up to two triangles: (a, c, b) + (d, b, c), else (b, a, d) + (c, d, a),
else any single one whose three pixels are in the mask and whose two grid edges are not cut. Triangles wind
counter-clockwise seen from the camera, so face normals point toward it, like the vertex normals.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from geoprior.frames import convert_frame

__all__ = ["Mesh", "build_mesh", "geometry_normals"]


@dataclass
class Mesh:
    """vertices [V, 3] float32 (camera frame ``frame``; geoprior's is x right, y up, z toward the camera); normals
    [V, 3] float32 unit; colors [V, 3] uint8 or None; faces [F, 3] int32 (counter-clockwise seen from the camera);
    pixels [V, 2] int64 (row, column) of each vertex."""

    vertices: np.ndarray
    normals: np.ndarray
    colors: np.ndarray | None
    faces: np.ndarray
    pixels: np.ndarray
    frame: str = "diligent"

    def in_frame(self, frame: str) -> Mesh:
        """The same mesh with vertices and normals in camera frame ``frame`` (a rotation: faces keep their
        winding, still counter-clockwise seen from the camera)."""
        return replace(self, vertices=convert_frame(self.vertices, self.frame, frame),
                       normals=convert_frame(self.normals, self.frame, frame), frame=frame)


def _colors_u8(colors: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    colors = np.asarray(colors)
    if colors.ndim == 2:
        colors = np.repeat(colors[:, :, None], 3, axis=2)
    if colors.shape != (*shape, 3):
        raise ValueError(f"colors must be [H, W, 3] = {(*shape, 3)}, got {colors.shape}")
    if colors.dtype == np.uint8:
        return colors
    if colors.dtype == np.uint16:
        return (colors >> 8).astype(np.uint8)
    return np.rint(255 * np.clip(np.nan_to_num(colors.astype(np.float32)), 0, 1)).astype(np.uint8)


def build_mesh(surface, colors: np.ndarray | None = None) -> Mesh:
    """Mesh of a :class:`geoprior.surface.Surface` (see module docstring); colors [H, W, 3] float [0, 1] or uint8."""
    mask = surface.mask
    H, W = mask.shape
    index = np.full((H, W), -1, np.int64)
    rows, cols = np.nonzero(mask)
    index[rows, cols] = np.arange(rows.size)
    ok_u = mask[:, :-1] & mask[:, 1:] & ~surface.cut_u  # [H, W-1]
    ok_v = mask[:-1, :] & mask[1:, :] & ~surface.cut_v  # [H-1, W]
    # corner triangles of each 2 x 2 block (a b / c d): valid if both of the corner's grid edges are usable
    top, bottom = ok_u[:-1, :], ok_u[1:, :]  # a-b, c-d
    left, right = ok_v[:, :-1], ok_v[:, 1:]  # a-c, b-d
    at_a, at_d = top & left, bottom & right
    at_b, at_c = top & right, bottom & left
    a, b = index[:-1, :-1], index[:-1, 1:]
    c, d = index[1:, :-1], index[1:, 1:]
    split_ad = at_a & at_d
    split_bc = ~split_ad & at_b & at_c
    single = ~split_ad & ~split_bc
    one_a = single & at_a
    one_d = single & ~at_a & at_d
    one_b = single & ~at_a & ~at_d & at_b
    one_c = single & ~at_a & ~at_d & ~at_b & at_c
    faces = np.concatenate([
        np.stack([a[split_ad | one_a], c[split_ad | one_a], b[split_ad | one_a]], axis=1),
        np.stack([d[split_ad | one_d], b[split_ad | one_d], c[split_ad | one_d]], axis=1),
        np.stack([b[split_bc | one_b], a[split_bc | one_b], d[split_bc | one_b]], axis=1),
        np.stack([c[split_bc | one_c], d[split_bc | one_c], a[split_bc | one_c]], axis=1),
    ]).astype(np.int32)
    vertex_colors = _colors_u8(colors, (H, W))[rows, cols] if colors is not None else None
    return Mesh(surface.points[rows, cols].astype(np.float32), surface.normals[rows, cols].astype(np.float32),
                vertex_colors, faces, np.stack([rows, cols], axis=1))


def geometry_normals(points: np.ndarray, mask: np.ndarray, cut_u: np.ndarray, cut_v: np.ndarray) -> np.ndarray:
    """Normals [H, W, 3] float32 of a point map [H, W, 3]: cross product of the u and v tangents (central where both
    neighbours are usable, one-sided otherwise); 0 where an axis has no usable neighbour."""
    H, W = mask.shape
    P = np.where(mask[..., None], points.astype(np.float64), 0.0)
    ok_u = np.zeros((H, W + 1), bool)
    ok_u[:, 1:-1] = mask[:, :-1] & mask[:, 1:] & ~cut_u  # ok_u[:, j] : edge between j-1 and j
    ok_v = np.zeros((H + 1, W), bool)
    ok_v[1:-1, :] = mask[:-1, :] & mask[1:, :] & ~cut_v
    Pu = np.pad(P, ((0, 0), (1, 1), (0, 0)))
    Pv = np.pad(P, ((1, 1), (0, 0), (0, 0)))
    nxt_u, prv_u = ok_u[:, 1:], ok_u[:, :-1]
    nxt_v, prv_v = ok_v[1:, :], ok_v[:-1, :]
    t_u = np.where(nxt_u[..., None], Pu[:, 2:], P) - np.where(prv_u[..., None], Pu[:, :-2], P)
    t_v = np.where(prv_v[..., None], Pv[:-2, :], P) - np.where(nxt_v[..., None], Pv[2:, :], P)  # toward row - 1: up
    n = np.cross(t_u, t_v)
    length = np.linalg.norm(n, axis=2, keepdims=True)
    valid = mask & (nxt_u | prv_u) & (nxt_v | prv_v) & (length[..., 0] > 0)
    return np.where(valid[..., None], n / np.maximum(length, 1e-300), 0.0).astype(np.float32)

"""Triangle meshes for the scene generator: procedural shapes as numpy arrays, and OBJ/PLY loading.

A :class:`TriMesh` holds vertices [V, 3] float32, faces [F, 3] int32 (counter-clockwise seen from outside), smooth
vertex normals [V, 3] and texture coordinates [V, 2] in [0, 1]. Procedural shapes are star-shaped surfaces
``p(d) = r(d) * d`` over a latitude-longitude grid of unit directions ``d`` (poles welded, so normals are smooth
everywhere; the seam column is duplicated so the UVs stay continuous), plus a torus. Every random choice takes an
explicit ``np.random.Generator``.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .files import list_files

__all__ = [
    "MESH_EXTENSIONS",
    "PROCEDURAL_SHAPES",
    "TriMesh",
    "blob",
    "displaced_sphere",
    "list_mesh_files",
    "load_mesh",
    "make_shape",
    "sphere",
    "superquadric",
    "torus",
    "vertex_normals",
]

_logger = logging.getLogger(__name__)

MESH_EXTENSIONS = (".obj", ".ply")


@dataclass
class TriMesh:
    """A triangle mesh. vertices [V, 3] float32, faces [F, 3] int32, normals [V, 3] unit, uvs [V, 2] in [0, 1]."""

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    uvs: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        V = self.vertices.shape[0]
        for name, arr, width in (("vertices", self.vertices, 3), ("normals", self.normals, 3), ("uvs", self.uvs, 2)):
            if arr.shape != (V, width):
                raise ValueError(f"{name} must be [{V}, {width}], got {arr.shape}")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3:
            raise ValueError(f"faces must be [F, 3], got {self.faces.shape}")
        if self.faces.size and (self.faces.min() < 0 or self.faces.max() >= V):
            raise ValueError(f"face indices out of range [0, {V})")

    def normalized(self) -> TriMesh:
        """Copy centred on its bounding-box centre and scaled into the unit sphere."""
        lo, hi = self.vertices.min(axis=0), self.vertices.max(axis=0)
        centred = self.vertices - (lo + hi) / 2
        radius = float(np.linalg.norm(centred, axis=1).max())
        if radius <= 0:
            raise ValueError("degenerate mesh: all vertices coincide")
        return TriMesh(np.float32(centred / radius), self.faces, self.normals, self.uvs, dict(self.meta))

    def transformed(self, rotation: np.ndarray, scale: float, translation: np.ndarray) -> TriMesh:
        """Copy with ``p -> scale * R p + t`` applied (R a rotation [3, 3]); normals rotate with R."""
        rotation = np.asarray(rotation, dtype=np.float64)
        vertices = scale * self.vertices @ rotation.T + np.asarray(translation, dtype=np.float64)
        normals = self.normals @ rotation.T
        return TriMesh(np.float32(vertices), self.faces, np.float32(normals), self.uvs, dict(self.meta))


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals [V, 3] (unit; +z for vertices that touch no face)."""
    v = vertices.astype(np.float64)
    face_normals = np.cross(v[faces[:, 1]] - v[faces[:, 0]], v[faces[:, 2]] - v[faces[:, 0]])  # |n| = 2 area
    normals = np.zeros_like(v)
    for k in range(3):
        np.add.at(normals, faces[:, k], face_normals)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    normals = np.where(length > 0, normals / np.maximum(length, 1e-300), np.array([0.0, 0.0, 1.0]))
    return normals.astype(np.float32)


# ----------------------------------------------------------------------------------------------- star-shaped grid


def _grid(num_lat: int, num_lon: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Lat-long grid: unit directions [V, 3], uvs [V, 2], faces [F, 3] and weld map [V] (seam/pole duplicates)."""
    theta = np.linspace(0.0, np.pi, num_lat + 1)  # polar angle from +y
    phi = np.linspace(0.0, 2 * np.pi, num_lon + 1)
    t, p = np.meshgrid(theta, phi, indexing="ij")  # [num_lat + 1, num_lon + 1]
    dirs = np.stack([np.sin(t) * np.sin(p), np.cos(t), np.sin(t) * np.cos(p)], axis=-1).reshape(-1, 3)
    uvs = np.stack([p / (2 * np.pi), 1 - t / np.pi], axis=-1).reshape(-1, 2)
    ids = np.arange((num_lat + 1) * (num_lon + 1)).reshape(num_lat + 1, num_lon + 1)
    weld = ids.copy()
    weld[:, -1] = ids[:, 0]  # seam column
    weld[0, :] = ids[0, 0]  # north pole
    weld[-1, :] = ids[-1, 0]  # south pole
    a, b = ids[:-1, :-1].ravel(), ids[:-1, 1:].ravel()
    c, d = ids[1:, :-1].ravel(), ids[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, c, b], 1), np.stack([b, c, d], 1)])
    w = weld.ravel()[faces]
    keep = (w[:, 0] != w[:, 1]) & (w[:, 1] != w[:, 2]) & (w[:, 0] != w[:, 2])  # drop pole slivers
    return dirs, uvs, faces[keep].astype(np.int32), weld.ravel()


def _star_mesh(radius_fn: Callable[[np.ndarray], np.ndarray], resolution: int, meta: dict[str, Any]) -> TriMesh:
    """Mesh of ``p(d) = radius_fn(d) * d`` on a grid with ``resolution`` latitude rows; normals welded."""
    dirs, uvs, faces, weld = _grid(resolution, 2 * resolution)
    vertices = dirs * radius_fn(dirs)[:, None]
    welded_faces = weld[faces]
    normals = vertex_normals(vertices, welded_faces)[weld]  # duplicates share the normal of their canonical vertex
    return TriMesh(np.float32(vertices), faces, normals, np.float32(uvs), meta)


def sphere(resolution: int = 96) -> TriMesh:
    """Unit sphere (vertex normals are the exact radial directions)."""
    mesh = _star_mesh(lambda d: np.ones(len(d)), resolution, {"shape": "sphere"})
    mesh.normals = np.float32(mesh.vertices / np.linalg.norm(mesh.vertices, axis=1, keepdims=True))
    return mesh


def _fourier_field(rng: np.random.Generator, num_waves: int, freq_range: tuple[float, float]) -> dict[str, Any]:
    """Random 3-D plane waves ``sum_k a_k sin(w_k . d + phase_k)`` with amplitudes ~ 1/|w|."""
    direction = rng.normal(size=(num_waves, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    freq = rng.uniform(*freq_range, size=num_waves)
    amp = rng.uniform(0.5, 1.0, size=num_waves) / freq
    return {"waves": (direction * freq[:, None]).tolist(), "amplitudes": amp.tolist(),
            "phases": rng.uniform(0, 2 * np.pi, size=num_waves).tolist()}


def _eval_field(field_params: dict[str, Any], dirs: np.ndarray) -> np.ndarray:
    waves = np.asarray(field_params["waves"])
    values = np.sin(dirs @ waves.T + np.asarray(field_params["phases"])) @ np.asarray(field_params["amplitudes"])
    return values / max(float(np.sum(field_params["amplitudes"])), 1e-12)  # in [-1, 1]


def blob(rng: np.random.Generator, resolution: int = 96) -> TriMesh:
    """Smooth random blob: a sphere with low-frequency radial bumps (relative amplitude 0.2-0.5)."""
    params = _fourier_field(rng, num_waves=int(rng.integers(3, 9)), freq_range=(1.0, 3.5))
    amplitude = float(rng.uniform(0.2, 0.5))
    mesh = _star_mesh(lambda d: 1 + amplitude * _eval_field(params, d), resolution, {})
    mesh.meta = {"shape": "blob", "amplitude": amplitude, **params}
    return mesh


def displaced_sphere(rng: np.random.Generator, resolution: int = 128) -> TriMesh:
    """Sphere with fine random displacement (relative amplitude 0.02-0.08, frequencies 4-14)."""
    params = _fourier_field(rng, num_waves=int(rng.integers(8, 24)), freq_range=(4.0, 14.0))
    amplitude = float(rng.uniform(0.02, 0.08))
    mesh = _star_mesh(lambda d: 1 + amplitude * _eval_field(params, d) / 0.3, resolution, {})
    mesh.meta = {"shape": "displaced_sphere", "amplitude": amplitude, **params}
    return mesh


def superquadric(rng: np.random.Generator, resolution: int = 96) -> TriMesh:
    """Superellipsoid ``(|x/a|^(2/e2) + |z/c|^(2/e2))^(e2/e1) + |y/b|^(2/e1) = 1`` with random a, b, c, e1, e2."""
    axes = rng.uniform(0.5, 1.0, size=3)
    e1, e2 = (float(x) for x in rng.uniform(0.3, 1.8, size=2))

    def radius(d: np.ndarray) -> np.ndarray:
        x, y, z = (np.abs(d[:, k]) / axes[k] + 1e-12 for k in range(3))
        f = (x ** (2 / e2) + z ** (2 / e2)) ** (e2 / e1) + y ** (2 / e1)
        return f ** (-e1 / 2)

    mesh = _star_mesh(radius, resolution, {})
    mesh.meta = {"shape": "superquadric", "axes": axes.tolist(), "e1": e1, "e2": e2}
    return mesh


def torus(rng: np.random.Generator, resolution: int = 64) -> TriMesh:
    """Torus in the xz-plane with random tube radius (0.2-0.45 of the ring radius)."""
    tube = float(rng.uniform(0.2, 0.45))
    n_u, n_v = 2 * resolution, resolution
    u = np.linspace(0, 2 * np.pi, n_u + 1)
    v = np.linspace(0, 2 * np.pi, n_v + 1)
    uu, vv = np.meshgrid(u, v, indexing="ij")
    centre = np.stack([np.cos(uu), np.zeros_like(uu), np.sin(uu)], -1)
    normal = np.stack([np.cos(vv) * np.cos(uu), np.sin(vv), np.cos(vv) * np.sin(uu)], -1)
    vertices = (centre + tube * normal).reshape(-1, 3)
    ids = np.arange((n_u + 1) * (n_v + 1)).reshape(n_u + 1, n_v + 1)
    a, b, c, d = ids[:-1, :-1].ravel(), ids[:-1, 1:].ravel(), ids[1:, :-1].ravel(), ids[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([b, d, c], 1)]).astype(np.int32)
    uvs = np.stack([uu / (2 * np.pi), vv / (2 * np.pi)], -1).reshape(-1, 2)
    return TriMesh(np.float32(vertices), faces, np.float32(normal.reshape(-1, 3)), np.float32(uvs),
                   {"shape": "torus", "tube_radius": tube})


PROCEDURAL_SHAPES: dict[str, Callable[[np.random.Generator], TriMesh]] = {
    "blob": blob,
    "superquadric": superquadric,
    "displaced_sphere": displaced_sphere,
    "torus": torus,
}


def make_shape(name: str, rng: np.random.Generator, *, resolution: int = 96) -> TriMesh:
    """Build procedural shape ``name`` (a key of ``PROCEDURAL_SHAPES``, or ``"sphere"``), normalised to the unit
    sphere. ``resolution``: latitude rows (1.5x for the finely displaced sphere, 2/3 for the torus tube)."""
    if name == "sphere":
        return sphere(resolution)
    if name not in PROCEDURAL_SHAPES:
        raise ValueError(f"unknown shape {name!r}; expected one of {sorted(PROCEDURAL_SHAPES)} or 'sphere'")
    factor = {"displaced_sphere": 1.5, "torus": 2 / 3}.get(name, 1.0)
    return PROCEDURAL_SHAPES[name](rng, resolution=max(16, round(resolution * factor))).normalized()


# ------------------------------------------------------------------------------------------------------ loading


def list_mesh_files(folder: str | Path) -> list[Path]:
    """OBJ/PLY files under ``folder`` (recursive), sorted, so a seed picks the same file on every machine."""
    return list_files(folder, MESH_EXTENSIONS, "mesh")


def _spherical_uvs(vertices: np.ndarray) -> np.ndarray:
    d = vertices - vertices.mean(axis=0)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    u = (np.arctan2(d[:, 0], d[:, 2]) / (2 * np.pi)) % 1.0
    v = 1 - np.arccos(np.clip(d[:, 1], -1, 1)) / np.pi
    return np.float32(np.stack([u, v], axis=1))


def load_mesh(path: str | Path) -> TriMesh:
    """Load an OBJ or PLY file with Mitsuba's reader (needs a variant set, see :func:`choose_variant`), orient the
    faces outward (by signed volume), weld duplicated positions, recompute smooth normals and normalise into the
    unit sphere. UVs are kept when the file
    has them, else a spherical projection is used."""
    import mitsuba as mi  # lazy: only the renderer needs mitsuba

    path = Path(path)
    kind = path.suffix.lower().lstrip(".")
    if kind not in ("obj", "ply"):
        raise ValueError(f"{path}: unsupported mesh format {path.suffix!r}; expected .obj or .ply")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such mesh file")
    shape = mi.load_dict({"type": kind, "filename": str(path)})
    params = mi.traverse(shape)
    vertices = np.array(params["vertex_positions"], dtype=np.float32).reshape(-1, 3)
    faces = np.array(params["faces"], dtype=np.int64).reshape(-1, 3)
    uvs = (np.array(params["vertex_texcoords"], dtype=np.float32).reshape(-1, 2)
           if "vertex_texcoords" in params else None)
    if uvs is not None and uvs.shape[0] != vertices.shape[0]:
        uvs = None
    v = vertices.astype(np.float64)
    signed_volume = np.sum(np.einsum("ij,ij->i", v[faces[:, 0]], np.cross(v[faces[:, 1]], v[faces[:, 2]])))
    if signed_volume < 0:  # inward winding: flip so the normals point out (meaningful for closed meshes)
        faces = faces[:, ::-1]
    # Weld vertices that the loader split at UV/normal seams, so the recomputed normals are smooth.
    _, canonical, inverse = np.unique(np.round(vertices, 6), axis=0, return_index=True, return_inverse=True)
    welded = canonical[inverse.ravel()]
    normals = vertex_normals(vertices, welded[faces].astype(np.int32))[welded]
    if uvs is None:
        uvs = _spherical_uvs(vertices)
    mesh = TriMesh(vertices, faces.astype(np.int32), normals, np.float32(np.mod(uvs, 1.0)),
                   {"shape": "file", "file": str(path)})
    _logger.debug("loaded %s: %d vertices, %d faces", path, len(vertices), len(faces))
    return mesh.normalized()

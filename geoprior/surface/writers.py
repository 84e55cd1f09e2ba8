"""Files of integrated surfaces: depth (.npy / .exr float32 with NaN outside the mask, 16-bit .png for viewing),
meshes (binary PLY, OBJ) and a shaded preview PNG. Every writer is atomic (:func:`geoprior.io.atomic.atomic_write`:
temporary file in the destination folder, then rename) and refuses to replace a file unless ``overwrite=True``.

A small writer rather than trimesh: both formats are a header plus numpy arrays here, one vertex per masked pixel
must stay one vertex (trimesh merges and drops vertices unless told not to), and the bytes have to go through our
atomic writer anyway; trimesh would be a dependency for forty lines.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from geoprior.io.atomic import atomic_write
from geoprior.io.images import cv2_writer, write_exr
from geoprior.io.layouts import write_intrinsics_matrix
from geoprior.surface.mesh import Mesh

__all__ = ["depth_png_levels", "render_preview", "write_depth", "write_depth_exr", "write_depth_npy",
           "write_depth_png", "write_intrinsics", "write_mesh", "write_mesh_obj", "write_mesh_ply", "write_preview"]

PathLike = str | Path


def _depth_array(surface) -> np.ndarray:
    depth = np.asarray(surface.depth, dtype=np.float32)
    return np.where(surface.mask, depth, np.float32(np.nan))


def write_depth_npy(path: PathLike, surface, *, overwrite: bool = False) -> Path:
    """float32 [H, W] ``.npy``, NaN outside the mask."""
    depth = _depth_array(surface)

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as handle:
            np.save(handle, depth)

    return atomic_write(path, write, overwrite=overwrite)


def write_depth_exr(path: PathLike, surface, *, overwrite: bool = False) -> Path:
    """float32 single-channel ("Y") EXR, NaN outside the mask. Needs the OpenEXR package."""
    return write_exr(path, {"Y": _depth_array(surface)}, overwrite=overwrite)


def depth_png_levels(surface) -> tuple[np.ndarray, float, float]:
    """(uint16 [H, W], lo, hi): nearness mapped linearly to 1..65535 (nearest = 65535), 0 outside the mask.
    Nearness is the height (orthographic) or minus the depth (perspective); lo / hi are its extremes."""
    near = np.asarray(surface.depth, dtype=np.float64)
    if surface.camera.kind == "perspective":
        near = -near
    values = near[surface.mask]
    lo, hi = float(values.min()), float(values.max())
    scale = 65534.0 / (hi - lo) if hi > lo else 0.0
    levels = np.zeros(surface.mask.shape, np.uint16)
    levels[surface.mask] = np.rint(1 + (values - lo) * scale).astype(np.uint16) if scale else 32768
    return levels, lo, hi


def write_depth_png(path: PathLike, surface, *, overwrite: bool = False) -> Path:
    """16-bit grey PNG for viewing (see :func:`depth_png_levels`; not for measurements)."""
    levels, _, _ = depth_png_levels(surface)
    return atomic_write(path, cv2_writer(levels, path), overwrite=overwrite)


def write_depth(path: PathLike, surface, *, overwrite: bool = False) -> Path:
    """Depth by suffix: .npy, .exr or .png."""
    suffix = Path(path).suffix.lower()
    writers = {".npy": write_depth_npy, ".exr": write_depth_exr, ".png": write_depth_png}
    if suffix not in writers:
        raise ValueError(f"{path}: depth files must end in .npy, .exr or .png")
    return writers[suffix](path, surface, overwrite=overwrite)


# ----------------------------------------------------------------------------------------------------- meshes


def _frame_words(frame: str) -> str:
    axes = "x right, y down, z forward" if frame == "opencv" else "x right, y up, z toward the camera"
    return f"{frame} camera frame ({axes})"


def write_intrinsics(path: PathLike, camera, *, overwrite: bool = False) -> Path:
    """The pinhole matrix K [3, 3] of a perspective camera as text (three rows; :func:`read_intrinsics` reads it)."""
    return write_intrinsics_matrix(path, camera.matrix, overwrite=overwrite)


def _ply_bytes(mesh: Mesh) -> bytes:
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if mesh.colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vertices = np.empty(len(mesh.vertices), dtype=fields)
    for i, name in enumerate("xyz"):
        vertices[name] = mesh.vertices[:, i]
        vertices["n" + name] = mesh.normals[:, i]
    if mesh.colors is not None:
        for i, name in enumerate(("red", "green", "blue")):
            vertices[name] = mesh.colors[:, i]
    faces = np.empty(len(mesh.faces), dtype=[("n", "u1"), ("v", "<i4", (3,))])
    faces["n"] = 3
    faces["v"] = mesh.faces
    header = ["ply", "format binary_little_endian 1.0", f"comment geoprior surface mesh, {_frame_words(mesh.frame)}",
              f"element vertex {len(vertices)}"]
    types = {"<f4": "float", "u1": "uchar"}
    header += [f"property {types[t]} {name}" for name, t in fields]
    header += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    return ("\n".join(header) + "\n").encode("ascii") + vertices.tobytes() + faces.tobytes()


def write_mesh_ply(path: PathLike, mesh: Mesh, *, overwrite: bool = False) -> Path:
    """Binary little-endian PLY: float x y z, nx ny nz, uchar red green blue (when coloured); int triangles."""
    data = _ply_bytes(mesh)
    return atomic_write(path, lambda tmp: tmp.write_bytes(data), overwrite=overwrite)


def write_mesh_obj(path: PathLike, mesh: Mesh, *, overwrite: bool = False) -> Path:
    """Wavefront OBJ: ``v x y z [r g b]`` (colours in [0, 1], the common extension), ``vn``, ``f a//a b//b c//c``."""

    def write(tmp: Path) -> None:
        with open(tmp, "w") as handle:
            handle.write(f"# geoprior surface mesh, {_frame_words(mesh.frame)}\n")
            if mesh.colors is not None:
                rows = np.concatenate([mesh.vertices, mesh.colors.astype(np.float32) / 255], axis=1)
                np.savetxt(handle, rows, fmt="v %.6g %.6g %.6g %.4f %.4f %.4f")
            else:
                np.savetxt(handle, mesh.vertices, fmt="v %.6g %.6g %.6g")
            np.savetxt(handle, mesh.normals, fmt="vn %.5f %.5f %.5f")
            one = mesh.faces.astype(np.int64) + 1
            np.savetxt(handle, np.repeat(one, 2, axis=1), fmt="f %d//%d %d//%d %d//%d")

    return atomic_write(path, write, overwrite=overwrite)


def write_mesh(path: PathLike, mesh: Mesh, *, overwrite: bool = False) -> Path:
    """Mesh by suffix: .ply (binary) or .obj."""
    suffix = Path(path).suffix.lower()
    if suffix == ".ply":
        return write_mesh_ply(path, mesh, overwrite=overwrite)
    if suffix == ".obj":
        return write_mesh_obj(path, mesh, overwrite=overwrite)
    raise ValueError(f"{path}: mesh files must end in .ply or .obj")


# ----------------------------------------------------------------------------------------------------- preview


def _rotation(yaw_deg: float, pitch_deg: float) -> np.ndarray:
    a, b = math.radians(yaw_deg), math.radians(pitch_deg)
    yaw = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    pitch = np.array([[1, 0, 0], [0, math.cos(b), -math.sin(b)], [0, math.sin(b), math.cos(b)]])
    return pitch @ yaw


def render_preview(mesh: Mesh, *, size: int | None = None, yaw_deg: float = 25.0,
                   pitch_deg: float = 15.0) -> np.ndarray:
    """Shaded picture [h, w, 3] uint8 (RGB) of ``mesh`` seen orthographically from a viewpoint turned by ``yaw_deg``
    about the vertical axis and ``pitch_deg`` about the horizontal one (around the mesh's centroid); Lambertian
    headlight from the upper left, vertex colours when the mesh has them, z-buffered triangles. ``size``: longest
    side in pixels (default: 3 x the grid's, between 256 and 768)."""
    if len(mesh.vertices) == 0:
        raise ValueError("the mesh has no vertex to render")
    mesh = mesh.in_frame("diligent")  # the view below is set up in geoprior's frame
    R = _rotation(yaw_deg, pitch_deg)
    P = (mesh.vertices.astype(np.float64) - mesh.vertices.mean(axis=0)) @ R.T
    N = mesh.normals.astype(np.float64) @ R.T
    light = np.array([-0.35, 0.45, 1.0])
    light /= np.linalg.norm(light)
    albedo = mesh.colors.astype(np.float64) / 255 if mesh.colors is not None else np.full((len(P), 3), 0.8)
    shade = albedo * (0.15 + 0.85 * np.clip(N @ light, 0, None))[:, None]
    if size is None:
        grid = int(mesh.pixels.max(initial=0)) + 1
        size = int(np.clip(3 * grid, 256, 768))
    lo, hi = P[:, :2].min(axis=0), P[:, :2].max(axis=0)
    extent = float(max(hi - lo)) or 1.0
    scale = (size - 8) / extent
    width, height = (np.ceil((hi - lo) * scale).astype(int) + 8)
    x = (P[:, 0] - lo[0]) * scale + 4
    y = (hi[1] - P[:, 1]) * scale + 4  # image rows grow downward
    image = np.full((height, width, 3), 0.12)
    F = mesh.faces
    if len(F):
        fx, fy, fz = x[F], y[F], P[F, 2]  # [F, 3]
        x0, y0 = np.floor(fx.min(axis=1)).astype(int), np.floor(fy.min(axis=1)).astype(int)
        span_x = np.floor(fx.max(axis=1)).astype(int) - x0 + 1
        span_y = np.floor(fy.max(axis=1)).astype(int) - y0 + 1
        (ax, bx, cx), (ay, by, cy) = fx.T, fy.T
        area = (bx - ax) * (cy - ay) - (cx - ax) * (by - ay)
        keep = np.abs(area) > 1e-12
        hits_pix, hits_z, hits_c = [], [], []

        def raster(sel: np.ndarray, px: np.ndarray, py: np.ndarray) -> None:
            """Test pixel centres (px, py) against triangles ``sel`` (same length) and keep the hits."""
            a_ = area[sel]
            w0 = ((bx[sel] - px) * (cy[sel] - py) - (cx[sel] - px) * (by[sel] - py)) / a_
            w1 = ((cx[sel] - px) * (ay[sel] - py) - (ax[sel] - px) * (cy[sel] - py)) / a_
            w2 = 1 - w0 - w1
            inside = (w0 >= -1e-9) & (w1 >= -1e-9) & (w2 >= -1e-9)
            inside &= (px >= 0) & (px < width) & (py >= 0) & (py < height)
            s, w = sel[inside], np.stack([w0, w1, w2], axis=1)[inside]
            hits_pix.append(py[inside].astype(int) * width + px[inside].astype(int))
            hits_z.append(np.sum(w * fz[s], axis=1))
            hits_c.append(np.einsum("nk,nkc->nc", w, shade[F[s]]))

        small = keep & (span_x <= 4) & (span_y <= 4)
        for oy in range(4):  # the many small triangles: vectorised over the offsets of their bounding boxes
            for ox in range(4):
                sel = np.nonzero(small & (span_x > ox) & (span_y > oy))[0]
                raster(sel, x0[sel] + ox + 0.5, y0[sel] + oy + 0.5)
        for f in np.nonzero(keep & ~small)[0]:  # the few large ones (steep, seen from the side): one by one
            gy, gx = np.mgrid[0 : min(span_y[f], height), 0 : min(span_x[f], width)]
            sel = np.full(gx.size, f)
            raster(sel, x0[f] + gx.ravel() + 0.5, y0[f] + gy.ravel() + 0.5)
        pix, depth, colour = np.concatenate(hits_pix), np.concatenate(hits_z), np.concatenate(hits_c)
        order = np.lexsort((-depth, pix))  # per pixel, nearest (largest z) first
        pix, colour = pix[order], colour[order]
        first = np.ones(len(pix), bool)
        first[1:] = pix[1:] != pix[:-1]
        flat = image.reshape(-1, 3)
        flat[pix[first]] = colour[first]
    return np.rint(255 * np.clip(image, 0, 1)).astype(np.uint8)


def write_preview(path: PathLike, mesh: Mesh, *, size: int | None = None, overwrite: bool = False) -> Path:
    """8-bit PNG of :func:`render_preview`."""
    rgb = render_preview(mesh, size=size)
    return atomic_write(path, cv2_writer(np.ascontiguousarray(rgb[:, :, ::-1]), path), overwrite=overwrite)

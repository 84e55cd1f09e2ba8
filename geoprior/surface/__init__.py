"""From normal maps to depth maps and meshes: cameras, integrators (DCT Poisson, masked least squares, bilateral
normal integration), mesh building and file writers. Runs on the core install (scipy); ``pip install
'geoprior[surface]'`` adds pyamg for fast large solves. Normals are in geoprior's frame (x right, y up, z toward
the camera); :func:`geoprior.frames.convert_normals` converts OpenCV / OpenGL ones.
"""

from geoprior.frames import convert_frame, convert_normals
from geoprior.surface.integrate import METHODS, Surface, integrate, points_from_depth
from geoprior.surface.linear import ConvergenceError
from geoprior.surface.mesh import Mesh, build_mesh, geometry_normals
from geoprior.surface.projection import Camera, OrthographicCamera, PerspectiveCamera, read_intrinsics
from geoprior.surface.writers import (
    render_preview,
    write_depth,
    write_mesh,
    write_preview,
)

__all__ = [
    "METHODS",
    "Camera",
    "ConvergenceError",
    "Mesh",
    "OrthographicCamera",
    "PerspectiveCamera",
    "Surface",
    "build_mesh",
    "convert_frame",
    "convert_normals",
    "geometry_normals",
    "integrate",
    "points_from_depth",
    "read_intrinsics",
    "render_preview",
    "write_depth",
    "write_mesh",
    "write_preview",
]

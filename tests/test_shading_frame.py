"""The frame from the images: a coplanar set found in any linear frame and levelled; the candidates' scores."""
import numpy as np

from geoprior.shading.factor import unit
from geoprior.shading.frame import frame_scores, plane_gbr, support_plane
from geoprior.shading.gbr import gbr_matrix


def _sphere_on_table(size=64):
    """A hemisphere of radius 0.6 on a camera-facing table filling the frame: normals [H, W, 3], sphere mask."""
    y, x = np.mgrid[1:-1:size * 1j, -1:1:size * 1j]
    r2 = x**2 + y**2
    inside = r2 < 0.36
    normals = np.zeros((size, size, 3))
    normals[..., 2] = 1.0
    z = np.sqrt(np.clip(0.36 - r2, 1e-6, None))
    normals[inside] = unit(np.stack([x, y, z], -1)[inside])
    return normals, inside


def test_a_table_is_found_in_any_linear_frame_and_levelled():
    normals, sphere = _sphere_on_table()
    b = normals.reshape(-1, 3) @ gbr_matrix(0.4, -0.3, 0.6)  # a GBR away from the truth: the table tilted
    plane = support_plane(b)
    assert plane is not None and abs(plane.share - (~sphere).mean()) < 0.02  # the table, every pixel of it
    levelled = unit(b @ plane_gbr(plane.normal))
    np.testing.assert_allclose(levelled[~sphere.reshape(-1)], [[0.0, 0.0, 1.0]] * int((~sphere).sum()), atol=1e-3)
    sphere_normals = unit(normals[sphere])
    assert support_plane(sphere_normals).share < 0.1  # a sphere alone has no plane


def test_scores_prefer_the_true_frame():
    normals, sphere = _sphere_on_table()
    valid = sphere  # the sphere's outline is an occluding boundary
    truth = normals[valid]
    flat = truth @ gbr_matrix(0.0, 0.0, 3.0)  # depth flattened (n_z x 3)
    good = frame_scores(truth, truth, valid, valid, None)
    bad = frame_scores(flat, truth, valid, valid, None)
    assert good["prior_deg"] < 1e-3 < bad["prior_deg"] and good["plane_deg"] is None
    assert good["boundary_deg"] < bad["boundary_deg"]  # outline normals perpendicular to the view
    whole = np.ones_like(valid)  # no outline inside the frame
    assert frame_scores(normals.reshape(-1, 3), normals.reshape(-1, 3), whole, whole, None)["boundary_deg"] is None

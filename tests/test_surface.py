"""geoprior.surface: integrators on analytic surfaces (both cameras), components, round trip, mesh files, the
``integrate`` CLI end to end, ``predict --surface`` and every bad input. Small grids, so each test takes seconds."""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers import FAST, angles_deg, run_cli, write_sphere_object

from geoprior.frames import convert_frame, convert_normals
from geoprior.io.normal_maps import write_normal_png
from geoprior.predict import Prediction
from geoprior.surface import (
    ConvergenceError,
    OrthographicCamera,
    PerspectiveCamera,
    integrate,
    read_intrinsics,
)
from geoprior.surface.analytic import AnalyticSurface, hemisphere, perspective_sphere, plane_with_box, revolution

# ----------------------------------------------------------------------------------------------- helpers


def rel_rmse(surface, truth: AnalyticSurface, mask: np.ndarray | None = None) -> float:
    """RMSE as a fraction of the true depth range: best offset (orthographic) or best scale (perspective)."""
    m = truth.mask if mask is None else mask
    d, t = surface.depth[m].astype(np.float64), truth.depth[m]
    assert np.isfinite(d).all()
    if truth.camera.kind == "perspective":
        e = (d @ t) / (d @ d) * d - t
    else:
        e = d - t
        e = e - e.mean()
    return float(np.sqrt(np.mean(e**2)) / truth.depth_range)


def read_ply(path: Path) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Independent little parser for the binary PLY layout (vertex properties by name, triangles)."""
    raw = path.read_bytes()
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    lines = raw[:end].decode("ascii").splitlines()
    assert lines[0] == "ply" and lines[1] == "format binary_little_endian 1.0"
    types = {"float": "<f4", "uchar": "u1", "int": "<i4"}
    props, counts, element = [], {}, None
    for line in lines:
        words = line.split()
        if words[0] == "element":
            element = words[1]
            counts[element] = int(words[2])
        elif words[0] == "property" and element == "vertex":
            props.append((words[2], types[words[1]]))
    vertices = np.frombuffer(raw, dtype=props, count=counts["vertex"], offset=end)
    faces = np.frombuffer(raw, dtype=[("n", "u1"), ("v", "<i4", (3,))], count=counts["face"],
                          offset=end + vertices.nbytes)
    assert (faces["n"] == 3).all() and end + vertices.nbytes + faces.nbytes == len(raw)
    return {name: vertices[name] for name, _ in props}, faces["v"]


# ----------------------------------------------------------------------------------------------- frames, cameras


def test_frame_converter_maps_opencv_to_geoprior_and_back() -> None:
    n_cv = np.array([[0.6, 0.0, -0.8], [0.0, 0.6, -0.8]], np.float32)  # facing an OpenCV camera (z forward)
    ours = convert_normals(n_cv, "opencv")
    np.testing.assert_allclose(ours, [[0.6, 0.0, 0.8], [0.0, -0.6, 0.8]])  # y down -> y up, toward the camera
    assert ours.dtype == np.float32
    np.testing.assert_allclose(convert_frame(ours, "diligent", "opencv"), n_cv)
    np.testing.assert_array_equal(convert_normals(ours, "opengl"), ours)
    with pytest.raises(ValueError, match="unknown camera frame"):
        convert_normals(ours, "directx")  # type: ignore[arg-type]


def test_read_intrinsics_and_its_errors(tmp_path: Path) -> None:
    good = tmp_path / "K.txt"
    good.write_text("600 0 63.5\n0 610 60\n0 0 1\n")
    cam = read_intrinsics(good)
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (600, 610, 63.5, 60)
    cases = {"few.txt": ("600 0 63.5 0 600 60", "expected 9 numbers"),
             "text.txt": ("600 0 x\n0 600 60\n0 0 1", "not a number"),
             "singular.txt": ("0 0 0\n0 0 0\n0 0 1", "singular"),
             "skew.txt": ("600 5 63\n0 600 60\n0 0 1", "skew"),
             "negative.txt": ("-600 0 63\n0 600 60\n0 0 1", "positive"),
             "projective.txt": ("600 0 63\n0 600 60\n0.1 0 1", "not a pinhole")}
    for name, (text, message) in cases.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(ValueError, match=message) as info:
            read_intrinsics(tmp_path / name)
        assert name in str(info.value)
    with pytest.raises(FileNotFoundError, match="missing.txt"):
        read_intrinsics(tmp_path / "missing.txt")


# ----------------------------------------------------------------------------------------------- accuracy
# The bound: 0.5 % of the depth range after the best offset (orthographic) or best scale (perspective).
# Each method is tested at the smallest grid where it holds with a margin (figures in docs/performance.md):
# least squares and refined bilateral integration use the edge normal n_p + n_q on smooth edges, exact on spheres,
# so 64-128 px suffice; the DCT embeds a disk in its bounding box (a flat apron), which needs 256 px.
BOUND = 0.005
HEMISPHERE_SIZE = {"fft": 256, "poisson": 64, "bini": 128}
PERSPECTIVE_SIZE = {"fft": 192, "poisson": 96, "bini": 384}  # image side; the ball spans 0.52 of it


@pytest.mark.parametrize("method", ["fft", "poisson", "bini"])
def test_orthographic_hemisphere_and_surface_of_revolution(method: str) -> None:
    # bini: the render-tuned scheme; the default's one-sided rim residuals miss the bound (next test)
    scheme = "sharp" if method == "bini" else "geoprior"
    for truth in (hemisphere(HEMISPHERE_SIZE[method]), revolution(64)):
        surface = integrate(truth.normals, truth.mask, OrthographicCamera(), method, scheme=scheme)
        assert rel_rmse(surface, truth) <= BOUND, (truth.name, method, rel_rmse(surface, truth))
        assert np.isnan(surface.depth[~truth.mask]).all() and np.isfinite(surface.depth[truth.mask]).all()
        assert surface.iterations >= 1 and np.isfinite(surface.energy)


def test_least_squares_is_exact_on_a_sphere_and_the_paper_scheme_is_not() -> None:
    truth = hemisphere(64)
    exact = integrate(truth.normals, truth.mask, method="poisson")
    assert rel_rmse(exact, truth) < 1e-6  # edge normals: exact for circular sections, at any size
    plain = integrate(truth.normals, truth.mask, method="bini", scheme="paper")  # one-sided
    # measured 1.81 %: one-sided differences are biased at the steep rim
    assert plain.converged and 0.012 <= rel_rmse(plain, truth) <= 0.025
    assert plain.iterations == len(plain.energies) and plain.iterations > 1
    # the default keeps the paper's rim weights: measured 1.15 % at 128 px (the render-tuned scheme: < 0.5 %)
    big = hemisphere(128)
    default = integrate(big.normals, big.mask, method="bini")
    assert 0.008 <= rel_rmse(default, big) <= 0.015


@pytest.mark.parametrize("method", ["fft", "poisson", "bini"])
def test_perspective_sphere_at_600_px(method: str) -> None:
    size = PERSPECTIVE_SIZE[method]
    truth = perspective_sphere(size, focal=600.0, radius=0.8 * size / 96, centre=(0.2, -0.15, 10.0))
    surface = integrate(truth.normals, truth.mask, truth.camera, method)
    assert rel_rmse(surface, truth) <= BOUND, rel_rmse(surface, truth)
    assert np.nanmedian(surface.depth) == pytest.approx(600.0, rel=1e-6)  # documented scale convention
    # points lie on the rays of the camera: x / -z = (u - cx) / fx
    rows, cols = np.nonzero(truth.mask)
    P = surface.points[rows, cols]
    np.testing.assert_allclose(P[:, 0] / -P[:, 2], (cols - truth.camera.cx) / 600.0, atol=1e-5)


@pytest.mark.parametrize("size", [64, 128, 256])
def test_bilateral_keeps_the_box_edge_least_squares_smears(size: int) -> None:
    truth = plane_with_box(size)
    smooth = integrate(truth.normals, truth.mask, method="poisson")
    bilateral = integrate(truth.normals, truth.mask, method="bini", k=2.0, scheme="sharp")
    e_lsq, e_bini = rel_rmse(smooth, truth), rel_rmse(bilateral, truth)
    # measured 8.6x, 16.4x and 30.8x; at 512 px it also loses (docs/performance.md)
    assert e_bini * 5 <= e_lsq, (e_bini, e_lsq)
    # Cao et al.'s iterations (the paper's scheme and the default) do not keep this step: measured 1.07-1.09x
    # least squares' error, the default 1.10-1.11x. The trade-off for real normals (docs/performance.md).
    for scheme in ("paper", "geoprior"):
        e = rel_rmse(integrate(truth.normals, truth.mask, method="bini", scheme=scheme), truth)
        assert 0.8 * e_lsq <= e <= 1.2 * e_lsq and e > 2 * e_bini, (scheme, e, e_lsq)
    assert not smooth.discontinuity.any()


def test_components_and_holes_are_solved_separately() -> None:
    a, b = hemisphere(96, radius=18, centre=(-24, 20)), hemisphere(96, radius=14, centre=(22, -18))
    normals = a.normals + b.normals
    mask = a.mask | b.mask
    ring = hemisphere(96, radius=12, centre=(24, 24))  # a third object with a hole in the middle
    hole = hemisphere(96, radius=4, centre=(24, 24)).mask
    ring_mask = ring.mask & ~hole
    normals[ring_mask] = ring.normals[ring_mask]
    mask |= ring_mask
    # small spheres: coarse rims; the default bini's one-sided rim residuals: measured 0.8 % and 5.3 %
    for method, scheme, bound in (("fft", "geoprior", 0.03), ("poisson", "geoprior", 0.03), ("bini", "sharp", 0.03),
                                  ("bini", "geoprior", 0.07)):
        surface = integrate(normals, mask, method=method, scheme=scheme)
        assert surface.num_components == 3
        assert np.isfinite(surface.depth[mask]).all() and np.isnan(surface.depth[~mask]).all()
        for part in (a, b):
            assert np.nanmin(surface.depth[part.mask]) == 0.0  # each component's own offset
            assert rel_rmse(surface, part) <= bound, (method, scheme)


def test_round_trip_normals_depth_normals() -> None:
    truth = revolution(64)
    surface = integrate(truth.normals, method="bini")
    back = surface.normals_from_depth()
    inner = np.zeros_like(truth.mask)
    inner[2:-2, 2:-2] = True
    err = angles_deg(back[inner], truth.normals[inner])
    assert np.median(err) < 0.5 and err.max() < 5.0


# ----------------------------------------------------------------------------------------------- meshes


def test_mesh_ply_and_obj_reread(tmp_path: Path) -> None:
    truth = plane_with_box(48)
    surface = integrate(truth.normals, method="bini", scheme="sharp")  # cuts the box's walls (the default: none)
    assert surface.cut_u.any() or surface.cut_v.any()
    colors = np.random.default_rng(0).random((48, 48, 3)).astype(np.float32)
    surface.write_mesh(tmp_path / "m.ply", colors)
    props, faces = read_ply(tmp_path / "m.ply")
    V = int(surface.mask.sum())
    assert len(props["x"]) == V and faces.min() >= 0 and faces.max() < V
    rows, cols = np.nonzero(surface.mask)
    np.testing.assert_allclose(props["z"], surface.depth[rows, cols], rtol=1e-6)
    np.testing.assert_array_equal(props["red"], np.rint(255 * colors[rows, cols, 0]).astype(np.uint8))
    normals = np.stack([props["nx"], props["ny"], props["nz"]], axis=1)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1, atol=1e-5)
    # every face: three 4/8-neighbour pixels, no grid edge of it across a cut, counter-clockwise from the camera
    fr, fc = rows[faces], cols[faces]
    assert (fr.max(1) - fr.min(1) <= 1).all() and (fc.max(1) - fc.min(1) <= 1).all()
    for i, j in ((0, 1), (1, 2), (2, 0)):
        horizontal = (fr[:, i] == fr[:, j]) & (fc[:, i] != fc[:, j])
        r, c = fr[horizontal, i], np.minimum(fc[horizontal, i], fc[horizontal, j])
        assert not surface.cut_u[r, c].any()
        vertical = (fc[:, i] == fc[:, j]) & (fr[:, i] != fr[:, j])
        r, c = np.minimum(fr[vertical, i], fr[vertical, j]), fc[vertical, i]
        assert not surface.cut_v[r, c].any()
    P = np.stack([props["x"], props["y"], props["z"]], axis=1)
    face_n = np.cross(P[faces[:, 1]] - P[faces[:, 0]], P[faces[:, 2]] - P[faces[:, 0]])
    assert (face_n[:, 2] > 0).all()
    surface.write_mesh(tmp_path / "m.obj", colors)
    lines = (tmp_path / "m.obj").read_text().splitlines()
    assert sum(line.startswith("v ") for line in lines) == V
    assert sum(line.startswith("vn ") for line in lines) == V
    assert sum(line.startswith("f ") for line in lines) == len(faces)
    with pytest.raises(FileExistsError):
        surface.write_mesh(tmp_path / "m.ply")


def test_mesh_of_a_masked_object_has_faces_only_inside() -> None:
    truth = hemisphere(40)
    mesh = integrate(truth.normals, truth.mask, method="poisson").mesh()
    assert len(mesh.vertices) == truth.mask.sum()
    assert truth.mask[mesh.pixels[mesh.faces][..., 0], mesh.pixels[mesh.faces][..., 1]].all()
    assert len(mesh.faces) > 1.8 * truth.mask.sum() * 0.9


# ----------------------------------------------------------------------------------------------- CLI


def test_integrate_cli_end_to_end(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import OpenEXR

    truth = hemisphere(48)
    normals_png = write_normal_png(tmp_path / "normal.png", truth.normals, 16, mask=truth.mask)
    out = tmp_path / "out"
    start = time.perf_counter()
    status, stdout, stderr = run_cli(capsys, "integrate", normals_png, "-o", out, "--method", "bini", "--k", "2",
                                     "--focal", "600", "--obj")
    wall = time.perf_counter() - start
    assert status == 0, stderr
    names = {"depth.npy", "depth.exr", "depth.png", "K.txt", "mesh.ply", "mesh.obj", "preview.png", "surface.json"}
    assert {p.name for p in out.iterdir()} == names
    np.testing.assert_array_equal(np.loadtxt(out / "K.txt"), [[600, 0, 23.5], [0, 600, 23.5], [0, 0, 1]])
    record = json.loads((out / "surface.json").read_text())
    assert record["method"] == "bini" and record["camera"]["type"] == "perspective" and record["camera"]["fx"] == 600
    # the record is the library's own run on the same decoded map (an independent call), and its time is part of
    # the command's wall time
    from geoprior.io.normal_maps import read_normals

    ref = integrate(read_normals(normals_png).normals, None, PerspectiveCamera.from_focal(600, truth.mask.shape),
                    "bini", k=2)
    assert record["iterations"] == ref.iterations >= 2
    assert record["energy"] == pytest.approx(ref.energy, rel=1e-9)
    assert 0 < record["time_s"] <= wall
    depth = np.load(out / "depth.npy")
    assert depth.dtype == np.float32 and np.isnan(depth[~truth.mask]).all() and np.isfinite(depth[truth.mask]).all()
    with OpenEXR.File(str(out / "depth.exr")) as exr:
        exr_depth = np.asarray(exr.channels()["Y"].pixels)
    np.testing.assert_array_equal(np.isnan(exr_depth), ~truth.mask)
    np.testing.assert_allclose(exr_depth[truth.mask], depth[truth.mask])
    png = cv2.imread(str(out / "depth.png"), cv2.IMREAD_UNCHANGED)
    assert png.dtype == np.uint16 and (png[~truth.mask] == 0).all() and png[truth.mask].min() >= 1
    assert png[24, 24] > png[truth.mask].min()  # the centre of the sphere is nearest
    preview = cv2.imread(str(out / "preview.png"))
    assert preview is not None and preview.std() > 5
    props, _ = read_ply(out / "mesh.ply")
    assert len(props["x"]) == truth.mask.sum()
    # the ortho default, a .npy input and a mask file; existing output needs --overwrite
    np.save(tmp_path / "n.npy", truth.normals)
    cv2.imwrite(str(tmp_path / "mask.png"), truth.mask.astype(np.uint8) * 255)
    status, _, stderr = run_cli(capsys, "integrate", tmp_path / "n.npy", "-o", out, "--mask", tmp_path / "mask.png",
                                "--method", "fft")
    assert status == 1 and "--overwrite" in stderr
    status, _, stderr = run_cli(capsys, "integrate", tmp_path / "n.npy", "-o", out, "--mask", tmp_path / "mask.png",
                                "--method", "fft", "--overwrite")
    assert status == 0, stderr
    assert json.loads((out / "surface.json").read_text())["camera"]["type"] == "orthographic"


def _bad(tmp_path: Path, capsys, *argv) -> str:
    out = tmp_path / "bad_out"
    status, _, stderr = run_cli(capsys, "integrate", *argv, "-o", out)
    assert status == 1, stderr
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # nothing half-written
    return stderr


def test_integrate_cli_bad_inputs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    truth = hemisphere(32)
    mask_png = tmp_path / "mask.png"
    cv2.imwrite(str(mask_png), truth.mask.astype(np.uint8) * 255)
    good = tmp_path / "good.npy"
    np.save(good, truth.normals)

    nan = truth.normals.copy()
    nan[16, 16] = np.nan
    np.save(tmp_path / "nan.npy", nan)
    assert "nan.npy" in (err := _bad(tmp_path, capsys, tmp_path / "nan.npy", "--mask", mask_png)) and "NaN" in err

    zero = truth.normals.copy()
    zero[16, 16] = 0
    np.save(tmp_path / "zero.npy", zero)
    assert "zero length" in _bad(tmp_path, capsys, tmp_path / "zero.npy", "--mask", mask_png)

    away = truth.normals * np.array([1, 1, -1], np.float32)
    np.save(tmp_path / "away.npy", away)
    err = _bad(tmp_path, capsys, tmp_path / "away.npy")
    assert "away.npy" in err and "face away" in err and "convert_normals" in err

    empty = tmp_path / "empty.png"
    cv2.imwrite(str(empty), np.zeros((32, 32), np.uint8))
    assert "empty.png" in (err := _bad(tmp_path, capsys, good, "--mask", empty)) and "empty" in err

    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.full((20, 32), 255, np.uint8))
    err = _bad(tmp_path, capsys, good, "--mask", small)
    assert "small.png" in err and "20 x 32" in err and "32 x 32" in err

    singular = tmp_path / "K.txt"
    singular.write_text("600 0 16\n0 0 16\n0 0 1\n")
    assert "K.txt" in (err := _bad(tmp_path, capsys, good, "--intrinsics", singular)) and "singular" in err
    malformed = tmp_path / "K2.txt"
    malformed.write_text("600 0 16\n0 600\n")
    assert "K2.txt" in _bad(tmp_path, capsys, good, "--intrinsics", malformed)

    broken = tmp_path / "broken.npy"
    broken.write_bytes(b"not numpy")
    assert "broken.npy" in _bad(tmp_path, capsys, broken)
    assert "missing.png" in _bad(tmp_path, capsys, tmp_path / "missing.png")

    box = plane_with_box(32)
    np.save(tmp_path / "box.npy", box.normals)
    err = _bad(tmp_path, capsys, tmp_path / "box.npy", "--max-iter", "2", "--tol", "1e-12")
    assert "box.npy" in err and "did not converge" in err


def test_back_facing_can_be_clamped_and_non_unit_normals_are_normalised() -> None:
    truth = hemisphere(32)
    normals = truth.normals * 3.0  # not unit: normalised, and said so
    normals[16, 3] = (0.0, 0.2, -0.98)  # one normal facing away
    with pytest.raises(ValueError, match="1 of"):
        integrate(normals, truth.mask)
    surface = integrate(normals, truth.mask, back_facing="clamp", method="poisson")
    assert surface.report["clamped"] == 1 and surface.report["renormalised"] == truth.mask.sum() - 1  # all but it
    assert np.isfinite(surface.depth[truth.mask]).all()


def test_bilateral_raises_when_it_does_not_converge() -> None:
    truth = plane_with_box(32)
    with pytest.raises(ConvergenceError, match="did not converge in 2 iterations"):
        integrate(truth.normals, method="bini", max_iter=2, tol=1e-12)


@pytest.mark.parametrize("scheme", ["geoprior", "paper", "sharp"])
def test_reported_iterations_are_the_reweighting_iterations_run(scheme: str) -> None:
    # issue 24: max_iter 3 reported 4 (the refinement solve was counted); measured 1 / 1 / 3 iterations
    truth = plane_with_box(32)
    calls: list[int] = []
    surface = integrate(truth.normals, method="bini", scheme=scheme, max_iter=3, tol=0.9,
                        callback=lambda i, e: calls.append(i))
    assert 1 <= surface.iterations <= 3 and calls == list(range(1, surface.iterations + 1))
    assert len(surface.energies) == surface.iterations


def test_conjugate_gradients_repeat_scipy_step_for_step() -> None:
    from scipy.sparse import linalg

    from geoprior.surface.linear import conjugate_gradients

    rng = np.random.default_rng(1)
    matrix = _grid_laplacian(40, 10 ** rng.uniform(-2, 0, 2 * 40 * 39))
    rhs, x0 = rng.standard_normal(1600), rng.standard_normal(1600)
    inv = 1.0 / matrix.diagonal()
    steps = [0]
    reference, info = linalg.cg(matrix, rhs, x0=x0, rtol=1e-3, atol=0.0, maxiter=500,
                                M=linalg.LinearOperator(matrix.shape, matvec=lambda r: inv * r),
                                callback=lambda _: steps.__setitem__(0, steps[0] + 1))
    ours, count, converged = conjugate_gradients(matrix, rhs, x0, 1e-3, 500, lambda r: inv * r)
    assert info == 0 and converged and count == steps[0] > 5
    np.testing.assert_array_equal(ours, reference)  # the paper's loose solves depend on the exact iterates
    assert np.linalg.norm(matrix @ ours - rhs) < 1e-3 * np.linalg.norm(rhs)


def _grid_laplacian(n: int, weights: np.ndarray):
    """Weighted 4-neighbour graph Laplacian of an n x n grid plus 1e-3 I (an SPD M-matrix), CSR."""
    from scipy import sparse

    idx = np.arange(n * n).reshape(n, n)
    i = np.concatenate([idx[:, :-1].ravel(), idx[:-1, :].ravel()])
    j = np.concatenate([idx[:, 1:].ravel(), idx[1:, :].ravel()])
    w = sparse.coo_matrix((weights, (i, j)), shape=(n * n, n * n))
    w = w + w.T
    return (sparse.diags(np.asarray(w.sum(axis=1)).ravel() + 1e-3) - w).tocsr()


def test_amg_hierarchy_is_rebuilt_by_iteration_count_and_solves_repeat_exactly(
        monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("pyamg")
    from geoprior.surface.linear import AMG_SETUP_ITERATIONS, SparseSolver

    rng = np.random.default_rng(0)
    n, edges = 64, 2 * 64 * 63
    uniform = _grid_laplacian(n, np.ones(edges))
    close = _grid_laplacian(n, np.full(edges, 1.01))
    rough = _grid_laplacian(n, 10 ** rng.uniform(-4, 0, edges))  # the first hierarchy preconditions it badly
    rhs = rng.standard_normal(n * n)

    def run() -> tuple[list[np.ndarray], list[int], list[int]]:
        solver, ys, iterations, builds = SparseSolver("amg"), [], [], []
        for matrix in (uniform, close, rough, rough):
            y, count = solver.solve(matrix, rhs)
            ys.append(y)
            iterations.append(count)
            builds.append(solver.builds)
        return ys, iterations, builds

    ys, iterations, builds = run()
    assert iterations[1] <= iterations[0] + AMG_SETUP_ITERATIONS  # kept: a near-identical system
    assert iterations[2] > iterations[0] + AMG_SETUP_ITERATIONS  # too many extra iterations: rebuilt for the next
    assert builds == [1, 1, 1, 2] and iterations[3] < iterations[2] / 4
    clock = iter(range(0, 10**9, 12345))  # a clock that races, as on a loaded machine: nothing may depend on it
    monkeypatch.setattr("time.perf_counter", lambda: float(next(clock)))
    again, iterations_again, builds_again = run()
    assert (iterations_again, builds_again) == (iterations, builds)
    assert all(np.array_equal(a, b) for a, b in zip(ys, again))


# ----------------------------------------------------------------------------------------------- predictor


def test_prediction_surface_one_liner(tmp_path: Path) -> None:
    truth = hemisphere(40)
    prediction = Prediction(truth.normals, truth.mask, np.arange(3), (0, 40, 0, 40), 40, 1, 0, 0, 0.1)
    path = prediction.surface(PerspectiveCamera.from_focal(500, (40, 40)), "poisson").write_mesh(tmp_path / "o.ply")
    props, faces = read_ply(path)
    assert len(props["x"]) == truth.mask.sum() and len(faces) > 0


def test_predict_with_surface_writes_the_surface_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    obj = write_sphere_object(tmp_path / "sphere")
    out = tmp_path / "out"
    status, stdout, stderr = run_cli(capsys, "predict", obj, "-o", out, "--random-weights", *FAST, "--surface",
                                     "--surface-method", "poisson", "--focal", "300")
    assert status == 0, stderr
    folder = out / "sphere"
    for name in ("normal.png", "depth.npy", "depth.exr", "depth.png", "mesh.ply", "preview.png", "surface.json"):
        assert (folder / name).is_file(), name
    result = json.loads((folder / "result.json").read_text())
    assert result["surface"]["method"] == "poisson" and "mesh.ply" in result["outputs"]
    props, _ = read_ply(folder / "mesh.ply")
    mask = cv2.imread(str(folder / "mask.png"), cv2.IMREAD_GRAYSCALE) > 0
    assert len(props["x"]) == mask.sum() and "red" in props


# ----------------------------------------------------------------------------------------------- rendered scene


def test_rendered_sphere_normals_integrate_to_its_rendered_depth() -> None:
    pytest.importorskip("mitsuba", reason="mitsuba is not installed (pip install mitsuba)")
    from geoprior.render import Light, Material, SceneObject, SceneSpec, frame_camera, render_scene

    size = 48
    camera = frame_camera(np.zeros(3), 1.0, (size, size), focal_mm=50.0, margin=1.2)
    ball = SceneObject("sphere", 0, ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)), 1.0, (0.0, 0.0, 0.0),
                       Material("diffuse", (1.0, 1.0, 1.0)))
    spec = SceneSpec(camera, (ball,), ((Light("directional", 1.0, direction=(0.0, 0.0, 1.0)),),), spp=1,
                     max_depth=2, render_seeds=(1,))
    result = render_scene(spec, variant="scalar_rgb")
    focal_px = camera.focal_mm / camera.sensor_mm * size  # horizontal fov on the 36 mm sensor
    surface = integrate(result.normals, result.mask, PerspectiveCamera.from_focal(focal_px, (size, size)), "poisson")
    inner = cv2.erode(result.mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    d, t = surface.depth[inner].astype(np.float64), result.depth[inner].astype(np.float64)
    e = (d @ t) / (d @ d) * d - t
    # tessellated sphere at 48 px: looser than the analytic bound
    assert np.sqrt(np.mean(e**2)) <= 0.02 * (t.max() - t.min())


# ------------------------------------------------------------------------------------------ integrate: frames, files


def test_integrate_opencv_frame_mesh_is_the_pinhole_back_projection_of_its_depth(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """--frame opencv: vertices = depth * K^-1 [u, v, 1] (Open3D's pinhole back-projection), normals face -z."""
    truth = perspective_sphere(40, 500.0)
    np.save(tmp_path / "n.npy", convert_normals(truth.normals, "diligent", "opencv"))  # input in --frame too
    out = tmp_path / "out"
    status, _, stderr = run_cli(capsys, "integrate", tmp_path / "n.npy", "-o", out, "--mask",
                                _mask_png(tmp_path, truth), "--method", "poisson", "--focal", "500", "--frame",
                                "opencv", "--obj")
    assert status == 0, stderr
    K = np.loadtxt(out / "K.txt")
    depth = np.load(out / "depth.npy").astype(np.float64)
    rows, cols = np.nonzero(truth.mask)
    z = depth[rows, cols]
    expected = np.stack([(cols - K[0, 2]) * z / K[0, 0], (rows - K[1, 2]) * z / K[1, 1], z], axis=1)
    props, _ = read_ply(out / "mesh.ply")
    vertices = np.stack([props["x"], props["y"], props["z"]], axis=1).astype(np.float64)
    np.testing.assert_allclose(vertices, expected, rtol=2e-6, atol=1e-4)
    normals = np.stack([props["nx"], props["ny"], props["nz"]], axis=1)
    assert (normals[:, 2] < 0).mean() > 0.99  # toward the camera is -z in OpenCV's frame
    record = json.loads((out / "surface.json").read_text())
    assert record["frame"] == "opencv" and record["mesh"]["frame"] == "opencv" and "K.txt" in record["outputs"]
    obj_vertices = np.array([line.split()[1:4] for line in (out / "mesh.obj").read_text().splitlines()
                             if line.startswith("v ")], float)
    np.testing.assert_allclose(obj_vertices, expected, rtol=1e-5, atol=1e-3)
    assert "opencv camera frame" in (out / "mesh.obj").read_text().splitlines()[0]


def _mask_png(tmp_path: Path, truth) -> Path:
    path = tmp_path / "mask.png"
    cv2.imwrite(str(path), truth.mask.astype(np.uint8) * 255)
    return path


def test_integrate_reads_the_frame_recorded_with_the_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("OpenEXR", reason="OpenEXR package not installed")
    from geoprior.io.normal_maps import write_normal_exr

    truth = hemisphere(32)
    exr = write_normal_exr(tmp_path / "n.exr", truth.normals, mask=truth.mask, frame="opencv")
    status, _, stderr = run_cli(capsys, "integrate", exr, "-o", tmp_path / "a", "--method", "poisson")
    assert status == 0, stderr  # read as OpenCV normals (else every normal faces away)
    record = json.loads((tmp_path / "a" / "surface.json").read_text())
    assert record["input_frame"] == "opencv" and record["frame"] == "diligent"
    status, _, stderr = run_cli(capsys, "integrate", exr, "-o", tmp_path / "b", "--input-frame", "diligent")
    assert status == 1 and "'opencv' frame" in stderr and not (tmp_path / "b").exists()
    # a DiLiGenT-frame file that records no frame, with --frame opencv for the mesh: --input-frame says what it is
    np.save(tmp_path / "n.npy", truth.normals)
    status, _, stderr = run_cli(capsys, "integrate", tmp_path / "n.npy", "-o", tmp_path / "c", "--frame", "opencv")
    assert status == 1 and "read in the opencv frame (default)" in stderr and "--input-frame" in stderr
    status, _, stderr = run_cli(capsys, "integrate", tmp_path / "n.npy", "-o", tmp_path / "c", "--frame", "opencv",
                                "--input-frame", "diligent", "--method", "poisson")
    assert status == 0, stderr


def test_integrate_never_replaces_its_input_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """issue 24: `integrate obj/normal.png -o obj --overwrite` replaced the whole folder."""
    truth = hemisphere(32)
    obj = tmp_path / "obj"
    obj.mkdir()
    write_normal_png(obj / "normal.png", truth.normals, 16, mask=truth.mask)
    (obj / "notes.txt").write_text("mine")
    before = {p.name: p.read_bytes() for p in obj.iterdir()}
    for extra in ([], ["--overwrite"]):
        status, _, stderr = run_cli(capsys, "integrate", obj / "normal.png", "-o", obj, *extra)
        assert status == 1 and "contains the input" in stderr
        assert {p.name: p.read_bytes() for p in obj.iterdir()} == before


def test_integrate_overwrite_replaces_only_its_own_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    truth = hemisphere(32)
    normals = write_normal_png(tmp_path / "normal.png", truth.normals, 16, mask=truth.mask)
    out = tmp_path / "out"
    assert run_cli(capsys, "integrate", normals, "-o", out, "--method", "fft", "--obj", "--focal", "300")[0] == 0
    (out / "notes.txt").write_text("mine")
    status, _, stderr = run_cli(capsys, "integrate", normals, "-o", out, "--method", "fft")
    assert status == 1 and "--overwrite" in stderr and "depth.npy" in stderr
    status, _, stderr = run_cli(capsys, "integrate", normals, "-o", out, "--method", "fft", "--overwrite")
    assert status == 0, stderr
    assert (out / "notes.txt").read_text() == "mine"  # not ours: kept
    assert not (out / "mesh.obj").exists() and not (out / "K.txt").exists()  # ours from the last run, not rewritten
    assert not [p for p in out.iterdir() if p.name.startswith(".")]


def test_integrate_into_the_current_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    """issue 24: `-o .` failed with a rename error."""
    truth = hemisphere(32)
    normals = write_normal_png(tmp_path / "normal.png", truth.normals, 16, mask=truth.mask)
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    status, _, stderr = run_cli(capsys, "integrate", normals, "-o", ".", "--method", "fft")
    assert status == 0, stderr
    assert {p.name for p in work.iterdir()} == {"depth.npy", "depth.exr", "depth.png", "mesh.ply", "preview.png",
                                                 "surface.json"}
    monkeypatch.chdir(tmp_path)
    status, _, stderr = run_cli(capsys, "integrate", "normal.png", "-o", ".")
    assert status == 1 and "contains the input" in stderr


def _write_exr(path: Path, normals: np.ndarray, names: str) -> Path:
    OpenEXR = pytest.importorskip("OpenEXR", reason="OpenEXR package not installed")
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with OpenEXR.File(header, {c: np.ascontiguousarray(normals[:, :, i]) for i, c in enumerate(names)}) as exr:
        exr.write(str(path))
    return path


def test_integrate_reads_exr_channels_x_y_z_and_says_so(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """issue 24: an EXR with channels X, Y, Z was read as grey (Y repeated)."""
    truth = hemisphere(32)
    xyz = _write_exr(tmp_path / "xyz.exr", truth.normals, "XYZ")
    status, stdout, stderr = run_cli(capsys, "integrate", xyz, "-o", tmp_path / "a", "--method", "poisson")
    assert status == 0, stderr
    assert "read EXR channels X, Y, Z" in stdout
    assert "EXR channels X, Y, Z" in json.loads((tmp_path / "a" / "surface.json").read_text())["input_read"]
    reference = integrate(truth.normals, truth.mask, method="poisson")
    np.testing.assert_allclose(np.load(tmp_path / "a" / "depth.npy")[truth.mask], reference.depth[truth.mask],
                               atol=1e-4)


def test_integrate_exr_with_nan_background_and_a_mask(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """issue 24: NaN outside --mask was refused for EXR (the same array as .npy worked)."""
    truth = hemisphere(32)
    nan = np.where(truth.mask[:, :, None], truth.normals, np.nan).astype(np.float32)
    exr = _write_exr(tmp_path / "nan.exr", nan, "RGB")
    status, _, stderr = run_cli(capsys, "integrate", exr, "-o", tmp_path / "a", "--mask", _mask_png(tmp_path, truth),
                                "--method", "poisson")
    assert status == 0, stderr
    reference = integrate(truth.normals, truth.mask, method="poisson")
    np.testing.assert_allclose(np.load(tmp_path / "a" / "depth.npy")[truth.mask], reference.depth[truth.mask],
                               atol=1e-4)
    inside = nan.copy()
    inside[16, 16] = np.nan  # NaN inside the mask is still refused
    exr = _write_exr(tmp_path / "inside.exr", inside, "RGB")
    status, _, stderr = run_cli(capsys, "integrate", exr, "-o", tmp_path / "b", "--mask", tmp_path / "mask.png")
    assert status == 1 and "NaN" in stderr and not (tmp_path / "b").exists()


def test_integrate_refuses_a_one_channel_image(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """issue 24: a one-channel image (our own 16-bit depth PNG) was accepted as a normal map."""
    truth = hemisphere(32)
    write_normal_png(tmp_path / "normal.png", truth.normals, 16, mask=truth.mask)
    assert run_cli(capsys, "integrate", tmp_path / "normal.png", "-o", tmp_path / "a", "--method", "fft")[0] == 0
    status, _, stderr = run_cli(capsys, "integrate", tmp_path / "a" / "depth.png", "-o", tmp_path / "b")
    assert status == 1 and "three channels" in stderr and "depth.png" in stderr and not (tmp_path / "b").exists()


def test_integrate_warns_loudly_on_float_normals_stored_as_n_plus_1_over_2(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], caplog: pytest.LogCaptureFixture) -> None:
    """issue 24: a float .npy holding (n + 1) / 2 was renormalised with an INFO log only."""
    truth = hemisphere(32)
    mask_png = _mask_png(tmp_path, truth)
    np.save(tmp_path / "offset.npy", np.where(truth.mask[:, :, None], (truth.normals + 1) / 2, 0).astype(np.float32))
    with caplog.at_level("WARNING"):
        run_cli(capsys, "integrate", tmp_path / "offset.npy", "-o", tmp_path / "c", "--mask", mask_png,
                "--clamp-back-facing")
    assert any(r.levelname == "WARNING" and "--encoding offset" in r.getMessage() for r in caplog.records)
    caplog.clear()
    with caplog.at_level("WARNING"):
        status, _, stderr = run_cli(capsys, "integrate", tmp_path / "offset.npy", "-o", tmp_path / "d", "--mask",
                                    mask_png, "--encoding", "offset", "--method", "poisson")
    assert status == 0, stderr
    assert not [r for r in caplog.records if r.levelname == "WARNING"]
    reference = integrate(truth.normals, truth.mask, method="poisson")
    np.testing.assert_allclose(np.load(tmp_path / "d" / "depth.npy")[truth.mask], reference.depth[truth.mask],
                               atol=1e-3)


def test_integrate_without_pyamg_runs_and_says_how_to_speed_it_up(
        tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch,
        caplog: pytest.LogCaptureFixture) -> None:
    """issue 37: scipy is core; pyamg (the surface extra) only speeds up large solves, and its absence is said."""
    import sys

    from geoprior.extras import MissingExtra
    from geoprior.surface import linear

    monkeypatch.setitem(sys.modules, "pyamg", None)  # import pyamg -> ImportError, as on the core install
    monkeypatch.setattr(linear, "_said_no_pyamg", False)
    monkeypatch.setattr(linear, "_DIRECT_MAX", 100)  # a 24² hemisphere goes past the direct solver's size
    truth = hemisphere(24)
    np.save(tmp_path / "n.npy", truth.normals)
    with caplog.at_level("WARNING"):
        status, _, stderr = run_cli(capsys, "integrate", tmp_path / "n.npy", "-o", tmp_path / "out",
                                    "--method", "poisson")
    assert status == 0, stderr
    said = [r.getMessage() for r in caplog.records if "pyamg is not installed" in r.getMessage()]
    assert len(said) == 1 and "geoprior[surface]" in said[0]
    with pytest.raises(MissingExtra, match=r"pip install 'geoprior\[surface\]'"):
        linear.SparseSolver("amg")


def test_integrate_mesh_colours_as_the_readme_says(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """issue 24: README said integrate's mesh.ply has vertex colours; it has them with --colors, not without."""
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    assert "colours with `--colors IMAGE`" in readme
    truth = hemisphere(24)
    np.save(tmp_path / "n.npy", truth.normals)
    status, _, stderr = run_cli(capsys, "integrate", tmp_path / "n.npy", "-o", tmp_path / "plain", "--method", "fft")
    assert status == 0, stderr
    assert "red" not in read_ply(tmp_path / "plain" / "mesh.ply")[0]
    image = np.zeros((24, 24, 3), np.uint8)
    image[..., 0], image[..., 1], image[..., 2] = np.arange(24)[None, :] * 10, np.arange(24)[:, None] * 10, 77
    cv2.imwrite(str(tmp_path / "photo.png"), image[:, :, ::-1])
    status, _, stderr = run_cli(capsys, "integrate", tmp_path / "n.npy", "-o", tmp_path / "coloured", "--method",
                                "fft", "--colors", tmp_path / "photo.png")
    assert status == 0, stderr
    props, _ = read_ply(tmp_path / "coloured" / "mesh.ply")
    rows, cols = np.nonzero(truth.mask)
    np.testing.assert_array_equal(np.stack([props["red"], props["green"], props["blue"]], axis=1), image[rows, cols])

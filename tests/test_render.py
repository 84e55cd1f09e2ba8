"""Tests for geoprior.render (Mitsuba 3 scene generator). Tiny images, low spp, scalar_rgb variant."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

# Bare importorskip (the module object is not needed): ruff exempts it from E402, so the imports below may follow.
pytest.importorskip("mitsuba", reason="mitsuba is not installed (pip install mitsuba); render tests skipped")

from helpers import angles_deg

from geoprior.cli import main as cli_main
from geoprior.io import read_ps_folder
from geoprior.io.normal_maps import read_normal_file
from geoprior.render import (
    Camera,
    Light,
    Material,
    RenderConfig,
    RenderResult,
    SceneObject,
    SceneSpec,
    frame_camera,
    load_mesh,
    make_shape,
    render_dataset,
    render_scene,
    sample_scene,
    scene_rng,
    write_scene,
)
from geoprior.render.scene import CAPTURE
from geoprior.render.shapes import PROCEDURAL_SHAPES
from geoprior.render.writer import parse_shard, shard_indices

VARIANT = "scalar_rgb"
IDENTITY = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
TINY = RenderConfig(size=24, num_images=2, spp=4, max_depth=3)


def _white_sphere_spec(camera: Camera, light_dir: np.ndarray, spp: int = 64) -> SceneSpec:
    sphere = SceneObject("sphere", 0, IDENTITY, 1.0, (0.0, 0.0, 0.0), Material("diffuse", (1.0, 1.0, 1.0)))
    light = Light("directional", 1.0, direction=tuple(float(v) for v in light_dir))
    return SceneSpec(camera, (sphere,), ((light,),), spp=spp, max_depth=2, render_seeds=(1,))


def _analytic_sphere(camera: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit sphere at the origin, at the pixel centres: camera-frame normals [H, W, 3], world hit points [H, W, 3]
    and hit mask [H, W]."""
    origins, dirs = camera.pixel_rays()
    b = np.sum(origins * dirs, axis=-1)
    disc = b * b - (np.sum(origins * origins, axis=-1) - 1)
    hit = disc > 0
    t = -b - np.sqrt(np.clip(disc, 0, None))
    points = origins + t[..., None] * dirs
    return np.where(hit[..., None], camera.to_camera(points), 0.0), points, hit


def _interior(mask: np.ndarray) -> np.ndarray:
    return cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)


@pytest.mark.parametrize("focal_mm", [25.0, None], ids=["perspective", "orthographic"])
def test_sphere_normals_match_analytic(focal_mm: float | None) -> None:
    camera = frame_camera(np.zeros(3), 1.0, (48, 48), focal_mm=focal_mm, margin=1.1)
    result = render_scene(_white_sphere_spec(camera, np.array([0.0, 0.0, 1.0]), spp=1), variant=VARIANT)
    expected, _, hit = _analytic_sphere(camera)
    assert (result.mask != hit).sum() <= 0.01 * hit.sum()  # silhouette pixels may differ (tessellation)
    inner = _interior(hit) & result.mask
    errors = angles_deg(result.normals[inner], expected[inner])
    assert errors.max() < 1.0, f"max normal error {errors.max():.3f} deg"
    # DiLiGenT axes: right half has n_x > 0, top half n_y > 0, everything faces the camera
    H, W = hit.shape
    assert (result.normals[inner][:, 2] > 0).all()
    assert result.normals[H // 2, W - 12, 0] > 0.3 and result.normals[12, W // 2, 1] > 0.3
    assert np.all(result.normals[~result.mask] == 0) and np.all(result.depth[~result.mask] == 0)


def test_depth_is_distance_along_axis() -> None:
    camera = frame_camera(np.zeros(3), 1.0, (32, 32), focal_mm=35.0)
    result = render_scene(_white_sphere_spec(camera, np.array([0.0, 0.0, 1.0]), spp=1), variant=VARIANT)
    _, points, hit = _analytic_sphere(camera)
    expected = -camera.points_to_camera(points)[..., 2]
    inner = _interior(hit) & result.mask
    np.testing.assert_allclose(result.depth[inner], expected[inner], rtol=2e-3)
    assert abs(result.depth[16, 16] - (camera.distance - 1)) < 0.01


def test_lambertian_sphere_shading_matches_normals() -> None:
    """Diffuse white sphere, one directional light of irradiance 1: radiance = max(0, n.l) / pi."""
    light = np.array([0.85, 0.1, 0.5])
    light /= np.linalg.norm(light)
    camera = frame_camera(np.zeros(3), 1.0, (48, 48), focal_mm=50.0)
    result = render_scene(_white_sphere_spec(camera, light, spp=32), variant=VARIANT)
    shading = np.clip(result.normals @ light, 0, None) / math.pi
    inner = _interior(result.mask) & (shading > 0.2 / math.pi)
    image = result.images[0].mean(axis=-1)
    ratio = image[inner] / shading[inner]
    assert abs(np.median(ratio) - 1) < 0.02, f"median radiance / (n.l / pi) = {np.median(ratio):.4f}"
    assert np.percentile(np.abs(ratio - 1), 95) < 0.05
    shadow = _interior(result.mask) & (result.normals @ light < -0.2)  # beyond the 2-px reconstruction filter
    assert shadow.any() and image[shadow].max() < 1e-4  # attached shadow is black


def test_directional_scene_reads_as_calibrated_and_woodham_recovers_it(tmp_path: Path) -> None:
    """A rendered scene with one directional light per image gives its lights from scene.json (camera frame,
    intensity x colour), so calibrated least squares runs on it and recovers the sphere."""
    from geoprior.eval import mean_angular_error, woodham

    camera = frame_camera(np.zeros(3), 1.0, (40, 40), focal_mm=None)
    dirs = np.array([[0.5, 0.2, 0.84], [-0.4, 0.3, 0.87], [0.1, -0.5, 0.86], [-0.2, -0.1, 0.97]])
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    colours = [(1.0, 0.9, 0.8), (0.7, 1.0, 1.0), (1.0, 1.0, 1.0), (0.9, 0.9, 1.0)]
    lights = tuple((Light("directional", 0.6 + 0.2 * k, colours[k], direction=tuple(float(v) for v in d)),)
                   for k, d in enumerate(dirs))
    sphere = SceneObject("sphere", 0, IDENTITY, 1.0, (0.0, 0.0, 0.0), Material("diffuse", (1.0, 1.0, 1.0)))
    spec = SceneSpec(camera, (sphere,), lights, spp=32, max_depth=2, render_seeds=(1, 2, 3, 4))
    path = write_scene(tmp_path, 0, spec, render_scene(spec, variant=VARIANT), seed=0)
    obj = read_ps_folder(path)
    np.testing.assert_allclose(obj.light_dirs, dirs, atol=1e-6)
    np.testing.assert_allclose(obj.light_intensities, [np.multiply(0.6 + 0.2 * k, colours[k]) for k in range(4)],
                               atol=1e-6)
    lit = _interior(obj.mask) & np.all(obj.normal_gt @ dirs.T > 0.2, axis=-1)  # no attached shadow in any image
    normals = woodham(obj.images, obj.light_dirs, lit, obj.light_intensities)
    assert mean_angular_error(normals, obj.normal_gt, lit) < 2.0
    mixed = SceneSpec(camera, (sphere,), lights[:1] + ((Light("point", 1.0, direction=(0.0, 0.0, 1.0),
                                                               position=(0.0, 0.0, 0.0)),),) + lights[2:],
                      spp=4, max_depth=2, render_seeds=(1, 2, 3, 4))
    point = read_ps_folder(write_scene(tmp_path, 1, mixed, render_scene(mixed, variant=VARIANT), seed=0))
    assert point.light_dirs is None and point.light_intensities is None  # a point light has no one direction


def test_sampling_is_deterministic_and_varied() -> None:
    a = sample_scene(scene_rng(3, 5), TINY).to_json()
    b = sample_scene(scene_rng(3, 5), TINY).to_json()
    c = sample_scene(scene_rng(3, 6), TINY).to_json()
    assert a == b and a != c
    assert len(a["images"]) == TINY.num_images
    camera = a["camera"]
    assert camera["type"] == "perspective" and 20 <= camera["focal_mm"] <= 70
    assert math.isclose(camera["fov_deg"], math.degrees(2 * math.atan(18 / camera["focal_mm"])))
    ortho = sample_scene(scene_rng(3, 5), RenderConfig(size=24, orthographic=True)).camera
    assert ortho.kind == "orthographic" and ortho.fov_deg is None


def test_lighting_modes_and_object_count_are_chosen() -> None:
    capture = RenderConfig(size=24, num_images=6, lighting=("directional", "point"), max_objects=1)
    specs = [sample_scene(scene_rng(2, i), capture) for i in range(12)]
    kinds = {light.kind for spec in specs for image in spec.lights for light in image}
    assert kinds == {"directional", "point"}
    assert all(len(spec.lights[k]) == 1 for spec in specs for k in range(6))  # no mixes: one light per image
    assert {len(spec.objects) for spec in specs} == {1}
    only_env = sample_scene(scene_rng(2, 0), RenderConfig(size=24, num_images=4, lighting=("environment",)))
    assert {light.kind for image in only_env.lights for light in image} == {"environment"}
    default = [sample_scene(scene_rng(2, i), TINY) for i in range(12)]  # all modes, up to three objects
    assert len({light.kind for spec in default for image in spec.lights for light in image}) >= 3
    assert max(len(spec.objects) for spec in default) > 1
    for bad in ((), ("sun",), ("point", "point")):
        with pytest.raises(ValueError, match="lighting modes"):
            RenderConfig(lighting=bad)


def test_capture_scenes_are_lit_like_diligent() -> None:
    config = RenderConfig(size=24, num_images=16, capture=True)
    specs = [sample_scene(scene_rng(4, i), config) for i in range(8)]
    lights = [image[0] for spec in specs for image in spec.lights]
    assert {len(spec.objects) for spec in specs} == {1}
    assert all(len(image) == 1 for spec in specs for image in spec.lights)
    assert {light.kind for light in lights} == {"directional"}
    tilt = np.degrees(np.arccos([light.direction[2] for light in lights]))
    assert tilt.max() <= CAPTURE.max_angle_deg + 1e-6 and tilt.max() > 30
    strengths = np.array([light.intensity for light in lights])
    lo, hi = CAPTURE.intensity_range
    assert strengths.min() >= lo and strengths.max() <= hi and strengths.std() / strengths.mean() > 0.35
    exposures = [spec.meta["exposure"] for spec in specs]
    assert all(CAPTURE.exposure_range[0] <= e <= CAPTURE.exposure_range[1] for e in exposures)
    assert len(set(exposures)) == len(exposures)
    plain = sample_scene(scene_rng(4, 0), RenderConfig(size=24, num_images=16))
    assert "exposure" not in plain.meta  # the other profiles draw as before
    with pytest.raises(ValueError, match="capture scenes fix their own lighting"):
        RenderConfig(capture=True, lighting=("point",))


def test_cli_capture_writes_dark_exposed_scenes(tmp_path: Path) -> None:
    out = tmp_path / "cap"
    code = cli_main(["render", str(out), "--scenes", "1", "--size", "24", "--images", "4", "--spp", "4",
                     "--max-depth", "2", "--capture", "--variant", VARIANT])
    assert code == 0
    scene = out / "scene_000000.data"
    meta = json.loads((scene / "scene.json").read_text())
    images = np.stack([cv2.imread(str(scene / f"L{k:02d}.png"), cv2.IMREAD_UNCHANGED) for k in range(4)])
    mask = cv2.imread(str(scene / "mask.png"), cv2.IMREAD_UNCHANGED) > 0
    level = np.percentile(images[:, mask].astype(np.float64) / 65535, 99.9)
    assert abs(level - meta["exposure"]) < 0.02  # the 99.9th percentile sits at the drawn exposure, not 0.75
    with pytest.raises(SystemExit, match="--capture fixes the lighting"):
        cli_main(["render", str(tmp_path / "bad"), "--scenes", "1", "--capture", "--max-objects", "2"])
    assert not (tmp_path / "bad").exists()


def test_cli_lighting_and_max_objects(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    code = cli_main(["render", str(out), "--scenes", "2", "--size", "16", "--images", "3", "--spp", "2",
                     "--max-depth", "2", "--lighting", "directional", "--max-objects", "1", "--variant", VARIANT])
    assert code == 0
    for i in range(2):
        meta = json.loads((out / f"scene_00000{i}.data" / "scene.json").read_text())
        assert len(meta["objects"]) == 1
        assert [light["type"] for image in meta["lights"] for light in image] == ["directional"] * 3
    with pytest.raises(SystemExit):
        cli_main(["render", str(tmp_path / "bad"), "--scenes", "1", "--lighting", "directional,sun"])
    assert "lighting modes must be distinct names" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_procedural_shapes_are_valid() -> None:
    rng = np.random.default_rng(0)
    for name in (*PROCEDURAL_SHAPES, "sphere"):
        mesh = make_shape(name, rng)
        assert np.linalg.norm(mesh.vertices, axis=1).max() == pytest.approx(1.0, abs=1e-5), name
        np.testing.assert_allclose(np.linalg.norm(mesh.normals, axis=1), 1, atol=1e-5)
        v = mesh.vertices[mesh.faces].astype(np.float64)
        face_n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
        agree = np.sum(face_n * mesh.normals[mesh.faces].sum(axis=1), axis=1) > 0
        assert agree.mean() > 0.99, name  # counter-clockwise winding matches the smooth normals
        if name != "torus":  # star-shaped: normals point away from the centre
            assert (np.sum(mesh.vertices * mesh.normals, axis=1) > 0).mean() > 0.95, name
        assert mesh.uvs.min() >= 0 and mesh.uvs.max() <= 1


def test_load_obj_and_ply(tmp_path: Path) -> None:
    from geoprior.render.variants import choose_variant

    choose_variant(VARIANT)
    mesh = make_shape("blob", np.random.default_rng(1))
    V, F = mesh.vertices * 3 + 5, mesh.faces[:, ::-1]  # shifted, scaled and inward-wound on purpose
    obj = tmp_path / "blob.obj"
    obj.write_text("".join(f"v {x} {y} {z}\n" for x, y, z in V) + "".join(f"f {a+1} {b+1} {c+1}\n" for a, b, c in F))
    ply = tmp_path / "blob.ply"
    ply.write_text(f"ply\nformat ascii 1.0\nelement vertex {len(V)}\nproperty float x\nproperty float y\n"
                   f"property float z\nelement face {len(F)}\nproperty list uchar int vertex_indices\nend_header\n"
                   + "".join(f"{x} {y} {z}\n" for x, y, z in V) + "".join(f"3 {a} {b} {c}\n" for a, b, c in F))
    for path in (obj, ply):
        loaded = load_mesh(path)
        assert np.linalg.norm(loaded.vertices, axis=1).max() == pytest.approx(1.0, abs=1e-4)
        radial = np.sum(loaded.vertices * loaded.normals, axis=1)
        assert (radial > 0).mean() > 0.95, f"{path.name}: normals not outward after orientation fix"


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_shards_equal_one_run_and_resume(tmp_path: Path) -> None:
    whole, sharded = tmp_path / "whole", tmp_path / "sharded"
    records = list(render_dataset(whole, TINY, num_scenes=3, seed=11, variant=VARIANT))
    assert [r.status for r in records] == ["rendered"] * 3
    for i in range(2):
        list(render_dataset(sharded, TINY, num_scenes=3, seed=11, shard=(i, 2), variant=VARIANT))
    assert _files(whole) == _files(sharded)
    stale = whole / ".partial" / "scene_000001.data.1-dead"  # leftover of a killed job
    stale.mkdir(parents=True)
    (stale / "L00.png").write_bytes(b"half")
    again = list(render_dataset(whole, TINY, num_scenes=4, seed=11, variant=VARIANT))
    assert [r.status for r in again] == ["skipped"] * 3 + ["rendered"]
    assert sorted(p.name for p in whole.iterdir()) == [f"scene_00000{i}.data" for i in range(4)]


def test_layout_is_readable_by_loader(tmp_path: Path) -> None:
    config = RenderConfig(size=32, num_images=3, spp=4, max_depth=2)
    (path,) = [r.path for r in render_dataset(tmp_path, config, num_scenes=1, seed=2, variant=VARIANT, exr=True)]
    assert sorted(p.name for p in path.iterdir()) == [
        "L00.png", "L01.png", "L02.png", "depth.npy", "gt_normal.png", "mask.png", "normal.exr", "scene.json"]
    raw = cv2.imread(str(path / "L00.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.shape == (32, 32, 3)
    obj = read_ps_folder(path)
    assert obj.images.shape == (3, 32, 32, 3) and obj.bit_depth == 16 and obj.images.max() <= 1
    assert obj.mask is not None and obj.mask.any()
    exr = read_normal_file(path / "normal.exr")
    assert obj.normal_gt is not None
    np.testing.assert_allclose(obj.normal_gt[obj.mask], exr[obj.mask], atol=1e-4)
    assert np.all(obj.normal_gt[~obj.mask] == 0)
    depth = np.load(path / "depth.npy")
    assert depth.dtype == np.float32 and depth.shape == (32, 32) and (depth[obj.mask] > 0).all()
    assert (depth[~obj.mask] == 0).all()
    meta = json.loads((path / "scene.json").read_text())
    assert meta["seed"] == 2 and meta["index"] == 0 and meta["camera"]["resolution"] == [32, 32]
    assert {"type", "focal_mm", "sensor_mm", "fov_deg", "distance"} <= set(meta["camera"])
    assert len(meta["lights"]) == 3 and meta["lights"][1] == meta["images"][1]["lights"]
    for image in meta["images"]:
        for light in image["lights"]:
            assert {"type", "direction", "position", "intensity", "colour"} <= set(light)
            assert light["type"] in ("directional", "point", "environment")
    assert all("material" in o for o in meta["objects"])


def test_user_meshes_and_hdris_via_cli(tmp_path: Path) -> None:
    import OpenEXR

    meshes, hdris = tmp_path / "meshes", tmp_path / "hdris"
    meshes.mkdir()
    hdris.mkdir()
    mesh = make_shape("superquadric", np.random.default_rng(4))
    (meshes / "sq.obj").write_text("".join(f"v {x} {y} {z}\n" for x, y, z in mesh.vertices)
                                   + "".join(f"f {a+1} {b+1} {c+1}\n" for a, b, c in mesh.faces))
    sky = np.ones((8, 16), np.float32)
    sky[:4] = 3.0
    channels = {c: sky.copy() for c in "RGB"}
    with OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}, channels) as f:
        f.write(str(hdris / "sky.exr"))
    out = tmp_path / "out"
    code = cli_main(["render", str(out), "--scenes", "2", "--size", "24", "--seed", "5", "--images", "4",
                     "--spp", "4", "--max-depth", "2", "--meshes", str(meshes), "--hdris", str(hdris),
                     "--focal-range", "20,1000", "--variant", VARIANT])
    assert code == 0
    metas = [json.loads((out / f"scene_00000{i}.data" / "scene.json").read_text()) for i in range(2)]
    lights = [light for meta in metas for image_lights in meta["lights"] for light in image_lights]
    environments = [light for light in lights if light["type"] == "environment"]
    assert environments and all(light["source"].endswith("sky.exr") for light in environments)
    assert any(obj["shape"] == "file" and obj["file"].endswith("sq.obj") for meta in metas for obj in meta["objects"])
    assert all(20 <= meta["camera"]["focal_mm"] <= 1000 for meta in metas)


def test_failed_write_leaves_nothing(tmp_path: Path) -> None:
    spec = sample_scene(scene_rng(0, 0), TINY)
    good = render_scene(spec, variant=VARIANT)
    bad = RenderResult(good.images, good.normals[:, :, :2], good.mask, good.depth)  # broken normals
    with pytest.raises(ValueError):
        write_scene(tmp_path, 0, spec, bad, seed=0)
    assert not list(tmp_path.glob("scene_*")) and not list((tmp_path / ".partial").iterdir())
    path = write_scene(tmp_path, 0, spec, good, seed=0)
    with pytest.raises(FileExistsError):
        write_scene(tmp_path, 0, spec, good, seed=0)
    assert [p.name for p in tmp_path.glob("scene_*")] == [path.name]


def test_parse_shard() -> None:
    assert parse_shard("1/4") == (1, 4)
    assert list(shard_indices(10, (1, 4))) == [1, 5, 9]
    for bad in ("4/4", "-1/2", "a/b", "3"):
        with pytest.raises(ValueError):
            parse_shard(bad)

"""geoprior.data: scene discovery, samples, augmentations and seeded batching on tiny synthetic scenes.

The scene writers here (Lambertian sphere-plus-bump objects under directional lights, numpy only) are shared by
the other training tests.
"""
from __future__ import annotations

import hashlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from helpers import _write_normal16, _write_rgb16, render_object, write_perp_scene, write_perp_scenes

from geoprior.data import (
    Dihedral,
    PSMixDataset,
    PSPerpDataset,
    PSWildDataset,
    SceneBatchSampler,
    SceneDataset,
    SceneKey,
    choose_images,
    collate_scenes,
    find_scenes,
    normalise_intensity,
    split_scenes,
)

# ----------------------------------------------------------------------------------------------------- scenes


def write_wild_scene(root: Path, name: str, *, size: int = 32, num_lights: int = 5, with_mask: bool = False,
                     seed: int = 1) -> Path:
    """``<name>.obj_0.data/`` in the PS-Wild layout (TIFF images, normal.tif, BRDF maps; mask.png optional)."""
    obj = render_object(size, np.random.default_rng(seed), num_lights)
    folder = root / f"{name}.obj_0.data"
    folder.mkdir(parents=True)
    for k, image in enumerate(obj["images"]):
        _write_rgb16(folder / f"{k:05d}.tif", image)
    _write_normal16(folder / "normal.tif", obj["normal"])
    _write_rgb16(folder / "baseColor.tif", np.full((size, size, 3), 0.5) * obj["mask"][..., None])
    _write_rgb16(folder / "roughness.tif", np.full((size, size, 3), 0.3))
    _write_rgb16(folder / "metal.tif", np.zeros((size, size, 3)))
    if with_mask:
        cv2.imwrite(str(folder / "mask.png"), obj["mask"].astype(np.uint8) * 255)
    return folder


def write_mix_scene(root: Path, name: str, *, size: int = 32, num_lights: int = 4, seed: int = 2) -> Path:
    """A PS-Mix style folder: PNG images, 16-bit normal.tif and a view-direction map."""
    obj = render_object(size, np.random.default_rng(seed), num_lights)
    folder = root / name
    folder.mkdir(parents=True)
    for k, image in enumerate(obj["images"]):
        _write_rgb16(folder / f"img_{k:03d}.png", image)
    _write_normal16(folder / "normal.tif", obj["normal"])
    view = np.zeros((size, size, 3), np.float32)
    view[..., 0], view[..., 2] = 0.1, np.sqrt(1 - 0.01)
    _write_normal16(folder / "view.tif", view)
    return folder


def snapshot(root: Path) -> dict[str, tuple[int, int, str]]:
    """relative path -> (size, mtime_ns, sha1) of every file under root."""
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns, hashlib.sha1(p.read_bytes()).hexdigest())
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture()
def perp_root(tmp_path: Path) -> Path:
    return write_perp_scenes(tmp_path / "perp", 3)


# ----------------------------------------------------------------------------------------------------- discovery


def test_find_scenes_classifies_each_layout(tmp_path: Path) -> None:
    root = tmp_path / "mixed"
    write_perp_scene(root, 0)
    write_wild_scene(root, "bunny")
    write_mix_scene(root, "obj_a")
    (root / "notes").mkdir()
    scenes = find_scenes(root)
    assert sorted(s.layout for s in scenes) == ["ps_mix", "ps_perp", "ps_wild"]
    assert [s.name for s in find_scenes(root, "ps_wild")] == ["bunny.obj_0"]
    mix = find_scenes(root, "ps_mix")
    assert sorted(s.name for s in mix) == ["bunny.obj_0", "obj_a"]
    # a PS-Wild folder (normal.tif next to the images) also reads as PS-Mix; a PS-Perp one (gt_normal.png) does not
    obj_a = next(s for s in mix if s.name == "obj_a")
    assert [p.name for p in obj_a.images] == [f"img_{k:03d}.png" for k in range(4)]
    assert dict(obj_a.maps)["view"].name == "view.tif"
    assert find_scenes(root / "scene_000000.data")[0].layout == "ps_perp"  # a scene folder as the root
    with pytest.raises(FileNotFoundError):
        find_scenes(tmp_path / "missing")
    with pytest.raises(ValueError, match="no"):
        find_scenes(root / "notes")
    with pytest.raises(ValueError, match="layout"):
        find_scenes(root, "cycles")


def test_split_scenes_is_seeded_and_disjoint(perp_root: Path) -> None:
    scenes = find_scenes(perp_root)
    train, val = split_scenes(scenes, 0.2, seed=1)
    assert len(val) == 1 and len(train) == 2 and not {s.name for s in val} & {s.name for s in train}
    assert split_scenes(scenes, 0.2, seed=1) == (train, val)
    assert split_scenes(scenes, 0.0) == (scenes, [])


# ----------------------------------------------------------------------------------------------------- samples


def test_perp_sample_contract(perp_root: Path) -> None:
    ds = PSPerpDataset(perp_root, image_size=16, num_images=(3, 6), seed=0)
    sample = ds[0]
    K = sample["images"].shape[0]
    assert 3 <= K <= 6
    assert sample["images"].shape == (K, 3, 16, 16) and sample["images"].dtype == torch.float32
    assert sample["mask"].shape == (1, 16, 16) and set(sample["mask"].unique().tolist()) <= {0.0, 1.0}
    assert sample["normal"].shape == (3, 16, 16)
    inside = sample["mask"][0] > 0
    norms = sample["normal"].norm(dim=0)
    assert torch.allclose(norms[inside], torch.ones(()), atol=1e-4) and (norms[~inside] == 0).all()
    assert sample["name"] == "scene_000000" and isinstance(sample["seed"], int)


def test_sample_without_augmentation_matches_files(perp_root: Path) -> None:
    ds = PSPerpDataset(perp_root, image_size=None, num_images=None, augment=False, normalisation="max")
    sample = ds[1]
    folder = perp_root / "scene_000001.data"
    gt = cv2.imread(str(folder / "gt_normal.png"), cv2.IMREAD_UNCHANGED)[..., ::-1] / 65535.0 * 2 - 1
    mask = cv2.imread(str(folder / "mask.png"), cv2.IMREAD_UNCHANGED) > 0
    assert sample["images"].shape[0] == 6  # num_images=None: every image
    assert torch.equal(sample["mask"][0] > 0, torch.from_numpy(mask))
    np.testing.assert_allclose(sample["normal"].permute(1, 2, 0).numpy()[mask], gt[mask], atol=1e-4)
    # max normalisation: the brightest masked pixel (RGB mean) of every image is 1
    peak = sample["images"].mean(dim=1).flatten(1)[:, torch.from_numpy(mask).flatten()].amax(dim=1)
    torch.testing.assert_close(peak, torch.ones(6), atol=1e-4, rtol=0)


def test_interior_crops_hide_the_outline(perp_root: Path) -> None:
    plain = PSPerpDataset(perp_root, image_size=16, num_images=4, seed=0)
    inner = PSPerpDataset(perp_root, image_size=16, num_images=4, seed=0, interior_crops=1.0)
    none = PSPerpDataset(perp_root, image_size=16, num_images=4, seed=0, interior_crops=0.0)
    for i in range(3):
        a, b, c = plain[i], inner[i], none[i]
        assert torch.equal(a["images"], c["images"]) and torch.equal(a["normal"], c["normal"])  # 0: as before
        assert b["images"].shape == a["images"].shape and b["mask"].mean() > a["mask"].mean()  # more object, less edge
        inside = b["mask"][0] > 0
        assert torch.allclose(b["normal"].norm(dim=0)[inside], torch.ones(()), atol=1e-4)
        assert torch.equal(inner[i]["images"], b["images"])  # still a pure function of the key
    with pytest.raises(ValueError, match="interior_crops"):
        SceneDataset([], interior_crops=1.5)


def test_wild_mask_from_normal_and_maps(tmp_path: Path) -> None:
    folder = write_wild_scene(tmp_path / "wild", "ball", size=24)
    ds = PSWildDataset(tmp_path / "wild", image_size=24, num_images=3, augment=False,
                       maps=("base_color", "roughness", "metal", "depth"))
    sample = ds[0]
    expected = render_object(24, np.random.default_rng(1), 5)["mask"]
    assert torch.equal(sample["mask"][0] > 0, torch.from_numpy(expected))  # no mask.png: from |n| = 1
    assert sample["base_color"].shape == (3, 24, 24) and sample["roughness"].shape == (1, 24, 24)
    assert sample["base_color_valid"] and sample["metal_valid"] and not sample["depth_valid"]
    assert float(sample["roughness"].mean()) == pytest.approx(0.3, abs=1e-3)
    assert (folder / "metal.tif").is_file() and (folder / "baseColor.tif").is_file()  # never deleted


def test_mix_view_map_follows_flips(tmp_path: Path) -> None:
    write_mix_scene(tmp_path / "mix", "obj_a")
    plain = PSMixDataset(tmp_path / "mix", num_images=4, augment=False, maps=("view",))
    ds = PSMixDataset(tmp_path / "mix", num_images=4, augment=True, maps=("view",))
    view = plain[0]["view"]
    assert plain[0]["view_valid"] and torch.allclose(view.norm(dim=0), torch.ones(()), atol=1e-4)
    xs = {round(float(ds[SceneKey(0, seed, 4)]["view"][0].mean()), 2) for seed in range(12)}
    ys = {round(float(ds[SceneKey(0, seed, 4)]["view"][1].mean()), 2) for seed in range(12)}
    assert xs | ys <= {0.1, -0.1, 0.0} and {0.1, -0.1} <= xs | ys  # x flips / moves to y under the transforms


def test_samples_are_pure_functions_of_the_key(perp_root: Path) -> None:
    ds = SceneDataset(find_scenes(perp_root), image_size=16, seed=5)
    a, b = ds[SceneKey(2, 123, 4)], ds[SceneKey(2, 123, 4)]
    assert all(torch.equal(a[k], b[k]) for k in ("images", "mask", "normal"))
    assert a["images"].shape[0] == 4
    c = ds[SceneKey(2, 124, 4)]
    assert not torch.equal(a["images"], c["images"]) or not torch.equal(a["normal"], c["normal"])
    assert torch.equal(ds[2]["images"], SceneDataset(find_scenes(perp_root), image_size=16, seed=5)[2]["images"])


def test_reading_never_touches_the_dataset_folder(tmp_path: Path) -> None:
    root = tmp_path / "data"
    write_perp_scene(root, 0)
    write_wild_scene(root, "bunny")
    write_mix_scene(root, "obj_a")
    before = snapshot(root)
    ds = SceneDataset(find_scenes(root), image_size=16, maps=("base_color", "roughness", "metal", "depth", "view"))
    for i in range(len(ds)):
        for seed in range(3):
            ds[SceneKey(i, seed, 3)]
    assert snapshot(root) == before


def test_augmented_images_and_normals_stay_consistent(perp_root: Path) -> None:
    """Lambertian scenes: after any flip/transpose, I_k = n . l'_k still holds for one light l'_k per image, so the
    images moved with the normals (the axis signs are checked by the height-field test below)."""
    ds = PSPerpDataset(perp_root, image_size=None, num_images=6, augment=True, normalisation="mean")
    for seed in range(6):
        sample = ds[SceneKey(0, seed, 6)]
        normals = sample["normal"].permute(1, 2, 0).reshape(-1, 3).double()
        for image in sample["images"].mean(dim=1).reshape(6, -1).double():
            lit = (image > 0.05 * image.max()) & (normals.norm(dim=1) > 0)
            light = torch.linalg.lstsq(normals[lit], image[lit, None]).solution
            residual = (normals[lit] @ light)[:, 0] - image[lit]
            assert float(residual.abs().max()) < 0.02 * float(image.max()), f"seed {seed}"


# ----------------------------------------------------------------------------------------------------- augment


@pytest.mark.parametrize("code", range(8))
def test_dihedral_normals_match_transformed_geometry(code: int) -> None:
    """Normals moved with Dihedral.apply_normals equal the normals of the moved height field."""
    flip = Dihedral(bool(code & 4), bool(code & 2), bool(code & 1))
    S = 48
    c = np.arange(S, dtype=np.float64) - S / 2 + 0.5
    x, y = np.meshgrid(c, -c)  # pixel units, y up
    height = 6.0 * np.exp(-((x - 7) ** 2 + (y - 3) ** 2 / 4) / 60.0) + 0.05 * x
    gy, gx = np.gradient(height)  # d/drow, d/dcol
    normals = np.stack([-gx, gy, np.ones_like(gx)], -1)  # d/dy = -d/drow
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)

    moved_height = flip.apply_spatial(height)
    my, mx = np.gradient(moved_height)
    expected = np.stack([-mx, my, np.ones_like(mx)], -1)
    expected /= np.linalg.norm(expected, axis=-1, keepdims=True)
    np.testing.assert_allclose(flip.apply_normals(normals)[2:-2, 2:-2], expected[2:-2, 2:-2], atol=1e-9)


def test_dihedral_random_covers_the_group() -> None:
    rng = np.random.default_rng(0)
    assert len({Dihedral.random(rng) for _ in range(200)}) == 8
    assert Dihedral().is_identity


def test_normalisation_modes_and_image_choice() -> None:
    rng = np.random.default_rng(0)
    images = rng.uniform(0, 2, (3, 5, 5, 3)).astype(np.float32)
    mask = np.zeros((5, 5), bool)
    mask[1:4, 1:4] = True
    mean = normalise_intensity(images, mask, "mean")
    np.testing.assert_allclose(mean.mean(axis=3)[:, mask].mean(axis=1), 1.0, rtol=1e-5)
    np.testing.assert_allclose(normalise_intensity(images, mask, "max").mean(axis=3)[:, mask].max(axis=1), 1.0,
                               rtol=1e-5)
    with pytest.raises(ValueError):
        normalise_intensity(images, mask, "median")  # type: ignore[arg-type]
    picked = choose_images(3, 5, rng)
    assert len(picked) == 5 and set(picked.tolist()) == {0, 1, 2}
    assert len(set(choose_images(10, 4, rng).tolist())) == 4


# ----------------------------------------------------------------------------------------------------- batching


def test_sampler_shards_one_global_batch_across_ranks() -> None:
    single = list(SceneBatchSampler(10, 4, seed=3, epoch=1))
    ranks = [list(SceneBatchSampler(10, 2, seed=3, epoch=1, rank=r, world_size=2)) for r in range(2)]
    assert len(single) == 2 and all(len(r) == 2 for r in ranks)
    for b, batch in enumerate(single):
        assert ranks[0][b] + ranks[1][b] == batch
        assert len({key.num_images for key in batch}) == 1 and 3 <= batch[0].num_images <= 6
    assert list(SceneBatchSampler(10, 4, seed=3, epoch=1, start=1)) == single[1:]
    assert single != list(SceneBatchSampler(10, 4, seed=3, epoch=2))
    tiny = list(SceneBatchSampler(1, 2, seed=0))  # fewer scenes than a batch: repeated
    assert len(tiny) == 1 and [k.index for k in tiny[0]] == [0, 0] and tiny[0][0].seed != tiny[0][1].seed


def test_collate_stacks_and_names_size_mismatches(perp_root: Path) -> None:
    ds = PSPerpDataset(perp_root, image_size=16)
    batch = collate_scenes([ds[SceneKey(0, 1, 3)], ds[SceneKey(1, 2, 3)]])
    assert batch["images"].shape == (2, 3, 3, 16, 16) and batch["name"] == ["scene_000000", "scene_000001"]
    assert batch["seed"].tolist() == [1, 2]
    small = PSPerpDataset(perp_root, image_size=8)
    with pytest.raises(ValueError, match="image_size"):
        collate_scenes([ds[SceneKey(0, 1, 3)], small[SceneKey(1, 2, 3)]])

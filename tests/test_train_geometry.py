"""The geometry pretraining task: it trains, resumes on the same curve, exports a backbone that GeoUniPS loads frozen;
the depth loss is affine-invariant; the renderer's sensor model; the ablation table reads finished and unfinished
runs."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from helpers import preserved_global_state, write_perp_scenes

from geoprior.checkpoint import read_state_dict
from geoprior.cli.train import config_from_args, register
from geoprior.models import GeoUniPS
from geoprior.train import GeometryPretrainer, TrainConfig, get_task, list_tasks, train
from geoprior.train.geometry_task import affine_invariant_depth_loss, backbone_state
from geoprior.train.table4 import evaluate_runs, format_table, load_run


def geometry_config(data: Path, out: Path, **overrides) -> TrainConfig:
    base: dict = {"task": "geometry", "data": (str(data),), "out": str(out), "preset": "micro", "image_size": 32,
                  "batch_size": 2, "steps": 3, "log_every": 1, "ckpt_every": 1, "val_every": 3,
                  "val_fraction": 0.25, "num_images": (1, 3), "progress": False, "seed": 3, "num_threads": 1,
                  "lr": 1e-3}
    base.update(overrides)
    return TrainConfig(**base)


@pytest.fixture(scope="module")
def data_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_perp_scenes(tmp_path_factory.mktemp("geometry_data"), 4)


@pytest.fixture(scope="module")
def pretrained(data_root: Path, tmp_path_factory: pytest.TempPathFactory):
    with preserved_global_state():
        return train(geometry_config(data_root, tmp_path_factory.mktemp("runs") / "pre"))


def test_tasks_are_registered_and_unknown_ones_are_named() -> None:
    assert {"ps", "geometry"} <= set(list_tasks())
    with pytest.raises(ValueError, match="unknown training task 'nope'.*geometry"):
        get_task("nope")


def test_pretrainer_predicts_unit_normals_and_depth_per_image() -> None:
    torch.manual_seed(0)
    model = GeometryPretrainer("micro")
    out = model(torch.rand(2, 3, 3, 32, 32), torch.ones(2, 1, 32, 32))
    assert out["normal"].shape == (2, 3, 3, 32, 32) and out["depth"].shape == (2, 3, 1, 32, 32)
    torch.testing.assert_close(out["normal"].norm(dim=2), torch.ones(2, 3, 32, 32))
    with pytest.raises(ValueError, match="geometry branch"):
        GeometryPretrainer("demo_light_only")


def test_depth_loss_ignores_scale_and_shift_but_not_shape() -> None:
    torch.manual_seed(0)
    depth = torch.rand(2, 3, 1, 8, 8) + 1.0
    mask = (torch.rand(2, 3, 1, 8, 8) > 0.3).float()
    assert affine_invariant_depth_loss(3.0 * depth - 7.0, depth, mask) < 1e-5
    assert affine_invariant_depth_loss(depth.flip(-1), depth, mask) > 0.1
    outside = depth + 100.0 * (1 - mask)  # values outside the mask do not count
    assert affine_invariant_depth_loss(outside, depth, mask) < 1e-5


def test_geometry_run_learns_and_writes_its_files(pretrained) -> None:
    run = pretrained.run_dir
    assert {"config.json", "metrics.jsonl", "model.safetensors", "backbone.safetensors"} <= {
        p.name for p in run.iterdir()}
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == [1, 2, 3]
    assert {"loss_normal", "loss_depth"} <= set(records[0])
    # measured 2026-12-21: 123.94 deg after 3 steps from random weights (the averaged normals of a barely trained
    # pretrainer point away from the camera); band +-8 deg
    assert records[-1]["val_mae"] == pytest.approx(123.94, abs=8.0)
    torch.testing.assert_close(torch.tensor(records[0]["loss"]),
                               torch.tensor(records[0]["loss_normal"] + records[0]["loss_depth"]))
    before = GeometryPretrainer("micro").geometry.backbone.state_dict()
    trained = pretrained.model.geometry.backbone.state_dict()
    assert any(not torch.equal(before[k], trained[k]) for k in before)  # the backbone itself was trained


def test_geometry_run_resumes_on_the_same_curve(data_root: Path, pretrained, tmp_path: Path) -> None:
    with preserved_global_state():
        train(geometry_config(data_root, tmp_path / "pre", steps=2))
        resumed = train(geometry_config(data_root, tmp_path / "pre", steps=3, resume=True))
    full = [json.loads(line) for line in (pretrained.run_dir / "metrics.jsonl").read_text().splitlines()]
    again = [json.loads(line) for line in (tmp_path / "pre" / "metrics.jsonl").read_text().splitlines()]
    assert [r["loss"] for r in again] == [r["loss"] for r in full]
    assert resumed.step == 3
    with pytest.raises(ValueError, match="task"):  # a geometry checkpoint cannot continue as a PS run
        train(geometry_config(data_root, tmp_path / "pre", task="ps", steps=4, resume=True))


def test_backbone_loads_frozen_into_a_dual_model_and_stays_fixed(data_root: Path, pretrained, tmp_path: Path) -> None:
    backbone = pretrained.run_dir / "backbone.safetensors"
    file = read_state_dict(backbone)
    assert "aggregator.camera_token" in file and any(k.startswith("geometry_task.") for k in file)
    assert set(file) == set(backbone_state(pretrained.model))
    cfg = TrainConfig(data=(str(data_root),), out=str(tmp_path / "ps"), preset="micro", image_size=32, batch_size=2,
                      pixel_samples=64, steps=2, log_every=1, ckpt_every=1, val_every=0, num_images=(1, 3),
                      progress=False, seed=1, num_threads=1, init=str(backbone))
    with preserved_global_state():
        result = train(cfg)
    model: GeoUniPS = result.model  # type: ignore[assignment]
    assert not any(p.requires_grad for p in model.geometry.backbone.parameters())
    for k, v in model.geometry.backbone.state_dict().items():
        torch.testing.assert_close(v, file[f"aggregator.{k}"], rtol=0, atol=0)
    assert any(p.requires_grad for p in model.geometry.projector.parameters())


def test_init_projector_starts_the_projector_from_the_pretrained_one(pretrained, tmp_path: Path) -> None:
    from geoprior.checkpoint import CheckpointError, save_safetensors
    from geoprior.models import get_config
    from geoprior.train import load_init

    backbone = pretrained.run_dir / "backbone.safetensors"
    file = read_state_dict(backbone)
    prefix = "geometry_task.projector."
    default, with_projector = GeoUniPS(get_config("micro")), GeoUniPS(get_config("micro"))
    load_init(default, backbone)
    load_init(with_projector, backbone, projector=True)
    for k, v in with_projector.geometry.projector.state_dict().items():
        torch.testing.assert_close(v, file[prefix + k], rtol=0, atol=0)
    assert any(not torch.equal(v, file[prefix + k]) for k, v in default.geometry.projector.state_dict().items())
    assert any(p.requires_grad for p in with_projector.geometry.projector.parameters())
    bare = tmp_path / "vggt_only.safetensors"  # a backbone file without the task's projector
    save_safetensors({k: v for k, v in file.items() if not k.startswith("geometry_task.")}, bare)
    with pytest.raises(CheckpointError, match="no 'geometry_task.projector"):
        load_init(GeoUniPS(get_config("micro")), bare, projector=True)
    whole = tmp_path / "whole.safetensors"
    save_safetensors(dict(default.state_dict()), whole)
    with pytest.raises(CheckpointError, match="init_projector needs"):
        load_init(GeoUniPS(get_config("micro")), whole, projector=True)
    torch.save({"model": dict(default.state_dict())}, tmp_path / "other.pt")  # a .pt file is never a backbone file
    with pytest.raises(CheckpointError, match="not a .pt file"):
        load_init(GeoUniPS(get_config("micro")), tmp_path / "other.pt", projector=True)


def test_a_checkpoint_from_before_a_new_setting_resumes_with_its_default(tmp_path: Path) -> None:
    import dataclasses

    from geoprior.train.settings import check_resume_config

    cfg = TrainConfig(data=("d",), out=str(tmp_path), preset="micro", init="b.safetensors")
    old = {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(cfg).items()
           if k not in ("task", "init_projector")}  # written before tasks and init_projector existed
    check_resume_config(old, cfg, tmp_path)  # no error: the old run was a PS run without a projector init
    with pytest.raises(ValueError, match="init_projector: False -> True"):
        check_resume_config(old, dataclasses.replace(cfg, init_projector=True), tmp_path)
    with pytest.raises(ValueError, match="task: 'ps' -> 'geometry'"):
        check_resume_config(old, dataclasses.replace(cfg, task="geometry"), tmp_path)


def test_cli_passes_the_task(tmp_path: Path) -> None:
    import argparse

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    args = parser.parse_args(["train", "--task", "geometry", "--data", "d", "--out", str(tmp_path)])
    assert config_from_args(args).task == "geometry"
    assert config_from_args(parser.parse_args(["train", "--data", "d", "--out", "o"])).task == "ps"
    assert not config_from_args(parser.parse_args(["train", "--data", "d", "--out", "o"])).init_projector
    assert config_from_args(parser.parse_args(["train", "--data", "d", "--out", "o", "--init", "b.safetensors",
                                               "--init-projector"])).init_projector


def test_ablation_table_reads_finished_and_unfinished_runs(data_root: Path, pretrained, tmp_path: Path) -> None:
    cfg = TrainConfig(data=(str(data_root),), out=str(tmp_path / "ps"), preset="micro", image_size=32, batch_size=2,
                      pixel_samples=64, steps=1, ckpt_every=1, val_every=0, num_images=(1, 3), progress=False,
                      seed=2, num_threads=1)
    with preserved_global_state():
        done = train(cfg)
    (tmp_path / "part").mkdir()
    (tmp_path / "part" / "config.json").write_text((tmp_path / "ps" / "config.json").read_text())
    (tmp_path / "part" / "checkpoints").mkdir()
    (tmp_path / "ps" / "checkpoints" / "last.pt").rename(tmp_path / "part" / "checkpoints" / "last.pt")
    model, _, note = load_run(tmp_path / "part")
    assert note == "step 1 of 1"
    for k, v in done.model.state_dict().items():
        torch.testing.assert_close(model.state_dict()[k], v)
    result = evaluate_runs([data_root], [("final", tmp_path / "ps"), ("partial", tmp_path / "part"),
                                          ("missing", tmp_path / "none")], [1, 2])
    final, partial = result["runs"]["final"]["mean"], result["runs"]["partial"]["mean"]
    assert set(final) == {"K=1", "K=2"} and final == pytest.approx(partial)
    # measured 2026-12-21: K=1 51.62, K=2 51.98 deg (one PS step from random weights, seed 2); band +-5 deg
    assert final["K=1"] == pytest.approx(51.62, abs=5.0) and final["K=2"] == pytest.approx(51.98, abs=5.0)
    assert result["runs"]["missing"]["note"].startswith("not available")
    table = format_table(result)
    assert "| **final** |" in table and "K=2" in table and "step 1 of 1" in table


def test_sensor_model_quantises_adds_noise_and_softens_the_mask(tmp_path: Path) -> None:
    from geoprior.render import RenderConfig, RenderResult, sample_scene, scene_rng, write_scene
    from geoprior.render.sensor import SensorModel, apply_sensor

    mask = np.zeros((16, 16), bool)
    mask[4:12, 4:12] = True
    images = np.full((2, 16, 16, 3), 0.5, np.float32)
    sensor = SensorModel(shot=1e-3, read=1e-3, bits=8, mask_blur=1.0, noise_seed=5)
    out, soft = apply_sensor(images, mask, sensor)
    assert out.dtype == np.uint8 and out.std() > 0
    assert abs(out.mean() / 255 - 0.5) < 0.01
    np.testing.assert_array_equal(out, apply_sensor(images, mask, sensor)[0])  # seeded
    assert (soft[mask] == 255).all() and 0 < soft[3, 8] < 255 and soft[0, 0] == 0
    with pytest.raises(ValueError, match="bits"):
        SensorModel(0, 0, 12, 0, 0)

    config = RenderConfig(size=16, num_images=2, spp=1, sensor=True)
    spec = sample_scene(scene_rng(0, 0), config)
    assert spec.meta["sensor"]["bits"] in (8, 16)
    plain = sample_scene(scene_rng(0, 0), RenderConfig(size=16, num_images=2, spp=1))
    assert plain.camera == spec.camera and plain.lights == spec.lights  # the sensor draw comes last
    normals = np.zeros((16, 16, 3), np.float32)
    normals[mask] = (0, 0, 1)
    folder = write_scene(tmp_path, 0, spec, RenderResult(images, normals, mask, mask.astype(np.float32)), seed=0)
    stored = cv2.imread(str(folder / "L00.png"), cv2.IMREAD_UNCHANGED)
    assert stored.dtype == (np.uint8 if spec.meta["sensor"]["bits"] == 8 else np.uint16)
    assert json.loads((folder / "scene.json").read_text())["sensor"] == spec.meta["sensor"]
    assert len(np.unique(cv2.imread(str(folder / "mask.png"), cv2.IMREAD_UNCHANGED))) > 2


def test_a_sidecar_can_ask_for_the_scalable_tiled_mode(tmp_path: Path) -> None:
    from geoprior.config import InferenceDefaults
    from geoprior.predict import Predictor

    defaults = InferenceDefaults.from_sidecar({"inference": {"max_res": 512, "tile_size": 64, "scalable": True}})
    assert defaults == InferenceDefaults(512, 64, True)
    assert not InferenceDefaults.from_sidecar({"inference": {"max_res": 64, "tile_size": 64}}).scalable
    model = GeoUniPS.from_preset("micro")
    model.inference_defaults = defaults
    predictor = Predictor(model)
    assert predictor.scalable and predictor.tile_size == 64 and predictor.max_res == 512
    assert predictor.pixel_samples == 10000  # the official chunk unless the sidecar names one
    chunked = InferenceDefaults.from_sidecar({"inference": {"max_res": 512, "tile_size": 64, "pixel_samples": 1024}})
    model.inference_defaults = chunked
    assert Predictor(model).pixel_samples == 1024 and Predictor(model, pixel_samples=77).pixel_samples == 77
    with pytest.raises(ValueError, match="pixel_samples"):
        Predictor(model, pixel_samples=0)


def test_ablation_reads_shipped_weights_with_their_sidecar(tmp_path: Path) -> None:
    from geoprior.checkpoint import save_safetensors

    torch.manual_seed(0)
    weights = save_safetensors(GeoUniPS.from_preset("micro"), tmp_path / "demo.safetensors")
    with pytest.raises(ValueError, match="names no \"preset\""):  # neither in its header nor in a sidecar
        load_run(weights)
    weights.with_suffix(".json").write_text(json.dumps({"preset": "micro", "inference": {"max_res": 48}}))
    model, cfg, note = load_run(weights)
    assert cfg.image_size == 48 and note == "shipped demo.safetensors" and isinstance(model, GeoUniPS)
    scalable = {"preset": "micro", "inference": {"max_res": 512, "tile_size": 32, "scalable": True}}
    weights.with_suffix(".json").write_text(json.dumps(scalable))
    assert load_run(weights)[1].image_size == 32  # trained on 32² tiles: scored at 32², not at the 512² cap
    from geoprior.models.sidecar import settings_metadata

    (tmp_path / "carried").mkdir()
    carried = save_safetensors(GeoUniPS.from_preset("micro"), tmp_path / "carried" / "w.safetensors",
                               metadata=settings_metadata({"preset": "micro", "inference": {"tile_size": 40}}))
    assert load_run(carried)[1].image_size == 40  # the settings in the file's header, no sidecar (issue 35)


def _ddp_worker(rank: int, port: int, data: str, out: str, results: str) -> None:
    import os

    import torch.distributed as dist

    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE="2", MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    torch.set_num_threads(1)
    dist.init_process_group("gloo")
    result = train(geometry_config(Path(data), Path(out), batch_size=1, steps=2, val_every=0, val_fraction=0.0))
    torch.save(result.model.state_dict(), Path(results) / f"params_{rank}.pt")
    dist.destroy_process_group()


def test_geometry_task_trains_under_ddp(data_root: Path, tmp_path: Path) -> None:
    from helpers import free_port, start_ranks

    results = tmp_path / "results"
    results.mkdir()
    start_ranks(_ddp_worker, (free_port(), str(data_root), str(tmp_path / "ddp"), str(results)))
    params = [torch.load(results / f"params_{r}.pt", weights_only=True) for r in range(2)]
    assert all(torch.equal(params[0][k], params[1][k]) for k in params[0])  # averaged gradients: no drift
    torch.manual_seed(3)
    fresh = GeometryPretrainer("micro").state_dict()
    assert any(not torch.equal(fresh[k], params[0][k]) for k in fresh)
    assert (tmp_path / "ddp" / "backbone.safetensors").is_file()  # rank 0 exported the backbone
    assert len((tmp_path / "ddp" / "metrics.jsonl").read_text().splitlines()) == 2


def test_ablation_scores_a_soft_mask_only_where_the_gt_exists() -> None:
    from geoprior.io.objects import PSObject
    from geoprior.train.table4 import _object_with_gt_mask

    gt = np.zeros((8, 8, 3), np.float32)
    gt[2:6, 2:6, 2] = 1.0  # the object: GT normals on a 4 x 4 square
    halo = np.zeros((8, 8), bool)
    halo[1:7, 1:7] = True  # a blurred mask file reaches one pixel further, onto the background
    obj = PSObject("scene", np.ones((2, 8, 8, 3), np.float32), mask=halo, normal_gt=gt)
    tight = _object_with_gt_mask(obj)
    assert tight.mask.sum() == 16 and (tight.mask == (gt[..., 2] > 0)).all() and obj.mask.sum() == 36
    assert _object_with_gt_mask(PSObject("no mask", obj.images, normal_gt=gt)).mask.sum() == 16
    with pytest.raises(ValueError, match="needs GT normals"):
        _object_with_gt_mask(PSObject("no gt", obj.images, mask=halo))


def test_ablation_has_a_calibrated_least_squares_row(tmp_path: Path) -> None:
    from geoprior.eval import mean_angular_error, woodham
    from geoprior.io import read_object
    from geoprior.io.normal_maps import write_normal_png
    from geoprior.render.blob import render_blob, write_diligent

    scene = render_blob(size=32, num_lights=8, seed=3)
    write_diligent(scene, tmp_path / "lit" / "blobPNG")
    result = evaluate_runs([tmp_path / "lit"], [("least squares", "woodham")], [1, 4, 8])
    row = result["runs"]["least squares"]
    assert set(row["mean"]) == {"K=4", "K=8"} and "Woodham" in row["note"]  # no cell below three lights
    obj = read_object(tmp_path / "lit" / "blobPNG")  # as stored: 16-bit images, 8-bit GT normals
    direct = woodham(obj.images, obj.light_dirs, obj.mask, obj.light_intensities)
    assert row["mean"]["K=8"] == pytest.approx(float(mean_angular_error(direct, obj.normal_gt, obj.mask)), abs=1e-4)
    assert row["mean"]["K=8"] < 8 and row["mean"]["K=4"] > row["mean"]["K=8"] - 1
    dark = tmp_path / "uncalibrated" / "blob.data"  # the same scene as a plain object folder: no lights
    dark.mkdir(parents=True)
    for k, image in enumerate(obj.images):
        cv2.imwrite(str(dark / f"L{k:02d}.png"), np.rint(image[..., ::-1] * 65535).astype(np.uint16))
    write_normal_png(dark / "gt_normal.png", obj.normal_gt, 16, mask=obj.mask)
    with pytest.raises(RuntimeError, match="no light directions"):
        evaluate_runs([dark.parent], [("least squares", "woodham")], [4])

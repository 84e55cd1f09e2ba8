"""geoprior.train: loss, schedule, optimiser set-up, the training step and a tiny end-to-end run (micro preset)."""
from __future__ import annotations

import argparse
import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import preserved_global_state, tiny_config, write_perp_scenes

from geoprior.cli.train import config_from_args, register
from geoprior.data import PSPerpDataset, SceneBatchSampler, collate_scenes
from geoprior.models import GeoUniPS
from geoprior.train import (
    CHECKPOINT_FORMAT,
    TrainConfig,
    TrainingStep,
    WarmupStepDecay,
    apply_freeze,
    build_model,
    build_optimizer,
    build_scheduler,
    gather_targets,
    normal_mse_loss,
    sample_pixels,
    train,
)


@pytest.fixture(autouse=True, scope="module")
def one_thread() -> Iterator[None]:
    """Two shared cores: one intra-op thread is faster and far steadier than two."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def data_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_perp_scenes(tmp_path_factory.mktemp("train_data"), 5)


@pytest.fixture(scope="module")
def finished_run(data_root: Path, tmp_path_factory: pytest.TempPathFactory):
    out = tmp_path_factory.mktemp("runs") / "run"
    with preserved_global_state():
        result = train(tiny_config(data_root, out))
    return result


# ----------------------------------------------------------------------------------------------------- pieces


def test_loss_sums_both_scales() -> None:
    gen = torch.Generator().manual_seed(0)
    target = torch.nn.functional.normalize(torch.randn(2, 5, 3, generator=gen), dim=-1)
    base, fine = torch.randn(2, 5, 3, generator=gen), torch.randn(2, 5, 3, generator=gen)
    total, parts = normal_mse_loss({"base": base, "normal": fine, "fine_raw": fine}, target)
    expected = ((base - target) ** 2).mean() + ((fine - target) ** 2).mean()
    torch.testing.assert_close(total, expected)
    assert sorted(parts) == ["base", "normal"]
    single, parts = normal_mse_loss({"normal": fine}, target)  # single-scale decoder
    assert list(parts) == ["normal"] and torch.allclose(single, ((fine - target) ** 2).mean())
    with pytest.raises(ValueError, match="target"):
        normal_mse_loss({"normal": fine[:, :4]}, target)
    with pytest.raises(KeyError):
        normal_mse_loss({"fine_raw": fine}, target)


def test_schedule_warms_up_over_one_epoch_then_decays_every_ten() -> None:
    rule = WarmupStepDecay(warmup_steps=4, decay_steps=40, gamma=0.8)
    assert [rule(i) for i in range(5)] == [0.25, 0.5, 0.75, 1.0, 1.0]
    assert rule(39) == 1.0 and rule(40) == pytest.approx(0.8) and rule(85) == pytest.approx(0.64)
    model = torch.nn.Linear(2, 2)
    cfg = TrainConfig(data=("x",), lr=1e-4)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = build_scheduler(opt, cfg, steps_per_epoch=4)
    lrs = []
    for _ in range(44):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert lrs[0] == pytest.approx(2.5e-5) and lrs[3] == pytest.approx(1e-4) and lrs[40] == pytest.approx(8e-5)
    assert opt.param_groups[0]["weight_decay"] == 0.05


def test_optimizer_holds_only_trainable_parameters() -> None:
    model = GeoUniPS.from_preset("micro")
    opt = build_optimizer(model, TrainConfig(data=("x",)))
    held = {id(p) for group in opt.param_groups for p in group["params"]}
    assert held == {id(p) for p in model.parameters() if p.requires_grad}
    assert not any(id(p) in held for p in model.geometry.backbone.parameters())
    frozen = apply_freeze(model, ["encoder"])
    assert len(frozen) == 2 and all(not p.requires_grad for p in model.light.parameters())
    assert {id(p) for g in build_optimizer(model, TrainConfig(data=("x",))).param_groups for p in g["params"]} == \
        {id(p) for p in model.decoder.parameters()}
    with pytest.raises(ValueError, match="no submodule"):
        apply_freeze(model, ["lights"])
    with pytest.raises(ValueError, match="no trainable"):
        apply_freeze(model, ["decoder"])


def test_sample_pixels_and_targets() -> None:
    mask = torch.zeros(6, 6)
    mask[1:4, 2:5] = 1
    gen = torch.Generator().manual_seed(0)
    ids = sample_pixels(mask, 5, gen)
    assert len(set(ids.tolist())) == 5 and bool((mask.flatten()[ids] > 0).all())
    many = sample_pixels(mask, 20, gen)  # more than the 9 masked pixels: with replacement
    assert len(many) == 20 and set(many.tolist()) <= set(torch.nonzero(mask.flatten())[:, 0].tolist())
    normal = torch.arange(2 * 3 * 36, dtype=torch.float32).view(2, 3, 6, 6)
    pix = torch.tensor([[0, 7, 35], [1, 2, 3]])
    got = gather_targets(normal, pix)
    assert got.shape == (2, 3, 3) and torch.equal(got[1, 2], normal[1, :, 0, 3]) and torch.equal(got[0, 1],
                                                                                                 normal[0, :, 1, 1])


def test_training_step_reaches_every_trainable_weight_and_no_frozen_one(data_root: Path) -> None:
    torch.manual_seed(0)
    model = build_model(TrainConfig(data=("x",), preset="micro", dropout=0.0))
    ds = PSPerpDataset(data_root, image_size=32, seed=0)
    batch = collate_scenes([ds[k] for k in next(iter(SceneBatchSampler(len(ds), 2, seed=0)))])
    gen = torch.Generator().manual_seed(1)
    ids = torch.stack([sample_pixels(batch["mask"][g, 0], 64, gen) for g in range(2)])
    step = TrainingStep(model).train()
    assert not model.geometry.backbone.training  # the frozen backbone stays in eval mode
    out = step(batch["images"], batch["mask"], ids)
    assert out["base"].shape == out["normal"].shape == (2, 64, 3)
    loss, _ = normal_mse_loss(out, gather_targets(batch["normal"], ids))
    loss.backward()
    assert all(p.grad is None for p in model.geometry.backbone.parameters())
    missing = [n for n, p in model.named_parameters() if p.requires_grad and p.grad is None]
    assert not missing


# ----------------------------------------------------------------------------------------------------- runs


def test_run_writes_metrics_checkpoint_and_weights(finished_run) -> None:
    run_dir = finished_run.run_dir
    records = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == [1, 2, 3, 4]
    assert all(np.isfinite(r["loss"]) and r["loss"] == pytest.approx(r["loss_base"] + r["loss_normal"])
               for r in records)
    assert [("val_mae" in r) for r in records] == [False, True, False, True]
    # seed 7: measured 51.8 -> 47.0 deg (steps 2, 4); other seeds land far away (8: 80.3, 9: 104.0 at step 4),
    # so the band (twice the step-to-step change) pins this run without depending on float summation order
    assert records[1]["val_mae"] == pytest.approx(51.8, abs=10)
    assert records[-1]["val_mae"] == pytest.approx(47.0, abs=10)
    assert 3 <= records[0]["num_images"] <= 6
    assert records[0]["lr"] < records[1]["lr"] == pytest.approx(1e-4)  # warm-up over the 2-step epoch
    ckpt = torch.load(run_dir / "checkpoints" / "last.pt", map_location="cpu", weights_only=True)
    assert ckpt["format"] == CHECKPOINT_FORMAT and ckpt["step"] == 4
    assert {"model", "optimizer", "scheduler", "rng", "config"} <= set(ckpt)
    assert not any(k.startswith("aggregator.") for k in ckpt["model"])  # frozen backbone not duplicated
    assert any(k.startswith("light_aggregator.") for k in ckpt["model"])
    reloaded = GeoUniPS.from_pretrained(run_dir / "model.safetensors", "micro")
    for (name, a), b in zip(finished_run.model.state_dict().items(), reloaded.state_dict().values()):
        assert torch.equal(a, b), name
    assert json.loads((run_dir / "config.json").read_text())["preset"] == "micro"


def test_frozen_backbone_unchanged_by_training(finished_run) -> None:
    with preserved_global_state():
        torch.manual_seed(7)  # train() seeds with cfg.seed before building the model
        fresh = build_model(TrainConfig(data=("x",), preset="micro"))
    for a, b in zip(fresh.geometry.backbone.parameters(), finished_run.model.geometry.backbone.parameters()):
        assert torch.equal(a, b)
    assert not all(torch.equal(a, b) for a, b in zip(fresh.decoder.parameters(),
                                                     finished_run.model.decoder.parameters()))


def test_existing_run_needs_resume(finished_run, data_root: Path) -> None:
    with pytest.raises(FileExistsError, match="resume"):
        train(tiny_config(data_root, finished_run.run_dir))


def test_init_from_weights_with_frozen_encoder(finished_run, data_root: Path, tmp_path: Path) -> None:
    with preserved_global_state():
        result = train(tiny_config(data_root, tmp_path / "ft", init=str(finished_run.run_dir / "model.safetensors"),
                                   freeze=("encoder",), steps=1, val_every=0))
    before, after = finished_run.model.state_dict(), result.model.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before if not k.startswith(("glc_", "regressor",
                                                                                     "img_embedding")))
    assert not all(torch.equal(before[k], after[k]) for k in before if k.startswith("regressor."))
    with pytest.raises(FileNotFoundError):
        train(tiny_config(data_root, tmp_path / "bad", init=str(tmp_path / "nope.safetensors")))


def test_cli_maps_flags_onto_the_config(tmp_path: Path) -> None:
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    args = parser.parse_args(["train", "--data", "a", "--data", "b", "--preset", "micro", "--out", str(tmp_path),
                              "--steps", "5", "--resume", "--num-images", "4-5", "--freeze", "encoder,decoder",
                              "--ckpt-every", "3", "--init", "w.safetensors", "--seed", "9", "--image-size", "64"])
    cfg = config_from_args(args)
    assert cfg.data == ("a", "b") and cfg.steps == 5 and cfg.resume and cfg.num_images == (4, 5)
    assert cfg.freeze == ("encoder", "decoder") and cfg.ckpt_every == 3 and cfg.init == "w.safetensors"
    assert cfg.seed == 9 and cfg.image_size == 64 and args.func.__name__ == "_cmd_train"
    defaults = config_from_args(parser.parse_args(["train", "--data", "a", "--out", "o"]))
    assert (defaults.lr, defaults.weight_decay, defaults.batch_size, defaults.pixel_samples) == (1e-4, 0.05, 2, 2048)
    assert defaults.num_images == (3, 6) and defaults.preset == "paper" and defaults.val_pixel_samples == 10000
    with pytest.raises(SystemExit):
        parser.parse_args(["train", "--data", "a", "--out", "o", "--num-images", "6-3"])


def test_resume_drops_records_past_the_checkpoint_and_checks_settings(finished_run, data_root: Path,
                                                                      tmp_path: Path) -> None:
    import shutil

    run = tmp_path / "copy"
    shutil.copytree(finished_run.run_dir, run)
    metrics = run / "metrics.jsonl"
    logged = metrics.read_text()
    metrics.write_text(logged + json.dumps({"step": 5, "loss": 1.0}) + "\n" + '{"step": 6, "lo')  # killed mid-line
    with pytest.raises(ValueError, match="seed"):
        train(tiny_config(data_root, run, resume=True, seed=8))
    with preserved_global_state():
        result = train(tiny_config(data_root, run, resume=True))  # checkpoint at the last step: nothing to do
    assert result.step == 4 and result.history == [] and metrics.read_text() == logged


def test_continuing_a_finished_run_keeps_its_weights_and_records_the_new_settings(
        finished_run, data_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import shutil

    from geoprior.train import engine
    from geoprior.train.table4 import load_run

    run = tmp_path / "copy"
    shutil.copytree(finished_run.run_dir, run)
    step4 = (run / "model.safetensors").read_bytes()

    def killed(_run) -> None:
        raise KeyboardInterrupt  # the continuation is stopped before its first new step

    monkeypatch.setattr(engine, "_run_steps", killed)
    with preserved_global_state(), pytest.raises(KeyboardInterrupt):
        train(tiny_config(data_root, run, resume=True, steps=6))
    assert not (run / "model.safetensors").exists()  # nothing stale for a reader of the run to take as final
    assert (run / "model_step4.safetensors").read_bytes() == step4
    assert json.loads((run / "config.json").read_text())["steps"] == 6
    assert load_run(run)[2] == "step 4 of 6"  # read from the checkpoint, as an unfinished run
    monkeypatch.undo()
    with preserved_global_state():
        result = train(tiny_config(data_root, run, resume=True, steps=6))
    assert result.step == 6 and (run / "model_step4.safetensors").read_bytes() == step4
    assert (run / "model.safetensors").read_bytes() != step4 and load_run(run)[2] == "final"


"""What a training step will cost, said before the first one: peak tensor bytes, the meta-device estimate against
a real step, the working-resolution warning and the ``geoprior train`` lines."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch
from helpers import preserved_global_state, run_cli, write_perp_scenes

import geoprior.train.cost
from geoprior.cli import build_parser
from geoprior.train import TrainConfig, TrainingStep, build_model
from geoprior.train.cost import estimate_step_memory, peak_bytes, resolution_warning, training_image_size

MB = 1000 * 1000


def test_peak_bytes_counts_storages_until_they_are_freed() -> None:
    def step() -> None:
        a = torch.empty(1000, 1000, device="meta")  # 4 MB
        b = a * 2  # 8 MB held
        del b  # 4 MB
        c = a + 1  # 8 MB
        c.view(-1).add_(1)  # a view and an in-place op: no new storage
        d = torch.empty(2000, 1000, device="meta")  # 16 MB held: the peak
        del a, c, d

    assert peak_bytes(step) == 16 * MB


def test_meta_estimate_matches_a_real_step_and_leaves_the_rng_alone() -> None:
    cfg = TrainConfig(data=("unused",), preset="micro", batch_size=1, num_images=(3, 3), pixel_samples=64,
                      dropout=0.0)
    state = torch.get_rng_state()
    estimate = estimate_step_memory(cfg, 32)
    assert torch.equal(torch.get_rng_state(), state)
    model = build_model(cfg)
    assert estimate.weights == sum(p.numel() * 4 for p in model.parameters()) + sum(
        b.numel() * b.element_size() for b in model.buffers())
    assert estimate.optimizer == 2 * 4 * sum(p.numel() for p in model.parameters() if p.requires_grad)
    assert estimate.optimizer < 2 * estimate.weights  # the geometry backbone is frozen: no moments for it
    net = TrainingStep(model).train()

    def real_step() -> None:  # the same step on real CPU tensors, counted the same way
        images, mask = torch.rand(1, 3, 3, 32, 32), torch.ones(1, 1, 32, 32)
        ids, target = torch.randint(0, 32 * 32, (1, 64)), torch.rand(1, 64, 3)
        out = net(images, mask, ids)
        sum(torch.nn.functional.mse_loss(out[k], target) for k in ("base", "normal")).backward()

    with preserved_global_state():
        real = peak_bytes(real_step)
    assert real > 5 * MB
    assert estimate.activations == pytest.approx(real, rel=0.1)
    assert estimate.total == estimate.weights + estimate.optimizer + estimate.activations


def test_geometry_task_estimate_is_its_own_step_not_a_ps_step() -> None:
    from geoprior.train import GeometryPretrainer

    cfg = TrainConfig(data=("unused",), task="geometry", preset="micro", batch_size=1, num_images=(3, 3),
                      pixel_samples=4096, dropout=0.0)
    estimate = estimate_step_memory(cfg, 32)
    with preserved_global_state():
        model = GeometryPretrainer("micro").train()
    assert estimate.weights == sum(t.numel() * t.element_size() for t in (*model.parameters(), *model.buffers()))
    assert estimate.optimizer == 2 * 4 * sum(p.numel() for p in model.parameters() if p.requires_grad)

    def real_step() -> None:  # the pretrainer's forward and backward on real CPU tensors
        out = model(torch.rand(1, 3, 3, 32, 32), torch.ones(1, 1, 32, 32))
        sum(o.square().mean() for o in out.values()).backward()

    with preserved_global_state():
        real = peak_bytes(real_step)
    assert estimate.activations == pytest.approx(real, rel=0.1)
    # the decoder's pixel samples play no part in a geometry step
    assert estimate_step_memory(dataclasses.replace(cfg, pixel_samples=64), 32) == estimate


def test_cost_line_names_pixel_samples_only_for_a_task_that_samples_pixels(tmp_path: Path) -> None:
    from geoprior.train.cost import step_cost_report

    write_perp_scenes(tmp_path / "data", 1)
    common = dict(data=(str(tmp_path / "data"),), preset="micro", batch_size=1, num_images=(3, 3), pixel_samples=32)
    with preserved_global_state():
        _, ps_notes = step_cost_report(TrainConfig(**common), torch.device("cpu"))
        _, geo_notes = step_cost_report(TrainConfig(task="geometry", **common), torch.device("cpu"))
    assert "(ps task, batch 1, up to 3 images of 32x32, 32 pixel samples, preset micro)" in ps_notes[0]
    assert "(geometry task, batch 1, up to 3 images of 32x32, preset micro)" in geo_notes[0]


def test_resolution_warning_when_the_encoder_is_far_above_the_data() -> None:
    tiny = TrainConfig(data=("x",), preset="tiny")
    message = resolution_warning(tiny, 64)
    assert message is not None and "64x64" in message and "518x518" in message and "8.1x" in message
    assert "--preset micro" in message and "docs/demo_model.md" in message
    assert resolution_warning(tiny, 256) is None  # 2x: fine
    assert resolution_warning(TrainConfig(data=("x",), preset="micro"), 64) is None  # 112 for 64 px: fine


def test_train_cli_says_the_cost_before_the_first_step(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    data = write_perp_scenes(tmp_path / "data", 2, size=16)
    assert training_image_size(TrainConfig(data=(str(data),))) == 16  # the scenes' own size
    monkeypatch.setattr(geoprior.train.cost, "available_memory", lambda device: 2**20)  # 1 MiB free
    argv = ["train", "--data", data, "--preset", "micro", "--out", tmp_path / "run", "--steps", "1",
            "--batch-size", "1", "--num-images", "3-3", "--pixel-samples", "32", "--val-fraction", "0",
            "--workers", "0", "--threads", "1", "--no-progress"]
    with preserved_global_state():
        status, _, stderr = run_cli(capsys, *argv)
    assert status == 0, stderr
    lines = [line for line in stderr.splitlines() if line.startswith("geoprior train: ")]
    assert lines[0].startswith("geoprior train: estimated memory per step and process (ps task, batch 1, up to 3 "
                               "images of 16x16, 32 pixel samples, preset micro): ")
    assert any("encodes at 112x112" in line and "upsampled 7.0x" in line for line in lines)  # 112 / 16
    assert any("free on cpu: the run may be killed" in line for line in lines)
    assert (tmp_path / "run" / "model.safetensors").is_file()
    assert build_parser().parse_args([str(a) for a in argv] + ["--no-estimate"]).estimate is False

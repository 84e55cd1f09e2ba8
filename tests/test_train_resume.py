"""A run killed with SIGKILL and restarted with --resume logs exactly the losses of an uninterrupted run, in one
process and in two (gloo), and a resume that cannot be exact (another global batch) is refused.

Only the run to be killed is a separate process (importing geoprior costs seconds); the reference run and the resume
go through the same command line in this process.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import torch
import torch.distributed as dist
from helpers import free_port, preserved_global_state, start_ranks, write_perp_scenes
from torch.multiprocessing.spawn import ProcessExitedException

import geoprior
from geoprior.cli.train import config_from_args, register
from geoprior.distributed import Process
from geoprior.train import TrainConfig, engine, run_state, train

STEPS = 6


def _arguments(data: Path, out: Path, *extra: str) -> list[str]:
    # Decoder dropout stays on (micro preset: 0.1), so the restored torch RNG state matters.
    return ["train", "--data", str(data), "--preset", "micro", "--out", str(out), "--steps", str(STEPS),
            "--ckpt-every", "2", "--log-every", "1", "--val-every", "0", "--image-size", "32", "--pixel-samples",
            "64", "--num-images", "3-4", "--workers", "0", "--threads", "1", "--seed", "11", "--no-progress", *extra]


def _train_here(arguments: list[str]) -> None:
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    with preserved_global_state():
        train(config_from_args(parser.parse_args(arguments)))


def _env() -> dict[str, str]:
    root = str(Path(geoprior.__file__).resolve().parents[1])
    return {**os.environ, "PYTHONPATH": os.pathsep.join([root, os.environ.get("PYTHONPATH", "")])}


def _losses(run: Path) -> list[tuple[int, float]]:
    return [(r["step"], r["loss"]) for r in map(json.loads, (run / "metrics.jsonl").read_text().splitlines())]


def test_sigkill_then_resume_reproduces_the_loss_curve(tmp_path: Path) -> None:
    data = write_perp_scenes(tmp_path / "data", 4)
    reference, interrupted = tmp_path / "reference", tmp_path / "interrupted"
    _train_here(_arguments(data, reference))

    command = [sys.executable, "-m", "geoprior", *_arguments(data, interrupted)]
    proc = subprocess.Popen(command, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    checkpoint = interrupted / "checkpoints" / "last.pt"
    deadline = time.monotonic() + 240
    while not checkpoint.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL, f"the run ended before it was killed: {stderr.decode()[-2000:]}"
    assert not (interrupted / "model.safetensors").exists()
    assert len(_losses(interrupted)) < STEPS

    _train_here(_arguments(data, interrupted, "--resume"))
    expected = _losses(reference)
    assert [s for s, _ in expected] == list(range(1, STEPS + 1))
    assert _losses(interrupted) == expected  # bit-identical floats
    assert (interrupted / "model.safetensors").read_bytes() == (reference / "model.safetensors").read_bytes()


# ----------------------------------------------------------------------------------------------------- 2 processes

DDP_STEPS, KILL_AT = 4, 2


def _ddp_config(data: Path, out: Path, batch_size: int, resume: bool = False) -> TrainConfig:
    # dropout off: one process with the same global batch then computes the same function as two
    return TrainConfig(data=(str(data),), out=str(out), preset="micro", image_size=32, batch_size=batch_size,
                       pixel_samples=64, num_images=(3, 4), steps=DDP_STEPS, log_every=1, ckpt_every=KILL_AT,
                       val_every=0, dropout=0.0, seed=7, progress=False, num_threads=1, resume=resume)


def _ddp_worker(rank: int, port: int, data: str, out: str, kill_at: int, resume: bool) -> None:
    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE="2", MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    torch.set_num_threads(1)
    dist.init_process_group("gloo")
    if kill_at:
        save = engine.save_checkpoint

        def save_then_die(run: Any) -> None:
            save(run)
            if run.step == kill_at:  # both ranks, right after the checkpoint is on disk: no clean-up runs
                os.kill(os.getpid(), signal.SIGKILL)

        engine.save_checkpoint = save_then_die  # this child's copy only
    train(_ddp_config(Path(data), Path(out), batch_size=1, resume=resume))
    dist.destroy_process_group()


def _two_processes(data: Path, out: Path, *, kill_at: int = 0, resume: bool = False) -> None:
    start_ranks(_ddp_worker, (free_port(), str(data), str(out), kill_at, resume))


def test_two_process_run_killed_after_a_checkpoint_resumes_exactly(tmp_path: Path) -> None:
    """gloo, 2 x batch 1: killed after the step-2 checkpoint; resumed on 2 processes (bit-identical curve), on
    1 process x batch 2 (same global batch: same curve up to float summation order) and refused on 1 x batch 1."""
    data = write_perp_scenes(tmp_path / "data", 4)
    reference, killed = tmp_path / "reference", tmp_path / "killed"
    _two_processes(data, reference)
    with pytest.raises(ProcessExitedException) as died:
        _two_processes(data, killed, kill_at=KILL_AT)
    assert died.value.signal_name == "SIGKILL"
    assert not (killed / "model.safetensors").exists()
    assert [s for s, _ in _losses(killed)] == list(range(1, KILL_AT + 1))
    single, refused = tmp_path / "single", tmp_path / "refused"
    for copy in (single, refused):
        shutil.copytree(killed, copy)

    _two_processes(data, killed, resume=True)
    expected = _losses(reference)
    assert [s for s, _ in expected] == list(range(1, DDP_STEPS + 1))
    assert _losses(killed) == expected  # bit-identical floats
    assert (killed / "model.safetensors").read_bytes() == (reference / "model.safetensors").read_bytes()

    with preserved_global_state():
        train(_ddp_config(data, single, batch_size=2, resume=True))
        before = (refused / "checkpoints" / "last.pt").read_bytes()
        with pytest.raises(ValueError, match=r"global batch of 2 scenes .* this run has 1 .*batch_size=2"):
            train(_ddp_config(data, refused, batch_size=1, resume=True))
    assert (refused / "checkpoints" / "last.pt").read_bytes() == before
    assert [s for s, _ in _losses(refused)] == list(range(1, KILL_AT + 1))
    resumed = _losses(single)
    assert [s for s, _ in resumed] == list(range(1, DDP_STEPS + 1))
    assert resumed[:KILL_AT] == expected[:KILL_AT]
    torch.testing.assert_close(torch.tensor([v for _, v in resumed]), torch.tensor([v for _, v in expected]),
                               rtol=1e-4, atol=0)


def test_resuming_is_decided_from_what_every_rank_sees(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Rank 0 sees the checkpoint, rank 1 does not (an --out that is not shared): every rank stops with the same
    clear error instead of one resuming and one starting afresh."""
    (tmp_path / "run" / "checkpoints").mkdir(parents=True)
    (tmp_path / "run" / "checkpoints" / "last.pt").write_bytes(b"x")
    cfg = TrainConfig(data=(str(tmp_path),), out=str(tmp_path / "run"), resume=True)
    proc = Process(rank=0, world_size=2, device=torch.device("cpu"), owns_group=False)

    def gather(out: list, value: object) -> None:
        out[:] = [value, False]  # what rank 1 reports

    monkeypatch.setattr(run_state.dist, "all_gather_object", gather)
    with pytest.raises(RuntimeError, match=r"not to rank\(s\) \[1\].*shares"):
        run_state.decide_resume(cfg, proc)
    monkeypatch.setattr(run_state.dist, "all_gather_object",
                        lambda out, value: out.__setitem__(slice(None), [value] * 2))
    assert run_state.decide_resume(cfg, proc) is True
    with pytest.raises(FileExistsError, match="resume"):
        run_state.decide_resume(TrainConfig(data=(str(tmp_path),), out=str(tmp_path / "run")), proc)

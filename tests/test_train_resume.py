"""A run killed with SIGKILL and restarted with --resume logs exactly the losses of an uninterrupted run.

Only the run to be killed is a separate process (importing geoprior costs seconds); the reference run and the resume
go through the same command line in this process.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from test_train_loaders import write_perp_scenes
from test_train_loop import preserved_global_state

import geoprior
from geoprior.train import train
from geoprior.train.cli import config_from_args, register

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

    command = [sys.executable, "-m", "geoprior.train.cli", *_arguments(data, interrupted)]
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

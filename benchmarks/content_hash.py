"""Cost of the content identity (issue 32): hashing an object's images and a large checkpoint, against predict.

Cases, each printed as a row (seconds, best of --repeat, and throughput):

    images      96 16-bit 612 x 512 PNGs of noise (incompressible: the most bytes such an object can have), written
                to a temporary folder: ``input_fingerprint`` (what predict runs per object), and the same bytes
                read only, hashed with XXH3-128, BLAKE2b and SHA-256
    checkpoint  one file of --checkpoint-gb GB (default 4.8, the paper model's size) outside the repository:
                ``file_digest`` (what load_model runs once per run), sparse (no disk behind it) and, with
                --random, written with random bytes; deleted afterwards
    predict     with --predict OBJECT: ``geoprior predict OBJECT --max-images 16`` (the shipped demo model) as a
                subprocess, and the same command on the 96-image noise object, beside their fingerprints

The files are read from the page cache (they were just written or read), as on a rerun; a cold disk is slower for
the read and the hash alike.

    python benchmarks/content_hash.py
    python benchmarks/content_hash.py --random --predict /path/to/ballPNG

Not a test: pytest never collects this folder.
"""
from __future__ import annotations

import argparse
import hashlib
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from geoprior.io.digest import file_digest
from geoprior.io.objects import input_fingerprint

GB = 1e9


def _best(fn: Callable[[], object], repeat: int) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def _read_only(files: list[Path]) -> None:
    for path in files:
        path.read_bytes()


def _stdlib(files: list[Path], name: str) -> None:
    for path in files:
        with open(path, "rb") as file:
            hashlib.file_digest(file, name)


def _write_noise_object(folder: Path, count: int, shape: tuple[int, int], seed: int) -> list[Path]:
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True)
    files = []
    for k in range(count):
        path = folder / f"{k + 1:03d}.png"
        assert cv2.imwrite(str(path), rng.integers(0, 65536, (*shape, 3), dtype=np.uint16))
        files.append(path)
    (folder / "filenames.txt").write_text("".join(f"{p.name}\n" for p in files))
    return files


def _write_file(path: Path, size: int, random: bool, seed: int) -> None:
    with open(path, "wb") as file:
        if not random:
            file.truncate(size)  # sparse: reads return zeros, no disk behind them
            return
        rng = np.random.default_rng(seed)
        block = 64 << 20
        for start in range(0, size, block):
            file.write(rng.bytes(min(block, size - start)))


def _predict_s(folder: Path, out: Path) -> float:
    command = [sys.executable, "-m", "geoprior", "predict", str(folder), "-o", str(out), "--max-images", "16",
               "--overwrite"]
    start = time.perf_counter()
    subprocess.run(command, check=True, capture_output=True)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=96)
    parser.add_argument("--checkpoint-gb", type=float, default=4.8)
    parser.add_argument("--random", action="store_true", help="also hash a checkpoint-sized file of random bytes")
    parser.add_argument("--predict", type=Path, default=None, help="a real object to time predict --max-images 16 on")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--tmp", type=Path, default=None, help="folder for the temporary files (default: the system's)")
    args = parser.parse_args()

    print(f"# {platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"
          f", {time.strftime('%Y-%m-%d')}")
    print(f"# python benchmarks/content_hash.py {' '.join(sys.argv[1:])}")
    rows: list[tuple[str, float, float]] = []
    with tempfile.TemporaryDirectory(dir=args.tmp, prefix="geoprior-hash-") as tmp:
        root = Path(tmp)
        files = _write_noise_object(root / "noisePNG", args.images, (512, 612), seed=0)
        total = sum(p.stat().st_size for p in files)
        label = f"{args.images} x 16-bit 612x512 PNG ({total / GB:.2f} GB)"
        for what, fn in (("input_fingerprint (XXH3-128)", lambda: input_fingerprint(root / "noisePNG")),
                         ("read only", lambda: _read_only(files)),
                         ("BLAKE2b (hashlib)", lambda: _stdlib(files, "blake2b")),
                         ("SHA-256 (hashlib)", lambda: _stdlib(files, "sha256"))):
            rows.append((f"{label}: {what}", _best(fn, args.repeat), total))
        kinds = ["sparse"] + (["random"] if args.random else [])
        size = int(args.checkpoint_gb * GB)
        for kind in kinds:
            path = root / f"{kind}.safetensors"
            _write_file(path, size, kind == "random", seed=1)
            rows.append((f"{size / GB:.1f} GB {kind} file: file_digest (XXH3-128)",
                         _best(lambda: file_digest(path), args.repeat), size))
            if kind == "random":
                rows.append((f"{size / GB:.1f} GB {kind} file: BLAKE2b (hashlib)",
                             _best(lambda: _stdlib([path], "blake2b"), 1), size))
            path.unlink()
        predicted: list[tuple[str, float, float]] = []
        if args.predict is not None:
            for folder in (args.predict, root / "noisePNG"):
                seconds = _predict_s(folder, root / "out")
                fingerprint = _best(lambda: input_fingerprint(folder), args.repeat)
                predicted.append((folder.name, seconds, fingerprint))

    print("\n| case | time (s) | GB/s |\n|---|---:|---:|")
    for what, seconds, nbytes in rows:
        print(f"| {what} | {seconds:.3f} | {nbytes / GB / seconds:.2f} |")
    if predicted:
        print("\n| object | predict --max-images 16 (s) | input_fingerprint (s) | share |\n|---|---:|---:|---:|")
        for name, seconds, fingerprint in predicted:
            print(f"| {name} | {seconds:.1f} | {fingerprint:.3f} | {100 * fingerprint / seconds:.2f} % |")


if __name__ == "__main__":
    main()

"""Time and peak resident memory of loading weights: the old copy path against one-copy (meta + assign) loading.

Each case runs in its own process; the peak is the kernel's high-water mark (VmHWM, reset through
/proc/self/clear_refs right before the load) minus the resident size before it, after every parameter has
been read once (a forward reads them all), so memory-mapped weights count. Cases:

    copy       the pre-issue-9 path: build the model with fresh weights, read the whole file, copy it in
    meta       GeoUniPS.from_pretrained: parameters on meta, the file's (mapped) tensors assigned
    meta_bf16  the same with dtype=torch.bfloat16 (tensors converted one at a time, fp32 pages dropped)
    vggt       GeometryBranch.from_vggt on a VGGT-style file whose heads are as large again (never read)

    python benchmarks/load.py                        # the ~200 MB "mid" model, .pt and .safetensors
    python benchmarks/load.py --preset paper --formats safetensors --cases meta,meta_bf16   # 5.1 GB
    python benchmarks/load.py --json out.json        # also write the rows

Not a test: pytest never collects this folder (tests/test_checkpoint_memory.py runs it on "mid" and checks bands).
"""
from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import torch

MIB = 2**20
CASES = ("copy", "meta", "meta_bf16", "vggt")


def _register_mid() -> None:
    """'mid': the tiny preset widened to 384 channels, 4 blocks (51.9 M parameters, 198 MiB in fp32)."""
    from geoprior.models import get_config, list_presets, register_preset

    if "mid" in list_presets():
        return
    tiny = get_config("tiny")
    geometry = replace(tiny.geometry, aggregator=replace(tiny.geometry.aggregator, embed_dim=384, num_heads=4,
                                                         depth=4, tokenizer_depth=4))
    light = replace(tiny.light, aggregator=replace(tiny.light.aggregator, embed_dim=384, num_heads=4))
    register_preset("mid", replace(tiny, geometry=geometry, light=light))


# ---------------------------------------------------------------------------------------------- the files
def _random_state(model: torch.nn.Module, seed: int) -> dict[str, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    return {k: torch.randn(v.shape, generator=gen).to(v.dtype) if v.is_floating_point() else torch.zeros_like(v)
            for k, v in model.state_dict().items()}


def _write_safetensors_streaming(meta_state: dict[str, torch.Tensor], path: Path, seed: int) -> None:
    """A random fp32 ``.safetensors`` written one tensor at a time (a 5 GB file without 5 GB of memory)."""
    offsets, header, start = {}, {}, 0
    for k, v in meta_state.items():
        nbytes = v.numel() * v.element_size()
        header[k] = {"dtype": {torch.float32: "F32", torch.int64: "I64"}[v.dtype], "shape": list(v.shape),
                     "data_offsets": [start, start + nbytes]}
        offsets[k], start = start, start + nbytes
    blob = json.dumps(header, separators=(",", ":")).encode()
    blob += b" " * (-len(blob) % 8)
    gen = torch.Generator().manual_seed(seed)
    with open(path, "wb") as fh:
        fh.write(len(blob).to_bytes(8, "little") + blob)
        for k, v in meta_state.items():
            t = torch.randn(v.shape, generator=gen) if v.is_floating_point() else torch.zeros(v.shape, dtype=v.dtype)
            fh.write(t.contiguous().numpy().tobytes())


def write_files(preset: str, formats: list[str], cases: list[str], folder: Path, seed: int = 0) -> dict[str, Path]:
    """GeoUniPS checkpoints (official ``module.`` keys in .pt, our keys in .safetensors) and a VGGT-style file."""
    from geoprior import GeometryBranch, GeoUniPS
    from geoprior.checkpoint import read_state_dict

    files: dict[str, Path] = {}
    meta_model = GeoUniPS.from_preset(preset, device="meta")
    st = folder / f"{preset}.safetensors"
    _write_safetensors_streaming(meta_model.state_dict(), st, seed)
    files["safetensors"] = st
    if "pt" in formats:
        mapped = read_state_dict(st)  # file pages only: no second copy in anonymous memory
        torch.save({"module." + k: v for k, v in mapped.items()}, folder / f"{preset}.pt")
        files["pt"] = folder / f"{preset}.pt"
        del mapped
    if "vggt" in cases:
        backbone = GeometryBranch.from_preset(preset, device="meta").backbone
        sd = {"aggregator." + k: v for k, v in _random_state(backbone.to_empty(device="cpu"), seed).items()}
        heads = sum(v.numel() for v in sd.values())
        sd["depth_head.blob"] = torch.ones(heads)  # the heads: as many numbers as the aggregator, never read
        torch.save(sd, folder / "vggt.pt")
        files["vggt"] = folder / "vggt.pt"
    return files


# ---------------------------------------------------------------------------------------------- one case
def _status() -> dict[str, int]:
    out = {}
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(("VmRSS:", "VmHWM:")):
                out[line.split(":")[0]] = int(line.split()[1]) * 1024
    return out


def _reset_peak() -> None:
    with open("/proc/self/clear_refs", "w") as fh:
        fh.write("5")  # VmHWM := VmRSS


def _load(case: str, path: Path, preset: str) -> torch.nn.Module:
    from geoprior import GeometryBranch, GeoUniPS
    from geoprior.checkpoint import load_strict, read_state_dict
    from geoprior.models.sidecar import filter_geounips_official

    if case == "copy":  # as before: torch files read whole; safetensors' load_file was mapped already
        model = GeoUniPS.from_preset(preset)
        sd = read_state_dict(path, mmap=path.suffix == ".safetensors")
        load_strict(model, filter_geounips_official(sd), source=str(path))
        return model.eval()
    if case == "meta":
        return GeoUniPS.from_pretrained(path, preset)
    if case == "meta_bf16":
        return GeoUniPS.from_pretrained(path, preset, dtype=torch.bfloat16)
    if case == "vggt":
        return GeometryBranch.from_vggt(path, preset=preset)
    raise ValueError(f"unknown case {case!r}; expected one of {CASES}")


def run_case(case: str, path: Path, preset: str) -> dict:
    """Load once in this process; time, kept bytes and peak RSS above the level before the load."""
    gc.collect()
    before = _status()["VmRSS"]
    _reset_peak()
    t0 = time.perf_counter()
    model = _load(case, path, preset)
    t1 = time.perf_counter()
    with torch.no_grad():
        checksum = float(sum(p.float().sum() if p.dtype == torch.float32 else p.sum().float()
                             for p in model.parameters()))
    t2 = time.perf_counter()
    peak = _status()["VmHWM"]
    kept = sum(t.numel() * t.element_size() for t in model.state_dict().values())
    on_meta = sum(p.is_meta for p in model.parameters())
    return {"case": case, "file": path.name, "file_mib": path.stat().st_size / MIB, "kept_mib": kept / MIB,
            "load_s": t1 - t0, "touch_s": t2 - t1, "peak_mib": (peak - before) / MIB, "finite": checksum == checksum,
            "on_meta": on_meta, "dtypes": sorted({str(p.dtype).removeprefix("torch.") for p in model.parameters()})}


def _release_freed_memory() -> None:
    gc.collect()
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)  # hand freed heap back, so the next case starts clean
    except (OSError, AttributeError):
        pass


def _child_main(args: argparse.Namespace) -> None:
    torch.set_num_threads(args.threads)
    _register_mid()
    for case, file in zip(args.child.split(","), args.file.split(","), strict=True):
        print(json.dumps(run_case(case, Path(file), args.preset)), flush=True)
        _release_freed_memory()


def run_all(preset: str, formats: list[str], cases: list[str], folder: Path, threads: int, *,
            single_process: bool = False) -> list[dict]:
    """Write the files, then run every (case, file) in its own process (or all in one, in order)."""
    files = write_files(preset, formats, cases, folder)
    jobs = [(case, files[fmt]) for case in cases for fmt in (["vggt"] if case == "vggt" else formats)]
    batches = [jobs] if single_process else [[job] for job in jobs]
    rows = []
    for batch in batches:
        cmd = [sys.executable, __file__, "--child", ",".join(c for c, _ in batch),
               "--file", ",".join(str(f) for _, f in batch), "--preset", preset, "--threads", str(threads)]
        done = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if done.returncode:
            raise RuntimeError(f"{batch} failed:\n{done.stderr[-3000:]}")
        rows += [json.loads(line) for line in done.stdout.splitlines() if line.startswith("{")]
    return rows


def format_table(rows: list[dict]) -> str:
    lines = ["| case | file | file MiB | kept MiB | load s | read-all s | peak RSS MiB | peak / kept |",
             "|---|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['case']} | {r['file']} | {r['file_mib']:.0f} | {r['kept_mib']:.0f} | {r['load_s']:.2f} | "
                     f"{r['touch_s']:.2f} | {r['peak_mib']:.0f} | {r['peak_mib'] / r['kept_mib']:.2f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="mid", help="a GeoUniPS preset, or 'mid' (default, ~200 MB)")
    parser.add_argument("--formats", default="pt,safetensors", help="comma-separated: pt, safetensors")
    parser.add_argument("--cases", default=",".join(CASES), help=f"comma-separated: {', '.join(CASES)}")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--workdir", help="where the checkpoints are written (default: a temporary folder)")
    parser.add_argument("--json", help="also write the rows to this file")
    parser.add_argument("--single-process", action="store_true",
                        help="all cases in one process, in order, freed memory returned between them (faster)")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    parser.add_argument("--file", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        _child_main(args)
        return 0
    _register_mid()
    formats, cases = args.formats.split(","), args.cases.split(",")
    with tempfile.TemporaryDirectory(dir=args.workdir) as tmp:
        rows = run_all(args.preset, formats, cases, Path(tmp), args.threads, single_process=args.single_process)
    print(f"# load benchmark: preset {args.preset}, {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} CPUs, torch {torch.__version__}, {time.strftime('%Y-%m-%d')}")
    print(format_table(rows))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Time and peak memory per stage of the full GeoUniPS forward ("paper" preset, random weights).

Setting of issue 2: K=2 images, 518² encoder input, 512×512 decoder grid, a centred disc mask of
radius 145 px (66,009 pixels), 2 threads. Each mode runs in its own process so peaks do not mix:

    python benchmarks/forward.py                 # float32 and bfloat16, table + normal agreement
    python benchmarks/forward.py --k-sweep       # also encoder time for K = 1, 2, 4, 8 (default / frame_only)

Not a test: pytest never collects this folder.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import torch

GIB = 1024**3


def disc_mask(size: int = 512, radius: float = 145.0) -> torch.Tensor:
    """[1, 1, size, size] disc: pixels (y, x) with (y - size/2)² + (x - size/2)² < radius² (66,009 at 512/145)."""
    c = size / 2
    yy, xx = torch.meshgrid(torch.arange(size), torch.arange(size), indexing="ij")
    return (((yy - c) ** 2 + (xx - c) ** 2) < radius**2).float()[None, None]


class RSSMonitor:
    """Samples the resident set size (from /proc) every few ms; tracks the peak per active stage."""

    def __init__(self, period: float = 0.002) -> None:
        self.period, self.peak, self.stage_peak, self.stack = period, 0, {}, []
        self._page = os.sysconf("SC_PAGE_SIZE")
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def rss(self) -> int:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * self._page

    def _run(self) -> None:
        while not self._stop.is_set():
            r = self.rss()
            self.peak = max(self.peak, r)
            for s in self.stack:
                self.stage_peak[s] = max(self.stage_peak.get(s, 0), r)
            time.sleep(self.period)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()


class StageTimer:
    """Accumulates wall time of modules through forward pre/post hooks (label -> seconds)."""

    def __init__(self, monitor: RSSMonitor | None = None) -> None:
        self.seconds: dict[str, float] = {}
        self.monitor = monitor
        self._start: dict[str, float] = {}
        self._hooks = []

    def watch(self, module: torch.nn.Module, label: str) -> None:
        def pre(*_):
            self._start[label] = time.perf_counter()
            if self.monitor:
                self.monitor.stack.append(label)

        def post(*_):
            self.seconds[label] = self.seconds.get(label, 0.0) + time.perf_counter() - self._start[label]
            if self.monitor and label in self.monitor.stack:
                self.monitor.stack.remove(label)

        self._hooks += [module.register_forward_pre_hook(pre), module.register_forward_hook(post)]


def analytic_tflop(K: int, chunk_sizes: list[int], n_pixels: int) -> dict[str, float]:
    """FLOPs of each stage from the spec's formulas (2 × multiply-accumulates), in TFLOP."""
    f_pix = 22_105_280 * K + 13_312 * K**2 + 2_162_688
    regress = sum(10_134_528 * n + 6_144 * n**2 for n in chunk_sizes)
    return {"geometry aggregator": (2862.5 * K + 185.6 * K**2) / 1e3,
            "light aggregator": (924.3 * K + 0.0675 * K**2) / 1e3,
            "DPT heads": 231.2 * K / 1e3, "decoder per-pixel": n_pixels * f_pix / 1e12,
            "decoder regressors": regress / 1e12}


def load_weights(model: torch.nn.Module, path: Path) -> None:
    """Copy tensors from a safetensors file into the model one by one (peak = model + one tensor)."""
    from safetensors import safe_open

    sd = model.state_dict()
    with safe_open(str(path), framework="pt") as fh:
        assert set(fh.keys()) == set(sd), "weight file does not match the model"
        for k in fh.keys():
            sd[k].copy_(fh.get_tensor(k))


def worker(args: argparse.Namespace) -> None:
    from geoprior import GeoUniPS
    from geoprior.checkpoint import save_safetensors

    torch.set_num_threads(args.threads)
    args.mode = args.worker
    dtype = torch.bfloat16 if args.mode == "bf16" else torch.float32
    weights = Path(args.weights)
    if weights.exists():
        with torch.device("meta"):
            model = GeoUniPS.from_preset("paper", dtype=dtype)
        model = model.to_empty(device="cpu")
        load_weights(model, weights)
    else:
        torch.manual_seed(0)
        model = GeoUniPS.from_preset("paper", dtype=dtype)
        for reg in (model.decoder.regressor_base, model.decoder.regressor):  # avoid a near-constant random normal
            with torch.no_grad():
                reg.prediction_normal.regression[2].bias.add_(torch.tensor([0.3, -0.2, 0.6], dtype=dtype))
        save_safetensors(model, weights)
    model.eval()
    weight_bytes = sum(p.numel() * p.element_size() for p in model.parameters())
    g = torch.Generator().manual_seed(1)
    images = (torch.rand(1, args.K, 3, 512, 512, generator=g) * 1.1).to(dtype)
    mask = disc_mask().to(dtype)
    monitor = RSSMonitor()
    timer = StageTimer(monitor)
    m, d = model, model.decoder
    timer.watch(m.geometry.backbone, "geometry aggregator")
    timer.watch(m.light.backbone, "light aggregator")
    timer.watch(m.geometry.projector, "DPT heads")
    timer.watch(m.light.projector, "DPT heads")
    timer.watch(d, "decoder")
    timer.watch(d.regressor_base, "decoder regressors")
    timer.watch(d.regressor, "decoder regressors")
    base_rss = monitor.rss()
    with monitor, torch.inference_mode():
        t0 = time.perf_counter()
        normals = model(images, mask, decoder_resolution=512, pixel_samples=10000, generator=0)
        total = time.perf_counter() - t0
    sec = dict(timer.seconds)
    sec["decoder per-pixel"] = sec["decoder"] - sec["decoder regressors"]
    n_pix = int(mask.sum())
    num = n_pix // 10000 + 1 if n_pix > 10000 else 1
    chunks = [len(c) for c in torch.tensor_split(torch.arange(n_pix), num)]
    torch.save(normals.float(), args.out + ".normals.pt")
    json.dump({"mode": args.mode, "K": args.K, "total_s": total, "seconds": sec, "weights_gib": weight_bytes / GIB,
               "rss_before_gib": base_rss / GIB, "peak_gib": monitor.peak / GIB,
               "stage_peak_gib": {k: v / GIB for k, v in monitor.stage_peak.items()},
               "tflop": analytic_tflop(args.K, chunks, n_pix), "pixels": n_pix, "chunks": chunks,
               "threads": torch.get_num_threads()}, open(args.out, "w"))


def sweep_worker(args: argparse.Namespace) -> None:
    """Geometry-branch time for K = 1, 2, 4, 8, with and without global attention (same weights)."""
    from geoprior import GeometryBranch

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    branch = GeometryBranch.from_preset("paper").eval()
    rows = []
    for frame_only in (False, True):
        branch.frame_only = frame_only
        for K in (1, 2, 4, 8):
            x = torch.rand(1, K, 3, 518, 518)
            with torch.inference_mode():
                t0 = time.perf_counter()
                branch(x)
                rows.append({"frame_only": frame_only, "K": K, "seconds": time.perf_counter() - t0})
            print(rows[-1], flush=True)
    json.dump(rows, open(args.out, "w"))


def gemm_rate(dtype: torch.dtype, threads: int) -> float:
    """Best GFLOP/s of a [2748, 1024] x [1024, 4096] matrix product (the aggregator's MLP shape)."""
    torch.set_num_threads(threads)
    x, w = torch.randn(2748, 1024, dtype=dtype), torch.randn(4096, 1024, dtype=dtype)
    best = 0.0
    for _ in range(3):
        t0 = time.perf_counter()
        torch.nn.functional.linear(x, w)
        best = max(best, 2 * 2748 * 1024 * 4096 / (time.perf_counter() - t0) / 1e9)
    return best


def _run(mode: str, args, tmp: Path, weights: Path) -> dict:
    out = tmp / f"{mode}.json"
    cmd = [sys.executable, __file__, "--worker", mode, "--weights", str(weights), "--out", str(out),
           "--threads", str(args.threads), "--K", str(args.K)]
    subprocess.run(cmd, check=True)
    return json.loads(out.read_text()) if mode != "sweep" else json.loads(out.read_text())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--modes", default="fp32,bf16")
    p.add_argument("--k-sweep", action="store_true")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--K", type=int, default=2)
    p.add_argument("--force-bf16", action="store_true", help="run bf16 even where it is slower than fp32")
    p.add_argument("--worker", help=argparse.SUPPRESS)
    p.add_argument("--weights", help="safetensors cache of the random fp32 weights (made on first use)")
    p.add_argument("--out", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.worker == "sweep":
        return sweep_worker(args)
    if args.worker:
        return worker(args)
    with tempfile.TemporaryDirectory() as tmpdir:
        tmp = Path(tmpdir)
        weights = Path(args.weights) if args.weights else tmp / "paper_random.safetensors"
        rates = {"fp32": gemm_rate(torch.float32, args.threads), "bf16": gemm_rate(torch.bfloat16, args.threads)}
        print(f"matrix-product rate on this CPU ({args.threads} threads): fp32 {rates['fp32']:.0f} GFLOP/s, "
              f"bf16 {rates['bf16']:.0f} GFLOP/s ({torch.backends.cpu.get_cpu_capability()})")
        modes = ["fp32"] + [m for m in args.modes.split(",") if m != "fp32"]
        if "bf16" in modes and rates["bf16"] < rates["fp32"] and not args.force_bf16:
            modes.remove("bf16")
            print("bf16 skipped: this CPU has no native bfloat16 matrix unit, bf16 would be slower than fp32 "
                  "(--force-bf16 runs it anyway)")
        results = {}
        for mode in modes:
            results[mode] = _run(mode, args, tmp, weights)
        print(f"\nGeoUniPS 'paper' forward, K={args.K}, 518² encoder, 512² decoder, "
              f"{results['fp32']['pixels']} masked px in {len(results['fp32']['chunks'])} chunks, "
              f"{args.threads} threads, torch {torch.__version__}\n")
        stages = ["geometry aggregator", "light aggregator", "DPT heads", "decoder per-pixel", "decoder regressors"]
        head = "| stage | TFLOP | " + " | ".join(f"{m} s | {m} GFLOP/s | {m} peak GiB" for m in results) + " |"
        print(head)
        print("|" + "---|" * (2 + 3 * len(results)))
        for s in stages:
            tf = results["fp32"]["tflop"][s]
            cells = []
            for r in results.values():
                t = r["seconds"].get(s, 0.0)
                peak = r["stage_peak_gib"].get(s if not s.startswith("decoder") else "decoder", float("nan"))
                cells.append(f"{t:.1f} | {tf * 1e3 / t if t else 0:.0f} | {peak:.2f}")
            print(f"| {s} | {tf:.2f} | " + " | ".join(cells) + " |")
        cells = [f"{r['total_s']:.1f} | {sum(r['tflop'].values()) * 1e3 / r['total_s']:.0f} | {r['peak_gib']:.2f}"
                 for r in results.values()]
        print(f"| **total** | {sum(results['fp32']['tflop'].values()):.2f} | " + " | ".join(cells) + " |")
        for m, r in results.items():
            print(f"{m}: weights {r['weights_gib']:.2f} GiB, RSS before the forward {r['rss_before_gib']:.2f} GiB "
                  f"(weights + runtime), peak RSS {r['peak_gib']:.2f} GiB: {r['peak_gib'] - r['weights_gib']:.2f} GiB "
                  f"above the weights, {r['peak_gib'] - r['rss_before_gib']:.2f} GiB of it for the forward")
        if "bf16" in results:
            a = torch.load(tmp / "fp32.json.normals.pt")
            b = torch.load(tmp / "bf16.json.normals.pt")
            sel = disc_mask()[0, 0] > 0
            cos = (a[0][:, sel] * b[0][:, sel]).sum(0) / (b[0][:, sel].norm(dim=0) + 1e-12)
            ang = torch.rad2deg(torch.acos(cos.clamp(-1, 1)))
            print(f"bf16 vs fp32 normals: mean {ang.mean():.3f}°, median {ang.median():.3f}°, max {ang.max():.2f}°")
        if args.k_sweep:
            out = tmp / "sweep.json"
            subprocess.run([sys.executable, __file__, "--worker", "sweep", "--out", str(out),
                            "--threads", str(args.threads)], check=True)
            rows = json.loads(out.read_text())
            print("\n| K | geometry branch s (frame+global) | geometry branch s (frame_only) |\n|---|---|---|")
            for K in (1, 2, 4, 8):
                a, b = (next(r["seconds"] for r in rows if r["K"] == K and r["frame_only"] == fo)
                        for fo in (False, True))
                print(f"| {K} | {a:.1f} | {b:.1f} |")


if __name__ == "__main__":
    main()

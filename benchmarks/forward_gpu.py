"""GeoUniPS forward on a GPU at the paper's settings: seconds and peak GPU memory per precision and frame_only.

Paper figures (GeoUniPS, official code, K = 16): 5.62 s and 10.69 GB at 512², 22.77 s at 1024². Here: random
"paper" weights built directly on the device, K = 16 images, 518² encoder input, decoder grid = input size,
a centred disc mask (radius 145/512 of the side: 66,009 pixels at 512²), chunks of 10,000 pixels, one
warm-up run then the timed runs (``torch.cuda.synchronize`` around each). Each configuration stops being
scheduled once ``--budget-s`` is spent, so the whole run fits a 10-minute slot on one H100:

    python benchmarks/forward_gpu.py   # cuda, K=16, 512 and 1024, fp32/mixed/bf16, frame_only off/on
    python benchmarks/forward_gpu.py --device cpu --preset tiny --sizes 64 --K 2 --repeats 1   # CPU smoke test

Not a test: pytest never collects this folder.
"""
from __future__ import annotations

import argparse
import time

import torch

from geoprior import GeoUniPS

PAPER = {512: "5.62 s / 10.69 GB", 1024: "22.77 s / –"}  # official code, K = 16 (paper's table)
GB = 1e9


def disc_mask(size: int, device) -> torch.Tensor:
    """[1, 1, size, size] centred disc of radius 145/512 · size."""
    c, r = size / 2, 145 / 512 * size
    yy, xx = torch.meshgrid(torch.arange(size, device=device), torch.arange(size, device=device), indexing="ij")
    return (((yy - c) ** 2 + (xx - c) ** 2) < r**2).float()[None, None]


def build(preset: str, device: torch.device) -> GeoUniPS:
    torch.manual_seed(0)
    model = GeoUniPS.from_preset(preset, device=device).eval()
    with torch.no_grad():  # a random decoder's normals are near-constant without this offset
        for reg in (model.decoder.regressor_base, model.decoder.regressor):
            reg.prediction_normal.regression[2].bias.add_(torch.tensor([0.3, -0.2, 0.6], device=device))
    return model


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_forward(model: GeoUniPS, images, mask, precision: str, repeats: int, pixel_samples: int,
                 device: torch.device) -> tuple[float, float | None, torch.Tensor]:
    """Best wall time of ``repeats`` runs after one warm-up, peak GPU memory (GB) of the timed runs, normals."""
    kw = dict(decoder_resolution=images.shape[-1], pixel_samples=pixel_samples, generator=0, precision=precision)
    with torch.inference_mode():
        model(images, mask, **kw)  # warm-up: kernels, cuDNN autotuning, allocator
        _sync(device)
        if device.type == "cuda":
            torch.cuda.reset_peak_memory_stats(device)
        best = float("inf")
        for _ in range(repeats):
            t0 = time.perf_counter()
            normals = model(images, mask, **kw)
            _sync(device)
            best = min(best, time.perf_counter() - t0)
    peak = torch.cuda.max_memory_allocated(device) / GB if device.type == "cuda" else None
    return best, peak, normals.float()


def mean_angle(a: torch.Tensor, b: torch.Tensor, mask: torch.Tensor) -> float:
    sel = mask[0, 0] > 0
    a, b = a[0][:, sel].double(), b[0][:, sel].double()
    cos = ((a * b).sum(0) / (a.norm(dim=0) * b.norm(dim=0))).clamp(-1, 1)
    return float(torch.rad2deg(torch.acos(cos)).mean())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cuda")
    p.add_argument("--preset", default="paper")
    p.add_argument("--K", type=int, default=16)
    p.add_argument("--sizes", default="512,1024", help="input = decoder grid sizes (square)")
    p.add_argument("--precisions", default="fp32,mixed,bf16")
    p.add_argument("--frame-only", default="off,on", help="'off', 'on' or both")
    p.add_argument("--repeats", type=int, default=2, help="timed runs after the warm-up (best is reported)")
    p.add_argument("--pixel-samples", type=int, default=10000)
    p.add_argument("--budget-s", type=float, default=540.0, help="stop scheduling runs after this many seconds")
    p.add_argument("--tf32", action="store_true", help="allow TF32 matrix products in fp32 (default: off)")
    args = p.parse_args()
    started = time.perf_counter()
    device = torch.device(args.device)
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = args.tf32
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else f"CPU, {torch.get_num_threads()} threads"
    model = build(args.preset, device)
    weights_gb = sum(t.numel() * t.element_size() for t in model.parameters()) / GB
    print(f"{name}, torch {torch.__version__}, preset {args.preset!r} (random weights, {weights_gb:.2f} GB), "
          f"K={args.K}, TF32 {'on' if args.tf32 else 'off'}; built in {time.perf_counter() - started:.1f} s\n",
          flush=True)
    print("| size | frame_only | precision | seconds | peak GPU GB | mean angle to fp32 | paper (official, fp32) |")
    print("|---:|---|---|---:|---:|---:|---|")
    for size in (int(s) for s in args.sizes.split(",")):
        g = torch.Generator().manual_seed(1)
        images = (torch.rand(1, args.K, 3, size, size, generator=g) * 1.1).to(device)
        mask = disc_mask(size, device)
        for frame_only in (f.strip() == "on" for f in args.frame_only.split(",")):
            model.geometry.frame_only = frame_only
            ref = None
            for precision in args.precisions.split(","):
                label = f"| {size} | {'on' if frame_only else 'off'} | {precision} |"
                if time.perf_counter() - started > args.budget_s:
                    print(f"{label} skipped (budget of {args.budget_s:.0f} s spent) | | | |", flush=True)
                    continue
                try:
                    seconds, peak, normals = time_forward(model, images, mask, precision, args.repeats,
                                                          args.pixel_samples, device)
                except torch.cuda.OutOfMemoryError:
                    print(f"{label} out of memory | | | |", flush=True)
                    torch.cuda.empty_cache()
                    continue
                if precision == "fp32":
                    ref = normals
                angle = f"{mean_angle(ref, normals, mask):.3f}°" if ref is not None else "–"
                peak_s = f"{peak:.2f}" if peak is not None else "–"
                print(f"{label} {seconds:.2f} | {peak_s} | {angle} | {PAPER.get(size, '–')} |", flush=True)
    pixels = ", ".join(f"{s}²: {int(disc_mask(int(s), torch.device('cpu')).sum())}" for s in args.sizes.split(","))
    print(f"\nmasked pixels: {pixels}; total {time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()

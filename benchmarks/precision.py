"""Where bfloat16 error comes from, stage by stage (accuracy only; speed is benchmarks/forward.py's job).

Runs one forward in float32, then the same forward (same pixel chunks) under each precision setting, and
prints the mean angle of the normals to float32 (degrees, over the mask) and the relative error
||x - x_fp32|| / ||x_fp32|| of the branch maps, the GLC and the decoder features:

* the named policies ``fp32`` / ``mixed`` / ``bf16`` (geoprior.precision);
* one stage at a time in bf16 under autocast (``PrecisionPolicy({stage})``), all others float32;
* ``torch.autocast`` around the whole forward (no policy: the GLC, its smoothing and sampling round too);
* ``model.to(torch.bfloat16)``, also one stage at a time (that module and its inputs cast to bf16).

    python benchmarks/precision.py --preset tiny --resolution 128 --K 2
    python benchmarks/precision.py --preset micro --weights geoprior/weights/demo.safetensors --scene blob

Not a test: pytest never collects this folder.
"""
from __future__ import annotations

import argparse
import contextlib
import copy
import time

import numpy as np
import torch
from torch import Tensor, nn

from geoprior import GeoUniPS
from geoprior.precision import STAGES, PrecisionPolicy

# (label, module path) whose outputs are compared; per-pixel modules run in slices, their outputs are concatenated.
PROBES = (("geometry map", "geometry"), ("light map", "light"), ("base set attention", "decoder.glc_aggregation_base"),
          ("fine set attention", "decoder.glc_aggregation"), ("fine regressor attention", "decoder.regressor.comm"))
# Stages of the cast (model.to(bf16)) experiments: module paths cast together.
CAST_STAGES = {"geometry": ("geometry",), "light": ("light",),
               "decoder": ("decoder.glc_upsample_base", "decoder.glc_aggregation_base", "decoder.glc_upsample",
                           "decoder.glc_aggregation", "decoder.img_embedding"),
               "regressor": ("decoder.regressor_base.comm", "decoder.regressor.comm"),
               "head": ("decoder.regressor_base.prediction_normal.regression",
                        "decoder.regressor.prediction_normal.regression")}


def disc(size: int, frac: float = 145 / 512) -> Tensor:
    c, r = size / 2, frac * size
    yy, xx = torch.meshgrid(torch.arange(size), torch.arange(size), indexing="ij")
    return (((yy - c) ** 2 + (xx - c) ** 2) < r**2).float()[None, None]


def inputs(args) -> tuple[Tensor, Tensor]:
    if args.scene == "blob":
        from geoprior.render.blob import render_blob

        scene = render_blob(args.resolution, args.K, seed=args.seed)
        images = torch.from_numpy(scene.images).permute(0, 3, 1, 2)[None]
        return images, torch.from_numpy(scene.mask).float()[None, None]
    g = torch.Generator().manual_seed(args.seed)
    return torch.rand(1, args.K, 3, args.resolution, args.resolution, generator=g) * 1.1, disc(args.resolution)


def build(args) -> GeoUniPS:
    torch.manual_seed(0)
    if args.weights:
        model = GeoUniPS.from_pretrained(args.weights, config=args.preset)
    else:
        model = GeoUniPS.from_preset(args.preset)
        for reg in (model.decoder.regressor_base, model.decoder.regressor):  # a random net's normals vary then
            with torch.no_grad():
                reg.prediction_normal.regression[2].bias.add_(torch.tensor([0.3, -0.2, 0.6]))
    return model.eval()


class Probe:
    """Records the float32 outputs of the PROBES modules during one forward."""

    def __init__(self, model: nn.Module) -> None:
        self.values: dict[str, list[Tensor]] = {}
        self.hooks = [model.get_submodule(path).register_forward_hook(self._hook(label)) for label, path in PROBES]

    def _hook(self, label):
        def hook(_module, _args, out):
            self.values.setdefault(label, []).append(out.detach().float())
        return hook

    def result(self) -> dict[str, Tensor]:
        for h in self.hooks:
            h.remove()
        return {k: torch.cat([v.flatten() for v in vs]) for k, vs in self.values.items()}


@contextlib.contextmanager
def cast_modules(model: nn.Module, paths) -> None:
    """Cast the modules at ``paths`` (and their float inputs) to bf16, their outputs back to float32."""
    hooks, saved = [], {}
    for path in paths:
        module = model.get_submodule(path)
        saved[path] = copy.deepcopy(module.state_dict())
        module.to(torch.bfloat16)
        hooks.append(module.register_forward_pre_hook(
            lambda _m, a: tuple(x.to(torch.bfloat16) if isinstance(x, Tensor) and x.is_floating_point() else x
                                for x in a)))
        hooks.append(module.register_forward_hook(lambda _m, _a, out: out.float()))
    try:
        yield
    finally:
        for h in hooks:
            h.remove()
        for path in paths:
            module = model.get_submodule(path)
            module.to(torch.float32)
            module.load_state_dict(saved[path])


def run(model: GeoUniPS, images: Tensor, mask: Tensor, args, precision=None, dtype=torch.float32):
    probe = Probe(model)
    with torch.inference_mode():
        t0 = time.perf_counter()
        x, m = images.to(dtype), mask.to(dtype)
        glc = model.encode(x, m, precision=precision)
        normals = model.decode(glc, x, m, pixel_samples=args.pixel_samples, generator=0, precision=precision)
        seconds = time.perf_counter() - t0
    feats = probe.result()
    feats["GLC"] = glc.float().flatten()
    return normals.float(), feats, seconds


def compare(ref, out, mask) -> dict[str, float]:
    (n0, f0, _), (n1, f1, s) = ref, out
    sel = mask[0, 0] > 0
    a, b = n0[0][:, sel].double(), n1[0][:, sel].double()
    cos = (a * b).sum(0) / (a.norm(dim=0) * b.norm(dim=0) + 1e-12)
    row = {"mean deg": float(torch.rad2deg(torch.acos(cos.clamp(-1, 1))).mean()), "seconds": s}
    for k in f0:
        row[k] = float((f1[k] - f0[k]).norm() / f0[k].norm().clamp_min(1e-30))
    return row


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="tiny")
    p.add_argument("--weights", help="a checkpoint of the preset (default: seeded random weights)")
    p.add_argument("--scene", choices=("random", "blob"), default="random")
    p.add_argument("--resolution", type=int, default=128, help="input and decoder grid (square)")
    p.add_argument("--encoder-resolution", type=int, help="override the preset's encoder input size")
    p.add_argument("--K", type=int, default=2)
    p.add_argument("--pixel-samples", type=int, default=10000)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--only", default="named,stages,autocast,cast,castall",
                   help="comma-separated groups: named, stages, autocast, cast (per stage), castall")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    model = build(args)
    if args.encoder_resolution:
        import dataclasses
        model.config = dataclasses.replace(model.config, encoder_resolution=args.encoder_resolution)
    images, mask = inputs(args)
    groups = set(args.only.split(","))
    ref = run(model, images, mask, args)
    rows: list[tuple[str, dict]] = [("fp32 (reference)", compare(ref, ref, mask))]

    def add(label, out):
        rows.append((label, compare(ref, out, mask)))
        print(label, {k: round(v, 5) for k, v in rows[-1][1].items()}, flush=True)

    if "named" in groups:
        for name in ("mixed", "bf16"):
            add(f"policy {name}", run(model, images, mask, args, precision=name))
    if "stages" in groups:
        for stage in STAGES:
            add(f"autocast: {stage} only", run(model, images, mask, args, precision=PrecisionPolicy({stage})))
    if "autocast" in groups:
        with torch.autocast("cpu", dtype=torch.bfloat16):
            add("torch.autocast, whole forward", run(model, images, mask, args))
    if "cast" in groups:
        for stage, paths in CAST_STAGES.items():
            with cast_modules(model, paths):
                add(f"cast: {stage} only", run(model, images, mask, args))
    if "castall" in groups:  # last: the weights are rounded to bf16 for good
        model.to(torch.bfloat16)
        add("model.to(bfloat16), bf16 inputs", run(model, images, mask, args, dtype=torch.bfloat16))
    n_pix = int((mask > 0).sum())
    print(f"\n{args.preset} ({'weights ' + args.weights if args.weights else 'random weights'}), {args.scene} input, "
          f"K={args.K}, {args.resolution}² grid, encoder {model.config.encoder_resolution}², {n_pix} masked px, "
          f"torch {torch.__version__}, {torch.get_num_threads()} threads\n")
    keys = ["mean deg"] + [k for k in rows[0][1] if k not in ("mean deg", "seconds")] + ["seconds"]
    print("| run | " + " | ".join(keys) + " |\n|---|" + "---:|" * len(keys))
    for label, row in rows:
        cells = [f"{row[k]:.3f}°" if k == "mean deg" else f"{row[k]:.1f}" if k == "seconds" else f"{row[k]:.1e}"
                 for k in keys]
        print(f"| {label} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    np.set_printoptions(precision=4)
    main()

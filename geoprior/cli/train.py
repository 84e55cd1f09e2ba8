"""``geoprior train``: the command line of :func:`geoprior.train.train`.

Several processes: ``torchrun --nproc_per_node N -m geoprior train --data DIR --preset NAME --out RUN_DIR``.
"""
from __future__ import annotations

import argparse
import logging
import os
import sys
from typing import Any

import torch

from geoprior._moved import moved_names
from geoprior.io.ownership import refuse_overlap
from geoprior.train import TrainConfig, train
from geoprior.train.cost import step_cost_report

__all__ = ["config_from_args", "register"]


def _num_images(text: str) -> tuple[int, int]:
    """"3-6" or "4" -> (min, max)."""
    try:
        lo, _, hi = text.partition("-")
        rng = (int(lo), int(hi or lo))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected MIN-MAX or K (e.g. 3-6), got {text!r}") from None
    if not 1 <= rng[0] <= rng[1]:
        raise argparse.ArgumentTypeError(f"need 1 <= MIN <= MAX, got {text!r}")
    return rng


def register(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``train`` sub-command (``set_defaults(func=_cmd_train)``) to an ``add_subparsers()`` object."""
    p = subparsers.add_parser("train", help="train GeoUniPS on synthetic scene folders (PS-Wild, PS-Mix, PS-Perp)",
                              description="Train GeoUniPS (paper recipe by default). Multi-GPU/CPU: "
                                          "torchrun --nproc_per_node N -m geoprior train ...")
    d = p.add_argument_group("data")
    d.add_argument("--data", action="append", required=True, metavar="DIR",
                   help="dataset root (a scene folder or a folder of scenes); repeat for several")
    d.add_argument("--val-data", action="append", default=[], metavar="DIR",
                   help="validation root(s); default: hold out --val-fraction of the training scenes")
    d.add_argument("--layout", default="auto", choices=("auto", "ps_wild", "ps_mix", "ps_perp"))
    d.add_argument("--val-fraction", type=float, default=0.02)
    d.add_argument("--max-val-scenes", type=int, default=32)
    d.add_argument("--image-size", type=int, default=None, metavar="S",
                   help="resize scenes to S x S (default: keep each scene's size)")
    d.add_argument("--num-images", type=_num_images, default=(3, 6), metavar="MIN-MAX",
                   help="images per scene, drawn per batch (default 3-6)")
    d.add_argument("--val-num-images", type=int, default=6)
    d.add_argument("--no-augment", dest="augment", action="store_false",
                   help="no flips/transposes, max normalisation only")
    d.add_argument("--colour-swap", action="store_true", help="also permute RGB channels at random")
    d.add_argument("--interior-crops", type=float, default=0.0, metavar="SHARE",
                   help="share of training samples cropped to a window inside the object, where only the shading "
                        "tells the shape (default 0)")
    d.add_argument("--normalisation", default="random", choices=("random", "max", "mean"))
    d.add_argument("--workers", type=int, default=2, help="DataLoader worker processes per rank")

    m = p.add_argument_group("model")
    m.add_argument("--task", default="ps", choices=("ps", "geometry"),
                   help="ps: photometric stereo (default); geometry: pretrain the preset's geometry backbone on "
                        "depth + normals (writes RUN_DIR/backbone.safetensors for --init)")
    m.add_argument("--preset", default="paper", help="model preset (paper, tiny, micro, ...)")
    m.add_argument("--init", default=None, metavar="PATH",
                   help="start from weights: official ckpt.pytmodel, .safetensors, VGGT-1B model.pt")
    m.add_argument("--init-projector", action="store_true",
                   help="with --init RUN/backbone.safetensors of the geometry task: also start the geometry "
                        "projector from its pretrained one (it stays trainable)")
    m.add_argument("--freeze", action="append", default=[], metavar="MODULE",
                   help="also freeze a submodule: encoder, geometry, light, light.projector, decoder, ... "
                        "(repeat or comma-separate; the VGGT backbone is always frozen)")
    m.add_argument("--dropout", type=float, default=None, help="override the decoder dropout")

    o = p.add_argument_group("optimisation")
    o.add_argument("--out", required=True, metavar="RUN_DIR")
    o.add_argument("--steps", type=int, default=None, help="total optimiser steps (overrides --epochs)")
    o.add_argument("--epochs", type=int, default=30)
    o.add_argument("--batch-size", type=int, default=2, help="scenes per batch and process")
    o.add_argument("--pixel-samples", type=int, default=2048, help="sampled pixels per scene at training")
    o.add_argument("--val-pixel-samples", type=int, default=10000, help="pixels per decoder chunk at validation")
    o.add_argument("--lr", type=float, default=1.0e-4)
    o.add_argument("--weight-decay", type=float, default=0.05)
    o.add_argument("--lr-decay", type=float, default=0.8)
    o.add_argument("--decay-every", type=float, default=10.0, metavar="EPOCHS")
    o.add_argument("--warmup-epochs", type=float, default=1.0)
    o.add_argument("--grad-clip", type=float, default=None)
    o.add_argument("--precision", default="fp32", choices=("fp32", "mixed", "bf16"),
                   help="bf16 autocast regions (geoprior.precision): mixed = encoder branches, bf16 = also the "
                        "decoder's attention; default fp32")
    o.add_argument("--seed", type=int, default=0)

    r = p.add_argument_group("run")
    r.add_argument("--resume", action="store_true", help="continue from RUN_DIR/checkpoints/last.pt")
    r.add_argument("--ckpt-every", type=int, default=1000, metavar="STEPS")
    r.add_argument("--log-every", type=int, default=10, metavar="STEPS")
    r.add_argument("--val-every", type=int, default=None, metavar="STEPS",
                   help="validate every N steps (default: each epoch end; 0: never)")
    r.add_argument("--save-frozen", action="store_true", help="also store frozen weights in checkpoints")
    r.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    r.add_argument("--deterministic", action="store_true", help="torch.use_deterministic_algorithms (GPU)")
    r.add_argument("--threads", type=int, default=None, help="torch CPU threads per process")
    r.add_argument("--no-progress", dest="progress", action="store_false")
    r.add_argument("--no-estimate", dest="estimate", action="store_false",
                   help="skip the memory estimate before the first step (it runs the step's shapes on the meta "
                        "device: about 10 CPU-seconds for the tiny preset)")
    p.set_defaults(func=_cmd_train)
    return p


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """argparse namespace -> :class:`geoprior.train.TrainConfig`."""
    freeze = tuple(name.strip() for item in args.freeze for name in item.split(",") if name.strip())
    return TrainConfig(
        data=tuple(args.data), out=args.out, task=args.task, preset=args.preset, layout=args.layout,
        val_data=tuple(args.val_data),
        val_fraction=args.val_fraction, max_val_scenes=args.max_val_scenes, image_size=args.image_size,
        num_images=args.num_images, val_num_images=args.val_num_images, batch_size=args.batch_size,
        pixel_samples=args.pixel_samples, val_pixel_samples=args.val_pixel_samples, lr=args.lr,
        weight_decay=args.weight_decay, lr_decay=args.lr_decay, decay_every_epochs=args.decay_every,
        warmup_epochs=args.warmup_epochs, epochs=args.epochs, steps=args.steps, seed=args.seed,
        augment=args.augment, colour_swap=args.colour_swap, interior_crops=args.interior_crops,
        normalisation=args.normalisation,
        dropout=args.dropout, init=args.init, init_projector=args.init_projector, freeze=freeze, resume=args.resume,
        ckpt_every=args.ckpt_every,
        log_every=args.log_every, val_every=args.val_every, save_frozen=args.save_frozen, workers=args.workers,
        device=args.device, precision=args.precision, grad_clip=args.grad_clip, deterministic=args.deterministic,
        num_threads=args.threads, progress=args.progress,
    )


def _device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def _cmd_train(args: argparse.Namespace) -> int:
    """Entry point of ``geoprior train``: configure logging (rank 0 at INFO), say what a step will cost (rank 0),
    train, print where results are."""
    rank = int(os.environ.get("RANK", "0"))
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO if rank == 0 else logging.WARNING,
                            format=f"%(asctime)s [rank {rank}] %(levelname)s %(name)s: %(message)s")
    cfg = config_from_args(args)
    refuse_overlap(cfg.out, [*cfg.data, *cfg.val_data], "run folder (--out)")
    if rank == 0 and args.estimate:
        warnings, notes = step_cost_report(cfg, _device(cfg.device))
        for line in notes:
            print(f"geoprior train: {line}", file=sys.stderr)
        for line in warnings:
            print(f"geoprior train: warning: {line}", file=sys.stderr)
    result = train(cfg)
    logging.getLogger(__name__).info("finished at step %d: last loss %s, val MAE %s; weights in %s",
                                     result.step, result.loss, result.val_mae, result.run_dir / "model.safetensors")
    return 0


#: The old public name of the handler (deprecated: geoprior._moved).
__getattr__ = moved_names(__name__)

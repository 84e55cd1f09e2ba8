"""Fine-tune a baseline PS network with a grafted geometry prior.

Wraps geoprior's SDM-UniPS-compatible network (or your SDM-UniPS checkpoint, ``--checkpoint``) with a
``GeometryBranch`` through ``geoprior_adapters.sdm_unips.graft``: the grafted network starts from exactly
the baseline's output, then trains on generated scenes. By default everything runs on CPU in a few
minutes (about 4 on 2 cores) and prints the training loss falling and the validation mean angular error (MAE) improving.

    python examples/finetune.py                               # random SDM-UniPS + micro geometry branch
    python examples/finetune.py --checkpoint sdm_unips.pytmodel --vggt VGGT-1B/model.pt --steps 2000
    python examples/finetune.py --data scenes/                # PS-Perp scenes from `geoprior render`

Scenes: analytic glossy blobs (``geoprior.render.blob``) rendered in memory, or ``--data`` folders read with
``geoprior.data.PSPerpDataset``. Loss: MSE between predicted and true normals on the mask.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch
import torch.nn.functional as F

from geoprior import GeometryBranch
from geoprior.baselines import SDMUniPSNet
from geoprior_adapters.sdm_unips import graft, load_sdm_unips


def blob_scenes(count: int, size: int, num_images: int, seed: int) -> list[dict[str, torch.Tensor]]:
    """``count`` scenes: images [K, 3, S, S] (each divided by its max), mask [1, S, S], normal [3, S, S]."""
    from geoprior.render.blob import render_blob

    scenes = []
    for i in range(count):
        s = render_blob(size=size, num_lights=num_images, seed=seed + i)
        images = torch.from_numpy(s.images).permute(0, 3, 1, 2)
        images = images / images.amax(dim=(1, 2, 3), keepdim=True).clamp_min(1e-6)
        scenes.append({"images": images, "mask": torch.from_numpy(s.mask).float()[None],
                       "normal": torch.from_numpy(s.normals).permute(2, 0, 1)})
    return scenes


def folder_scenes(root: str, count: int, size: int, num_images: int, seed: int) -> list[dict[str, torch.Tensor]]:
    from geoprior.data import PSPerpDataset

    data = PSPerpDataset(root, image_size=size, num_images=num_images, augment=False, normalisation="max", seed=seed)
    return [{k: data[i][k] for k in ("images", "mask", "normal")} for i in range(min(count, len(data)))]


def sdm_inputs(batch: list[dict[str, torch.Tensor]]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Official SDM-UniPS call layout: I [B, 3, H, W, N], M [B, 1, H, W], nImgArray [B, 1]."""
    images = torch.stack([s["images"] for s in batch])  # [B, K, 3, H, W]
    mask = torch.stack([s["mask"] for s in batch])
    counts = torch.full((len(batch), 1), images.shape[1])
    return images.permute(0, 2, 3, 4, 1).contiguous(), mask, counts


def masked_loss_and_mae(pred: torch.Tensor, batch: list[dict[str, torch.Tensor]]) -> tuple[torch.Tensor, float]:
    """MSE on the mask and mean angular error (degrees), at the prediction's resolution."""
    size = pred.shape[-2:]
    gt = F.interpolate(torch.stack([s["normal"] for s in batch]), size=size, mode="nearest")
    mask = F.interpolate(torch.stack([s["mask"] for s in batch]), size=size, mode="nearest")[:, 0] > 0
    p, g = pred.permute(0, 2, 3, 1)[mask], gt.permute(0, 2, 3, 1)[mask]
    cos = (F.normalize(p, dim=-1) * F.normalize(g, dim=-1)).sum(-1).clamp(-1, 1)
    return F.mse_loss(p, g), float(torch.rad2deg(torch.acos(cos.detach())).mean())


@torch.no_grad()
def validate(model, scenes, args) -> float:
    model.eval()
    maes = []
    for i in range(0, len(scenes), args.batch):
        batch = scenes[i:i + args.batch]
        imgs, M, n = sdm_inputs(batch)
        pred = model(imgs, M, n, args.decoder_res, args.size, generator=torch.Generator().manual_seed(0))[0]
        maes.append(masked_loss_and_mae(pred, batch)[1])
    model.train()
    return float(np.mean(maes))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", help="SDM-UniPS weights (official keys); default: random initialisation")
    p.add_argument("--vggt", help="VGGT-1B model.pt for the geometry backbone (paper size); default: micro preset")
    p.add_argument("--data", help="folder of PS-Perp scenes (geoprior render); default: generated blobs")
    p.add_argument("--steps", type=int, default=30)
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--scenes", type=int, default=32, help="training scenes")
    p.add_argument("--val-scenes", type=int, default=6)
    p.add_argument("--images", type=int, default=6, help="images per scene")
    p.add_argument("--size", type=int, default=64, help="scene size (multiple of 32; also the canonical size)")
    p.add_argument("--decoder-res", type=int, default=32)
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--freeze-baseline", action="store_true",
                   help="train only the new columns (default when --checkpoint is given)")
    p.add_argument("--val-every", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch default)")
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)

    net = SDMUniPSNet(pixel_samples=4096)
    if args.checkpoint:
        load_sdm_unips(net, args.checkpoint)
    if args.vggt:
        branch, geo_res = GeometryBranch.from_vggt(args.vggt, preset="paper"), 518
    else:
        branch, geo_res = GeometryBranch.from_preset("micro"), 112
    train_baseline = not (args.freeze_baseline or args.checkpoint)
    model = graft(net, branch, geometry_resolution=geo_res, train_baseline=train_baseline)
    model.set_trainable(baseline=train_baseline, projector=True)
    model.train()

    make = (lambda n, s: folder_scenes(args.data, n, args.size, args.images, s)) if args.data else \
        (lambda n, s: blob_scenes(n, args.size, args.images, s))
    train_set, val_set = make(args.scenes, args.seed), make(args.val_scenes, args.seed + 10_000)
    trainable = list(model.trainable_parameters())
    opt = torch.optim.AdamW(trainable, lr=args.lr, weight_decay=0.05)
    print(f"grafted SDM-UniPS: {sum(p.numel() for p in trainable):,} trainable parameters "
          f"(baseline {'trainable' if train_baseline else 'frozen'}); {len(train_set)} train / "
          f"{len(val_set)} val scenes of {args.images} images at {args.size}²")
    first_mae = validate(model, val_set, args)
    print(f"step     0  val MAE {first_mae:6.2f}°")
    rng = np.random.default_rng(args.seed)
    g = torch.Generator().manual_seed(args.seed)
    start, losses = time.perf_counter(), []
    for step in range(1, args.steps + 1):
        batch = [train_set[i] for i in rng.choice(len(train_set), args.batch, replace=False)]
        imgs, M, n = sdm_inputs(batch)
        pred = model(imgs, M, n, args.decoder_res, args.size, generator=g)[0]
        loss, _ = masked_loss_and_mae(pred, batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(float(loss))
        if step % args.val_every == 0 or step == args.steps:
            mae = validate(model, val_set, args)
            print(f"step {step:5d}  loss {np.mean(losses[-args.val_every:]):.4f}  val MAE {mae:6.2f}°  "
                  f"({time.perf_counter() - start:.0f} s)", flush=True)
    print(f"\ntraining loss {np.mean(losses[:5]):.4f} -> {np.mean(losses[-5:]):.4f}; "
          f"validation MAE {first_mae:.2f}° -> {mae:.2f}°")


if __name__ == "__main__":
    main()

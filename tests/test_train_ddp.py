"""DistributedDataParallel on CPU: 2 processes on gloo match one process that sees the same global batch.

The workers set the torchrun environment (RANK, WORLD_SIZE, MASTER_ADDR, ...) and call the library as torchrun
would; decoder dropout is off so that one and two processes compute the same function.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import torch
import torch.distributed as dist
from helpers import free_port, preserved_global_state, start_ranks, write_perp_scenes
from torch.nn.parallel import DistributedDataParallel

from geoprior.data import SceneBatchSampler, SceneDataset, collate_scenes, derive_seed, find_scenes
from geoprior.train import TrainConfig, TrainingStep, build_model, gather_targets, normal_mse_loss, sample_pixels, train

WORLD = 2


def _config(data: Path, out: Path, batch_size: int) -> TrainConfig:
    return TrainConfig(data=(str(data),), out=str(out), preset="micro", image_size=32, batch_size=batch_size,
                       pixel_samples=64, num_images=(3, 4), steps=3, log_every=1, ckpt_every=10, val_fraction=0.0,
                       dropout=0.0, seed=5, progress=False, num_threads=1)


def _first_batch_loss(cfg: TrainConfig, net: torch.nn.Module, rank: int, world_size: int) -> torch.Tensor:
    """Loss of this rank's share of the first global batch (pixels drawn per scene from its sample seed)."""
    ds = SceneDataset(find_scenes(cfg.data[0]), image_size=cfg.image_size, num_images=cfg.num_images, seed=cfg.seed)
    keys = next(iter(SceneBatchSampler(len(ds), cfg.batch_size, num_images=cfg.num_images, seed=cfg.seed,
                                       rank=rank, world_size=world_size)))
    batch = collate_scenes([ds[k] for k in keys])
    ids = torch.stack([sample_pixels(batch["mask"][g, 0], cfg.pixel_samples,
                                     torch.Generator().manual_seed(derive_seed(k.seed, 9)))
                       for g, k in enumerate(keys)])
    loss, _ = normal_mse_loss(net(batch["images"], batch["mask"], ids), gather_targets(batch["normal"], ids))
    return loss


def _flat_grads(model: torch.nn.Module) -> torch.Tensor:
    return torch.cat([p.grad.flatten() for p in model.parameters() if p.requires_grad])


def _worker(rank: int, port: int, data: str, out: str, results: str) -> None:
    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(WORLD), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    torch.set_num_threads(1)
    dist.init_process_group("gloo")
    cfg = _config(Path(data), Path(out), batch_size=1)
    # 1. one DDP backward: averaged gradients, identical on both ranks
    torch.manual_seed(cfg.seed)
    model = build_model(cfg)
    net = DistributedDataParallel(TrainingStep(model))
    loss = _first_batch_loss(cfg, net, rank, WORLD)
    loss.backward()
    torch.save({"grads": _flat_grads(model), "loss": loss.detach()}, Path(results) / f"grads_{rank}.pt")
    # 2. the training loop under the torchrun environment (it reuses this process group)
    result = train(cfg)
    trained = {k: v for k, v in result.model.state_dict().items() if not k.startswith("aggregator.")}
    torch.save(trained, Path(results) / f"params_{rank}.pt")
    dist.destroy_process_group()


def test_two_gloo_processes_match_one_process(tmp_path: Path) -> None:
    data = write_perp_scenes(tmp_path / "data", 4)
    results = tmp_path / "results"
    results.mkdir()
    start_ranks(_worker, (free_port(), str(data), str(tmp_path / "ddp"), str(results)), WORLD)

    ranks = [torch.load(results / f"grads_{r}.pt", weights_only=True) for r in range(WORLD)]
    assert torch.equal(ranks[0]["grads"], ranks[1]["grads"])  # all-reduced
    assert not torch.equal(ranks[0]["loss"], ranks[1]["loss"])  # ... from different scenes

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with preserved_global_state():
            single_cfg = _config(data, tmp_path / "single", batch_size=WORLD)
            torch.manual_seed(single_cfg.seed)
            model = build_model(single_cfg)
            loss = _first_batch_loss(single_cfg, TrainingStep(model), 0, 1)
            loss.backward()
            torch.testing.assert_close(loss.detach(), (ranks[0]["loss"] + ranks[1]["loss"]) / 2, rtol=1e-5, atol=0)
            torch.testing.assert_close(_flat_grads(model), ranks[0]["grads"], rtol=1e-4, atol=1e-7)
            single = train(single_cfg)
    finally:
        torch.set_num_threads(threads)

    params = [torch.load(results / f"params_{r}.pt", weights_only=True) for r in range(WORLD)]
    assert params[0].keys() == params[1].keys()
    assert all(torch.equal(params[0][k], params[1][k]) for k in params[0])  # ranks never drift apart
    for key, value in params[0].items():
        torch.testing.assert_close(value, single.model.state_dict()[key], rtol=0, atol=2e-5, msg=key)

    def losses(run: Path) -> list[float]:
        return [json.loads(line)["loss"] for line in (run / "metrics.jsonl").read_text().splitlines()]

    ddp_losses, single_losses = losses(tmp_path / "ddp"), losses(tmp_path / "single")
    assert len(ddp_losses) == len(single_losses) == 3
    torch.testing.assert_close(torch.tensor(ddp_losses), torch.tensor(single_losses), rtol=1e-4, atol=0)

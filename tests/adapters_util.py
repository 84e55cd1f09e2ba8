"""Shared checks of the adapter tests: exactness at initialisation, one training step, frozen geometry, reload."""
from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import torch
from fixtures_util import shared_file_missing
from torch import Tensor, nn


def spec_dir() -> Path:
    env = os.environ.get("GEOPRIOR_SPEC")
    return Path(env) if env else Path(__file__).resolve().parents[1].parent / "shared" / "spec"


def read_key_listing(name: str, section: int = 0) -> dict[str, tuple[int, ...]]:
    """``key -> shape`` of one section (sections start with a '# ... Net(' header) of a spec key listing."""
    path = spec_dir() / name
    if not path.is_file():
        shared_file_missing(f"spec key listing {path} is absent (set GEOPRIOR_SPEC or place shared/ beside the repo)")
    sections: list[dict[str, tuple[int, ...]]] = []
    for line in path.read_text().splitlines():
        if line.startswith("# ") and "state_dict entries" in line:
            sections.append({})
        elif line and not line.startswith("#"):
            key, shape = line.split("\t")
            sections[-1][key] = tuple(int(s) for s in shape.strip("()").split(",") if s.strip())
    return sections[section]


def flags(module: nn.Module) -> dict[str, bool]:
    """``requires_grad`` of every parameter, by name."""
    return {n: p.requires_grad for n, p in module.named_parameters()}


def check_freezing_policy(model, user_flags: dict[str, bool]) -> None:
    """Lazy freezing: eval mode shows the host's own flags (those the user gave it), train mode freezes the
    baseline tensors (unless train_baseline), eval mode restores; trainable_parameters() follows the policy."""
    new = set(model.new_parameter_names())
    host_flags = {f"host.{k}": v for k, v in user_flags.items()}
    model.eval()
    assert {k: v for k, v in flags(model).items() if k in host_flags} == host_flags
    trainable = {id(p) for p in model.trainable_parameters()}
    names = {n for n, p in model.named_parameters() if id(p) in trainable}
    expected = set(new) | (set(host_flags) if model.train_baseline else set())
    if model.train_projector:
        expected |= {f"geometry.projector.{n}" for n, _ in model.geometry.projector.named_parameters()}
    assert names == expected
    model.train()
    assert {n for n, p in model.named_parameters() if p.requires_grad} == expected
    model.eval()
    assert {k: v for k, v in flags(model).items() if k in host_flags} == host_flags


def check_training_step(model, run: Callable[[nn.Module], Tensor]) -> None:
    """One SGD step on the trainable tensors changes the output; no gradient reaches the geometry branch,
    which stays in eval mode throughout."""
    with torch.no_grad():
        before = run(model.eval())
    model.train()
    assert not model.geometry.training and not any(m.training for m in model.geometry.modules())
    params = list(model.trainable_parameters())
    assert params and all(any(p is q for q in params) for p in model.new_parameters())
    assert {id(p) for p in model.parameters() if p.requires_grad} == {id(p) for p in params}  # frozen while training
    opt = torch.optim.SGD(params, lr=0.5)
    out = run(model)
    direction = torch.tensor([0.3, -0.5, 0.8]).view(1, 3, 1, 1)
    loss = -(out * direction).sum()
    loss.backward()
    assert all(p.grad is None for p in model.geometry.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.new_parameters())
    opt.step()
    assert not model.geometry.training
    with torch.no_grad():
        after = run(model.eval())
    assert not torch.equal(before, after)
    assert (before - after).abs().max() > 1e-6

"""What every graft shares: the wrapper module, geometry maps, freezing policy, checkpoints.

A graft never edits the host's ``forward`` code. It widens the host's layers in place (:mod:`.widen`) and
registers forward hooks on the host's submodules that concatenate geometry channels where the baseline's
anatomy allows it (``shared/spec/baselines.md``). Where a host bypasses module hooks (a driver calling
``net.forward(...)`` directly, as Uni MS-PS does), the graft replaces that network's ``forward`` on the instance
(:meth:`GraftedNetwork._replace_forward`), which the class's code then calls as before. The wrapper's
``forward`` is the host's ``forward``, so it takes the same arguments and returns the same structure. Hooks
and replaced forwards belong to the wrapper: :meth:`GraftedNetwork.remove_hooks` takes them off.
"""
from __future__ import annotations

import contextlib
import copy
import itertools
import logging
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from geoprior.checkpoint import CheckpointError, load_strict, save_safetensors, state_dict_from

from .widen import extra_parameter_names, extra_parameters

__all__ = ["GraftedNetwork", "build_graft", "check_graft_options", "host_for_graft", "load_baseline_weights",
           "load_grafted", "save_grafted",
           "split_counts", "unchanged_on_failure"]

_logger = logging.getLogger(__name__)


def split_counts(num_images: Tensor | Sequence[int] | int, total: int) -> list[int]:
    """Images per batch element from SDM-style ``nImgArray`` ([B, 1] tensor, array or list); checked to sum to total."""
    counts = [int(n) for n in torch.as_tensor(num_images).flatten().tolist()]
    if sum(counts) != total:
        raise ValueError(f"nImgArray {counts} sums to {sum(counts)}, but the encoder got {total} images")
    return counts


def host_for_graft(net: nn.Module, inplace: bool) -> nn.Module:
    """``net`` itself (``inplace``) or a deep copy, so that the caller's network stays a usable reference."""
    return net if inplace else copy.deepcopy(net)


def check_graft_options(geometry: nn.Module, geometry_resolution: int | tuple[int, int],
                        input_scaling: str) -> tuple[int, int]:
    """The options every graft shares, checked before anything is changed -> (height, width) for the branch."""
    size = (geometry_resolution,) * 2 if isinstance(geometry_resolution, int) else tuple(geometry_resolution)
    patch = int(getattr(getattr(geometry, "backbone", None), "patch_size", 14))
    if len(size) != 2 or any(int(s) != s or s <= 0 or s % patch for s in size):
        raise ValueError(f"geometry_resolution must be positive multiples of the patch size {patch}, got {size}")
    if input_scaling not in ("max", "none"):
        raise ValueError(f"input_scaling must be 'max' or 'none', got {input_scaling!r}")
    return int(size[0]), int(size[1])


_MISSING = object()


@contextlib.contextmanager
def unchanged_on_failure(net: nn.Module) -> Iterator[None]:
    """Put ``net`` back as it was if the body raises: every module's children (widening swaps them), forward
    hooks and instance ``forward``. So a graft that fails half-way (a layer that cannot be widened after another
    was) leaves an ``inplace`` host exactly as the caller gave it."""
    saved = [(m, dict(m._modules), dict(m._forward_hooks), dict(m._forward_pre_hooks),
              dict(m._forward_hooks_with_kwargs), dict(m._forward_pre_hooks_with_kwargs),
              m.__dict__.get("forward", _MISSING)) for m in net.modules()]
    try:
        yield
    except BaseException:
        for module, children, hooks, pre_hooks, hook_kwargs, pre_kwargs, forward in saved:
            for table, before in ((module._modules, children), (module._forward_hooks, hooks),
                                  (module._forward_pre_hooks, pre_hooks),
                                  (module._forward_hooks_with_kwargs, hook_kwargs),
                                  (module._forward_pre_hooks_with_kwargs, pre_kwargs)):
                table.clear()
                table.update(before)
            if forward is _MISSING:
                module.__dict__.pop("forward", None)
            else:
                module.__dict__["forward"] = forward
        raise


def build_graft(cls: type[GraftedNetwork], net: nn.Module, branch: nn.Module, *, inplace: bool,
                geometry_resolution: int | tuple[int, int], input_scaling: str, **options) -> GraftedNetwork:
    """``cls(host, branch, ...)`` on ``net`` (``inplace``) or a deep copy: the shared options are checked first,
    and a failure while widening leaves ``net`` unchanged (:func:`unchanged_on_failure`)."""
    check_graft_options(branch, geometry_resolution, input_scaling)
    host = host_for_graft(net, inplace)
    with unchanged_on_failure(host):
        return cls(host, branch, geometry_resolution=geometry_resolution, input_scaling=input_scaling, **options)


class GraftedNetwork(nn.Module):
    """A host PS network with a concatenated geometry branch. Subclasses add the hooks of one baseline.

    Children: ``host`` (the baseline, widened in place) and ``geometry`` (a GeometryBranch,
    images [B, K, 3, H, W] in [0, 1] -> [B, K, C, H/2, W/2]). State-dict keys: ``host.<baseline keys>``
    (unchanged names and shapes), ``host.<widened layer>.*_extra`` (new) and ``geometry.*``.

    Freezing policy (what trains; :meth:`trainable_parameters` is the optimizer's list):
    * the new ``*_extra`` tensors always train;
    * the geometry backbone never trains (no grad, always eval, run without autograd); its projector trains only
      after ``set_trainable(..., projector=True)``;
    * the baseline's own tensors train only with ``train_baseline``.

    The host's ``requires_grad`` flags are *not* changed by grafting: CPU kernels choose their algorithm by them
    (``matmul`` folds a non-contiguous input into one matrix product when the weight requires grad), so
    flipping them would change the host's output. In eval mode the host keeps exactly the flags the user gave it,
    hence its own numbers. Freezing is lazy: :meth:`train` sets the baseline tensors' flags to ``train_baseline``
    (no gradients are computed for a frozen baseline), :meth:`eval` restores the user's flags. Cost: none at
    inference under ``torch.no_grad()`` (as upstream runs it); a forward in eval mode *with* autograd on records
    the graph through the host's trainable tensors, as the un-grafted host would.
    """

    def __init__(self, host: nn.Module, geometry: nn.Module, *, geometry_resolution: int | tuple[int, int],
                 train_baseline: bool = False, input_scaling: str = "max") -> None:
        super().__init__()
        self.host = host
        self.geometry = geometry
        self.geometry_resolution: tuple[int, int] = check_graft_options(geometry, geometry_resolution,
                                                                        input_scaling)
        self.input_scaling = input_scaling
        self._handles: list[torch.utils.hooks.RemovableHandle] = []
        self._replaced: list[nn.Module] = []
        self._user_flags: dict[str, bool] | None = None  # the host's requires_grad flags while training
        self.set_trainable(baseline=train_baseline)

    # --- what the host sees --------------------------------------------------------------------------
    def forward(self, *args, **kwargs):
        """Exactly the host's forward (same arguments, same return structure)."""
        return self.host(*args, **kwargs)

    @property
    def geometry_channels(self) -> int:
        return int(self.geometry.out_channels)

    def geometry_maps(self, images: Tensor, size: tuple[int, int] | None = None) -> Tensor:
        """Geometry features of image stacks, resampled to the host's feature grid.

        images [B, K, 3, H, W] (any positive scale; with ``input_scaling="max"`` each image is divided by its
        maximum, giving [0, 1]) -> bilinear resize to ``geometry_resolution`` -> branch ->
        [B, K, C, *geometry_resolution / 2] -> bilinear resize -> [B, K, C, *size] (no resize if size is None),
        in the dtype of ``images``.
        """
        B, K, _, H, W = images.shape
        param = next(self.geometry.parameters())
        x = images.detach().to(param.dtype).flatten(0, 1)
        if self.input_scaling == "max":
            x = x / x.amax(dim=(1, 2, 3), keepdim=True).clamp_min(1e-8)
        if (H, W) != self.geometry_resolution:
            shrink = H > self.geometry_resolution[0] or W > self.geometry_resolution[1]
            x = F.interpolate(x, size=self.geometry_resolution, mode="bilinear", align_corners=False,
                              antialias=shrink)
        self.geometry.eval()
        with torch.set_grad_enabled(torch.is_grad_enabled() and self.train_projector):
            maps = self.geometry(x.unflatten(0, (B, K)))
        if size is not None and tuple(size) != tuple(maps.shape[-2:]):
            maps = F.interpolate(maps.flatten(0, 1), size=tuple(size), mode="bilinear", align_corners=False)
            maps = maps.unflatten(0, (B, K))
        return maps.to(images.dtype)

    def _hook(self, module: nn.Module, fn, *, pre: bool = False) -> None:
        """Register ``fn(module, args, kwargs[, output])`` on ``module``; the wrapper owns the handle."""
        register = module.register_forward_pre_hook if pre else module.register_forward_hook
        self._handles.append(register(fn, with_kwargs=True))

    def _replace_forward(self, module: nn.Module, fn: Callable) -> None:
        """Make ``module.forward`` (looked up on the instance by ``module(...)`` and by direct ``module.forward(...)``
        calls alike) be ``fn``; :meth:`remove_hooks` restores the class's forward."""
        if "forward" in vars(module):
            raise ValueError(f"{type(module).__name__} already has a replaced forward (grafted twice?)")
        module.forward = fn
        self._replaced.append(module)

    def remove_hooks(self) -> None:
        """Detach the graft from the host's forward (the widened layers stay)."""
        for h in self._handles:
            h.remove()
        self._handles.clear()
        for m in self._replaced:
            vars(m).pop("forward", None)
        self._replaced.clear()

    # --- freezing policy -----------------------------------------------------------------------------
    def set_trainable(self, *, baseline: bool, projector: bool = False) -> "GraftedNetwork":
        """Choose what trains: the new ``*_extra`` tensors always; the geometry projector iff ``projector``
        (useful when the projector is fresh, e.g. VGGT-1B weights, which carry no 128-channel projector); the
        baseline tensors iff ``baseline``. The geometry branch's flags are set now (it is ours and never changes
        the host's numbers); the host's flags only while training (see the class docstring)."""
        projector_module = getattr(self.geometry, "projector", None)
        if projector and projector_module is None:
            raise ValueError("this geometry branch has no 'projector' to train")
        self.geometry.requires_grad_(False)
        if projector:
            projector_module.requires_grad_(True)
        self.train_projector = projector
        self.geometry.eval()
        for p in extra_parameters(self.host):
            p.requires_grad_(True)
        self.train_baseline = baseline
        if self._user_flags is not None:  # already training: apply the new policy now
            self._freeze_baseline()
        return self

    def train(self, mode: bool = True) -> "GraftedNetwork":
        """Train mode freezes the baseline tensors (unless ``train_baseline``); eval mode gives the host back
        the ``requires_grad`` flags it had. The geometry branch stays in eval mode."""
        super().train(mode)
        self.geometry.eval()  # frozen branch: no dropout, no running statistics
        if mode:
            self._freeze_baseline()
        else:
            self._restore_baseline()
        return self

    def _baseline_parameters(self) -> Iterator[tuple[str, nn.Parameter]]:
        new = {id(p) for p in extra_parameters(self.host)}
        return ((n, p) for n, p in self.host.named_parameters() if id(p) not in new)

    def _freeze_baseline(self) -> None:
        if self._user_flags is None:
            self._user_flags = {n: p.requires_grad for n, p in self._baseline_parameters()}
        for _, p in self._baseline_parameters():
            p.requires_grad_(self.train_baseline)

    def _restore_baseline(self) -> None:
        if self._user_flags is None:
            return
        for n, p in self._baseline_parameters():
            p.requires_grad_(self._user_flags.get(n, p.requires_grad))
        self._user_flags = None

    def new_parameters(self) -> Iterator[nn.Parameter]:
        """The tensors the graft added (zero-initialised input columns, new LayerNorm)."""
        return extra_parameters(self.host)

    def trainable_parameters(self) -> Iterator[nn.Parameter]:
        """What the policy trains (hand these to the optimizer): the new tensors, the projector with
        ``projector=True``, the baseline with ``train_baseline``. Independent of the current flags."""
        groups: list[Iterable[nn.Parameter]] = [self.new_parameters()]
        if self.train_projector:
            groups.append(self.geometry.projector.parameters())
        if self.train_baseline:
            groups.append(p for _, p in self._baseline_parameters())
        seen: set[int] = set()
        for p in itertools.chain(*groups):
            if id(p) not in seen:
                seen.add(id(p))
                yield p

    def new_parameter_names(self) -> list[str]:
        return extra_parameter_names(self.host, prefix="host")

    # --- checkpoints -----------------------------------------------------------------------------------
    def load_baseline_state_dict(self, state_dict: Mapping[str, Tensor], *, ignore_prefixes: Iterable[str] = (),
                                 source: str = "baseline weights") -> "GraftedNetwork":
        """Load the baseline's own weights (its key names) into ``host``, strictly.

        Every host tensor must come from ``state_dict`` with its exact shape, except the graft's new ``*_extra``
        tensors (absent by design; they keep their values) and keys under ``ignore_prefixes`` (skipped in the
        file, kept in the host, e.g. a stand-in's encoder). Problems raise :class:`CheckpointError` naming
        the missing, unexpected and mis-shaped keys.
        """
        ignore = tuple(ignore_prefixes)
        new = set(extra_parameter_names(self.host))
        clash = [k for k in state_dict if k in new]
        if clash:
            raise CheckpointError(f"{source} holds the graft's own tensors {clash[:3]}: load it with load_grafted")
        own = self.host.state_dict()
        sd = {k: v for k, v in state_dict.items() if not (ignore and k.startswith(ignore))}
        sd.update({k: v for k, v in own.items() if k in new or (ignore and k.startswith(ignore))})
        load_strict(self.host, sd, source=source)
        _logger.info("loaded %d baseline tensors; %d new tensors keep their initialisation", len(sd) - len(new),
                     len(new))
        return self


def save_grafted(model: GraftedNetwork, path: str | Path, *, include_geometry: bool = True) -> Path:
    """Write the grafted model's state dict as ``.safetensors`` (without ``geometry.*`` if asked)."""
    sd = model.state_dict()
    if not include_geometry:
        sd = {k: v for k, v in sd.items() if not k.startswith("geometry.")}
    return save_safetensors(sd, path)


def load_grafted(model: GraftedNetwork, path_or_state: str | Path | Mapping[str, Tensor]) -> GraftedNetwork:
    """Strictly load a file written by :func:`save_grafted` into a model grafted the same way.

    A file without any ``geometry.*`` key leaves the geometry branch as it is (e.g. loaded from VGGT).
    """
    sd, source = state_dict_from(path_or_state)
    if not any(k.startswith("geometry.") for k in sd):
        sd.update({f"geometry.{k}": v for k, v in model.geometry.state_dict().items()})
    load_strict(model, sd, source=source)
    return model


def load_baseline_weights(model: nn.Module, path_or_state: str | Path | Mapping[str, Tensor], *, label: str,
                          filter_fn: Callable[[Mapping[str, Tensor]], dict[str, Tensor]],
                          ignore_prefixes: Sequence[str] = (), filename: str | None = None,
                          revision: str | None = None, sha256: str | None = None) -> nn.Module:
    """A baseline's weights into a plain host (every key must match) or a :class:`GraftedNetwork` (the graft's new
    ``*_extra`` tensors keep their values), strictly; keys under ``ignore_prefixes`` keep the host's.

    ``path_or_state``: a state dict, or weights named as :func:`geoprior.hub.resolve_weights` names them (file,
    folder, Hub repo id, with ``filename`` / ``revision`` / ``sha256``); ``filter_fn`` takes the file's keys to the
    host's. A host built under :func:`geoprior.checkpoint.parameters_on_meta` takes the file's tensors (one copy).
    """
    raw, where = state_dict_from(path_or_state, filename=filename, revision=revision, sha256=sha256)
    source = f"{label} {where}"
    sd = filter_fn(raw)
    ignore = tuple(ignore_prefixes)
    if isinstance(model, GraftedNetwork):
        return model.load_baseline_state_dict(sd, ignore_prefixes=ignore, source=source)
    if ignore:
        sd = {k: v for k, v in sd.items() if not k.startswith(ignore)}
        sd.update({k: v for k, v in model.state_dict().items() if k.startswith(ignore)})
    return load_strict(model, sd, source=source)


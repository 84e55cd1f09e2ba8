"""What every graft shares: the wrapper module, geometry maps, freezing policy, checkpoints.

A graft never edits the host's ``forward``. It widens the host's layers in place (:mod:`.widen`) and
registers forward hooks on the host's submodules that concatenate geometry channels where the baseline's
anatomy allows it (``shared/spec/baselines.md``). The wrapper's ``forward`` is the host's ``forward``, so it
takes the same arguments and returns the same structure. The hooks belong to the wrapper: they only fire
while it exists, and :meth:`GraftedNetwork.remove_hooks` takes them off.
"""
from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from geoprior.checkpoint import CheckpointError, check_state_dict, load_strict, read_state_dict, save_safetensors

from .widen import extra_parameter_names, extra_parameters, get_module, widen_attention_block

__all__ = ["GraftedNetwork", "save_grafted", "load_grafted", "split_counts"]

_logger = logging.getLogger(__name__)


def split_counts(num_images: Tensor | Sequence[int] | int, total: int) -> list[int]:
    """Images per batch element from SDM-style ``nImgArray`` ([B, 1] tensor, array or list); checked to sum to total."""
    counts = [int(n) for n in torch.as_tensor(num_images).flatten().tolist()]
    if sum(counts) != total:
        raise ValueError(f"nImgArray {counts} sums to {sum(counts)}, but the encoder got {total} images")
    return counts


class GraftedNetwork(nn.Module):
    """A host PS network with a concatenated geometry branch. Subclasses add the hooks of one baseline.

    Children: ``host`` (the baseline, widened in place) and ``geometry`` (a GeometryBranch,
    images [B, K, 3, H, W] in [0, 1] -> [B, K, C, H/2, W/2]). State-dict keys: ``host.<baseline keys>``
    (unchanged names and shapes), ``host.<widened layer>.*_extra`` (new) and ``geometry.*``.

    Freezing policy: the geometry backbone never trains (no grad, always eval, run without autograd); its
    projector trains only after ``set_trainable(..., projector=True)``; the baseline trains only when
    ``train_baseline``; the new ``*_extra`` tensors always train.
    """

    def __init__(self, host: nn.Module, geometry: nn.Module, *, geometry_resolution: int | tuple[int, int],
                 train_baseline: bool = False, input_scaling: str = "max") -> None:
        super().__init__()
        self.host = host
        self.geometry = geometry
        size = (geometry_resolution,) * 2 if isinstance(geometry_resolution, int) else tuple(geometry_resolution)
        patch = int(getattr(getattr(geometry, "backbone", None), "patch_size", 14))
        if len(size) != 2 or any(s <= 0 or s % patch for s in size):
            raise ValueError(f"geometry_resolution must be positive multiples of the patch size {patch}, got {size}")
        if input_scaling not in ("max", "none"):
            raise ValueError(f"input_scaling must be 'max' or 'none', got {input_scaling!r}")
        self.geometry_resolution: tuple[int, int] = size  # type: ignore[assignment]
        self.input_scaling = input_scaling
        self._handles: list[torch.utils.hooks.RemovableHandle] = []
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
        [B, K, C, *geometry_resolution / 2] -> bilinear resize -> [B, K, C, *size] (no resize if size is None).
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

    def remove_hooks(self) -> None:
        """Detach the graft from the host's forward (the widened layers stay)."""
        for h in self._handles:
            h.remove()
        self._handles.clear()

    # --- freezing policy -----------------------------------------------------------------------------
    def set_trainable(self, *, baseline: bool, projector: bool = False) -> "GraftedNetwork":
        """Geometry backbone frozen; its DPT projector trainable iff ``projector`` (useful when the projector is
        fresh, e.g. VGGT-1B weights, which carry no 128-channel projector); baseline tensors trainable iff
        ``baseline``; new ``*_extra`` tensors always trainable."""
        self.geometry.requires_grad_(False)
        projector_module = getattr(self.geometry, "projector", None)
        if projector and projector_module is None:
            raise ValueError("this geometry branch has no 'projector' to train")
        if projector:
            projector_module.requires_grad_(True)
        self.train_projector = projector
        self.geometry.eval()
        self.host.requires_grad_(baseline)
        for p in extra_parameters(self.host):
            p.requires_grad_(True)
        self.train_baseline = baseline
        return self

    def train(self, mode: bool = True) -> "GraftedNetwork":
        super().train(mode)
        self.geometry.eval()  # frozen branch: no dropout, no running statistics
        return self

    def new_parameters(self) -> Iterator[nn.Parameter]:
        """The tensors the graft added (zero-initialised input columns, new LayerNorm)."""
        return extra_parameters(self.host)

    def trainable_parameters(self) -> Iterator[nn.Parameter]:
        return (p for p in self.parameters() if p.requires_grad)

    def new_parameter_names(self) -> list[str]:
        return extra_parameter_names(self.host, prefix="host")

    # --- checkpoints -----------------------------------------------------------------------------------
    def load_baseline_state_dict(self, state_dict: Mapping[str, Tensor], *,
                                 ignore_prefixes: Iterable[str] = ()) -> "GraftedNetwork":
        """Load the baseline's own weights (its key names) into ``host``.

        Strict except for the graft's new ``*_extra`` tensors (missing by design, left as they are) and keys
        under ``ignore_prefixes`` (e.g. a stand-in's encoder); shapes must match exactly.
        """
        ignore = tuple(ignore_prefixes)
        sd = {k: v for k, v in state_dict.items() if not k.startswith(ignore)} if ignore else dict(state_dict)
        missing, unexpected, mismatched = check_state_dict(self.host, sd)
        new = set(extra_parameter_names(self.host))
        missing = [k for k in missing if k not in new and not (ignore and k.startswith(ignore))]
        if missing or unexpected or mismatched:
            raise CheckpointError(
                f"baseline weights do not match {type(self.host).__name__}: {len(missing)} missing "
                f"(e.g. {missing[:3]}), {len(unexpected)} unexpected (e.g. {unexpected[:3]}), "
                f"{len(mismatched)} mis-shaped (e.g. {mismatched[:3]})")
        self.host.load_state_dict(sd, strict=False)
        _logger.info("loaded %d baseline tensors; %d new tensors keep their initialisation", len(sd), len(new))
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
    sd = dict(path_or_state) if isinstance(path_or_state, Mapping) else read_state_dict(path_or_state)
    source = "state dict" if isinstance(path_or_state, Mapping) else str(path_or_state)
    if not any(k.startswith("geometry.") for k in sd):
        sd.update({f"geometry.{k}": v for k, v in model.geometry.state_dict().items()})
    load_strict(model, sd, source=source)
    return model


#: First set-attention blocks that read the GLC in SDM-UniPS-family decoders.
UPSAMPLE_BLOCK = "glc_upsample.comm.enc.0.mab"
AGGREGATION_BLOCK = "glc_aggregation.aggregation.enc.0.mab"


def widen_glc_consumers(net: nn.Module, required: Sequence[str], extra: int, *, widen_aggregation: bool) -> int:
    """Check ``net`` has every attribute path in ``required``, then widen ``UPSAMPLE_BLOCK`` (and, with
    ``widen_aggregation``, ``AGGREGATION_BLOCK``) by ``extra`` zero-initialised input channels.

    Returns the upsampling block's original input width.
    """
    for path in required:
        get_module(net, path)  # raises with the path that is missing
    mab = get_module(net, UPSAMPLE_BLOCK)
    base_in = mab.fc_q.in_features
    widen_attention_block(mab, extra)
    if widen_aggregation:
        widen_attention_block(get_module(net, AGGREGATION_BLOCK), extra)
    return base_in

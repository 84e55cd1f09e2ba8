"""The model a run trains: built from its preset, initialised from a weight file, partly frozen; its state saved
without the frozen weights and loaded back."""
from __future__ import annotations

import dataclasses
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path

from torch import Tensor, nn

from geoprior.branches import MoGeBackbone, TimmBackbone
from geoprior.checkpoint import CheckpointError, load_strict, read_weights_file, state_dict_of
from geoprior.models import GeoUniPS, get_config
from geoprior.models.geounips import read_pretrained
from geoprior.models.sidecar import identify_weights

from .settings import TrainConfig

__all__ = ["GEOMETRY_TASK_PREFIX", "apply_freeze", "build_model", "load_init", "load_model_state", "model_state"]

_logger = logging.getLogger(__name__)

#: Prefix of the geometry task's projector and head in its ``backbone.safetensors``
#: (:mod:`geoprior.train.geometry_task`).
GEOMETRY_TASK_PREFIX = "geometry_task."
_FREEZE_ALIASES: dict[str, tuple[str, ...]] = {"none": (), "encoder": ("geometry", "light")}


def build_model(cfg: TrainConfig) -> GeoUniPS:
    """Fresh GeoUniPS of ``cfg.preset`` (decoder dropout replaced by ``cfg.dropout`` when given), running at
    ``cfg.precision``."""
    config = get_config(cfg.preset)
    if cfg.dropout is not None:
        config = dataclasses.replace(config, decoder=dataclasses.replace(config.decoder, dropout=cfg.dropout))
    model = GeoUniPS(config)
    model.precision = cfg.precision
    return model


def _frozen_parameter_names(model: nn.Module) -> set[str]:
    return {name for name, p in model.named_parameters() if not p.requires_grad}


def model_state(model: nn.Module, *, include_frozen: bool) -> dict[str, Tensor]:
    """state_dict (official names) without the frozen parameters unless ``include_frozen``."""
    state = model.state_dict()
    if include_frozen:
        return state
    frozen = {p.data_ptr() for p in model.parameters() if not p.requires_grad and p.numel()}
    return {k: v for k, v in state.items() if v.data_ptr() not in frozen or not v.numel()}


def load_model_state(model: nn.Module, state: Mapping[str, Tensor], *, source: str) -> None:
    """Load a checkpoint's model state; only frozen parameters may be missing (they are not saved by default)."""
    result = model.load_state_dict(dict(state), strict=False)
    frozen = _frozen_parameter_names(model)
    missing = [k for k in result.missing_keys if k not in frozen]
    if missing or result.unexpected_keys:
        raise CheckpointError(f"{source}: {len(missing)} missing (e.g. {missing[:3]}), "
                              f"{len(result.unexpected_keys)} unexpected (e.g. {result.unexpected_keys[:3]}) keys")


def load_init(model: GeoUniPS, path: str | Path, *, projector: bool = False) -> None:
    """Initialise ``model`` from a weight file, strictly.

    Official ``ckpt.pytmodel`` or our ``.safetensors`` (whole model, read as ``GeoUniPS.from_pretrained`` reads it), a
    VGGT-1B ``model.pt`` (geometry backbone only), a MoGe ``model.pt`` (a MoGe geometry backbone), or a training
    checkpoint of ours that holds every tensor (``save_frozen``); the file's kind is
    :func:`~geoprior.models.sidecar.identify_weights`'s. A preset whose geometry backbone is a timm ViT also takes
    a DINOv2, VGGT-1B or timm file for that backbone (:meth:`~geoprior.branches.TimmBackbone.load_weights`).
    ``projector``: the file is a geometry-task ``backbone.safetensors``; also load its pretrained projector into
    ``model.geometry.projector``.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"init checkpoint not found: {path}")
    if projector and path.suffix in (".pt", ".pth"):
        raise CheckpointError(f"{path}: init_projector needs a geometry-task backbone.safetensors "
                              "(geoprior train --task geometry), not a .pt file")
    obj = read_weights_file(path)
    kind = identify_weights(obj)
    if kind.name == "moge":
        try:
            backbone = kind.key_filter(obj)
        except CheckpointError as err:  # the filter knows the tensors, not the file: name it
            raise CheckpointError(f"{path}: {err}") from err
        _init_from_moge(model, backbone, path)
    elif kind.name == "training":
        load_strict(model, kind.key_filter(obj), source=f"{path} (a checkpoint without frozen weights cannot "
                                                        "initialise a model: use the run's model.safetensors)")
        _logger.info("initialised from training checkpoint %s (step %d)", path, obj["step"])  # type: ignore[index]
    elif isinstance(getattr(model.geometry, "backbone", None), TimmBackbone) and not projector \
            and kind.name in ("vggt-1b", "other"):  # a DINOv2, VGGT-1B or timm file
        model.geometry.backbone.load_weights(state_dict_of(obj, source=str(path)), source=str(path))
        _logger.info("timm geometry backbone initialised from %s", path)
    elif kind.name == "vggt-1b":
        if model.geometry is None:
            raise CheckpointError(f"{path}: VGGT weights, but preset has no geometry branch")
        load_strict(model.geometry.backbone, kind.key_filter(obj), source=str(path))
        _logger.info("geometry backbone initialised from VGGT weights %s", path)
        if projector:
            _init_projector(model, state_dict_of(obj), path)
    elif projector:
        raise CheckpointError(f"{path}: init_projector needs a geometry-task backbone.safetensors "
                              "(geoprior train --task geometry), not a whole model")
    else:  # a whole GeoUniPS, read as from_pretrained reads it (which names another kind of file)
        del obj  # read again there: one copy of a 5 GB file in memory at a time, not two
        load_strict(model, read_pretrained(path, model.config).state_dict, source=str(path))
        _logger.info("initialised from %s", path)


def _init_projector(model: GeoUniPS, state: Mapping[str, Tensor], path: Path) -> None:
    """The geometry task's pretrained projector (``geometry_task.projector.*``) into the geometry branch."""
    prefix = f"{GEOMETRY_TASK_PREFIX}projector."
    projector_state = {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}
    if not projector_state:
        raise CheckpointError(f"{path}: no '{prefix}*' tensors (VGGT's own weights have no projector for us); "
                              "drop init_projector or use a backbone.safetensors of geoprior train --task geometry")
    load_strict(model.geometry.projector, projector_state, source=f"{path} ({prefix}*)")
    _logger.info("geometry projector initialised from %s", path)


def _init_from_moge(model: GeoUniPS, backbone_state: Mapping[str, Tensor], path: Path) -> None:
    """A MoGe ``model.pt``'s DINOv2 tensors into a MoGe geometry backbone (strict), nothing else."""
    backbone = model.geometry.backbone if model.geometry is not None else None
    if not isinstance(backbone, MoGeBackbone):
        raise CheckpointError(f"{path}: MoGe weights, but the preset's geometry branch is not a MoGe backbone "
                              "(use a *_moge preset)")
    load_strict(backbone.backbone, backbone_state, source=str(path))
    _logger.info("geometry backbone initialised from MoGe weights %s", path)


def apply_freeze(model: GeoUniPS, names: Sequence[str]) -> list[nn.Module]:
    """Freeze submodules by name ("encoder" = both branches; "none" = nothing extra) -> the frozen modules.

    The geometry backbone is always frozen by the model itself. Raises ValueError for an unknown name or when
    nothing trainable is left.
    """
    frozen: list[nn.Module] = []
    for name in names:
        for target in _FREEZE_ALIASES.get(name, (name,)):
            try:
                module = model.get_submodule(target)
            except AttributeError:
                module = None
            if module is None:
                raise ValueError(f"cannot freeze {name!r}: {type(model).__name__} has no submodule {target!r} "
                                 "(try encoder, geometry, light, light.projector, geometry.projector, decoder)")
            module.requires_grad_(False)
            frozen.append(module)
    if not any(p.requires_grad for p in model.parameters()):
        raise ValueError(f"freeze={list(names)} leaves no trainable parameter")
    return frozen

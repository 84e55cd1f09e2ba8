"""Uni MS-PS adapter: concatenate geometry into the per-pixel convolutional decoder (baselines.md §3, attachment a).

Uni MS-PS (``Transformer_8``, one per scale in ``Transformer_multi_res_7``) pools its per-image encoder
features over the images into p1 64@H, p2 128@H/2, p3 256@H/4, p4 512@H/8 and decodes them with
``up_block{1,2,3}`` (ConvTranspose2d 4/2/1 + LeakyReLU, each followed by a concat with the next pool) and
``output_block`` (3x3 conv -> 3). No normalisation sits in front of these convolutions, so zero-initialised
new input channels are exact. ``site`` picks where the geometry map is concatenated:

==============  =========  ===================================  ===================
site            scale      widened layer                        default in-width
==============  =========  ===================================  ===================
``up_block2``   H/4        ``up_block2.0`` (ConvTranspose2d)    768 -> 768 + C
``up_block3``   H/2        ``up_block3.0`` (ConvTranspose2d)    384 -> 384 + C
``output_block``  H        ``output_block`` (Conv2d)            192 -> 192 + C
==============  =========  ===================================  ===================

The decoder has no image axis, so the geometry map is the mean over the K images of the branch's maps
(the images of a PS stack share one viewpoint), computed from the first three input channels (RGB;
``Net_stage`` and calibrated nets carry the previous normal / light directions after them) at every call of
the stage network, and appended at the site in the site input's dtype and memory format.

The real multi-scale driver ``Transformer_multi_res_7`` calls ``self.Net_first.forward([x, mask])`` and
``self.Net_stage.forward(...)`` *directly* (``forward_stage``), per scale and per 256² patch, which bypasses
module hooks. :func:`graft` therefore accepts the driver itself: it widens the site of both ``Net_first`` and
``Net_stage`` and replaces their ``forward`` on the instance, so every pass the driver runs computes the
geometry of its own input; the driver keeps its methods, signatures and outputs (``model.process(x, nb_stage)``
runs upstream's ``process``; ``model(...)`` its ``forward``). A single ``Transformer_8`` is grafted the same way.

Exactness: the grafted host's normals equal the host's own (``torch.equal``) at step 0 in float32 with the
host's ``requires_grad`` flags as the user left them (upstream inference keeps them trainable and only wraps the
call in ``torch.no_grad()``; freezing them would change CPU ``Linear`` rounding on the permuted pooling input).

The tests graft :class:`geoprior_adapters.testing.UniMSPSStandIn` (one ``Transformer_8`` with the real decoder
layers) and :class:`geoprior_adapters.testing.UniMSPSDriverStandIn` (the driver's calling convention), faithful
minimal stand-ins (the test support module says what they mirror); their old paths here warn (``CHANGELOG.md``).

Checkpoints (:func:`load_uni_msps`), strict, key problems named. Supported layouts (assumed from upstream's
``Transformer_multi_res_7.load_weights``, which loads ``torch.load(file)`` strictly into the driver; the
released ``model_{un,}calibrated.pth`` was not available to verify):
* a driver file: ``Net_first.<Transformer_8 keys>`` and ``Net_stage.<Transformer_8 keys>``;
* a single ``Transformer_8`` state dict (``patch_embed1.proj.weight`` ... ``output_block.bias``);
* either of them wrapped (``{"state_dict": ...}`` / ``{"model": ...}``) or with DataParallel ``module.``.
A driver loads a driver file; a single network loads a single file or one ``sub_network`` of a driver file.
"""
from __future__ import annotations

import functools
from collections.abc import Mapping
from pathlib import Path

import torch.nn.functional as F
from torch import Tensor, nn

from geoprior._moved import moved_names
from geoprior.checkpoint import CheckpointError, load_strict, state_dict_from, strip_prefix

from .grafting import GraftedNetwork, build_graft
from .widen import concat_like, get_module, widen_module

__all__ = ["GraftedUniMSPS", "graft", "filter_uni_msps", "load_uni_msps", "stage_networks", "SITES",
           "DECODER_PREFIXES", "DRIVER_STAGES"]

SITES: dict[str, str] = {"up_block2": "up_block2.0", "up_block3": "up_block3.0", "output_block": "output_block"}
DECODER_PREFIXES = ("up_block1.", "up_block2.", "up_block3.", "output_block.")

#: The test stand-ins that lived here (deprecated: geoprior._moved, CHANGELOG.md).
__getattr__ = moved_names(__name__)


#: The stage networks of the multi-resolution driver ``Transformer_multi_res_7``.
DRIVER_STAGES = ("Net_first", "Net_stage")


def stage_networks(net: nn.Module) -> dict[str, nn.Module]:
    """``{"Net_first": ..., "Net_stage": ...}`` for a driver, ``{"": net}`` for a single ``Transformer_8``."""
    if all(isinstance(getattr(net, n, None), nn.Module) for n in DRIVER_STAGES):
        return {n: getattr(net, n) for n in DRIVER_STAGES}
    if isinstance(getattr(net, "output_block", None), nn.Module):
        return {"": net}
    raise TypeError(f"{type(net).__name__} is neither a Uni MS-PS Transformer_8 (no 'output_block') nor a "
                    f"Transformer_multi_res_7 driver (no 'Net_first' / 'Net_stage')")


class _StageForward:
    """Stands in a stage network's ``forward`` (on the instance): the graft computes the geometry of the call's
    input, then the class's own forward runs. Found by ``net(...)`` and by direct ``net.forward(...)`` alike."""

    def __init__(self, graft: "GraftedUniMSPS", path: str, net: nn.Module) -> None:
        self.graft, self.path, self.net = graft, path, net

    def __call__(self, x, *args, **kwargs):
        return self.graft._run_stage(self.path, self.net, x, *args, **kwargs)


class GraftedUniMSPS(GraftedNetwork):
    """A Uni MS-PS driver or single ``Transformer_8`` (real or stand-in) + geometry at one decoder ``site``.

    ``forward`` is the host's; :meth:`process` the driver's ``process``. New keys:
    ``host.<stage>.<widened layer>.weight_extra`` for each stage network, e.g.
    ``host.Net_first.up_block2.0.weight_extra`` [C, 256, 4, 4] (``host.up_block2.0.weight_extra`` for a single net).
    """

    def __init__(self, net: nn.Module, geometry: nn.Module, *, site: str = "up_block2",
                 geometry_resolution: int | tuple[int, int] = 518, train_baseline: bool = False,
                 input_scaling: str = "max") -> None:
        if site not in SITES:
            raise ValueError(f"unknown site {site!r}; expected one of {sorted(SITES)}")
        stages = stage_networks(net)
        for path, stage in stages.items():
            get_module(stage, site)
        for stage in stages.values():
            widen_module(stage, SITES[site], int(geometry.out_channels))
        super().__init__(net, geometry, geometry_resolution=geometry_resolution, train_baseline=train_baseline,
                         input_scaling=input_scaling)
        self.site = site
        self.stage_paths = tuple(stages)
        self._maps: dict[str, Tensor] = {}
        for path, stage in stages.items():
            self._replace_forward(stage, _StageForward(self, path, stage))
            self._hook(get_module(stage, site), functools.partial(self._append_geometry, path), pre=True)

    def process(self, *args, **kwargs):
        """The driver's inference entry point (upstream ``Transformer_multi_res_7.process(x, nb_stage)``), grafted."""
        fn = getattr(self.host, "process", None)
        if fn is None:
            raise AttributeError(f"{type(self.host).__name__} has no 'process' method; call the grafted model")
        return fn(*args, **kwargs)

    def _run_stage(self, path: str, net: nn.Module, x, *args, **kwargs):
        """x = (inputs [B, N, c_in, H, W], mask): geometry of inputs[:, :, :3], then the class's forward."""
        self._maps[path] = self.geometry_maps(x[0][:, :, :3]).mean(dim=1)  # [B, C, h, w]
        try:
            return type(net).forward(net, x, *args, **kwargs)
        finally:
            self._maps.pop(path, None)

    def _append_geometry(self, path: str, module, args: tuple, kwargs: dict):
        maps = self._maps.get(path)
        if maps is None:
            raise RuntimeError(f"{self.site} was called outside its network's forward; call the grafted network "
                               "(or its host) so the geometry of the current input is computed first")
        y = args[0]
        maps = F.interpolate(maps, size=y.shape[-2:], mode="bilinear", align_corners=False)
        return (concat_like(y, maps, dim=1), *args[1:]), kwargs


def graft(net: nn.Module, branch: nn.Module, *, site: str = "up_block2",
          geometry_resolution: int | tuple[int, int] = 518, train_baseline: bool = False,
          input_scaling: str = "max", inplace: bool = False) -> GraftedUniMSPS:
    """Graft ``branch`` at ``site`` (see the table above) onto a Uni MS-PS driver (``Transformer_multi_res_7``:
    both ``Net_first`` and ``Net_stage`` are grafted) or onto one ``Transformer_8``.

    Inputs of any size are resized to ``geometry_resolution`` (a multiple of 14) for the branch; the mean map
    is resized to the site's grid. ``inplace=False`` deep-copies ``net``. The host's ``requires_grad`` flags
    are left as they are (see :class:`~geoprior_adapters.GraftedNetwork`).
    """
    return build_graft(GraftedUniMSPS, net, branch, inplace=inplace,  # type: ignore[return-value]
                       geometry_resolution=geometry_resolution, input_scaling=input_scaling,
                       site=site, train_baseline=train_baseline)


def filter_uni_msps(state_dict: Mapping[str, Tensor], sub_network: str | None = None) -> dict[str, Tensor]:
    """Uni MS-PS weights (layouts in the module docstring) -> keys without wrapper or ``module.`` prefix.

    ``sub_network`` ("Net_first" / "Net_stage") selects one network of a driver file by its key prefix.
    Raises :class:`CheckpointError` on a file with no ``output_block.weight`` (under the chosen prefix).
    """
    sd = state_dict
    for wrapper in ("state_dict", "model"):
        if wrapper in sd and isinstance(sd[wrapper], Mapping):
            sd = sd[wrapper]
    sd = strip_prefix(sd)
    if sub_network is not None:
        prefix = sub_network.rstrip(".") + "."
        sd = {k[len(prefix):]: v for k, v in sd.items() if k.startswith(prefix)}
    sentinels = ["output_block.weight"] if sub_network or "output_block.weight" in sd else \
        [f"{n}.output_block.weight" for n in DRIVER_STAGES]
    missing = [k for k in sentinels if k not in sd]
    if missing:
        where = f" under {sub_network!r}" if sub_network else ""
        raise CheckpointError(f"not a Uni MS-PS state dict: {missing} missing{where}")
    return sd


def _is_decoder_key(key: str) -> bool:
    """``up_block*`` / ``output_block`` keys, of a single network or of a driver's stage network."""
    head, _, rest = key.partition(".")
    return (rest if head in DRIVER_STAGES else key).startswith(DECODER_PREFIXES)


def load_uni_msps(model: nn.Module, path_or_state: str | Path | Mapping[str, Tensor], *,
                  sub_network: str | None = None, decoder_only: bool | None = None,
                  filename: str | None = None, revision: str | None = None, sha256: str | None = None) -> nn.Module:
    """Load Uni MS-PS weights (a path or a state dict) strictly into a plain or grafted driver / ``Transformer_8``.

    The graft's new ``*_extra`` tensors keep their values. ``decoder_only`` (default: the host class's
    ``encoder_is_stand_in``, True for the stand-ins of :mod:`geoprior_adapters.testing`, whose encoders are not the
    real one, absent, so False, on the real networks) loads only ``up_block*`` / ``output_block`` and keeps the
    host's other tensors. Any missing, unexpected or mis-shaped key raises :class:`CheckpointError` naming the keys.
    ``path_or_state`` may also name weights as :func:`geoprior.hub.resolve_weights` does (file, folder, Hub repo id,
    with ``filename`` / ``revision`` / ``sha256``); a host built under :func:`geoprior.checkpoint.parameters_on_meta`
    takes the file's tensors (one copy of the weights).
    """
    raw, where = state_dict_from(path_or_state, filename=filename, revision=revision, sha256=sha256)
    source = f"Uni MS-PS {where}"
    sd = filter_uni_msps(raw, sub_network)
    host = model.host if isinstance(model, GraftedNetwork) else model
    if decoder_only is None:
        decoder_only = getattr(host, "encoder_is_stand_in", False)
    if decoder_only:
        own = host.state_dict()
        sd = {k: v for k, v in sd.items() if _is_decoder_key(k)}
        sd.update({k: v for k, v in own.items() if not _is_decoder_key(k)})
    if isinstance(model, GraftedNetwork):
        return model.load_baseline_state_dict(sd, source=source)
    return load_strict(model, sd, source=source)

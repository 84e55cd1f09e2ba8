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

:class:`UniMSPSStandIn` is a *faithful minimal stand-in*, not Uni MS-PS: ``up_block{1,2,3}`` and
``output_block`` are the real layers (names, shapes, LeakyReLU 0.1, the forward's concat order and the
``{"n", "loss"}`` output), while the encoder (PVTv2 blocks, light blocks) is reduced to one strided
convolution and one attention pooling over the images per stage, under the real ``patch_embed{i}`` /
``pool_block{i}`` names. :class:`UniMSPSDriverStandIn` mirrors the driver's calling convention.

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
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from geoprior.checkpoint import CheckpointError, load_strict, state_dict_from, strip_prefix
from geoprior.layers import PMA

from .grafting import GraftedNetwork, build_graft
from .widen import concat_like, get_module, widen_module

__all__ = ["UniMSPSStandIn", "UniMSPSDriverStandIn", "GraftedUniMSPS", "graft", "filter_uni_msps", "load_uni_msps",
           "stage_networks", "SITES", "DECODER_PREFIXES", "DRIVER_STAGES"]

SITES: dict[str, str] = {"up_block2": "up_block2.0", "up_block3": "up_block3.0", "output_block": "output_block"}
DECODER_PREFIXES = ("up_block1.", "up_block2.", "up_block3.", "output_block.")


class _PatchEmbed(nn.Module):
    """3x3 conv (stride 1 or 2) + LayerNorm over channels. [B', C, H, W] -> [B', D, H/s, W/s]."""

    def __init__(self, cin: int, dim: int, stride: int, *, device=None, dtype=None) -> None:
        super().__init__()
        self.proj = nn.Conv2d(cin, dim, 3, stride=stride, padding=1, device=device, dtype=dtype)
        self.norm = nn.LayerNorm(dim, device=device, dtype=dtype)

    def forward(self, x: Tensor) -> Tensor:
        return self.norm(self.proj(x).permute(0, 2, 3, 1)).permute(0, 3, 1, 2)


class _PoolBlock(nn.Module):
    """Attention pooling over the N images of each pixel (stand-in for TransformerLayer_pooling).

    [B, N, D, h, w] -> [B, D, h, w]. Mirrors upstream ``Transformer_8.forward_stage``: the input is
    ``x.permute(0, 3, 4, 1, 2).reshape(-1, N, D)``, a *non-contiguous view* when B = 1 (always at inference),
    which the attention's ``fc_k`` / ``fc_v`` read raw; CPU ``Linear`` on such an input folds it into one
    matrix product only when the weight requires grad, so the output depends (by ~1e-6) on the flags.
    """

    def __init__(self, dim: int, num_heads: int = 4, *, device=None, dtype=None) -> None:
        super().__init__()
        self.pma = PMA(dim, num_heads, 1, dim_feedforward=2 * dim, device=device, dtype=dtype)

    def forward(self, x: Tensor) -> Tensor:
        B, N, D, h, w = x.shape
        pooled = self.pma(x.permute(0, 3, 4, 1, 2).reshape(B * h * w, N, D))  # [B h w, 1, D]
        return pooled.view(B, h, w, D).permute(0, 3, 1, 2)


class UniMSPSStandIn(nn.Module):
    """Minimal ``Transformer_8`` with the real decoder (see the module docstring).

    forward(x = (inputs [B, N, c_in, H, W], mask [B, 1, H, W] bool, True = background)) ->
    {"n": unit normals [B, 3, H, W] (0 on the background), "loss": []}; H, W multiples of 8.
    """

    def __init__(self, c_in: int = 3, dims: Sequence[int] = (64, 128, 256, 512), *, device=None, dtype=None) -> None:
        super().__init__()
        f = {"device": device, "dtype": dtype}
        self.num_stages = len(dims)
        for i, d in enumerate(dims):
            setattr(self, f"patch_embed{i + 1}",
                    _PatchEmbed(c_in if i == 0 else dims[i - 1], d, 1 if i == 0 else 2, **f))
            setattr(self, f"pool_block{i + 1}", _PoolBlock(d, **f))
        rev = [0, *dims[::-1]]  # up_block{i+1}: (previous output + pool) -> next pool's width
        for i in range(self.num_stages - 1):
            up = nn.ConvTranspose2d(rev[i] + rev[i + 1], rev[i + 1], 4, stride=2, padding=1, **f)
            setattr(self, f"up_block{i + 1}", nn.Sequential(up, nn.LeakyReLU(0.1)))
        self.output_block = nn.Conv2d(rev[-2] + dims[0], 3, 3, padding=1, **f)

    def forward(self, x: tuple[Tensor, Tensor]) -> dict:
        inputs, mask = x
        B, N = inputs.shape[:2]
        feats, pools = inputs.flatten(0, 1), []
        for i in range(self.num_stages):
            feats = getattr(self, f"patch_embed{i + 1}")(feats)
            pools.append(getattr(self, f"pool_block{i + 1}")(feats.unflatten(0, (B, N))))
        pools = pools[::-1]
        y = pools[0]
        for i in range(self.num_stages - 1):
            y = torch.cat((getattr(self, f"up_block{i + 1}")(y), pools[i + 1]), dim=1)
        normal = F.normalize(self.output_block(y), p=2, dim=1)
        return {"n": normal.masked_fill(mask, 0), "loss": []}


class UniMSPSDriverStandIn(nn.Module):
    """Minimal ``Transformer_multi_res_7``: ``Net_first`` (c_in channels) and ``Net_stage`` (c_in + 3: RGB ⊕ the
    previous scale's normal), run coarse to fine by ``process(x, nb_stage)``.

    ``x = {"imgs": [B, c_in, N, H, W], "mask": [B, 1, H, W] bool (True = object)}`` -> ``{"n": [B, 3, H, W]}``
    (unit normals, 0 on the background); H = W = 32 * 2**(nb_stage - 1). Mirrors upstream in what a graft
    meets: stage i runs at H / 2**(nb_stage - 1 - i) (inputs halved by 2x2 averaging; the mask, inverted to
    True = background, grows by "any"), the previous normal is resized (bilinear, align_corners=True),
    renormalised and concatenated after the image channels, and the stage network is called as
    ``self.Net_first.forward([imgs, mask])`` / ``self.Net_stage.forward(...)`` -- directly, so module hooks on
    the stage networks never run. Parameters stay trainable (upstream inference only uses ``torch.no_grad()``).
    Omitted: the 256² patch loop of stages >= ``initial_stage_number`` (4), each patch being one more
    ``Net_stage.forward`` call, and the numpy / OpenCV round trip of the resizes. ``forward`` runs ``process``
    (upstream's own ``forward`` is not usable: it calls ``prepareInputs`` without its arguments).
    """

    def __init__(self, c_in: int = 3, dims: Sequence[int] = (64, 128, 256, 512), *, device=None, dtype=None) -> None:
        super().__init__()
        self.Net_first = UniMSPSStandIn(c_in, dims, device=device, dtype=dtype)
        self.Net_stage = UniMSPSStandIn(c_in + 3, dims, device=device, dtype=dtype)

    @staticmethod
    def _levels(x: Mapping[str, Tensor], nb_stage: int) -> list[tuple[Tensor, Tensor]]:
        imgs = torch.moveaxis(x["imgs"], 2, 0)  # [N, B, c, H, W], as upstream's prepareInputs
        background = ~x["mask"]
        levels = [(imgs, background)]
        for _ in range(nb_stage - 1):
            imgs = F.avg_pool2d(imgs.flatten(0, 1), 2).unflatten(0, imgs.shape[:2])
            background = F.avg_pool2d(background.float(), 2) > 0
            levels.append((imgs, background))
        return levels[::-1]

    def forward_stage(self, imgs: Tensor, mask: Tensor, index_scale: int, normal: Tensor | None) -> Tensor:
        """One scale: imgs [N, B, c, h, w], mask [B, 1, h, w] (True = background) -> unit normals [B, 3, h, w]."""
        if index_scale > 0:
            normal = F.interpolate(normal.detach(), size=imgs.shape[-2:], mode="bilinear", align_corners=True)
            normal = F.normalize(normal, 2, 1)
            imgs = torch.cat((imgs, normal.expand(imgs.shape[0], -1, -1, -1, -1)), dim=2)
        temp = imgs.permute(1, 0, 2, 3, 4)  # [B, N, c, h, w]
        net = self.Net_first if index_scale == 0 else self.Net_stage
        pred = net.forward([temp, mask])  # direct call, as upstream: bypasses the stage network's hooks
        return F.normalize(pred["n"], 2, 1)

    def process(self, x: Mapping[str, Tensor], nb_stage: int) -> dict:
        normal, mask = None, None
        for i, (imgs, mask) in enumerate(self._levels(x, nb_stage)):
            normal = self.forward_stage(imgs, mask, i, normal)
        return {"n": F.normalize(normal, 2, 1).masked_fill(mask, 0)}

    def forward(self, x: Mapping[str, Tensor], nb_stage: int) -> dict:
        return self.process(x, nb_stage)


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

    The graft's new ``*_extra`` tensors keep their values. ``decoder_only`` (default: True for the stand-ins,
    whose encoders are not the real one) loads only ``up_block*`` / ``output_block`` and keeps the host's other
    tensors. Any missing, unexpected or mis-shaped key raises :class:`CheckpointError` naming the keys.
    ``path_or_state`` may also name weights as :func:`geoprior.hub.resolve_weights` does (file, folder, Hub repo id,
    with ``filename`` / ``revision`` / ``sha256``); a host built under :func:`geoprior.checkpoint.parameters_on_meta`
    takes the file's tensors (one copy of the weights).
    """
    raw, where = state_dict_from(path_or_state, filename=filename, revision=revision, sha256=sha256)
    source = f"Uni MS-PS {where}"
    sd = filter_uni_msps(raw, sub_network)
    host = model.host if isinstance(model, GraftedNetwork) else model
    if decoder_only is None:
        decoder_only = isinstance(host, (UniMSPSStandIn, UniMSPSDriverStandIn))
    if decoder_only:
        own = host.state_dict()
        sd = {k: v for k, v in sd.items() if _is_decoder_key(k)}
        sd.update({k: v for k, v in own.items() if not _is_decoder_key(k)})
    if isinstance(model, GraftedNetwork):
        return model.load_baseline_state_dict(sd, source=source)
    return load_strict(model, sd, source=source)

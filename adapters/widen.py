"""Function-preserving widening: grow a layer's input by ``C`` channels without changing its output.

Every widened layer is *split-sum*: the original tensors keep their names and shapes (``weight``,
``bias``), so the host's checkpoint still loads, and the new input channels get their own zero-initialised
tensors (``weight_extra`` ...). The output is ``old(x[:n]) + new(x[n:])``; with the new weights at zero the
second term is exactly zero, so the widened layer is *bit-exact* at initialisation (a single widened weight
with zero columns is only exact up to the order of the floating-point sums).

LayerNorm cannot be widened into one ``LayerNorm(n + C)``: the mean and variance of the whole vector would
change. :class:`GroupLayerNorm` keeps the pretrained ``LayerNorm(n)`` on the old slice and adds a separate
``LayerNorm(C)`` on the new one.

Shapes: channels are the last axis for Linear / LayerNorm ([..., n] -> [..., n + C] input), axis 1 for
Conv2d / ConvTranspose2d ([B, n, H, W] -> [B, n + C, H, W] input). New channels are always appended.

Layout: CPU kernels pick their algorithm (and so their rounding) by the input's memory layout (a bf16
depthwise convolution on a channels-last tensor, ``matmul`` folding on a non-contiguous one). Every tensor a
graft hands back to its host is therefore laid out like the host's own tensor: :func:`concat_like` appends
channels in the host tensor's dimension order and dtype, and the widened layers give the old slice of their
input the input's dimension order (:func:`dense_like`) before the pretrained kernel sees it.
"""
from __future__ import annotations

from collections.abc import Iterator

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "Widened", "WidenedLinear", "GroupLayerNorm", "WidenedConv2d", "WidenedConvTranspose2d",
    "widen_linear", "widen_layer_norm", "widen_conv", "widen_attention_block", "widen_module",
    "extra_parameters", "extra_parameter_names", "get_module", "set_module", "dim_order",
    "empty_in_order", "dense_like", "concat_like",
]


class Widened(nn.Module):
    """Base of the widened layers: ``base_in`` old input channels, ``extra_in`` new ones (appended)."""

    base_in: int
    extra_in: int

    @property
    def in_features(self) -> int:
        return self.base_in + self.extra_in

    def extra_parameters(self) -> Iterator[nn.Parameter]:
        """The new tensors only (their names end in ``_extra``)."""
        for name, p in self.named_parameters(recurse=False):
            if name.endswith("_extra"):
                yield p

    def _split(self, x: Tensor, dim: int) -> tuple[Tensor, Tensor]:
        if x.shape[dim] != self.in_features:
            raise ValueError(f"{type(self).__name__}: expected {self.in_features} input channels on axis {dim} "
                             f"({self.base_in} + {self.extra_in}), got {x.shape[dim]}")
        old, new = x.split((self.base_in, self.extra_in), dim=dim)
        return dense_like(old, x), dense_like(new, x)  # the host's layout, hence the host's kernels and rounding


def dim_order(x: Tensor) -> list[int]:
    """x's dimensions from outermost to innermost in memory (stable: size-1 dims with equal strides keep
    their index order). Contiguous [N, C, H, W] -> [0, 1, 2, 3]; channels-last -> [0, 2, 3, 1]."""
    return sorted(range(x.ndim), key=lambda d: -x.stride(d))


def empty_in_order(shape: tuple[int, ...] | list[int], like: Tensor) -> Tensor:
    """An uninitialised dense tensor of ``shape`` with ``like``'s dtype, device and dimension order."""
    strides, step = [0] * len(shape), 1
    for d in reversed(dim_order(like)):
        strides[d] = step
        step *= max(int(shape[d]), 1)
    return torch.empty_strided(tuple(shape), tuple(strides), dtype=like.dtype, device=like.device)


def dense_like(t: Tensor, like: Tensor) -> Tensor:
    """A dense copy of ``t`` (e.g. a channel slice of ``like``) in ``like``'s dimension order and dtype."""
    return empty_in_order(t.shape, like).copy_(t)


def concat_like(host: Tensor, extra: Tensor, dim: int) -> Tensor:
    """``torch.cat((host, extra), dim)`` laid out like ``host``: its dimension order (contiguous, channels-last,
    any permutation) and its dtype (``extra`` is cast). Differentiable in both inputs."""
    dim = dim % host.ndim
    shape = list(host.shape)
    if extra.ndim != host.ndim or any(a != b for i, (a, b) in enumerate(zip(host.shape, extra.shape)) if i != dim):
        raise ValueError(f"cannot append {tuple(extra.shape)} to {tuple(host.shape)} along axis {dim}")
    shape[dim] += extra.shape[dim]
    out = empty_in_order(shape, host)
    out.narrow(dim, 0, host.shape[dim]).copy_(host)
    out.narrow(dim, host.shape[dim], extra.shape[dim]).copy_(extra)
    return out


def _zeros_like_param(shape: tuple[int, ...], like: Tensor) -> nn.Parameter:
    return nn.Parameter(torch.zeros(shape, device=like.device, dtype=like.dtype))


class WidenedLinear(Widened):
    """Linear on [..., base_in + extra_in] -> [..., out_features]; keys ``weight``, ``bias``, ``weight_extra``."""

    def __init__(self, linear: nn.Linear, extra_in: int) -> None:
        super().__init__()
        if extra_in < 1:
            raise ValueError(f"extra_in must be >= 1, got {extra_in}")
        self.base_in, self.extra_in, self.out_features = linear.in_features, extra_in, linear.out_features
        self.weight = linear.weight
        self.bias = linear.bias
        self.weight_extra = _zeros_like_param((linear.out_features, extra_in), linear.weight)

    def forward(self, x: Tensor) -> Tensor:
        old, new = self._split(x, -1)
        return F.linear(old, self.weight, self.bias) + F.linear(new, self.weight_extra)

    def merged(self) -> nn.Linear:
        """One plain ``nn.Linear(base_in + extra_in, out)`` with the same function (for deployment)."""
        out = nn.Linear(self.in_features, self.out_features, bias=self.bias is not None,
                        device=self.weight.device, dtype=self.weight.dtype)
        with torch.no_grad():
            out.weight.copy_(torch.cat((self.weight, self.weight_extra), dim=1))
            if self.bias is not None:
                out.bias.copy_(self.bias)
        return out

    def extra_repr(self) -> str:
        return (f"in_features={self.base_in}+{self.extra_in}, out_features={self.out_features}, "
                f"bias={self.bias is not None}")


class GroupLayerNorm(Widened):
    """LayerNorm(base_in) on the old slice and a new LayerNorm(extra_in) on the new one, concatenated.

    Keys ``weight``, ``bias`` (the pretrained norm, unchanged) and ``weight_extra``, ``bias_extra`` (ones, zeros).
    Shapes: [..., base_in + extra_in] -> same.
    """

    def __init__(self, norm: nn.LayerNorm, extra_in: int) -> None:
        super().__init__()
        if len(norm.normalized_shape) != 1:
            raise ValueError(f"only a LayerNorm over the last axis can be widened, got {norm.normalized_shape}")
        if extra_in < 1:
            raise ValueError(f"extra_in must be >= 1, got {extra_in}")
        self.base_in, self.extra_in, self.eps = norm.normalized_shape[0], extra_in, norm.eps
        self.weight, self.bias = norm.weight, norm.bias
        like = norm.weight if norm.weight is not None else torch.empty(0)
        if norm.weight is not None:
            self.weight_extra = nn.Parameter(torch.ones(extra_in, device=like.device, dtype=like.dtype))
        else:
            self.register_parameter("weight_extra", None)
        if norm.bias is not None:
            self.bias_extra = _zeros_like_param((extra_in,), norm.bias)
        else:
            self.register_parameter("bias_extra", None)

    def forward(self, x: Tensor) -> Tensor:
        old, new = self._split(x, -1)
        return torch.cat((F.layer_norm(old, (self.base_in,), self.weight, self.bias, self.eps),
                          F.layer_norm(new, (self.extra_in,), self.weight_extra, self.bias_extra, self.eps)), dim=-1)

    def extra_repr(self) -> str:
        return f"({self.base_in}) + ({self.extra_in}), eps={self.eps}"


class _WidenedConvBase(Widened):
    def __init__(self, conv: nn.Conv2d | nn.ConvTranspose2d, extra_in: int) -> None:
        super().__init__()
        if conv.groups != 1:
            raise ValueError(f"only ungrouped convolutions can be widened, got groups={conv.groups}")
        if conv.padding_mode != "zeros":
            raise ValueError(f"only zero padding is supported, got padding_mode={conv.padding_mode!r}")
        if extra_in < 1:
            raise ValueError(f"extra_in must be >= 1, got {extra_in}")
        self.base_in, self.extra_in, self.out_channels = conv.in_channels, extra_in, conv.out_channels
        self.kernel_size, self.stride, self.padding = conv.kernel_size, conv.stride, conv.padding
        self.dilation = conv.dilation
        self.weight, self.bias = conv.weight, conv.bias

    def extra_repr(self) -> str:
        return (f"{self.base_in}+{self.extra_in}, {self.out_channels}, kernel_size={self.kernel_size}, "
                f"stride={self.stride}, padding={self.padding}")


class WidenedConv2d(_WidenedConvBase):
    """Conv2d on [B, base_in + extra_in, H, W]; ``weight`` [out, base_in, k, k],
    ``weight_extra`` [out, extra_in, k, k]."""

    def __init__(self, conv: nn.Conv2d, extra_in: int) -> None:
        super().__init__(conv, extra_in)
        w = conv.weight
        self.weight_extra = _zeros_like_param((w.shape[0], extra_in, *w.shape[2:]), w)

    def forward(self, x: Tensor) -> Tensor:
        old, new = self._split(x, 1)
        conv = dict(stride=self.stride, padding=self.padding, dilation=self.dilation)
        return F.conv2d(old, self.weight, self.bias, **conv) + F.conv2d(new, self.weight_extra, None, **conv)

    def merged(self) -> nn.Conv2d:
        out = nn.Conv2d(self.in_features, self.out_channels, self.kernel_size, self.stride, self.padding,
                        self.dilation, bias=self.bias is not None, device=self.weight.device, dtype=self.weight.dtype)
        with torch.no_grad():
            out.weight.copy_(torch.cat((self.weight, self.weight_extra), dim=1))
            if self.bias is not None:
                out.bias.copy_(self.bias)
        return out


class WidenedConvTranspose2d(_WidenedConvBase):
    """ConvTranspose2d on [B, base_in + extra_in, H, W]; ``weight`` [base_in, out, k, k],
    ``weight_extra`` [extra_in, out, k, k]."""

    def __init__(self, conv: nn.ConvTranspose2d, extra_in: int) -> None:
        super().__init__(conv, extra_in)
        self.output_padding = conv.output_padding
        w = conv.weight
        self.weight_extra = _zeros_like_param((extra_in, *w.shape[1:]), w)

    def forward(self, x: Tensor) -> Tensor:
        old, new = self._split(x, 1)
        conv = dict(stride=self.stride, padding=self.padding, output_padding=self.output_padding,
                    dilation=self.dilation)
        return (F.conv_transpose2d(old, self.weight, self.bias, **conv)
                + F.conv_transpose2d(new, self.weight_extra, None, **conv))

    def merged(self) -> nn.ConvTranspose2d:
        out = nn.ConvTranspose2d(self.in_features, self.out_channels, self.kernel_size, self.stride, self.padding,
                                 self.output_padding, bias=self.bias is not None, dilation=self.dilation,
                                 device=self.weight.device, dtype=self.weight.dtype)
        with torch.no_grad():
            out.weight.copy_(torch.cat((self.weight, self.weight_extra), dim=0))
            if self.bias is not None:
                out.bias.copy_(self.bias)
        return out


def widen_linear(linear: nn.Linear, extra_in: int) -> WidenedLinear:
    return WidenedLinear(linear, extra_in)


def widen_layer_norm(norm: nn.LayerNorm, extra_in: int) -> GroupLayerNorm:
    return GroupLayerNorm(norm, extra_in)


def widen_conv(conv: nn.Conv2d | nn.ConvTranspose2d, extra_in: int) -> WidenedConv2d | WidenedConvTranspose2d:
    """Dispatch on the layer type (ConvTranspose2d is checked first: it is not a Conv2d subclass, but be explicit)."""
    if isinstance(conv, nn.ConvTranspose2d):
        return WidenedConvTranspose2d(conv, extra_in)
    if isinstance(conv, nn.Conv2d):
        return WidenedConv2d(conv, extra_in)
    raise TypeError(f"expected nn.Conv2d or nn.ConvTranspose2d, got {type(conv).__name__}")


def widen_attention_block(mab: nn.Module, extra_in: int) -> nn.Module:
    """Widen a set-attention block (MAB) in place: ``fc_q``, ``fc_k``, ``fc_v`` get zero columns and ``ln0``
    (the query-only LayerNorm of SDM-UniPS, if present) becomes a :class:`GroupLayerNorm`.

    Duck-typed: any module with Linear attributes ``fc_q/fc_k/fc_v`` and an optional LayerNorm ``ln0`` whose
    forward calls them as ``fc_q(ln0(x))``, ``fc_k(y)``, ``fc_v(y)`` (ours and the official SDM-UniPS block).
    """
    for name in ("fc_q", "fc_k", "fc_v"):
        layer = getattr(mab, name, None)
        if not isinstance(layer, nn.Linear):
            raise TypeError(f"{type(mab).__name__}.{name} should be nn.Linear, got {type(layer).__name__}")
    widths = {mab.fc_q.in_features, mab.fc_k.in_features, mab.fc_v.in_features}
    if len(widths) != 1:
        raise ValueError(f"fc_q/fc_k/fc_v of {type(mab).__name__} have different input widths {sorted(widths)}")
    for name in ("fc_q", "fc_k", "fc_v"):
        setattr(mab, name, WidenedLinear(getattr(mab, name), extra_in))
    ln0 = getattr(mab, "ln0", None)
    if isinstance(ln0, nn.LayerNorm):
        mab.ln0 = GroupLayerNorm(ln0, extra_in)
    elif ln0 is not None and not isinstance(ln0, nn.Identity):
        raise TypeError(f"{type(mab).__name__}.ln0 should be nn.LayerNorm or nn.Identity, got {type(ln0).__name__}")
    return mab


def get_module(root: nn.Module, path: str) -> nn.Module:
    """The submodule at a dotted attribute path (``"glc_upsample.comm.enc.0.mab"``), with a clear error."""
    try:
        return root.get_submodule(path) if path else root
    except AttributeError as e:
        raise AttributeError(f"{type(root).__name__} has no submodule {path!r}: {e}") from None


def set_module(root: nn.Module, path: str, module: nn.Module) -> None:
    parent_path, _, name = path.rpartition(".")
    setattr(get_module(root, parent_path), name, module)


def widen_module(root: nn.Module, path: str, extra_in: int) -> nn.Module:
    """Widen the layer at ``path`` in place (Linear, LayerNorm, Conv2d, ConvTranspose2d or a MAB with fc_q/k/v).

    Returns the widened module now sitting at ``path``.
    """
    layer = get_module(root, path)
    if isinstance(layer, Widened):
        raise ValueError(f"{path!r} is already widened")
    if isinstance(layer, nn.Linear):
        new: nn.Module = WidenedLinear(layer, extra_in)
    elif isinstance(layer, nn.LayerNorm):
        new = GroupLayerNorm(layer, extra_in)
    elif isinstance(layer, (nn.Conv2d, nn.ConvTranspose2d)):
        new = widen_conv(layer, extra_in)
    elif hasattr(layer, "fc_q"):
        return widen_attention_block(layer, extra_in)
    else:
        raise TypeError(f"cannot widen {path!r} of type {type(layer).__name__}")
    set_module(root, path, new)
    return new


def extra_parameters(root: nn.Module) -> Iterator[nn.Parameter]:
    """All new (``*_extra``) tensors of the widened layers under ``root``."""
    for m in root.modules():
        if isinstance(m, Widened):
            yield from m.extra_parameters()


def extra_parameter_names(root: nn.Module, prefix: str = "") -> list[str]:
    """State-dict keys of the new tensors under ``root`` (what a host checkpoint lacks by design)."""
    out = []
    for name, m in root.named_modules(prefix=prefix.rstrip(".")):
        if isinstance(m, Widened):
            out += [f"{name}.{n}" if name else n for n, p in m.named_parameters(recurse=False)
                    if n.endswith("_extra") and p is not None]
    return out

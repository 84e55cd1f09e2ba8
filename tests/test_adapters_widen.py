"""Function-preserving widening toolkit: exact at initialisation, trainable, mergeable."""
from __future__ import annotations

import pytest
import torch
from torch import nn

from geoprior.layers import SAB, MultiHeadAttentionBlock
from geoprior_adapters.widen import (
    GroupLayerNorm,
    WidenedConv2d,
    WidenedConvTranspose2d,
    WidenedLinear,
    concat_like,
    dense_like,
    dim_order,
    extra_parameter_names,
    extra_parameters,
    widen_attention_block,
    widen_module,
)


@pytest.fixture
def gen() -> torch.Generator:
    return torch.Generator().manual_seed(0)


def test_linear_is_exact_and_keeps_keys(gen):
    lin = nn.Linear(19, 7)
    x = torch.randn(5, 4, 19, generator=gen)
    ref = lin(x)
    w = WidenedLinear(lin, 6)
    assert set(w.state_dict()) == {"weight", "bias", "weight_extra"}
    assert w.weight is lin.weight and w.weight_extra.shape == (7, 6)
    assert torch.equal(w(torch.cat((x, torch.randn(5, 4, 6, generator=gen)), -1)), ref)
    with pytest.raises(ValueError, match="expected 25 input channels"):
        w(x)


def test_layer_norm_is_group_wise(gen):
    ln = nn.LayerNorm(11)
    nn.init.normal_(ln.weight, generator=gen)
    x = torch.randn(3, 11, generator=gen)
    e = torch.randn(3, 5, generator=gen) * 10 + 3
    g = GroupLayerNorm(ln, 5)
    out = g(torch.cat((x, e), -1))
    assert torch.equal(out[:, :11], ln(x))
    assert torch.allclose(out[:, 11:], nn.functional.layer_norm(e, (5,)), atol=1e-6)
    naive = nn.functional.layer_norm(torch.cat((x, e), -1), (16,))[:, :11] * ln.weight + ln.bias
    assert (naive - ln(x)).abs().max() > 1e-2  # a single widened LayerNorm is not function-preserving


@pytest.mark.parametrize("layout", [torch.contiguous_format, torch.channels_last])
@pytest.mark.parametrize("kind", ["conv", "convT"])
def test_conv_is_exact(gen, kind, layout):
    conv = nn.Conv2d(12, 5, 3, padding=1) if kind == "conv" else nn.ConvTranspose2d(12, 5, 4, stride=2, padding=1)
    x = torch.randn(2, 12, 8, 8, generator=gen).contiguous(memory_format=layout)
    e = torch.randn(2, 3, 8, 8, generator=gen).contiguous(memory_format=layout)
    ref = conv(x)
    w = WidenedConv2d(conv, 3) if kind == "conv" else WidenedConvTranspose2d(conv, 3)
    y = torch.cat((x, e), 1)
    assert torch.equal(w(y), ref)
    with torch.no_grad():
        w.weight_extra.normal_(generator=gen)
    assert torch.allclose(w.merged()(y), w(y), atol=1e-5)


def test_widen_module_dispatch_and_errors():
    seq = nn.Sequential(nn.Linear(4, 4), nn.LayerNorm(4), nn.Conv2d(4, 4, 1), nn.ConvTranspose2d(4, 4, 2), nn.ReLU())
    kinds = [type(widen_module(seq, str(i), 2)) for i in range(4)]
    assert kinds == [WidenedLinear, GroupLayerNorm, WidenedConv2d, WidenedConvTranspose2d]
    with pytest.raises(ValueError, match="already widened"):
        widen_module(seq, "0", 2)
    with pytest.raises(TypeError, match="cannot widen"):
        widen_module(seq, "4", 2)
    with pytest.raises(AttributeError, match="no submodule"):
        widen_module(seq, "9", 2)
    assert extra_parameter_names(seq) == ["0.weight_extra", "1.weight_extra", "1.bias_extra", "2.weight_extra",
                                          "3.weight_extra"]
    with pytest.raises(ValueError, match="ungrouped"):
        widen_module(nn.Sequential(nn.Conv2d(4, 4, 3, groups=2)), "0", 2)


def test_attention_block_is_exact_and_learns(gen):
    sab = SAB(10, 16, num_heads=4, dim_feedforward=32).eval()
    x = torch.randn(6, 3, 10, generator=gen)
    ref = sab(x)
    widen_attention_block(sab.mab, 7)
    assert isinstance(sab.mab.ln0, GroupLayerNorm) and isinstance(sab.mab.fc_k, WidenedLinear)
    y = torch.cat((x, torch.randn(6, 3, 7, generator=gen)), -1)
    assert torch.equal(sab(y), ref)
    sab(y).square().sum().backward()
    grads = {n: p.grad for n, p in sab.named_parameters() if n.endswith("_extra")}
    assert grads["mab.fc_q.weight_extra"].abs().sum() > 0 and grads["mab.fc_v.weight_extra"].abs().sum() > 0
    assert len(list(extra_parameters(sab))) == 5


def test_attention_block_duck_typing():
    mab = MultiHeadAttentionBlock(8, 8, 2, ln=False)
    widen_attention_block(mab, 3)  # ln0 is nn.Identity: only the projections grow
    assert isinstance(mab.ln0, nn.Identity) and mab.fc_q.in_features == 11
    with pytest.raises(TypeError, match="fc_q should be nn.Linear"):
        widen_attention_block(nn.Module(), 3)


def test_meta_device_widening():
    with torch.device("meta"):
        w = WidenedLinear(nn.Linear(259, 256, bias=False), 256)
    assert w.weight_extra.is_meta and w.weight_extra.shape == (256, 256)


def test_concat_like_keeps_the_host_layout_and_dtype(gen):
    host = torch.randn(2, 5, 3, 4, generator=gen).to(torch.bfloat16).contiguous(memory_format=torch.channels_last)
    extra = torch.randn(2, 3, 3, 4, generator=gen)  # float32, contiguous
    out = concat_like(host, extra, dim=1)
    assert out.dtype == torch.bfloat16 and out.is_contiguous(memory_format=torch.channels_last)
    assert torch.equal(out, torch.cat((host, extra.to(torch.bfloat16)), dim=1))
    perm = torch.randn(4, 6, 3, generator=gen).permute(1, 0, 2)  # [6, 4, 3] laid out [4, 6, 3]
    out = concat_like(perm, torch.zeros(6, 4, 2), dim=-1)
    assert dim_order(out) == dim_order(perm) == [1, 0, 2] and torch.equal(out[..., :3], perm)
    sliced = dense_like(out[..., :3], out)
    assert sliced.stride() == perm.stride() and torch.equal(sliced, perm)
    x = torch.randn(2, 3, requires_grad=True)
    concat_like(x, torch.ones(2, 1), dim=1).sum().backward()
    assert torch.equal(x.grad, torch.ones(2, 3))
    with pytest.raises(ValueError, match="cannot append"):
        concat_like(host, torch.zeros(2, 3, 3, 5), dim=1)


def test_widened_conv_gives_the_old_slice_the_input_layout(gen):
    """A channels-last input reaches the pretrained kernel channels-last (the host's kernel and rounding)."""
    conv = nn.Conv2d(6, 4, 3, padding=1).to(memory_format=torch.channels_last)
    x = torch.randn(1, 6, 5, 5, generator=gen).contiguous(memory_format=torch.channels_last)
    w = WidenedConv2d(conv, 2)
    wide = concat_like(x, torch.randn(1, 2, 5, 5, generator=gen), dim=1)
    old, _ = w._split(wide, 1)
    assert old.is_contiguous(memory_format=torch.channels_last) and torch.equal(old, x)
    assert torch.equal(w(wide), conv(x))

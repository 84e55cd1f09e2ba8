"""The attention layers' axis shuffles (einops patterns): which tokens form a sequence, the exact inverse, the
same bits as the view/permute chains they replaced, and the qkv head layout of both attention kinds."""
import math

import pytest
import torch

from geoprior.layers import Attention, AxisAttentionBlock, MultiHeadAttentionBlock, from_sequences, to_sequences

B, K, P, C = 2, 3, 5, 8


def _stack() -> torch.Tensor:
    return torch.randn(B, K, P, C, generator=torch.Generator().manual_seed(0))


def test_sequences_group_the_named_axis():
    x = _stack()
    frame, glob, light = (to_sequences(x, a) for a in ("frame", "global", "light"))
    assert frame.shape == (B * K, P, C) and glob.shape == (B, K * P, C) and light.shape == (B * P, K, C)
    for b in range(B):
        for k in range(K):
            assert torch.equal(frame[b * K + k], x[b, k])  # one image's P tokens
            assert torch.equal(glob[b, k * P:(k + 1) * P], x[b, k])  # frame-major
        for p in range(P):
            assert torch.equal(light[b * P + p], x[b, :, p])  # one token slot across the K images
    pos = torch.arange(B * K * P * 2).view(B, K, P, 2)
    assert torch.equal(to_sequences(pos, "light")[1], pos[0, :, 1])


@pytest.mark.parametrize("axis", ["frame", "global", "light"])
def test_sequences_invert_exactly_and_match_the_reshape_chains(axis):
    x = _stack()
    seq = to_sequences(x, axis)
    back = from_sequences(seq, axis, B, K, P)
    assert torch.equal(back, x) and back.is_contiguous()
    chain = {"frame": x.reshape(B * K, P, C), "global": x.reshape(B, K * P, C),
             "light": x.transpose(1, 2).reshape(B * P, K, C)}[axis]
    assert torch.equal(seq, chain) and seq.stride() == chain.stride()


def test_unknown_axis_is_refused():
    with pytest.raises(ValueError, match="unknown attention axis 'time'"):
        to_sequences(_stack(), "time")
    with pytest.raises(ValueError, match="unknown attention axis"):
        AxisAttentionBlock(C, 2, axis="time")


def test_light_block_mixes_only_the_image_axis():
    block = AxisAttentionBlock(C, 2, axis="light", init_values=1.0).eval()
    x = _stack()
    y = x.clone()
    y[:, :, 3] += 1.0  # change one token slot in every image
    with torch.no_grad():
        diff = (block(y) - block(x)).abs().amax(dim=(0, 1, 3))
    assert diff[3] > 0 and torch.all(diff[[0, 1, 2, 4]] == 0)


def _softmax_attention(q, k, v, scale):
    return torch.softmax(q @ k.transpose(-2, -1) * scale, dim=-1) @ v


def test_attention_heads_are_q_k_v_then_head_major():
    torch.manual_seed(0)
    attn = Attention(C, 2).eval()
    x = torch.randn(B, P, C)
    qkv = attn.qkv(x)
    q, k, v = (qkv[..., i * C:(i + 1) * C].view(B, P, 2, C // 2).transpose(1, 2) for i in range(3))
    expected = attn.proj(_softmax_attention(q, k, v, 1 / math.sqrt(C // 2)).transpose(1, 2).reshape(B, P, C))
    with torch.no_grad():
        torch.testing.assert_close(attn(x), expected, rtol=0, atol=1e-6)


def test_set_attention_heads_split_the_projected_width():
    torch.manual_seed(0)
    mab = MultiHeadAttentionBlock(C, C, 2, dim_feedforward=16, dropout=0.0).eval()
    x, y = torch.randn(B, P, C), torch.randn(B, K, C)
    heads = [slice(0, C // 2), slice(C // 2, C)]
    q, k, v = mab.fc_q(mab.ln0(x)), mab.fc_k(y), mab.fc_v(y)
    o = q + torch.cat([_softmax_attention(q[..., h], k[..., h], v[..., h], mab.scale) for h in heads], dim=-1)
    expected = o + mab.fc_o2(torch.nn.functional.gelu(mab.fc_o1(mab.ln1(o))))
    with torch.no_grad():
        torch.testing.assert_close(mab(x, y), expected, rtol=0, atol=1e-6)

"""Sparse convolution: mask semantics, normalisation, stride, stacking."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch.testing import assert_close

from selfdeco_lite.sparse_conv import SparseConv2d, SparseConvBlock, SparseSequential, sparse_conv2d


def _sparse(b=2, c=3, h=13, w=17, density=0.2, seed=0):
    g = torch.Generator().manual_seed(seed)
    mask = (torch.rand(b, 1, h, w, generator=g) < density).float()
    x = torch.randn(b, c, h, w, generator=g)
    return x, mask


@pytest.mark.parametrize("k,stride", [(3, 1), (3, 2), (5, 1), (5, 2), (1, 1)])
@pytest.mark.parametrize("normalize", [False, True])
def test_mask_out_is_max_pooled_mask(k, stride, normalize):
    x, mask = _sparse()
    conv = SparseConv2d(3, 4, k, stride=stride, normalize=normalize)
    y, m = conv(x, mask)
    want = F.max_pool2d(mask, k, stride, (k - 1) // 2)
    assert_close(m, want)
    assert y.shape == (2, 4, *want.shape[2:])
    assert y.shape[2:] == (-(-13 // stride), -(-17 // stride))  # ceil(H / s) for odd k


@pytest.mark.parametrize("normalize", [False, True])
def test_unobserved_inputs_do_not_contribute(normalize):
    x, mask = _sparse(seed=1)
    garbage = torch.randn(x.shape, generator=torch.Generator().manual_seed(2)) * 100
    conv = SparseConv2d(3, 5, 3, normalize=normalize)
    y1, _ = conv(x, mask)
    y2, _ = conv(torch.where(mask > 0, x, garbage), mask)
    assert_close(y1, y2)
    x = x.requires_grad_()
    conv(x, mask)[0].sum().backward()
    assert (x.grad * (1 - mask)).abs().max() == 0  # no gradient to unobserved pixels


def test_unnormalised_is_conv_of_masked_input_plus_bias():
    x, mask = _sparse(seed=3)
    conv = SparseConv2d(3, 4, 3, stride=2)
    y, _ = conv(x, mask)
    assert_close(y, F.conv2d(x * mask, conv.weight, conv.bias, stride=2, padding=1))


@pytest.mark.parametrize("density", [0.02, 0.2, 0.7, 1.0])
def test_normalised_recovers_constant_map_at_any_density(density):
    x, mask = _sparse(b=1, c=1, h=31, w=29, density=density, seed=4)
    c = 3.7
    conv = SparseConv2d(1, 1, 5, normalize=True)
    with torch.no_grad():
        conv.weight.fill_(1.0)
        conv.bias.zero_()
    y, m = conv(torch.full_like(x, c), mask)
    seen = m > 0
    assert seen.any()
    assert_close(y[seen], torch.full_like(y[seen], c), rtol=1e-6, atol=1e-6)
    assert_close(y[~seen], torch.zeros_like(y[~seen]))  # empty window: 0 / eps + bias = bias
    plain = SparseConv2d(1, 1, 5)  # unnormalised: c times the number of observed pixels in the window
    with torch.no_grad():
        plain.weight.fill_(1.0)
        plain.bias.zero_()
    count = F.conv2d(mask, torch.ones(1, 1, 5, 5), padding=2)
    assert_close(plain(torch.full_like(x, c), mask)[0], c * count)


def test_normaliser_counts_pixels_not_channels_and_is_not_trainable():
    x, mask = _sparse(b=1, c=3, h=15, w=15, density=0.3, seed=5)
    conv = SparseConv2d(3, 1, 3, normalize=True)
    assert [n for n, _ in conv.named_parameters()] == ["weight", "bias"]
    assert len(list(conv.buffers())) == 0
    with torch.no_grad():
        conv.weight.fill_(1.0)
        conv.bias.zero_()
    y, m = conv(torch.full_like(x, 2.0), mask)
    # a per-channel count (yxgeee's bug) would give 2.0; a per-pixel count sums the 3 channels
    assert_close(y[m > 0], torch.full_like(y[m > 0], 3 * 2.0), rtol=1e-6, atol=1e-6)


def test_stack_grows_the_mask_by_one_pixel_per_layer():
    mask = torch.zeros(1, 1, 21, 21)
    mask[0, 0, 10, 10] = 1
    n = 4
    stack = SparseSequential(*[SparseConvBlock(1 if i == 0 else 2, 2, 3) for i in range(n)])
    y, m = stack(torch.ones(1, 1, 21, 21), mask)
    want = torch.zeros_like(mask)
    want[0, 0, 10 - n:11 + n, 10 - n:11 + n] = 1
    assert_close(m, want)
    assert y.shape == (1, 2, 21, 21)


def test_block_activation_and_functional_form():
    x, mask = _sparse(seed=6)
    block = SparseConvBlock(3, 4, 3, stride=2, activation="relu")
    y, m = block(x, mask)
    y_ref, m_ref = sparse_conv2d(x, mask, block.conv.weight, block.conv.bias, stride=2)
    assert_close(y, y_ref.clamp(min=0))
    assert_close(m, m_ref)
    with pytest.raises(ValueError, match="activation"):
        SparseConvBlock(3, 4, activation="tanh")


def test_input_validation():
    x, mask = _sparse()
    conv = SparseConv2d(3, 4, 3)
    with pytest.raises(ValueError, match=r"mask: expected shape \(B, 1, H, W\), got \(2, 3, "):
        conv(x, mask.expand(-1, 3, -1, -1))
    with pytest.raises(ValueError, match=r"mask: expected shape \(2, 1, .*\) to match x"):
        conv(x, mask[:, :, :5])
    with pytest.raises(ValueError, match=r"x: expected shape \(B, C, H, W\), got \(3, "):
        conv(x[0], mask)
    with pytest.raises(ValueError, match=r"mask: expected a torch.Tensor of shape \(B, 1, H, W\), got ndarray"):
        conv(x, mask.numpy())
    with pytest.raises(ValueError, match="kernel_size"):
        SparseConv2d(3, 4, 0)

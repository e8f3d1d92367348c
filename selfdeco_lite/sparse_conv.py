"""Sparse convolutions for sparse depth: convolve only observed pixels and propagate the mask.
Notebook: 05_sparse_convolutions.

A sparse convolution takes features ``x`` and a binary observation mask ``m`` (1 = observed) and
convolves the *masked* features; the output mask is the max-pooled input mask (an output pixel is
observed if any input pixel in its window was)::

    unnormalised (SelfDeco, default):  y = conv(x * m, W) + b
    normalised (Uhrig et al. 2017):    y = conv(x * m, W) / (box_k(m) + eps) + b
    mask update (both):                m' = maxpool_k(m)   (same kernel, stride and padding)

``box_k(m)`` counts the observed pixels in each k x k window: a *single-channel* count with fixed
all-ones weights (not counted per input channel, not a trainable parameter -- the two bugs of the
yxgeee/DepthComplete re-implementation). SelfDeco drops the normalisation because stacking many
normalised layers degrades the features (see notebook 05).

Convention: inputs are zero-padded, and padded positions are unobserved (mask 0); with the default
padding ``(k - 1) // 2`` and stride ``s`` the output is ``ceil(H / s) x ceil(W / s)`` for odd ``k``.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .geometry import check_shape

__all__ = ["SparseConv2d", "SparseConvBlock", "SparseSequential", "sparse_conv2d"]


def _check_pair(x: Tensor, mask: Tensor) -> None:
    check_shape(x, ["B", "C", "H", "W"], "x")
    check_shape(mask, ["B", 1, "H", "W"], "mask")
    if mask.shape[0] != x.shape[0] or mask.shape[2:] != x.shape[2:]:
        raise ValueError(f"mask: expected shape ({x.shape[0]}, 1, {x.shape[2]}, {x.shape[3]}) to match x, "
                         f"got {tuple(mask.shape)}")


def sparse_conv2d(x: Tensor, mask: Tensor, weight: Tensor, bias: Tensor | None = None, stride: int = 1,
                  padding: int | None = None, normalize: bool = False, eps: float = 1e-8
                  ) -> tuple[Tensor, Tensor]:
    """Sparse convolution of ``x`` observed where ``mask`` is 1.

    .. math:: y = \\operatorname{conv}(x \\odot m, W)\\, [/ (\\operatorname{box}_k(m) + \\epsilon)] + b,
              \\qquad m' = \\operatorname{maxpool}_k(m)

    Args:
        x: (B, Cin, H, W) features.
        mask: (B, 1, H, W) observation mask in {0, 1} (float).
        weight: (Cout, Cin, k, k); bias: (Cout,) or None.
        stride: stride of the convolution and of the mask pooling.
        padding: zero padding (default ``(k - 1) // 2``); padded pixels count as unobserved.
        normalize: divide by the number of observed pixels in the window (Uhrig's sparsity invariance).
        eps: added to the count so that empty windows give ``0 + b`` instead of 0/0.

    Returns:
        ``(y, mask_out)``: (B, Cout, Ho, Wo) and (B, 1, Ho, Wo).

    >>> y, m = sparse_conv2d(torch.ones(2, 3, 5, 7), torch.ones(2, 1, 5, 7), torch.ones(4, 3, 3, 3), stride=2)
    >>> y.shape, m.shape
    (torch.Size([2, 4, 3, 4]), torch.Size([2, 1, 3, 4]))
    """
    _check_pair(x, mask)
    k = weight.shape[-1]
    padding = (k - 1) // 2 if padding is None else padding
    y = F.conv2d(x * mask, weight, None, stride, padding)
    if normalize:
        ones = torch.ones(1, 1, weight.shape[-2], k, dtype=mask.dtype, device=mask.device)
        y = y / (F.conv2d(mask, ones, None, stride, padding) + eps)
    if bias is not None:
        y = y + bias.view(1, -1, 1, 1)
    mask_out = F.max_pool2d(mask, (weight.shape[-2], k), stride, padding)
    return y, mask_out



def conv_reset_parameters(weight: Tensor, bias: Tensor | None) -> None:
    """``nn.Conv2d``'s initialisation: Kaiming-uniform(a=sqrt 5) weights, U(+-1/sqrt(fan_in)) bias.

    ``weight`` is (out, in, k, k); shared by :class:`SparseConv2d` and :class:`selfdeco_lite.pac.PacConv2d`.
    """
    with torch.no_grad():
        nn.init.kaiming_uniform_(weight, a=math.sqrt(5))
        if bias is not None:
            bound = 1.0 / math.sqrt(weight[0].numel())
            nn.init.uniform_(bias, -bound, bound)

class SparseConv2d(nn.Module):
    """Sparse convolution layer: ``forward(x, mask) -> (y, mask_out)``; see :func:`sparse_conv2d`.

    Args:
        in_ch, out_ch: channels.
        kernel_size: square kernel ``k`` (odd for "same" padding).
        stride: convolution and mask-pooling stride.
        normalize: Uhrig's mask normalisation (False = SelfDeco's unnormalised sparse convolution).
        padding: default ``(k - 1) // 2``.
        bias: learn ``b`` (added after the normalisation).

    ``weight`` (out_ch, in_ch, k, k) and ``bias`` (out_ch,) are initialised like ``nn.Conv2d``.

    >>> y, m = SparseConv2d(3, 8, 3)(torch.ones(2, 3, 5, 7), torch.ones(2, 1, 5, 7))
    >>> y.shape, m.shape
    (torch.Size([2, 8, 5, 7]), torch.Size([2, 1, 5, 7]))
    """

    def __init__(self, in_ch: int, out_ch: int, kernel_size: int, stride: int = 1, normalize: bool = False,
                 padding: int | None = None, bias: bool = True, eps: float = 1e-8) -> None:
        super().__init__()
        for name, v in (("in_ch", in_ch), ("out_ch", out_ch), ("kernel_size", kernel_size), ("stride", stride)):
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{name}: expected a positive int, got {v!r}")
        self.in_ch, self.out_ch, self.kernel_size, self.stride = in_ch, out_ch, kernel_size, stride
        self.padding = (kernel_size - 1) // 2 if padding is None else padding
        self.normalize, self.eps = normalize, eps
        self.weight = nn.Parameter(torch.empty(out_ch, in_ch, kernel_size, kernel_size))
        self.bias = nn.Parameter(torch.empty(out_ch)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        conv_reset_parameters(self.weight, self.bias)

    def forward(self, x: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
        return sparse_conv2d(x, mask, self.weight, self.bias, self.stride, self.padding, self.normalize, self.eps)

    def extra_repr(self) -> str:
        return (f"{self.in_ch}, {self.out_ch}, kernel_size={self.kernel_size}, stride={self.stride}, "
                f"padding={self.padding}, normalize={self.normalize}, bias={self.bias is not None}")


class SparseConvBlock(nn.Module):
    """Sparse convolution followed by an activation: ``(x, m) -> (act(y), m')``.

    No batch normalisation: its statistics would mix observed and unobserved pixels (whose values the
    next sparse convolution ignores anyway). ``activation`` is ``"relu"``, ``"leaky_relu"`` (0.2) or
    ``"none"``.

    >>> SparseConvBlock(1, 4, stride=2)(torch.ones(1, 1, 6, 8), torch.ones(1, 1, 6, 8))[0].shape
    torch.Size([1, 4, 3, 4])
    """

    def __init__(self, in_ch: int, out_ch: int, kernel_size: int = 3, stride: int = 1, normalize: bool = False,
                 activation: str = "relu") -> None:
        super().__init__()
        acts = {"relu": nn.ReLU(inplace=True), "leaky_relu": nn.LeakyReLU(0.2, inplace=True), "none": nn.Identity()}
        if activation not in acts:
            raise ValueError(f"activation: expected one of {sorted(acts)}, got {activation!r}")
        self.conv = SparseConv2d(in_ch, out_ch, kernel_size, stride, normalize)
        self.act = acts[activation]

    def forward(self, x: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
        y, m = self.conv(x, mask)
        return self.act(y), m


class SparseSequential(nn.Sequential):
    """A stack of sparse layers: threads ``(x, mask)`` through every module in order.

    >>> stack = SparseSequential(SparseConvBlock(1, 4, stride=2), SparseConvBlock(4, 8, stride=2))
    >>> [t.shape for t in stack(torch.ones(1, 1, 8, 8), torch.ones(1, 1, 8, 8))]
    [torch.Size([1, 8, 2, 2]), torch.Size([1, 1, 2, 2])]
    """

    def forward(self, x: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:  # type: ignore[override]
        for layer in self:
            x, mask = layer(x, mask)
        return x, mask

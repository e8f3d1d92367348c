"""Pixel-adaptive convolution: loop reference, constant guidance, unfold reference, gradcheck, memory."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from torch.testing import assert_close

from selfdeco_lite.pac import KERNEL_FLOOR, PacConv2d, pac_conv2d, pac_conv2d_unfold, pac_kernel, pac_output_size

DT = torch.float64


def pac_loop_reference(x, guide, weight, bias, dilation=1, padding=None):
    """y[b, :, r, c] = sum_{a, b'} exp(-0.5 |f_centre - f_tap|^2) W[:, :, a, b'] x[b, :, tap] + bias, by loops.

    Taps outside the image are skipped (zero padding of x).
    """
    bsz, _, h, w = x.shape
    c_out, _, k, _ = weight.shape
    half = dilation * (k // 2)
    padding = half if padding is None else padding
    ho, wo = h + 2 * padding - 2 * half, w + 2 * padding - 2 * half
    rows = []
    for bi in range(bsz):
        out = []
        for r in range(ho):
            for c in range(wo):
                ci, cj = r - padding + half, c - padding + half  # window centre (always inside)
                acc = bias.clone() if bias is not None else x.new_zeros(c_out)
                for a in range(k):
                    for b in range(k):
                        i, j = r - padding + a * dilation, c - padding + b * dilation
                        if 0 <= i < h and 0 <= j < w:
                            kern = torch.exp(-0.5 * ((guide[bi, :, ci, cj] - guide[bi, :, i, j]) ** 2).sum())
                            acc = acc + kern * (weight[:, :, a, b] @ x[bi, :, i, j])
                out.append(acc)
        rows.append(torch.stack(out, dim=1).view(c_out, ho, wo))
    return torch.stack(rows)


def _inputs(b, c_in, c_out, c_g, h, w, k, seed=0, dtype=DT):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(b, c_in, h, w, generator=g, dtype=dtype, requires_grad=True)
    guide = (0.7 * torch.randn(b, c_g, h, w, generator=g, dtype=dtype)).requires_grad_()
    weight = torch.randn(c_out, c_in, k, k, generator=g, dtype=dtype, requires_grad=True)
    bias = torch.randn(c_out, generator=g, dtype=dtype, requires_grad=True)
    return x, guide, weight, bias


def _grads(fn, args, gy):
    y = fn(*args)
    return (y, *torch.autograd.grad(y, args, gy))


CASES = [  # (B, Cin, Cout, Cg, H, W, k, dilation, padding)
    (2, 2, 3, 3, 5, 6, 3, 1, None),
    (1, 3, 2, 2, 7, 4, 3, 2, None),  # dilation > 1, non-square, window wider than the image
    (1, 2, 2, 4, 6, 7, 5, 1, None),
    (2, 2, 3, 2, 8, 6, 3, 2, 1),     # padding below "same": smaller output
    (1, 2, 2, 3, 5, 5, 3, 1, 0),
]


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("chunk", [None, 7])
def test_matches_loop_reference_outputs_and_gradients(case, chunk):
    b, c_in, c_out, c_g, h, w, k, d, p = case
    args = _inputs(b, c_in, c_out, c_g, h, w, k)
    ref = pac_loop_reference(*args, dilation=d, padding=p)
    assert ref.shape[2:] == pac_output_size(h, w, k, d, p)
    gy = torch.randn(ref.shape, generator=torch.Generator().manual_seed(1), dtype=DT)
    got = _grads(lambda *a: pac_conv2d(*a, dilation=d, padding=p, chunk=chunk), args, gy)
    want = _grads(lambda *a: pac_loop_reference(*a, dilation=d, padding=p), args, gy)
    for name, g1, g2 in zip(["y", "x", "guide", "weight", "bias"], got, want):
        assert_close(g1, g2, rtol=1e-9, atol=1e-10, msg=lambda m, name=name: f"{name}: {m}")


@pytest.mark.parametrize("dilation", [1, 2])
def test_constant_guidance_equals_plain_convolution(dilation):
    x, _, weight, bias = _inputs(2, 3, 4, 5, 9, 11, 3, seed=3)
    guide = torch.full((2, 5, 9, 11), 2.5, dtype=DT)  # K = exp(0) = 1 for every pair
    y = pac_conv2d(x, guide, weight, bias, dilation=dilation)
    y_conv = F.conv2d(x, weight, bias, padding=dilation, dilation=dilation)
    assert_close(y, y_conv, rtol=1e-12, atol=1e-12)
    gy = torch.randn_like(y)
    assert_close(torch.autograd.grad(y, (x, weight, bias), gy), torch.autograd.grad(y_conv, (x, weight, bias), gy),
                 rtol=1e-12, atol=1e-12)
    module = PacConv2d(3, 4, 3, dilation=dilation).double()
    conv = torch.nn.Conv2d(3, 4, 3, padding=dilation, dilation=dilation).double()
    conv.load_state_dict(module.state_dict())
    assert_close(module(x, guide), conv(x), rtol=1e-12, atol=1e-12)


def test_guidance_changes_result():
    """The counterpart of the constant-guidance test: a varying guide must change the output."""
    x, guide, weight, bias = _inputs(1, 2, 2, 3, 6, 6, 3, seed=4)
    y_conv = F.conv2d(x, weight, bias, padding=1)
    assert (pac_conv2d(x, guide, weight, bias) - y_conv).abs().max() > 1e-2


@pytest.mark.parametrize("case", [(2, 5, 4, 3, 11, 13, 3, 1, None), (1, 4, 6, 2, 10, 9, 3, 3, None),
                                  (3, 3, 2, 16, 12, 8, 5, 2, 3)])
@pytest.mark.parametrize("chunk", [None, 1, 64])
def test_fast_equals_unfold_reference(case, chunk):
    b, c_in, c_out, c_g, h, w, k, d, p = case
    args = _inputs(b, c_in, c_out, c_g, h, w, k, seed=5)
    y0 = pac_conv2d_unfold(*args, dilation=d, padding=p)
    gy = torch.randn(y0.shape, generator=torch.Generator().manual_seed(6), dtype=DT)
    got = _grads(lambda *a: pac_conv2d(*a, dilation=d, padding=p, chunk=chunk), args, gy)
    want = _grads(lambda *a: pac_conv2d_unfold(*a, dilation=d, padding=p), args, gy)
    for g1, g2 in zip(got, want):
        assert_close(g1, g2, rtol=1e-5, atol=1e-5)


def test_unfold_reference_matches_loop():
    args = _inputs(1, 2, 3, 2, 6, 5, 3, seed=7)
    assert_close(pac_conv2d_unfold(*args, dilation=2), pac_loop_reference(*args, dilation=2))


@pytest.mark.parametrize("chunk", [None, 5])
def test_gradcheck(chunk):
    x, guide, weight, bias = _inputs(1, 2, 2, 2, 5, 6, 3, seed=8)
    assert torch.autograd.gradcheck(lambda *a: pac_conv2d(*a, chunk=chunk), (x, guide, weight, bias))
    assert torch.autograd.gradcheck(lambda *a: pac_conv2d(*a, dilation=2, padding=1, chunk=chunk),
                                    (x, guide, weight, bias))


@pytest.mark.parametrize("which", ["x", "guide", "weight", "bias"])
def test_partial_gradients(which):
    """Only some inputs require grad: the skipped branches of backward must not change the others."""
    full = _inputs(2, 3, 2, 2, 6, 7, 3, seed=9)
    gy = torch.randn(2, 2, 6, 7, generator=torch.Generator().manual_seed(2), dtype=DT)
    want = dict(zip(["x", "guide", "weight", "bias"], _grads(pac_conv2d, full, gy)[1:]))
    part = [t.detach().requires_grad_(name == which) for name, t in zip(["x", "guide", "weight", "bias"], full)]
    y = pac_conv2d(*part, chunk=11)
    (g,) = torch.autograd.grad(y, [part[["x", "guide", "weight", "bias"].index(which)]], gy)
    assert_close(g, want[which])


def test_no_bias_and_float32():
    x, guide, weight, _ = _inputs(2, 4, 3, 4, 9, 10, 3, seed=10, dtype=torch.float32)
    y = pac_conv2d(x, guide, weight, None)
    assert y.dtype == torch.float32 and y.shape == (2, 3, 9, 10)
    assert_close(y, pac_conv2d_unfold(x, guide, weight, None), rtol=1e-4, atol=1e-4)


def test_saves_no_unfolded_tensor():
    """Everything autograd keeps for backward is O(input), not O(k*k*input) as in the unfold formulation."""
    b, c_in, c_g, h, w, k = 2, 16, 4, 20, 24, 3
    x, guide, weight, bias = _inputs(b, c_in, c_in, c_g, h, w, k, dtype=torch.float32)
    saved: dict[str, int] = {}

    def run(fn, name):
        total = 0

        def pack(t):
            nonlocal total
            total += t.numel()
            return t

        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
            fn(x, guide, weight, bias).sum().backward()
        saved[name] = total

    run(pac_conv2d, "fast")
    run(pac_conv2d_unfold, "unfold")
    padded = b * (h + 2) * (w + 2) + 2 * (w + 3)
    budget = (c_in + c_g + k * k) * padded + weight.numel()  # padded x and guide, k*k kernel maps, W
    assert saved["fast"] <= budget
    assert saved["unfold"] > k * k * x.numel()  # the check above is meaningful


def test_pac_kernel_values():
    _, guide, _, _ = _inputs(1, 1, 1, 3, 5, 6, 3, seed=11)
    guide = guide.detach()
    kern = pac_kernel(guide, 3)
    assert kern.shape == (1, 9, 5, 6)
    assert_close(kern[:, 4], torch.ones(1, 5, 6, dtype=DT))  # centre tap compares a pixel with itself
    r, c = 2, 3  # tap (a, b) = (0, 2) looks at pixel (r - 1, c + 1)
    want = math.exp(-0.5 * float(((guide[0, :, r, c] - guide[0, :, r - 1, c + 1]) ** 2).sum()))
    assert kern[0, 2, r, c].item() == pytest.approx(want, rel=1e-12)
    assert bool((kern > 0).all() and (kern <= 1).all())


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_kernel_floor_keeps_subnormals_out(dtype):
    """Kernel values below KERNEL_FLOOR count as 0 in the fast path; values above it are kept.

    One 1-channel guide column differs from its left neighbour by ``d``; x = 1 only in the left column,
    so the output right of the step is ``3 K`` (three taps of that column) with ``K = exp(-0.5 d^2)``.
    ``K = 1e-40`` is a float32 subnormal (the unfold reference produces one), ``1e-15`` is kept.
    """
    x = torch.zeros(1, 1, 3, 4, dtype=dtype)
    x[0, 0, :, 1] = 1.0
    weight = torch.ones(1, 1, 3, 3, dtype=dtype)
    tiny = torch.finfo(torch.float32).tiny
    for k_want, rel in ((1e-40, 1e-2), (1e-15, 1e-4)):  # float32 subnormals carry fewer digits
        guide = torch.zeros(1, 1, 3, 4, dtype=dtype)
        guide[0, 0, :, 2:] = math.sqrt(-2 * math.log(k_want))  # ||f_i - f_j||^2 = -2 log K across columns 1|2
        ref = pac_conv2d_unfold(x, guide, weight)
        fast = pac_conv2d(x, guide, weight)
        assert ref[0, 0, 1, 2].item() == pytest.approx(3 * k_want, rel=rel), k_want
        if k_want < KERNEL_FLOOR:
            assert fast[0, 0, 1, 2].item() == 0.0 and fast[0, 0, 0, 2].item() == 0.0, k_want
            assert not bool(((fast != 0) & (fast.abs() < tiny)).any()), k_want
            if dtype == torch.float32:  # the check above is meaningful: without the floor there are subnormals
                assert bool(((ref != 0) & (ref.abs() < tiny)).any())
        else:
            assert fast[0, 0, 1, 2].item() == pytest.approx(3 * k_want, rel=1e-4), k_want
        same = (fast - ref).abs() <= 1e-6  # every other pixel: identical up to rounding
        same[0, 0, :, 2] = True
        assert bool(same.all()), k_want


def test_empty_batch():
    x, guide, weight, bias = _inputs(1, 2, 3, 2, 5, 6, 3)
    x, guide = x.detach()[:0].requires_grad_(), guide.detach()[:0].requires_grad_()
    y = pac_conv2d(x, guide, weight, bias)
    assert y.shape == (0, 3, 5, 6)
    y.sum().backward()
    assert x.grad.shape == x.shape and float(weight.grad.abs().sum()) == 0.0


def test_module_parameters_like_conv2d():
    m = PacConv2d(3, 5, 3, dilation=2)
    conv = torch.nn.Conv2d(3, 5, 3)
    assert m.weight.shape == conv.weight.shape and m.bias.shape == conv.bias.shape
    assert [n for n, _ in m.named_parameters()] == ["weight", "bias"]
    bound = 1 / math.sqrt(3 * 9)
    assert m.weight.abs().max() <= bound + 1e-6 and m.bias.abs().max() <= bound + 1e-6
    y = m(torch.randn(2, 3, 7, 9), torch.randn(2, 4, 7, 9))
    assert y.shape == (2, 5, 7, 9)


def test_input_validation():
    x, guide, weight, bias = _inputs(1, 2, 2, 2, 5, 5, 3)
    with pytest.raises(ValueError, match="guide"):
        pac_conv2d(x, guide[:, :, :4], weight, bias)
    with pytest.raises(ValueError, match=r"guide: expected shape \(B, Cg, H, W\), got \(2, 5, 5\)"):
        pac_conv2d(x, guide[0], weight, bias)
    with pytest.raises(ValueError, match=r"x: expected a torch.Tensor of shape \(B, Cin, H, W\), got list"):
        pac_conv2d([x], guide, weight, bias)
    with pytest.raises(ValueError, match=r"weight: expected shape \(Cout, Cin, k, k\), got \(2, 2, 3\)"):
        pac_conv2d(x, guide, weight[..., 0], bias)
    with pytest.raises(ValueError, match="weight"):
        pac_conv2d(x, guide, weight[:, :1], bias)
    with pytest.raises(ValueError, match="odd"):
        pac_conv2d(x, guide, torch.randn(2, 2, 2, 2, dtype=DT), bias)
    with pytest.raises(ValueError, match="padding"):
        pac_conv2d(x, guide, weight, bias, padding=2)
    with pytest.raises(ValueError, match=r"bias: expected shape \(2,\), got \(1,\)"):
        pac_conv2d(x, guide, weight, bias[:1])
    with pytest.raises(ValueError, match="dtype"):
        pac_conv2d(x, guide.float(), weight, bias)
    with pytest.raises(ValueError, match="kernel_size"):
        PacConv2d(2, 2, 4)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_matches_cpu():
    args = _inputs(2, 8, 6, 4, 17, 23, 3, seed=12, dtype=torch.float32)
    gy = torch.randn(2, 6, 17, 23, generator=torch.Generator().manual_seed(3))
    cpu = _grads(pac_conv2d, args, gy)
    dev = [t.detach().cuda().requires_grad_() for t in args]
    gpu = _grads(pac_conv2d, dev, gy.cuda())
    for a, b in zip(cpu, gpu):
        assert_close(a, b.cpu(), rtol=1e-4, atol=1e-4)


def test_autocast_runs_in_float32():
    x, guide, weight, bias = _inputs(1, 3, 4, 2, 7, 8, 3, seed=13, dtype=torch.float32)
    want = pac_conv2d(x, guide, weight, bias)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = pac_conv2d(x.bfloat16(), guide, weight, bias)  # mixed dtypes are cast, not rejected
        same = pac_conv2d(x, guide, weight, bias)
    assert got.dtype == torch.float32
    assert_close(same, want)
    assert_close(got, pac_conv2d(x.bfloat16().float(), guide, weight, bias))

"""Pixel-adaptive convolution (PAC, Su et al. CVPR 2019), fast and lean on CPU and GPU.
Notebook: 06_pac_fusion.

A PAC multiplies a spatially invariant filter ``W`` with a kernel ``K`` computed from guidance features
``f`` (here: image features), so that neighbours that look different in the image contribute less::

    y_i = sum_{j in Omega(i)} K(f_i, f_j) W[p_i - p_j] x_j + b,    K(f_i, f_j) = exp(-0.5 ||f_i - f_j||^2)

Implementation. pacnet unfolds ``x`` into a (B, Cin*k*k, H*W) tensor (``k*k`` times the input) and
autograd keeps it, the unfolded guidance and their products for backward. :func:`pac_conv2d` never
holds more than a bounded chunk of it: the padded images are laid side by side as the columns of a
(C, L) matrix, where every filter tap ``o = (a, b)`` is a column shift, so the unfolded input of ``m``
output columns is a strided *view*. The kernel maps ``K_o`` (k*k single channels) are computed once,
one tap at a time; per chunk it builds ``U = K_o * x_o`` (k*k*Cin, m) in a reused buffer and computes
``W U`` with one matrix product. A custom :class:`torch.autograd.Function` saves only ``x``, ``guide``
(padded), ``weight`` and the (k*k, L) kernel maps, and rebuilds ``U`` chunk by chunk in backward (two
more matrix products: ``dW = gy U^T``, ``V = W^T gy``); the guidance gradient is assembled after the
loop from the (k*k, L) maps ``s_o = K_o dL/dK_o``. Memory is O(input + chunk), not O(k*k input).
Both this and the unfold formulation do the same three matrix products; they are the floor
``benchmarks/pac_bench.py`` reports next to the timings.
:func:`pac_conv2d_unfold` is the direct unfold/einsum formulation (pacnet's ``native_impl``), kept as
the reference for tests and ``benchmarks/pac_bench.py``.

Convention: ``x`` is zero-padded, so positions outside the image contribute nothing. The guidance is
zero-padded too (as pacnet's ``F.unfold`` does); its padded values never matter, because they only
ever multiply a zero ``x_j`` and because ``padding <= dilation * (kernel_size // 2)`` keeps every
window centre ``f_i`` inside the image. The kernel map of tap ``(a, b)`` at output pixel ``(r, c)``
compares the guidance at the window centre with the guidance at input pixel
``(r - padding + a * dilation, c - padding + b * dilation)``.
"""

from __future__ import annotations

import contextlib

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.autograd.function import once_differentiable

from .geometry import check_shape

__all__ = ["PacConv2d", "pac_conv2d", "pac_conv2d_unfold", "pac_kernel", "pac_output_size", "default_chunk",
           "KERNEL_FLOOR"]


# ----------------------------------------------------------------------------- checks and geometry


def _check_args(x: Tensor, guide: Tensor, weight: Tensor, bias: Tensor | None, dilation: int,
                padding: int | None) -> tuple[int, int]:
    """Validate the inputs of a PAC call; return ``(padding, half_window)``."""
    check_shape(x, ["B", "Cin", "H", "W"], "x")
    check_shape(guide, ["B", "Cg", "H", "W"], "guide")
    check_shape(weight, ["Cout", "Cin", "k", "k"], "weight")
    if guide.shape[0] != x.shape[0] or guide.shape[2:] != x.shape[2:]:
        raise ValueError(f"guide: expected shape (B, Cg, H, W) = ({x.shape[0]}, Cg, {x.shape[2]}, {x.shape[3]}) "
                         f"to match x, got {tuple(guide.shape)}")
    c_out, c_in, kh, kw = weight.shape
    if c_in != x.shape[1]:
        raise ValueError(f"weight: expected {x.shape[1]} input channels (from x), got shape {tuple(weight.shape)}")
    if kh != kw or kh % 2 == 0:
        raise ValueError(f"weight: expected a square odd kernel (k, k), got {kh}x{kw}")
    if bias is not None:
        check_shape(bias, [c_out], "bias")
    if not isinstance(dilation, int) or dilation < 1:
        raise ValueError(f"dilation: expected an int >= 1, got {dilation!r}")
    half = dilation * (kh // 2)
    padding = half if padding is None else padding
    if not isinstance(padding, int) or not 0 <= padding <= half:
        raise ValueError(f"padding: expected an int in [0, dilation*(k//2)] = [0, {half}], got {padding!r}")
    ho, wo = pac_output_size(x.shape[2], x.shape[3], kh, dilation, padding)
    if ho < 1 or wo < 1:
        raise ValueError(f"x: spatial size {tuple(x.shape[2:])} too small for kernel {kh}, dilation {dilation}, "
                         f"padding {padding}")
    if not (x.dtype == guide.dtype == weight.dtype) or (bias is not None and bias.dtype != x.dtype):
        raise ValueError(f"x, guide, weight, bias: expected one dtype, got {x.dtype}, {guide.dtype}, {weight.dtype}, "
                         f"{None if bias is None else bias.dtype}")
    return padding, half


def pac_output_size(height: int, width: int, kernel_size: int, dilation: int = 1, padding: int | None = None
                    ) -> tuple[int, int]:
    """Output size ``H + 2 padding - dilation (k - 1)`` (stride 1); the default padding keeps ``(H, W)``."""
    half = dilation * (kernel_size // 2)
    p = half if padding is None else padding
    return height + 2 * p - 2 * half, width + 2 * p - 2 * half


# ----------------------------------------------------------------------------- kernel


def pac_kernel(guide: Tensor, kernel_size: int, dilation: int = 1, padding: int | None = None) -> Tensor:
    """Gaussian adapting kernel of every tap, one channel per tap.

    .. math:: K_o(i) = \\exp(-\\tfrac12 \\lVert f_i - f_{i + o} \\rVert^2)

    Args:
        guide: (B, Cg, H, W) guidance features ``f``.
        kernel_size: odd ``k``.
        dilation, padding: as in :func:`pac_conv2d`.

    Returns:
        (B, k*k, Ho, Wo): tap ``o = a * k + b``. Taps that fall outside the image read zero-padded
        guidance (their value is irrelevant for the convolution, see the module docstring).
    """
    if kernel_size % 2 == 0 or kernel_size < 1:
        raise ValueError(f"kernel_size: expected an odd int >= 1, got {kernel_size}")
    dummy_w = guide.new_empty(1, guide.shape[1], kernel_size, kernel_size)
    padding, half = _check_args(guide, guide, dummy_w, None, dilation, padding)
    k, ho, wo = kernel_size, *pac_output_size(guide.shape[2], guide.shape[3], kernel_size, dilation, padding)
    gp = F.pad(guide, (padding,) * 4)
    gc = gp[:, :, half:half + ho, half:half + wo]
    maps = [torch.exp(-0.5 * (gc - gp[:, :, a * dilation:a * dilation + ho, b * dilation:b * dilation + wo])
                      .pow(2).sum(1)) for a in range(k) for b in range(k)]
    return torch.stack(maps, dim=1)


# ----------------------------------------------------------------------------- fast path

KERNEL_FLOOR = 1e-20
"""Kernel values ``K < KERNEL_FLOOR`` are set to exactly 0 by :func:`pac_conv2d`.

Guidance features that differ a lot (``174.7 < ||f_i - f_j||^2 < 207`` in float32, common for
untrained or unnormalised features; above that ``exp`` gives exactly 0) give *subnormal* kernel values
(< 1.2e-38), and CPU matrix products with subnormal operands are many times slower (the measured
slow-down is in ``benchmarks/README.md``). A neighbour weighted by less than 1e-20 only matters where
everything else in the window contributes less than ~1e-13 times as much (e.g. ``x = 0`` at every other
tap); such an output changes by at most that neighbour's ``1e-20 |W x|``. The gradient is consistent
(0 where the kernel is 0). ``U = K x`` can still be subnormal where features are tiny (``|x| < ~1e-18``,
rare in practice). :func:`pac_kernel` and :func:`pac_conv2d_unfold` keep the exact values (they are the references)."""


def _flatten_padded(t: Tensor, padding: int, tail: int) -> Tensor:
    """(B, C, H, W) -> (C, B*Hp*Wp + tail): zero-padded images side by side, then ``tail`` zeros.

    In this layout filter tap ``(a, b)`` of output column ``n`` reads column ``n + a*d*Wp + b*d``.
    """
    b, c, h, w = t.shape
    hp, wp = h + 2 * padding, w + 2 * padding
    flat = t.new_empty(c, b * hp * wp + tail)
    grid = flat[:, :b * hp * wp].view(c, b, hp, wp)
    grid[:, :, padding:padding + h, padding:padding + w] = t.transpose(0, 1)
    _zero_border(grid, padding, padding, padding, padding)
    flat[:, b * hp * wp:].zero_()
    return flat


def _zero_border(grid: Tensor, top: int, bottom: int, left: int, right: int) -> None:
    """Zero the outer rows/columns of a (..., Hp, Wp) grid in place (cheaper than zeroing it all first)."""
    hp, wp = grid.shape[-2:]
    for rows in (grid[..., :top, :], grid[..., hp - bottom:, :], grid[..., :, :left], grid[..., :, wp - right:]):
        if rows.numel():
            rows.zero_()


def _unflatten(flat: Tensor, b: int, hp: int, wp: int, top: int, h: int, w: int) -> Tensor:
    """Inverse of :func:`_flatten_padded` for the (rows, cols) window ``[top, top+h) x [top, top+w)``."""
    img = flat[:, :b * hp * wp].view(-1, b, hp, wp)[:, :, top:top + h, top:top + w]
    return img.transpose(0, 1).contiguous()


def _taps_view(flat: Tensor, k: int, dilation: int, wp: int, start: int, m: int) -> Tensor:
    """(k, k, C, m) view of ``flat`` (C, T): entry ``[a, b, :, j]`` is column ``start + j + a*d*Wp + b*d``.

    This is the unfolded input of ``m`` output columns, as a strided view (nothing is copied).
    """
    return flat.as_strided((k, k, flat.shape[0], m), (dilation * wp, dilation, flat.stride(0), 1),
                           flat.storage_offset() + start)


def default_chunk(c_max: int, k: int, device: torch.device) -> int:
    """Output columns per chunk: the (k*k, C, chunk) work buffers hold ~2^20 floats (4 MiB, an L2 cache)
    on CPU and ~2^24 on GPU (few kernel launches, still bounded memory); how the CPU budget was tuned is
    in ``benchmarks/README.md``."""
    budget = 2 ** 24 if device.type == "cuda" else 2 ** 20
    return max(256, budget // (k * k * c_max))


def _no_autocast(device: torch.device):
    """Disable autocast inside the PAC Function (its ``out=`` buffers are float32; AMP casts inputs first)."""
    if device.type in ("cpu", "cuda") and torch.is_autocast_enabled(device.type):
        return torch.autocast(device.type, enabled=False)
    return contextlib.nullcontext()


def _tap_offsets(k: int, dilation: int, wp: int) -> list[int]:
    """Column offset of tap ``o = a k + b`` in the padded-flat layout: ``(a Wp + b) d``."""
    return [(a * wp + b) * dilation for a in range(k) for b in range(k)]


def _kernel_maps(gf: Tensor, k: int, dilation: int, wp: int, half: int, n: int) -> Tensor:
    """(k*k, n) Gaussian kernel maps ``K_o(i) = exp(-0.5 ||f_i - f_{i+o}||^2)`` of all output columns.

    One pass per tap over the whole padded-flat guide ``gf`` (Cg, T); the work buffer is one guide.
    Values below :data:`KERNEL_FLOOR` are set to 0 (see there).
    """
    centre = gf[:, half * (wp + 1):half * (wp + 1) + n]
    diff = gf.new_empty(gf.shape[0], n)
    kernels = gf.new_empty(k * k, n)
    for o, off in enumerate(_tap_offsets(k, dilation, wp)):
        torch.sum(torch.sub(gf[:, off:off + n], centre, out=diff).square_(), dim=0, out=kernels[o])
    return F.threshold_(kernels.mul_(-0.5).exp_(), KERNEL_FLOOR, 0.0)


def _guide_grad(gf: Tensor, s_all: Tensor, offs: list[int], off_c: int, n: int) -> Tensor:
    """Gradient w.r.t. the padded-flat guide from ``s_o = K_o dL/dK_o`` (k*k, n).

    ``dK_o/df_i = -K_o (f_i - f_j) = -dK_o/df_j`` for the window centre ``i`` and tap ``j = i + o``, so
    ``dL/df_i += s_o (f_j - f_i)`` and ``dL/df_j -= s_o (f_j - f_i)``; one pass per tap.
    """
    grad = torch.zeros_like(gf)
    diff = gf.new_empty(gf.shape[0], n)
    centre, grad_c = gf[:, off_c:off_c + n], grad[:, off_c:off_c + n]
    for o, off in enumerate(offs):
        if off == off_c:
            continue  # f_j = f_i: no gradient
        torch.sub(gf[:, off:off + n], centre, out=diff)
        s_o = s_all[o:o + 1]
        grad_c.addcmul_(diff, s_o)
        grad[:, off:off + n].addcmul_(diff, s_o, value=-1.0)
    return grad


class _PacConv2dFunction(torch.autograd.Function):
    """Chunked PAC on a flat channel-first layout; one GEMM per chunk and pass (forward, dW, dx).

    Images are zero-padded to (Hp, Wp) and laid side by side as the columns of a (C, L) matrix,
    ``L = B Hp Wp``; output column ``n`` is the pixel whose window starts at padded column ``n``. The
    output is computed on that whole grid and the last ``2 P`` rows/columns of each image dropped (a
    few percent of extra work; in backward their gradient is zero). The columns are processed in
    chunks of ``m``: the K-scaled unfolded input of one chunk, ``U = K_o * x_o`` of shape
    (k*k*Cin, m), is built in a reused buffer and contracted with ``W`` (Cout, k*k*Cin) in one GEMM.
    Saved for backward: the padded-flat ``x`` and ``guide`` (the same data as ``x``, ``guide``),
    ``weight`` and the (k*k, L) kernel maps; ``U`` is rebuilt chunk by chunk in backward, where
    ``dW += gy U^T``, ``V = W^T gy`` (``V_o = dL/dU_o``), ``dL/dx_o += K_o V_o`` (scattered to the
    shifted columns) and ``s_o = sum_c U_o V_o = K_o dL/dK_o`` (kept for all columns, (k*k, L)).
    """

    @staticmethod
    def forward(ctx, x: Tensor, guide: Tensor, weight: Tensor, bias: Tensor | None, dilation: int, padding: int,
                half: int, chunk: int) -> Tensor:
        with _no_autocast(x.device):
            return _PacConv2dFunction._forward(ctx, x, guide, weight, bias, dilation, padding, half, chunk)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_y: Tensor):
        with _no_autocast(grad_y.device):
            return _PacConv2dFunction._backward(ctx, grad_y)

    @staticmethod
    def _forward(ctx, x: Tensor, guide: Tensor, weight: Tensor, bias: Tensor | None, dilation: int, padding: int,
                 half: int, chunk: int) -> Tensor:
        b, c_in, h, w = x.shape
        c_out, _, k, _ = weight.shape
        hp, wp = h + 2 * padding, w + 2 * padding
        n, tail = b * hp * wp, 2 * half * (wp + 1)
        xf, gf = _flatten_padded(x, padding, tail), _flatten_padded(guide, padding, tail)
        kernels = _kernel_maps(gf, k, dilation, wp, half, n)  # (k*k, n), computed once for all chunks
        w_flat = weight.permute(0, 2, 3, 1).reshape(c_out, k * k * c_in)  # column (a*k + b)*Cin + c
        y = x.new_empty(c_out, n)
        ubuf = x.new_empty(k * k * c_in * min(chunk, n))  # reused by every chunk (large allocations are slow)
        for c0 in range(0, n, chunk):
            m = min(chunk, n - c0)
            u = ubuf[:k * k * c_in * m].view(k, k, c_in, m)
            torch.mul(_taps_view(xf, k, dilation, wp, c0, m), kernels[:, c0:c0 + m].view(k, k, 1, m), out=u)
            if bias is None:  # y = W U (+ b)
                torch.mm(w_flat, u.view(k * k * c_in, m), out=y[:, c0:c0 + m])
            else:
                torch.addmm(bias.view(c_out, 1), w_flat, u.view(k * k * c_in, m), out=y[:, c0:c0 + m])
        ctx.save_for_backward(xf, gf, weight, kernels)
        ctx.conf = (b, h, w, dilation, padding, half, bias is not None, chunk)
        return y.view(c_out, b, hp, wp)[:, :, :hp - 2 * half, :wp - 2 * half].transpose(0, 1).contiguous()

    @staticmethod
    def _backward(ctx, grad_y: Tensor):
        xf, gf, weight, kernels = ctx.saved_tensors
        grad_y = grad_y.to(xf.dtype)
        b, h, w, dilation, padding, half, has_bias, chunk = ctx.conf
        need_x, need_g, need_w, need_b = ctx.needs_input_grad[:4]
        c_out, c_in, k, _ = weight.shape
        hp, wp = h + 2 * padding, w + 2 * padding
        n = b * hp * wp
        offs = _tap_offsets(k, dilation, wp)
        gy = grad_y.new_empty(c_out, b, hp, wp)  # zero on the dropped rows/columns: they add nothing
        gy[:, :, :hp - 2 * half, :wp - 2 * half] = grad_y.transpose(0, 1)
        _zero_border(gy, 0, 2 * half, 0, 2 * half)
        gy = gy.view(c_out, n)
        w_flat = weight.permute(0, 2, 3, 1).reshape(c_out, k * k * c_in)
        grad_b = gy.sum(1) if (need_b and has_bias) else None
        grad_wf = weight.new_zeros(c_out, k * k * c_in) if need_w else None
        grad_xf = torch.zeros_like(xf) if need_x else None
        s_all = kernels.new_empty(k * k, n) if need_g else None  # s_o = K_o dL/dK_o, for the guide (after the loop)
        m0 = min(chunk, n)
        ubuf = xf.new_empty(k * k * c_in * m0) if (need_w or need_g) else None
        vbuf = xf.new_empty(k * k * c_in * m0) if (need_x or need_g) else None
        for c0 in range(0, n, chunk if (need_x or need_g or need_w) else n + 1):
            m = min(chunk, n - c0)
            g, kc = gy[:, c0:c0 + m], kernels[:, c0:c0 + m].view(k, k, 1, m)
            if need_w or need_g:  # rebuild U = K_o * x_o for this chunk
                u = ubuf[:k * k * c_in * m].view(k, k, c_in, m)
                torch.mul(_taps_view(xf, k, dilation, wp, c0, m), kc, out=u)
            if need_w:  # dL/dW = gy U^T
                grad_wf.addmm_(g, u.view(k * k * c_in, m).t())
            if not (need_x or need_g):
                continue
            v = vbuf[:k * k * c_in * m].view(k, k, c_in, m)
            torch.mm(w_flat.t(), g, out=v.view(k * k * c_in, m))  # v_o = W_o^T gy = dL/dU_o
            if need_x:  # U_o = K_o x_o  ->  dL/dx_o += K_o v_o (scattered back to the shifted columns)
                for off, v_o, k_o in zip(offs, v.view(k * k, c_in, m).unbind(0), kc.view(k * k, 1, m).unbind(0)):
                    grad_xf[:, c0 + off:c0 + off + m].addcmul_(v_o, k_o)
            if need_g:  # s_o = K_o dL/dK_o = sum_c v_c U_c
                torch.sum(u.mul_(v), dim=2, keepdim=True, out=s_all[:, c0:c0 + m].view(k, k, 1, m))
        grad_x = _unflatten(grad_xf, b, hp, wp, padding, h, w) if need_x else None
        grad_g = _unflatten(_guide_grad(gf, s_all, offs, half * (wp + 1), n), b, hp, wp, padding, h, w) \
            if need_g else None
        grad_w = grad_wf.view(c_out, k, k, c_in).permute(0, 3, 1, 2).contiguous() if need_w else None
        return grad_x, grad_g, grad_w, grad_b, None, None, None, None


def pac_conv2d(x: Tensor, guide: Tensor, weight: Tensor, bias: Tensor | None = None, dilation: int = 1,
               padding: int | None = None, chunk: int | None = None) -> Tensor:
    """Pixel-adaptive convolution (stride 1), without materialising the unfolded input.

    .. math:: y_i = \\sum_{j \\in \\Omega(i)} \\exp(-\\tfrac12 \\lVert f_i - f_j \\rVert^2)\\, W[p_i - p_j]\\, x_j + b

    Args:
        x: (B, Cin, H, W) input features (zero-padded).
        guide: (B, Cg, H, W) guidance features ``f`` (zero-padded; the value never matters).
        weight: (Cout, Cin, k, k), odd ``k``.
        bias: (Cout,) or None.
        dilation: spacing of the taps.
        padding: ``0 <= padding <= dilation * (k // 2)``; default ``dilation * (k // 2)`` keeps ``(H, W)``.

        chunk: output columns per chunk (default :func:`default_chunk`); changes speed, not results.

    Returns:
        (B, Cout, Ho, Wo) with ``Ho = H + 2 padding - dilation (k - 1)``.

    Under autocast (AMP) the inputs are cast to float32 and the PAC runs in float32. Kernel values below
    :data:`KERNEL_FLOOR` (1e-20) count as 0, which keeps subnormal kernel values (slow matrix products
    on CPU) out of the computation.

    Memory: forward keeps zero-padded copies of ``x`` and ``guide`` and the k*k single-channel kernel
    maps; the work buffers hold ``k*k*Cin*chunk`` values (two in backward) plus one guide-sized buffer,
    and backward the (k*k, L) maps ``s_o``. Not twice differentiable.

    Convention: see the module docstring (window centre, zero padding, tap order ``o = a k + b``).
    """
    if isinstance(x, Tensor) and x.device.type in ("cpu", "cuda") and torch.is_autocast_enabled(x.device.type):
        x, guide, weight = x.float(), guide.float(), weight.float()  # under AMP, PAC runs in float32
        bias = None if bias is None else bias.float()
    padding, half = _check_args(x, guide, weight, bias, dilation, padding)
    if x.shape[0] == 0:  # an empty batch: nothing to chunk; the reference gives the empty result and graph
        return pac_conv2d_unfold(x, guide, weight, bias, dilation, padding)
    if chunk is None:
        chunk = default_chunk(max(x.shape[1], weight.shape[0], guide.shape[1]), weight.shape[-1], x.device)
    elif not isinstance(chunk, int) or chunk < 1:
        raise ValueError(f"chunk: expected a positive int or None, got {chunk!r}")
    return _PacConv2dFunction.apply(x, guide, weight, bias, dilation, padding, half, chunk)


# ----------------------------------------------------------------------------- reference


def pac_conv2d_unfold(x: Tensor, guide: Tensor, weight: Tensor, bias: Tensor | None = None, dilation: int = 1,
                      padding: int | None = None) -> Tensor:
    """Reference PAC: the direct unfold/einsum formulation (pacnet's ``native_impl``), autograd throughout.

    Unfolds ``x`` and ``guide`` to (B, C, k, k, Ho, Wo), computes ``K`` against the window centre,
    and contracts ``einsum('bcklhw,ockl->bohw', x_unf * K, W)``. Same arguments and result as
    :func:`pac_conv2d`; uses about ``k*k`` times the memory of ``x`` several times over.
    """
    padding, half = _check_args(x, guide, weight, bias, dilation, padding)
    b, c_in, h, w = x.shape
    k = weight.shape[-1]
    ho, wo = pac_output_size(h, w, k, dilation, padding)
    g_unf = F.unfold(guide, k, dilation=dilation, padding=padding).view(b, guide.shape[1], k, k, ho, wo)
    g_c = guide[:, :, half - padding:half - padding + ho, half - padding:half - padding + wo]
    kern = torch.exp(-0.5 * (g_unf - g_c[:, :, None, None]).pow(2).sum(1))  # (B, k, k, Ho, Wo)
    x_unf = F.unfold(x, k, dilation=dilation, padding=padding).view(b, c_in, k, k, ho, wo)
    y = torch.einsum("bcklhw,ockl->bohw", x_unf * kern[:, None], weight)
    return y if bias is None else y + bias.view(1, -1, 1, 1)


# ----------------------------------------------------------------------------- module


class PacConv2d(nn.Module):
    """Pixel-adaptive convolution layer: ``forward(x, guide)``; parameters as in ``nn.Conv2d``.

    Args:
        in_ch, out_ch: channels of ``x`` and ``y``.
        kernel_size: odd ``k``.
        dilation: tap spacing.
        padding: default ``dilation * (k // 2)`` (output size = input size); at most that.
        bias: learn a bias ``b``.

    Shapes: ``x`` (B, in_ch, H, W), ``guide`` (B, Cg, H, W) -> (B, out_ch, Ho, Wo).
    ``weight`` (out_ch, in_ch, k, k) and ``bias`` (out_ch,) are initialised like ``nn.Conv2d``.
    """

    def __init__(self, in_ch: int, out_ch: int, kernel_size: int, dilation: int = 1, padding: int | None = None,
                 bias: bool = True) -> None:
        super().__init__()
        if kernel_size < 1 or kernel_size % 2 == 0:
            raise ValueError(f"kernel_size: expected an odd int >= 1, got {kernel_size}")
        if in_ch < 1 or out_ch < 1:
            raise ValueError(f"in_ch, out_ch: expected positive ints, got {in_ch}, {out_ch}")
        self.in_ch, self.out_ch, self.kernel_size, self.dilation = in_ch, out_ch, kernel_size, dilation
        self.padding = dilation * (kernel_size // 2) if padding is None else padding
        self.weight = nn.Parameter(torch.empty(out_ch, in_ch, kernel_size, kernel_size))
        self.bias = nn.Parameter(torch.empty(out_ch)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        from .sparse_conv import conv_reset_parameters

        conv_reset_parameters(self.weight, self.bias)

    def forward(self, x: Tensor, guide: Tensor) -> Tensor:
        return pac_conv2d(x, guide, self.weight, self.bias, self.dilation, self.padding)

    def extra_repr(self) -> str:
        return (f"{self.in_ch}, {self.out_ch}, kernel_size={self.kernel_size}, dilation={self.dilation}, "
                f"padding={self.padding}, bias={self.bias is not None}")

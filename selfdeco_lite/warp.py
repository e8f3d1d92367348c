"""Differentiable inverse warping: synthesise the target view from a source view through depth and pose.
Notebook: 03_differentiable_warping.

.. math:: I'_t(x) = I_s\\langle \\pi(K \\, T_{s\\leftarrow t} \\, D_t(x) K^{-1} x_h) \\rangle

(the paper's eq. 1, with its ``T_{t->s}`` written ``T_s_t`` here). Built on
:func:`selfdeco_lite.geometry.backproject`, :func:`~selfdeco_lite.geometry.transform_points` and
:func:`~selfdeco_lite.geometry.project`; sampling is bilinear ``F.grid_sample``.

Convention (the ``grid_sample`` half-pixel trap): pixel centres sit at integer coordinates, the
top-left one at ``(0, 0)``. ``grid_sample(..., align_corners=True)`` puts the normalised coordinates
``-1`` / ``+1`` on the centres of the first / last pixel, so a pixel coordinate ``u`` becomes
``2 u / (W - 1) - 1``. (With ``align_corners=False``, ``-1`` / ``+1`` are the outer *corners* and the
matching map is ``(2 u + 1) / W - 1``.) Mixing the two -- normalising by ``W - 1`` and sampling with
``align_corners=False``, as Monodepth2 and Ma et al. do since PyTorch 1.3 -- shifts and scales the
image by up to half a pixel; an identity warp is then no longer the identity (see notebook 03).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.autograd.function import once_differentiable

from .geometry import backproject, check_shape, pixel_grid, project, transform_points

__all__ = ["pixels_to_grid", "inverse_warp", "inverse_warp_multi", "ALIGN_CORNERS", "MIN_SOURCE_DEPTH", "INSIDE_TOL"]

#: The ``grid_sample`` convention used by :func:`inverse_warp` (pixel centres at ``-1`` / ``+1``).
ALIGN_CORNERS = True
#: Points closer than this to the source camera plane (metres, along its z) are invalid.
MIN_SOURCE_DEPTH = 1e-3
#: A projection counts as inside the source image up to this many pixels beyond the outer pixel centres
#: (absorbs the ~1e-5 px round-off of an identity warp at the border; bilinear weights on the zero
#: padding stay below ``INSIDE_TOL``).
INSIDE_TOL = 1e-3


def pixels_to_grid(uv: Tensor, height: int, width: int, align_corners: bool = ALIGN_CORNERS) -> Tensor:
    """Pixel coordinates to the normalised ``[-1, 1]`` sampling grid of ``F.grid_sample``.

    .. math:: x_n = \\frac{2u}{W-1} - 1 \\;\\; (\\text{align\\_corners=True}), \\qquad
              x_n = \\frac{2u + 1}{W} - 1 \\;\\; (\\text{align\\_corners=False})

    (the same for ``v`` with ``H``). Pass the *same* ``align_corners`` to ``grid_sample``.

    Args:
        uv: (B, 2, H', W') pixel coordinates ``(u, v)`` in an image of size ``height x width``.
        height, width: size of the image that will be sampled; each at least 2 for ``align_corners=True``.
        align_corners: the ``grid_sample`` convention to normalise for.

    Returns:
        (B, H', W', 2) grid, last axis ``(x_n, y_n)``.

    Convention: pixel centres at integer coordinates, top-left centre ``(0, 0)``.

    >>> pixels_to_grid(torch.zeros(2, 2, 4, 5), height=8, width=10).shape
    torch.Size([2, 4, 5, 2])
    """
    check_shape(uv, ["B", 2, "H", "W"], "uv")
    if align_corners and (height < 2 or width < 2):
        raise ValueError(f"pixels_to_grid: align_corners=True needs height, width >= 2, got {height}x{width}")
    if align_corners:
        scale = uv.new_tensor([2.0 / (width - 1), 2.0 / (height - 1)]).view(1, 2, 1, 1)
        grid = uv * scale - 1.0
    else:
        scale = uv.new_tensor([2.0 / width, 2.0 / height]).view(1, 2, 1, 1)
        grid = (uv + 0.5) * scale - 1.0
    return grid.permute(0, 2, 3, 1)


def _check_inputs(src: Tensor, depth_t: Tensor, T_s_t: Tensor, K: Tensor) -> None:
    check_shape(src, ["B", "C", "H", "W"], "src")
    check_shape(depth_t, ["B", 1, "H", "W"], "depth_t")
    check_shape(T_s_t, ["B", 4, 4], "T_s_t")
    check_shape(K, ["B", 3, 3], "K")
    b = src.shape[0]
    for name, x in (("depth_t", depth_t), ("T_s_t", T_s_t), ("K", K)):
        if x.shape[0] != b:
            raise ValueError(f"inverse_warp: src has batch size {b} but {name} has {x.shape[0]}")
        if x.device != src.device:
            raise ValueError(f"inverse_warp: src is on {src.device} but {name} is on {x.device}")
    if src.shape[-2:] != depth_t.shape[-2:]:
        raise ValueError(
            f"inverse_warp: src is {tuple(src.shape[-2:])} (H, W) but depth_t is {tuple(depth_t.shape[-2:])}; "
            "resize one of them (and K) first"
        )
    if min(src.shape[-2:]) < 2:
        raise ValueError(f"inverse_warp: images must be at least 2x2, got {tuple(src.shape[-2:])}")
    if not (src.is_floating_point() and depth_t.is_floating_point()) or src.dtype != depth_t.dtype:
        raise ValueError(f"inverse_warp: src and depth_t must share a floating dtype, "
                         f"got {src.dtype} and {depth_t.dtype}")


def inverse_warp(src: Tensor, depth_t: Tensor, T_s_t: Tensor, K: Tensor) -> tuple[Tensor, Tensor]:
    """Warp a source image into the target view (backward warping with the target's depth).

    .. math:: p_s = \\pi(K \\, T_{s\\_t} \\, D_t(p) K^{-1} p_h), \\qquad I'_t(p) = I_s\\langle p_s \\rangle

    Bilinear sampling with zeros outside the source image. Differentiable with respect to ``depth_t``
    (and ``src``, ``T_s_t``). An identity pose returns ``src`` for any positive depth, up to the round-off
    of the coordinates: about 1e-12 in float64; in float32 the coordinates are off by ~1e-5 px, which
    moves intensities by about as much (the measured value is in ``benchmarks/README.md``).

    Args:
        src: (B, C, H, W) source image (C = 3 for RGB; any C works, e.g. a depth map).
        depth_t: (B, 1, H, W) target-view depth in metres, same dtype as ``src``.
        T_s_t: (B, 4, 4) pose mapping target-frame points into the source frame (the paper's ``T_{t->s}``).
        K: (B, 3, 3) intrinsics of both views at this image size (one per batch element).

    Returns:
        warped: (B, C, H, W) the source resampled on the target's pixel grid (0 where ``valid`` is false).
        valid: (B, 1, H, W) bool, true where the back-projected point lies in front of the source camera
        (``z_s > MIN_SOURCE_DEPTH``) and projects inside the source image
        (``0 <= u <= W-1``, ``0 <= v <= H-1``, up to ``INSIDE_TOL`` px), so that all four bilinear taps
        are real pixels.

    Convention: pixel centres at integer coordinates; ``F.grid_sample(align_corners=True)`` with the
    matching ``2u/(W-1) - 1`` normalisation (:func:`pixels_to_grid`).

    >>> src, depth = torch.zeros(2, 3, 4, 5), torch.ones(2, 1, 4, 5)
    >>> T, K = torch.eye(4).expand(2, 4, 4), torch.tensor([[4.0, 0, 2], [0, 4, 1.5], [0, 0, 1]]).expand(2, 3, 3)
    >>> warped, valid = inverse_warp(src, depth, T, K)
    >>> warped.shape
    torch.Size([2, 3, 4, 5])
    >>> valid.shape, valid.dtype
    (torch.Size([2, 1, 4, 5]), torch.bool)
    """
    _check_inputs(src, depth_t, T_s_t, K)
    h, w = src.shape[-2:]
    points_s = transform_points(T_s_t, backproject(depth_t, K))  # Bx3xHxW in the source frame
    uv = project(points_s, K)  # Bx2xHxW source pixel coordinates
    u, v = uv[:, :1], uv[:, 1:]
    in_front = points_s[:, 2:3] > MIN_SOURCE_DEPTH
    inside = (u >= -INSIDE_TOL) & (u <= w - 1 + INSIDE_TOL) & (v >= -INSIDE_TOL) & (v <= h - 1 + INSIDE_TOL)
    valid = in_front & inside
    # Points behind the camera project to meaningless coordinates: send them off-image (-> zeros).
    uv = torch.where(in_front, uv, torch.full_like(uv, -2.0 * max(h, w)))
    grid = pixels_to_grid(uv, h, w, align_corners=ALIGN_CORNERS)
    warped = F.grid_sample(src, grid, mode="bilinear", padding_mode="zeros", align_corners=ALIGN_CORNERS)
    return torch.where(valid, warped, torch.zeros_like(warped)), valid


def inverse_warp_multi(sources: Tensor, depths: Tensor, T_s_t: Tensor, K: Tensor) -> tuple[Tensor, Tensor]:
    """:func:`inverse_warp` of S sources with each of N depth maps, batched into one ``grid_sample``.

    The same numbers as ``inverse_warp(sources[s], depths[n], T_s_t[s], K)`` for every ``(n, s)``, up to
    float round-off, computed with fewer operations: the pose and the intrinsics are folded into one
    3x3 matrix per source, so every pixel needs a single multiply-add,

    .. math:: \\tilde p_s = D_t(p) \\, (K R_{s\\_t} K^{-1} p_h) + K t_{s\\_t}, \\qquad
              p_s = (\\tilde p_{s,1}, \\tilde p_{s,2}) / \\tilde p_{s,3}

    (``\\tilde p_{s,3}`` is the point's depth in the source camera, ``K``'s last row being ``(0, 0, 1)``).

    Args:
        sources: (S, B, C, H, W) source images.
        depths: (N, B, 1, H, W) target-view depth maps in metres (e.g. one per scale).
        T_s_t: (S, B, 4, 4) poses mapping target-frame points into each source frame.
        K: (B, 3, 3) intrinsics at H x W.

    Returns:
        warped: (N, S, B, C, H, W), 0 where ``valid`` is false.
        valid: (N, S, B, 1, H, W) bool, as :func:`inverse_warp`'s.

    Convention: as :func:`inverse_warp` (pixel centres at integer coordinates, ``align_corners=True``).

    >>> src, depth = torch.zeros(2, 3, 3, 4, 5), torch.ones(4, 3, 1, 4, 5)
    >>> T, K = torch.eye(4).expand(2, 3, 4, 4), torch.tensor([[4.0, 0, 2], [0, 4, 1.5], [0, 0, 1]]).expand(3, 3, 3)
    >>> warped, valid = inverse_warp_multi(src, depth, T, K)
    >>> warped.shape, valid.shape
    (torch.Size([4, 2, 3, 3, 4, 5]), torch.Size([4, 2, 3, 1, 4, 5]))
    """
    check_shape(sources, ["S", "B", "C", "H", "W"], "sources")
    s, b, c, h, w = sources.shape
    check_shape(depths, ["N", b, 1, h, w], "depths")
    check_shape(T_s_t, [s, b, 4, 4], "T_s_t")
    check_shape(K, [b, 3, 3], "K")
    _check_inputs(sources[0], depths[0], T_s_t[0], K)
    n, hw = depths.shape[0], h * w
    K = K.to(sources.dtype)
    T = T_s_t.to(sources.dtype)
    pix = pixel_grid(h, w, dtype=sources.dtype, device=sources.device).reshape(3, hw)
    rays = (K @ T[:, :, :3, :3] @ torch.linalg.inv(K)) @ pix  # S x B x 3 x HW
    offset = K @ T[:, :, :3, 3:]  # S x B x 3 x 1
    d = depths.reshape(n, b, hw)
    if d.requires_grad and not (rays.requires_grad or offset.requires_grad):
        grid, valid = _DepthToGrid.apply(d, rays, offset, h, w)  # hand-written backward (depth only)
    else:
        grid, valid = _depth_to_grid(d, rays, offset, h, w)[:2]
    src = sources.expand(n, s, b, c, h, w).reshape(n * s * b, c, h, w)
    warped = F.grid_sample(src, grid, mode="bilinear", padding_mode="zeros", align_corners=ALIGN_CORNERS)
    valid = valid.view(n, s, b, 1, h, w)
    warped = warped.view(n, s, b, c, h, w)
    return torch.where(valid, warped, torch.zeros_like(warped)), valid


def _depth_to_grid(d: Tensor, rays: Tensor, offset: Tensor, h: int, w: int, slopes: bool = False):
    """Depths (N, B, HW), rays ``K R K^-1 p`` (S, B, 3, HW), offsets ``K t`` (S, B, 3, 1) -> the sampling
    grid (N*S*B, H, W, 2), valid (N, S, B, HW) and, with ``slopes``, the derivatives of the grid's x and y
    with respect to the depth, (N, S, B, HW) each (0 behind the source camera)."""
    n, b, hw = d.shape
    s = rays.shape[0]
    d = d[:, None]  # N x 1 x B x HW
    a0, a1, a2 = rays.unbind(2)  # S x B x HW
    c0, c1, c2 = offset.unbind(2)  # S x B x 1
    z = torch.addcmul(c2, d, a2)  # N x S x B x HW: depth in the source camera
    zc = z.clamp(min=1e-6)  # the clamp of geometry.project
    u, v = torch.addcmul(c0, d, a0) / zc, torch.addcmul(c1, d, a1) / zc
    in_front = z > MIN_SOURCE_DEPTH
    valid = in_front & (u >= -INSIDE_TOL) & (u <= w - 1 + INSIDE_TOL) & (v >= -INSIDE_TOL) & (v <= h - 1 + INSIDE_TOL)
    # Points behind the camera project to meaningless coordinates: send them off-image (-> zeros).
    far = torch.full_like(u, -2.0 * max(h, w))
    sx, sy = 2.0 / (w - 1), 2.0 / (h - 1)  # pixels_to_grid with align_corners=True
    grid = torch.stack([torch.where(in_front, u, far) * sx - 1.0, torch.where(in_front, v, far) * sy - 1.0], dim=-1)
    grid = grid.view(n * s * b, h, w, 2)
    if not slopes:
        return grid, valid, None, None
    zero = torch.zeros_like(u)
    ku = torch.where(in_front, (a0 - u * a2) * (sx / zc), zero)  # d grid_x / d depth = sx (a0 - u a2) / z
    kv = torch.where(in_front, (a1 - v * a2) * (sy / zc), zero)
    return grid, valid, ku, kv


class _DepthToGrid(torch.autograd.Function):
    """:func:`_depth_to_grid` differentiated by hand with respect to the depths only:
    ``dL/dD = sum_s (dL/dx_s) k_x + (dL/dy_s) k_y`` with the slopes ``k`` saved by forward."""

    @staticmethod
    def forward(ctx, d: Tensor, rays: Tensor, offset: Tensor, h: int, w: int):  # type: ignore[override]
        grid, valid, ku, kv = _depth_to_grid(d, rays, offset, h, w, slopes=True)
        ctx.save_for_backward(ku, kv)
        ctx.mark_non_differentiable(valid)
        return grid, valid

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_grid: Tensor, _grad_valid):  # type: ignore[override]
        ku, kv = ctx.saved_tensors
        n, s, b, hw = ku.shape
        g = grad_grid.reshape(n, s, b, hw, 2)
        per_source = g[..., 0] * ku + g[..., 1] * kv
        grad = per_source[:, 0]
        for i in range(1, s):
            grad = grad + per_source[:, i]
        return grad, None, None, None, None

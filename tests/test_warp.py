"""Tests for selfdeco_lite.warp: identity, pixel shifts, validity, kornia agreement, gradients."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from kornia.geometry import depth as kornia_depth

import selfdeco_lite as sd
from selfdeco_lite.warp import inverse_warp, pixels_to_grid

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def _K(b: int, dtype=torch.float32, device="cpu") -> torch.Tensor:
    """Per-batch intrinsics that differ between batch elements."""
    K = torch.zeros(b, 3, 3, dtype=dtype, device=device)
    for i in range(b):
        K[i] = torch.tensor([[30.0 + 4 * i, 0.0, 9.5 + 0.3 * i], [0.0, 28.0 + 2 * i, 7.0 - 0.2 * i], [0.0, 0.0, 1.0]])
    return K


def _pose(rx: float, ry: float, rz: float, t, dtype=torch.float32) -> torch.Tensor:
    def rot(axis, a):
        c, s = math.cos(a), math.sin(a)
        i, j = [(1, 2), (2, 0), (0, 1)][axis]
        R = torch.eye(3, dtype=torch.float64)
        R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
        return R

    R = rot(0, rx) @ rot(1, ry) @ rot(2, rz)
    return sd.geometry.make_pose(R, torch.tensor(t, dtype=torch.float64)).to(dtype)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_identity_pose_returns_source(dtype, device):
    g = torch.Generator().manual_seed(0)
    b, h, w = 3, 15, 20
    src = torch.rand(b, 3, h, w, generator=g, dtype=dtype).to(device)
    depth = (0.1 + 10 * torch.rand(b, 1, h, w, generator=g, dtype=dtype)).to(device)  # any depth
    T = torch.eye(4, dtype=dtype, device=device).expand(b, 4, 4)
    warped, valid = inverse_warp(src, depth, T, _K(b, dtype, device))
    assert warped.dtype == dtype and warped.device.type == device
    assert bool(valid.all())
    tol = dict(atol=1e-5, rtol=0) if dtype == torch.float32 else dict(atol=1e-12, rtol=0)
    torch.testing.assert_close(warped, src, **tol)


def test_translation_shifts_by_whole_pixels_and_marks_border_invalid():
    # Fronto-parallel plane at z = 2 m, camera moved by tx: u_s = u_t + fx * tx / z = u_t + 2 px.
    b, h, w = 2, 12, 16
    K = _K(b)
    src = torch.rand(b, 3, h, w, generator=torch.Generator().manual_seed(1))
    depth = torch.full((b, 1, h, w), 2.0)
    T = torch.stack([_pose(0, 0, 0, [2.0 * 2.0 / float(K[i, 0, 0]), 0, 0]) for i in range(b)])
    warped, valid = inverse_warp(src, depth, T, K)
    torch.testing.assert_close(warped[..., : w - 2], src[..., 2:], atol=1e-5, rtol=0)
    assert bool(valid[..., : w - 2].all()) and not bool(valid[..., w - 2 :].any())
    assert float(warped[..., w - 2 :].abs().max()) == 0.0  # zeros outside


def test_points_behind_source_camera_are_invalid_and_zero():
    b, h, w = 1, 8, 10
    src = torch.rand(b, 3, h, w) + 0.5
    depth = torch.full((b, 1, h, w), 2.0)
    T = _pose(0, 0, 0, [0.0, 0.0, -3.0])[None]  # every target point ends up at z_s = -1
    warped, valid = inverse_warp(src, depth, T, _K(b))
    assert not bool(valid.any())
    assert float(warped.abs().max()) == 0.0
    # Left half behind the source camera (z_s = -1), right half in front (z_s = +1): only the left is all invalid.
    depth2 = torch.cat([torch.full((b, 1, h, w // 2), 2.0), torch.full((b, 1, h, w - w // 2), 4.0)], dim=3)
    _, valid2 = inverse_warp(src, depth2, T, _K(b))
    assert not bool(valid2[..., : w // 2].any())


@pytest.mark.parametrize("device", DEVICES)
def test_matches_kornia_warp_frame_depth_in_interior(device):
    g = torch.Generator().manual_seed(2)
    b, h, w = 2, 24, 32
    K = torch.stack([torch.tensor([[40.0, 0, 15.5], [0, 38.0, 11.5], [0, 0, 1]]),
                     torch.tensor([[45.0, 0, 16.0], [0, 44.0, 12.0], [0, 0, 1]])]).to(device)
    src = F.avg_pool2d(torch.rand(b, 3, h + 2, w + 2, generator=g), 3, 1).to(device)
    depth = (2.0 + F.avg_pool2d(torch.rand(b, 1, h + 4, w + 4, generator=g), 5, 1)).to(device)
    T = torch.stack([_pose(0.02, -0.03, 0.01, [0.05, -0.02, 0.03]),
                     _pose(-0.01, 0.02, 0.03, [-0.04, 0.03, -0.05])]).to(device)
    ours, valid = inverse_warp(src, depth, T, K)
    ref = kornia_depth.warp_frame_depth(src, depth, T, K)  # kornia: grid_sample(align_corners=True), zeros
    interior = valid.clone()
    interior[..., :2, :] = interior[..., -2:, :] = False
    interior[..., :2] = interior[..., -2:] = False
    assert interior.float().mean() > 0.6
    m = interior.expand_as(ours)
    torch.testing.assert_close(ours[m], ref[m], atol=1e-5, rtol=1e-5)


def test_gradcheck_wrt_depth_float64():
    g = torch.Generator().manual_seed(3)
    b, h, w = 2, 5, 6
    K = _K(b, torch.float64)
    K[:, 0, 2], K[:, 1, 2] = 2.5, 2.0
    src = torch.rand(b, 3, h, w, generator=g, dtype=torch.float64)
    depth = (1.5 + torch.rand(b, 1, h, w, generator=g, dtype=torch.float64)).requires_grad_()
    T = torch.stack([_pose(0.01, 0.02, 0.0, [0.03, 0.01, 0.0], torch.float64)] * b)
    assert torch.autograd.gradcheck(lambda d: inverse_warp(src, d, T, K)[0], (depth,), eps=1e-6, atol=1e-6)


def test_gradient_reaches_depth_float32():
    g = torch.Generator().manual_seed(4)
    src = F.avg_pool2d(torch.rand(1, 3, 14, 18, generator=g), 3, 1)
    depth = torch.full((1, 1, 12, 16), 2.0, requires_grad=True)
    T = _pose(0.0, 0.0, 0.0, [0.1, 0.0, 0.0])[None]
    warped, valid = inverse_warp(src, depth, T, _K(1))
    (warped * valid).sum().backward()
    assert depth.grad is not None and bool(torch.isfinite(depth.grad).all())
    assert float(depth.grad.abs().sum()) > 0


@pytest.mark.parametrize("align_corners", [True, False])
def test_pixels_to_grid_matches_grid_sample_convention(align_corners):
    h, w = 5, 7
    img = torch.rand(1, 2, h, w, generator=torch.Generator().manual_seed(5))
    uv = sd.geometry.pixel_grid(h, w)[None, :2]
    out = F.grid_sample(img, pixels_to_grid(uv, h, w, align_corners), mode="bilinear", align_corners=align_corners)
    torch.testing.assert_close(out, img, atol=1e-6, rtol=0)
    # The half-pixel trap: a (W-1) normalisation sampled with align_corners=False is not the identity.
    wrong = F.grid_sample(img, pixels_to_grid(uv, h, w, True), mode="bilinear", align_corners=False)
    assert float((wrong - img).abs().max()) > 0.05


def test_validation_messages():
    b, h, w = 1, 6, 8
    src, depth, T, K = torch.rand(b, 3, h, w), torch.ones(b, 1, h, w), torch.eye(4)[None], _K(1)
    with pytest.raises(ValueError, match="depth_t: expected shape"):
        inverse_warp(src, torch.ones(b, h, w), T, K)
    with pytest.raises(ValueError, match="T_s_t"):
        inverse_warp(src, depth, torch.eye(4), K)
    with pytest.raises(ValueError, match="batch size 1 but K has 2"):
        inverse_warp(src, depth, T, _K(2))
    with pytest.raises(ValueError, match="depth_t is"):
        inverse_warp(src, torch.ones(b, 1, h, w + 1), T, K)
    with pytest.raises(ValueError, match="dtype"):
        inverse_warp(src, depth.double(), T, K)
    with pytest.raises(ValueError, match="uv"):
        pixels_to_grid(torch.zeros(1, 3, 2, 2), 2, 2)

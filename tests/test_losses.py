"""Tests for selfdeco_lite.losses against direct NumPy references and hand-made cases."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import selfdeco_lite as sd
from selfdeco_lite.losses import (
    box_mean3,
    min_reprojection,
    photometric,
    smoothness,
    sparse_depth_loss,
    ssim,
    total_loss,
)
from selfdeco_lite.utils import image_to_tensor
from selfdeco_lite.warp import inverse_warp

# ----------------------------------------------------------------------------- NumPy references


def ssim_numpy(x: np.ndarray, y: np.ndarray, c1: float = 0.01**2, c2: float = 0.03**2) -> np.ndarray:
    """Direct per-pixel SSIM: 3x3 windows of the reflection-padded (B, C, H, W) images."""
    pad = ((0, 0), (0, 0), (1, 1), (1, 1))
    xp, yp = np.pad(x, pad, mode="reflect"), np.pad(y, pad, mode="reflect")
    out = np.empty_like(x)
    b, c, h, w = x.shape
    for i in range(h):
        for j in range(w):
            wx = xp[:, :, i : i + 3, j : j + 3].reshape(b, c, 9)
            wy = yp[:, :, i : i + 3, j : j + 3].reshape(b, c, 9)
            mx, my = wx.mean(-1), wy.mean(-1)
            vx, vy = ((wx - mx[..., None]) ** 2).mean(-1), ((wy - my[..., None]) ** 2).mean(-1)
            cxy = ((wx - mx[..., None]) * (wy - my[..., None])).mean(-1)
            out[:, :, i, j] = (2 * mx * my + c1) * (2 * cxy + c2) / ((mx**2 + my**2 + c1) * (vx + vy + c2))
    return out


def photometric_numpy(x: np.ndarray, y: np.ndarray, alpha: float = 0.85) -> np.ndarray:
    dssim = np.clip((1 - ssim_numpy(x, y)) / 2, 0, 1).mean(1, keepdims=True)
    return alpha * dssim + (1 - alpha) * np.abs(x - y).mean(1, keepdims=True)


def _rand(*shape, seed=0, dtype=torch.float64):
    return torch.rand(*shape, generator=torch.Generator().manual_seed(seed), dtype=dtype)


# ----------------------------------------------------------------------------- SSIM, photometric


def test_box_mean3_equals_avg_pool2d():
    t = _rand(2, 3, 7, 9, seed=12).requires_grad_()
    out = box_mean3(t)
    want = torch.nn.functional.avg_pool2d(t, 3, stride=1)
    torch.testing.assert_close(out, want, rtol=1e-12, atol=1e-14)
    gy = _rand(2, 3, 5, 7, seed=13)
    torch.testing.assert_close(torch.autograd.grad(out, t, gy)[0], torch.autograd.grad(want, t, gy)[0],
                               rtol=1e-12, atol=1e-14)
    assert box_mean3(torch.ones(1, 1, 4, 4)).shape == (1, 1, 2, 2)


def test_ssim_matches_numpy_reference():
    x = _rand(2, 3, 7, 9, seed=0)
    y = (0.7 * x + 0.3 * _rand(2, 3, 7, 9, seed=1)).clamp(0, 1)
    np.testing.assert_allclose(ssim(x, y).numpy(), ssim_numpy(x.numpy(), y.numpy()), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(ssim(x.float(), y.float()).numpy(), ssim_numpy(x.numpy(), y.numpy()), atol=2e-4)
    torch.testing.assert_close(ssim(x, x), torch.ones_like(x))


@pytest.mark.parametrize("alpha", [0.85, 0.0, 1.0])
def test_photometric_matches_numpy_reference(alpha):
    x, y = _rand(2, 3, 6, 8, seed=2), _rand(2, 3, 6, 8, seed=3)
    got = photometric(x, y, alpha)
    assert got.shape == (2, 1, 6, 8)
    np.testing.assert_allclose(got.numpy(), photometric_numpy(x.numpy(), y.numpy(), alpha), rtol=1e-10, atol=1e-12)
    assert float(photometric(x, x, alpha).abs().max()) < 1e-12


def test_gradcheck_ssim_photometric():
    x = _rand(1, 3, 5, 6, seed=4).requires_grad_()
    y = _rand(1, 3, 5, 6, seed=5).requires_grad_()
    assert torch.autograd.gradcheck(ssim, (x, y))
    assert torch.autograd.gradcheck(photometric, (x, y))


def test_photometric_validates_inputs():
    x = torch.rand(1, 3, 4, 4)
    with pytest.raises(ValueError, match="y: expected the shape of x"):
        photometric(x, torch.rand(1, 3, 4, 5))
    with pytest.raises(ValueError, match="alpha"):
        photometric(x, x, alpha=1.5)
    with pytest.raises(ValueError, match="x: expected shape"):
        ssim(torch.rand(3, 4, 4), torch.rand(3, 4, 4))


# ----------------------------------------------------------------------------- min-reprojection, auto-mask


def _maps(*rows):
    """Each argument: one source's (H=1, W=n) error row -> list of (1, 1, 1, n) tensors."""
    return [torch.tensor(r, dtype=torch.float64).view(1, 1, 1, -1) for r in rows]


def test_min_reprojection_minimum_source_and_ties():
    warped = _maps([0.3, 0.1, 0.2, 0.5], [0.2, 0.4, 0.2, 0.5])
    r = min_reprojection(warped)
    torch.testing.assert_close(r.loss.flatten(), torch.tensor([0.2, 0.1, 0.2, 0.5], dtype=torch.float64))
    assert r.source.flatten().tolist() == [1, 0, 0, 0]  # ties go to the lowest source index
    assert bool(r.mask.all())


def test_automask_strict_rule_ties_are_masked_out():
    warped = _maps([0.1, 0.2, 0.3, 0.0], [0.4, 0.4, 0.4, 0.4])
    identity = _maps([0.2, 0.2, 0.25, 0.0], [0.3, 0.5, 0.5, 0.0])
    # min warped: .1 .2 .3 0 ; min identity: .2 .2 .25 0 -> kept, tie, identity better, tie (static)
    r = min_reprojection(warped, identity)
    assert r.mask.flatten().tolist() == [True, False, False, False]
    # Within tie_tol counts as a tie (float round-off of an identity warp must not win).
    near = min_reprojection(_maps([0.19985, 0.15]), _maps([0.2, 0.2]))
    assert near.mask.flatten().tolist() == [False, True]
    rep = min_reprojection(_maps([0.19985, 0.15]), _maps([0.2, 0.2]), tie_tol=0.0)
    assert rep.mask.flatten().tolist() == [True, True]
    with pytest.raises(ValueError, match="tie_tol"):
        min_reprojection(warped, identity, tie_tol=-1.0)


def test_min_reprojection_validity_and_no_valid_source():
    warped = _maps([0.1, 0.5, 0.3], [0.2, 0.4, float("nan")])
    valid = [torch.tensor([[[[False, True, True]]]]), torch.tensor([[[[True, True, False]]]])]
    r = min_reprojection(warped, valid=valid)
    torch.testing.assert_close(r.loss.flatten(), torch.tensor([0.2, 0.4, 0.3], dtype=torch.float64))
    assert r.source.flatten().tolist() == [1, 1, 0]
    none = [torch.zeros(1, 1, 1, 3, dtype=torch.bool)] * 2
    r0 = min_reprojection(warped, _maps([1.0, 1.0, 1.0]), valid=none)
    assert float(r0.loss.abs().max()) == 0.0 and not bool(r0.mask.any())
    assert r0.source.flatten().tolist() == [-1, -1, -1]


def test_min_reprojection_input_layouts_agree():
    g = torch.Generator().manual_seed(6)
    errs = [torch.rand(2, 1, 4, 5, generator=g) for _ in range(3)]
    ident = [torch.rand(2, 1, 4, 5, generator=g) for _ in range(2)]
    a = min_reprojection(errs, ident)
    b = min_reprojection(torch.cat(errs, 1), torch.cat(ident, 1))
    c = min_reprojection(torch.stack(errs, 1), torch.stack(ident, 1))
    for r in (b, c):
        torch.testing.assert_close(r.loss, a.loss)
        assert torch.equal(r.mask, a.mask) and torch.equal(r.source, a.source)
    expected = torch.cat(errs, 1).min(1, keepdim=True).values < torch.cat(ident, 1).min(1, keepdim=True).values - 2e-4
    assert torch.equal(a.mask, expected)


def test_min_reprojection_mean_mode():
    warped = _maps([0.1, 0.3], [0.3, 0.7])
    valid = [torch.tensor([[[[True, True]]]]), torch.tensor([[[[True, False]]]])]
    r = min_reprojection(warped, _maps([0.25, 0.2], [0.25, 0.2]), valid=valid, reduce="mean")
    torch.testing.assert_close(r.loss.flatten(), torch.tensor([0.2, 0.3], dtype=torch.float64))
    assert r.mask.flatten().tolist() == [True, False] and r.source is None


def test_min_reprojection_validates():
    with pytest.raises(ValueError, match=r"warped_errors\[1\]"):
        min_reprojection([torch.rand(1, 1, 3, 3), torch.rand(1, 1, 3, 4)])
    with pytest.raises(ValueError, match="identity_errors"):
        min_reprojection([torch.rand(1, 1, 3, 3)], [torch.rand(2, 1, 3, 3)])
    with pytest.raises(ValueError, match="reduce"):
        min_reprojection([torch.rand(1, 1, 3, 3)], reduce="median")
    with pytest.raises(ValueError, match="valid"):
        min_reprojection([torch.rand(1, 1, 3, 3)], valid=[torch.ones(1, 1, 3, 2, dtype=torch.bool)])


# ----------------------------------------------------------------------------- sparse depth loss


def test_sparse_depth_loss_normalisations():
    depth = torch.full((2, 1, 4, 5), 2.0)
    sparse = torch.zeros(2, 1, 4, 5)
    sparse[0, 0, 0, 0], sparse[0, 0, 1, 2] = 1.0, 2.5  # errors 1.0 and 0.5
    sparse[1, 0, 3, 4] = 4.0  # error 2.0
    assert float(sparse_depth_loss(depth, sparse, "sum")) == pytest.approx((1.5 + 2.0) / 2)
    assert float(sparse_depth_loss(depth, sparse, "mean")) == pytest.approx(3.5 / 3)
    empty = torch.zeros_like(sparse)
    assert float(sparse_depth_loss(depth, empty, "sum")) == 0.0 == float(sparse_depth_loss(depth, empty, "mean"))


def test_sparse_depth_sum_is_half_the_mean_for_500_points_at_paper_lambda():
    g = torch.Generator().manual_seed(7)
    depth = 1 + 4 * torch.rand(1, 1, 60, 80, generator=g)
    sparse = torch.zeros_like(depth).flatten()
    idx = torch.randperm(sparse.numel(), generator=g)[:500]
    sparse[idx] = 1 + 4 * torch.rand(500, generator=g)
    sparse = sparse.view_as(depth)
    s, m = sparse_depth_loss(depth, sparse, "sum"), sparse_depth_loss(depth, sparse, "mean")
    assert float(1e-3 * s) == pytest.approx(0.5 * float(m), rel=1e-5)


def test_gradcheck_sparse_depth_and_smoothness():
    depth = (1 + _rand(2, 1, 4, 5, seed=8)).requires_grad_()
    sparse = torch.where(_rand(2, 1, 4, 5, seed=9) > 0.6, 3 * _rand(2, 1, 4, 5, seed=10),
                         torch.zeros(2, 1, 4, 5, dtype=torch.float64))
    assert torch.autograd.gradcheck(lambda d: sparse_depth_loss(d, sparse, "sum"), (depth,))
    assert torch.autograd.gradcheck(lambda d: sparse_depth_loss(d, sparse, "mean"), (depth,))
    img = _rand(2, 3, 4, 5, seed=11)
    assert torch.autograd.gradcheck(lambda d: smoothness(d, img), (depth,))


# ----------------------------------------------------------------------------- smoothness


def test_smoothness_constant_linear_and_edges():
    img = torch.zeros(2, 3, 6, 8)
    assert float(smoothness(torch.full((2, 1, 6, 8), 0.4), img)) == pytest.approx(0.0, abs=1e-7)
    u = torch.arange(8, dtype=torch.float32).view(1, 1, 1, 8).expand(2, 1, 6, 8)
    a, b = 0.5, 0.1
    ramp = a + b * u
    # d* = d / mean(d): |d_x d*| = b / (a + b (W-1)/2) everywhere, |d_y d*| = 0, no image edges.
    assert float(smoothness(ramp, img)) == pytest.approx(b / (a + b * 3.5), rel=1e-5)
    assert float(smoothness(7.0 * ramp, img)) == pytest.approx(float(smoothness(ramp, img)), rel=1e-5)
    # An image edge of height e under every x-step damps the term by exp(-e).
    edges = (u * 0.3).expand(2, 3, 6, 8)
    assert float(smoothness(ramp, edges)) == pytest.approx(np.exp(-0.3) * b / (a + b * 3.5), rel=1e-5)
    with pytest.raises(ValueError, match="image"):
        smoothness(ramp, torch.zeros(2, 3, 5, 8))


# ----------------------------------------------------------------------------- total loss


def _toy_batch(b=2, h=12, w=16, n_src=2, seed=12, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    target = F.avg_pool2d(torch.rand(b, 3, h + 2, w + 2, generator=g, dtype=dtype), 3, 1)
    sources = [F.avg_pool2d(torch.rand(b, 3, h + 2, w + 2, generator=g, dtype=dtype), 3, 1) for _ in range(n_src)]
    K = torch.tensor([[20.0, 0, (w - 1) / 2], [0, 20.0, (h - 1) / 2], [0, 0, 1]], dtype=dtype).expand(b, 3, 3)
    poses = []
    for s in range(n_src):
        T = torch.eye(4, dtype=dtype).repeat(b, 1, 1)
        T[:, 0, 3] = 0.05 * (s + 1) * (-1) ** s
        T[:, 1, 3] = 0.02
        poses.append(T)
    measured = torch.rand(b, 1, h, w, generator=g) > 0.8
    sparse = torch.where(measured, 1 + 2 * torch.rand(b, 1, h, w, generator=g), torch.zeros(b, 1, h, w)).to(dtype)
    inv = [0.3 + 0.4 * torch.rand(b, 1, h // 2**k, w // 2**k, generator=g, dtype=dtype) for k in range(2)]
    return target, sources, poses, K, sparse, inv


def test_total_loss_parts_and_multiscale_composition():
    target, sources, poses, K, sparse, inv = _toy_batch()
    valid = torch.ones(2, 2, dtype=torch.bool)
    inv = [d.requires_grad_() for d in inv]
    loss, parts = total_loss(target, sources, poses, valid, K, sparse, inv)
    assert loss.dim() == 0 and loss.requires_grad
    assert set(parts) >= {"loss", "photo", "depth", "smooth", "automask", "pose_valid"}
    # Recompose from one-scale calls: L = mean_k (photo_k + ld depth_k + ls smooth_k / 2^k).
    per_scale = []
    for k, d in enumerate(inv):
        up = F.interpolate(d, size=target.shape[-2:], mode="bilinear", align_corners=False)
        lk, pk = total_loss(target, sources, poses, valid, K, sparse, [up], lambda_s=0.0)
        sk = smoothness(d, F.interpolate(target, size=d.shape[-2:], mode="area"))
        per_scale.append(lk + 0.1 * sk / 2**k)
    torch.testing.assert_close(loss, torch.stack(per_scale).mean())
    assert float(parts["pose_valid"]) == 1.0 and 0.0 < float(parts["automask"]) <= 1.0


def test_total_loss_pose_validity_per_sample_and_per_source():
    target, sources, poses, K, sparse, inv = _toy_batch()
    kw = dict(lambda_d=0.0, lambda_s=0.0)
    inv = [d.clone().requires_grad_() for d in inv]
    # Sample 1 has no valid pose: its sources / poses (even NaN) must not matter, its depth gets no gradient.
    valid = torch.tensor([[True, True], [False, False]])
    bad_poses = [p.clone() for p in poses]
    for p in bad_poses:
        p[1] = float("nan")
    bad_sources = [s.clone() for s in sources]
    for s in bad_sources:
        s[1] = 1.0 - s[1]
    l1, p1 = total_loss(target, sources, poses, valid, K, sparse, inv, **kw)
    l2, _ = total_loss(target, bad_sources, bad_poses, valid, K, sparse, inv, **kw)
    torch.testing.assert_close(l1, l2)
    # ... and equals sample 0 alone.
    l0, _ = total_loss(target[:1], [s[:1] for s in sources], [p[:1] for p in poses], valid[:1, :], K[:1], sparse[:1],
                       [d[:1] for d in inv], **kw)
    torch.testing.assert_close(l1, l0)
    l2.backward()
    assert bool(torch.isfinite(inv[0].grad).all())
    assert float(inv[0].grad[1].abs().max()) == 0.0 and float(inv[0].grad[0].abs().max()) > 0.0
    # Per source: a frame with one good and one failed source equals using the good source alone.
    mixed = torch.tensor([[True, False], [True, False]])
    nan_pose = torch.full_like(poses[1], float("nan"))
    lm, _ = total_loss(target, sources, [poses[0], nan_pose], mixed, K, sparse, inv, **kw)
    lg, _ = total_loss(target, sources[:1], poses[:1], mixed[:, :1], K, sparse, inv, **kw)
    torch.testing.assert_close(lm, lg)
    assert float(lm.detach()) > 0
    # No valid pose at all: no photometric term, still a finite, differentiable loss.
    ln, pn = total_loss(target, sources, poses, torch.zeros(2, 2, dtype=torch.bool), K, sparse, inv)
    assert float(pn["photo"]) == 0.0 and float(pn["pose_valid"]) == 0.0 and bool(torch.isfinite(ln))


def test_total_loss_static_frames_are_fully_automasked():
    target, _, poses, K, sparse, inv = _toy_batch()
    loss, parts = total_loss(target, [target.clone(), target.clone()], poses, None, K, sparse, inv,
                             lambda_d=0, lambda_s=0)
    assert float(parts["automask"]) == 0.0 and float(loss) == 0.0
    _, parts_off = total_loss(target, [target.clone(), target.clone()], poses, None, K, sparse, inv, automask=False)
    assert float(parts_off["photo"]) > 0.0 and float(parts_off["automask"]) > 0.5


def test_total_loss_average_reprojection_is_not_below_min():
    target, sources, poses, K, sparse, inv = _toy_batch()
    kw = dict(lambda_d=0.0, lambda_s=0.0, automask=False)
    lmin, _ = total_loss(target, sources, poses, None, K, sparse, inv, **kw)
    lavg, _ = total_loss(target, sources, poses, None, K, sparse, inv, min_reproj=False, **kw)
    assert float(lavg) > float(lmin) > 0


def test_gradcheck_total_loss_float64():
    target, sources, poses, K, sparse, inv = _toy_batch(b=1, h=6, w=8, dtype=torch.float64)
    inv = [d.requires_grad_() for d in inv]
    valid = torch.tensor([[True, True]])
    fn = lambda a, b: total_loss(target, sources, poses, valid, K, sparse, [a, b], lambda_d=0.01)[0]  # noqa: E731
    assert torch.autograd.gradcheck(fn, tuple(inv), eps=1e-6, atol=1e-5)


def test_total_loss_validates():
    target, sources, poses, K, sparse, inv = _toy_batch()
    with pytest.raises(ValueError, match="one pose per source"):
        total_loss(target, sources, poses[:1], None, K, sparse, inv)
    with pytest.raises(ValueError, match="pose_valid"):
        total_loss(target, sources, poses, torch.ones(2, 3, dtype=torch.bool), K, sparse, inv)
    with pytest.raises(ValueError, match=r"inv_depths\[0\]"):
        total_loss(target, sources, poses, None, K, sparse, inv[::-1])
    with pytest.raises(ValueError, match=r"sources\[1\]"):
        total_loss(target, [sources[0], sources[1][:, :, :-1]], poses, None, K, sparse, inv)


# ----------------------------------------------------------------------------- synthetic sequences


@pytest.fixture(scope="module")
def synthetic_pairs():
    """Target frame 3 with sources 0 and 6 (0.3 s apart) of three synthetic rooms at 160x120."""
    out = []
    for seed in (0, 1, 2):
        seq = sd.synthetic.generate_sequence(frames=7, width=160, height=120, seed=seed)
        def img(i, seq=seq):
            return image_to_tensor(seq.rgb[i])

        def rel(s, seq=seq):
            T_w_s, T_w_t = torch.from_numpy(seq.poses[s]), torch.from_numpy(seq.poses[3])
            return sd.geometry.relative_pose(T_w_s, T_w_t).float()[None]

        out.append(dict(target=img(3), sources=[img(0), img(6)], poses=[rel(0), rel(6)],
                        K=torch.from_numpy(seq.K).float()[None], gt=torch.from_numpy(seq.gt[3])[None, None]))
    return out


def _mean_min_photo(p, depth) -> float:
    errs, valids = [], []
    for src, T in zip(p["sources"], p["poses"]):
        warped, valid = inverse_warp(src, depth, T, p["K"])
        errs.append(photometric(warped, p["target"]))
        valids.append(valid)
    r = min_reprojection(errs, valid=valids)
    return float(r.loss[r.mask].mean())


def test_gt_depth_and_pose_beat_constant_depth(synthetic_pairs):
    for p in synthetic_pairs:
        e_gt = _mean_min_photo(p, p["gt"])
        e_guess = _mean_min_photo(p, torch.ones_like(p["gt"]))  # a constant 1 m guess
        e_median = _mean_min_photo(p, torch.full_like(p["gt"], float(p["gt"].median())))  # the best-fitted constant
        assert e_guess / e_gt >= 3.0, (e_gt, e_guess)
        assert e_median / e_gt >= 1.03, (e_gt, e_median)


def test_loss_vs_depth_scale_has_its_minimum_near_one(synthetic_pairs):
    scales = np.linspace(0.6, 1.6, 21)
    for p in synthetic_pairs:
        curve = [_mean_min_photo(p, p["gt"] * s) for s in scales]
        best = scales[int(np.argmin(curve))]
        assert 0.9 <= best <= 1.1, (best, np.round(curve, 4))
        assert curve[0] > curve[int(np.argmin(curve))] * 1.2 and curve[-1] > curve[int(np.argmin(curve))] * 1.1

"""The fast training objective equals a straightforward composition of the library's public pieces.

:func:`selfdeco_lite.losses.total_loss` batches the warps of all scales and sources, computes the
target's SSIM statistics once and differentiates the photometric error by hand; the reference below
warps one (scale, source) pair at a time with :func:`inverse_warp` and lets autograd differentiate
:func:`photometric`. Loss and gradients must agree to float round-off.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from selfdeco_lite.losses import (
    _photometric_to_target,
    _target_stats,
    erode_valid,
    min_reprojection,
    photometric,
    smoothness,
    sparse_depth_loss,
    total_loss,
)
from selfdeco_lite.warp import inverse_warp, inverse_warp_multi


def reference_total_loss(target, sources, T_s_t, pose_valid, K, sparse, inv_depths, *, lambda_d=1e-3, lambda_s=0.1,
                         alpha=0.85, lambda_p=1.0, automask=True, min_reproj=True, depth_reduction="sum",
                         automask_tol=2e-4, min_inv_depth=1e-6):
    """total_loss written out scale by scale and source by source (its docstring, literally)."""
    b, n_src = target.shape[0], len(sources)
    h, w = target.shape[-2:]
    pose_valid = torch.ones(b, n_src, dtype=torch.bool) if pose_valid is None else pose_valid.bool()
    eye = torch.eye(4, dtype=target.dtype).expand(b, 4, 4)
    poses = [torch.where(pose_valid[:, s, None, None], T, eye) for s, T in enumerate(T_s_t)]
    src_valid = pose_valid[:, :, None, None]
    identity = torch.cat([photometric(src, target, alpha) for src in sources], dim=1) if automask else None
    has_pose = pose_valid.any(1)
    n_photo = has_pose.sum().clamp(min=1)
    total, photos = target.new_zeros(()), []
    for k, inv in enumerate(inv_depths):
        inv_full = F.interpolate(inv, size=(h, w), mode="bilinear", align_corners=False) if k else inv
        depth = 1.0 / inv_full.clamp(min=min_inv_depth)
        photo = target.new_zeros(())
        if lambda_p != 0:
            errs, valids = [], []
            for src, T in zip(sources, poses):
                warped, valid = inverse_warp(src, depth, T, K)
                errs.append(photometric(warped, target, alpha))
                valids.append(erode_valid(valid) if alpha > 0 else valid)
            rep = min_reprojection(torch.cat(errs, 1), identity, valid=torch.cat(valids, 1) & src_valid,
                                   identity_valid=None if identity is None else src_valid.expand_as(identity),
                                   reduce="min" if min_reproj else "mean", tie_tol=automask_tol)
            per_sample = torch.where(rep.mask, rep.loss, torch.zeros_like(rep.loss)).mean(dim=(1, 2, 3))
            photo = torch.where(has_pose, per_sample, torch.zeros_like(per_sample)).sum() / n_photo
        photos.append(photo)
        img_k = F.interpolate(target, size=inv.shape[-2:], mode="area") if k else target
        total = (total + lambda_p * photo + lambda_d * sparse_depth_loss(depth, sparse, depth_reduction)
                 + lambda_s * smoothness(inv, img_k) / 2**k)
    return total / len(inv_depths), torch.stack(photos).mean()


def _batch(b=3, h=20, w=28, n_src=2, scales=4, seed=0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    smooth = lambda *s: F.avg_pool2d(torch.rand(*s[:2], s[2] + 2, s[3] + 2, generator=g, dtype=dtype), 3, 1)  # noqa: E731
    target = smooth(b, 3, h, w)
    sources = [(0.8 * target + 0.2 * smooth(b, 3, h, w)).roll(s + 1, dims=-1) for s in range(n_src)]
    K = torch.tensor([[25.0, 0, (w - 1) / 2], [0, 25.0, (h - 1) / 2], [0, 0, 1]], dtype=dtype).expand(b, 3, 3)
    poses = []
    for s in range(n_src):
        T = torch.eye(4, dtype=dtype).repeat(b, 1, 1)
        a = 0.03 * (s + 1)
        T[:, 0, 0], T[:, 0, 2], T[:, 2, 0], T[:, 2, 2] = torch.cos(torch.tensor(a)), torch.sin(torch.tensor(a)), \
            -torch.sin(torch.tensor(a)), torch.cos(torch.tensor(a))
        T[:, :3, 3] = torch.tensor([0.08 * (-1) ** s, 0.02, 0.05 * s])
        poses.append(T)
    measured = torch.rand(b, 1, h, w, generator=g) > 0.85
    sparse = torch.where(measured, 1 + 2 * torch.rand(b, 1, h, w, generator=g, dtype=dtype),
                         torch.zeros(b, 1, h, w, dtype=dtype))
    inv = [(0.25 + 0.5 * torch.rand(b, 1, -(-h // 2**k), -(-w // 2**k), generator=g, dtype=dtype)).requires_grad_()
           for k in range(scales)]
    return target, sources, poses, K, sparse, inv


def _compare(dtype, rtol, atol, **kw):
    target, sources, poses, K, sparse, inv = _batch(dtype=dtype)
    pose_valid = kw.pop("pose_valid", None)
    loss, parts = total_loss(target, sources, poses, pose_valid, K, sparse, inv, **kw)
    ref, ref_photo = reference_total_loss(target, sources, poses, pose_valid, K, sparse, inv, **kw)
    torch.testing.assert_close(loss, ref, rtol=rtol, atol=atol)
    torch.testing.assert_close(parts["photo"], ref_photo.detach(), rtol=rtol, atol=atol)
    got = torch.autograd.grad(loss, inv)
    want = torch.autograd.grad(ref, inv)
    for g, r in zip(got, want):
        scale = float(r.abs().max())
        assert scale > 0
        torch.testing.assert_close(g, r, rtol=rtol, atol=atol * scale)


@pytest.mark.parametrize("kw", [{}, {"alpha": 0.0, "automask": False, "min_reproj": False}, {"alpha": 1.0},
                                {"pose_valid": torch.tensor([[True, False], [True, True], [False, False]])},
                                {"depth_reduction": "mean", "lambda_d": 0.5}])
def test_total_loss_equals_the_reference_float64(kw):
    _compare(torch.float64, rtol=1e-9, atol=1e-11, **kw)


def test_total_loss_equals_the_reference_float32():
    _compare(torch.float32, rtol=2e-5, atol=2e-5)


def test_the_photometric_term_follows_the_target_when_it_needs_a_gradient():
    target, sources, poses, K, sparse, inv = _batch(dtype=torch.float64, scales=2)
    target = target.clone().requires_grad_()
    loss, _ = total_loss(target, sources, poses, None, K, sparse, inv)
    ref, _ = reference_total_loss(target, sources, poses, None, K, sparse, inv)
    torch.testing.assert_close(torch.autograd.grad(loss, target), torch.autograd.grad(ref, target))


def test_hand_written_photometric_gradient_float64():
    g = torch.Generator().manual_seed(3)
    y = torch.rand(2, 3, 5, 6, generator=g, dtype=torch.float64)
    x = torch.rand(3, 2, 3, 5, 6, generator=g, dtype=torch.float64)
    x[0, 1] = y[1]  # identical neighbourhoods: SSIM = 1, the clamp's edge
    x.requires_grad_()
    stats = _target_stats(y)
    for alpha in (0.0, 0.85, 1.0):
        got = _photometric_to_target(x, stats, alpha)
        want = torch.stack([photometric(xi, y, alpha)[:, 0] for xi in x.unbind(0)])
        torch.testing.assert_close(got, want)
        w = torch.rand(got.shape, generator=g, dtype=torch.float64)
        torch.testing.assert_close(torch.autograd.grad(got, x, w)[0], torch.autograd.grad(want, x, w)[0])
    x2 = (x.detach() + 0.01).requires_grad_()
    assert torch.autograd.gradcheck(lambda z: _photometric_to_target(z, stats, 0.85), (x2,))


def test_inverse_warp_multi_equals_inverse_warp_per_pair():
    target, sources, poses, K, sparse, inv = _batch(dtype=torch.float64, scales=3)
    depths = torch.stack([1 / F.interpolate(d.detach(), size=target.shape[-2:], mode="bilinear") for d in inv])
    depths[1, 0, 0, :4, :4] = -1.0  # behind the source camera
    warped, valid = inverse_warp_multi(torch.stack(sources), depths, torch.stack(poses), K)
    for n in range(depths.shape[0]):
        for s in range(len(sources)):
            w_ref, v_ref = inverse_warp(sources[s], depths[n], poses[s], K)
            torch.testing.assert_close(warped[n, s], w_ref)
            assert torch.equal(valid[n, s], v_ref)
    assert not bool(valid[1, :, 0, 0, :4, :4].any())


def test_inverse_warp_multi_depth_gradient_equals_inverse_warp():
    target, sources, poses, K, sparse, inv = _batch(dtype=torch.float64, scales=2)
    depths = torch.stack([1 / F.interpolate(d.detach(), size=target.shape[-2:], mode="bilinear") for d in inv])
    depths[0, 1, 0, :3, :5] = -0.5  # behind the source camera: no gradient
    depths.requires_grad_()
    weights = torch.rand(depths.shape[0], len(sources), *sources[0].shape, dtype=torch.float64)
    warped, _ = inverse_warp_multi(torch.stack(sources), depths, torch.stack(poses), K)
    got = torch.autograd.grad((warped * weights).sum(), depths)[0]
    ref = sum((inverse_warp(sources[s], depths[n], poses[s], K)[0] * weights[n, s]).sum()
              for n in range(depths.shape[0]) for s in range(len(sources)))
    torch.testing.assert_close(got, torch.autograd.grad(ref, depths)[0])


def test_photometric_at_each_scales_own_size():
    """photo_full_res=False: the photometric term of scale k is the single-scale objective on the resized images."""
    from selfdeco_lite.geometry import resize_intrinsics

    target, sources, poses, K, sparse, inv = _batch(dtype=torch.float64, scales=3)
    kw = dict(lambda_d=0.0, lambda_s=0.0)
    loss, parts = total_loss(target, sources, poses, None, K, sparse, inv, photo_full_res=False, **kw)
    per_scale = []
    for k, d in enumerate(inv):
        size = tuple(d.shape[-2:])
        rs = lambda t, size=size, k=k: F.interpolate(t, size=size, mode="area") if k else t  # noqa: E731
        K_k = resize_intrinsics(K, tuple(target.shape[-2:]), size)
        per_scale.append(reference_total_loss(rs(target), [rs(s) for s in sources], poses, None, K_k,
                                              rs(sparse), [d], **kw)[0])
    ref = torch.stack(per_scale).mean()
    torch.testing.assert_close(loss, ref)
    for g, r in zip(torch.autograd.grad(loss, inv), torch.autograd.grad(ref, inv)):
        torch.testing.assert_close(g, r)
    full, _ = total_loss(target, sources, poses, None, K, sparse, inv, **kw)
    assert abs(float(full.detach()) - float(loss.detach())) > 1e-6  # a different objective


@pytest.mark.parametrize("holdout", [None, (0.2, 0.5)])
def test_dataset_cache_changes_no_item(tmp_path, holdout):
    from selfdeco_lite import synthetic
    from selfdeco_lite.data import AugmentConfig, SequenceDataset

    synthetic.write_synthetic_dataset(tmp_path, 1, frames=5, width=64, height=48)
    kw = dict(pose="gt", size=(40, 56), crop=(32, 48), augment=AugmentConfig(holdout=holdout), prior="linear",
              seed=4, prior_reach=0.1)
    cached, plain = SequenceDataset(tmp_path, **kw), SequenceDataset(tmp_path, cache_mb=0, **kw)
    for epoch in range(3):
        cached.set_epoch(epoch)
        plain.set_epoch(epoch)
        for i in range(len(plain)):
            a, b = cached[i], plain[i]
            assert a.keys() == b.keys()
            for key in a:
                assert torch.equal(torch.as_tensor(a[key]), torch.as_tensor(b[key])), (epoch, i, key)
            a["sparse"].zero_()  # items own their memory: the cache is not touched
            a["rgb"].zero_()
    assert cached._cache and not plain._cache
    assert any(key[0] == "prior" for key in cached._cache) == (holdout is None)
    with pytest.raises(ValueError, match="cache_mb"):
        SequenceDataset(tmp_path, cache_mb=-1, **kw)


def test_the_package_imports_its_modules_on_first_use():
    import subprocess
    import sys

    code = ("import sys, selfdeco_lite as sd; assert 'selfdeco_lite.train' not in sys.modules; "
            "assert 'torch' not in sys.modules, 'import selfdeco_lite imports torch'; "
            "assert 'geometry' in dir(sd) and 'geometry' in sd.__all__; "
            "assert sd.geometry.project.__module__ == 'selfdeco_lite.geometry'; "
            "from selfdeco_lite import losses; assert sd.losses is losses; print('ok')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr

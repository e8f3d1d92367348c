"""Options of the pose pipeline: exact matching, robust PnP solvers, failure reasons, feature
reuse and ``benchmarks/pose_bench.py --data``."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import cv2
import numpy as np
import pytest

import selfdeco_lite as sd
from selfdeco_lite import keypoints as kp
from selfdeco_lite import pose as P
from selfdeco_lite import pose_cache as PC

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "pose_bench.py"


def _feats(desc: np.ndarray) -> kp.Features:
    n = len(desc)
    return kp.Features(np.zeros((n, 2), np.float32), np.zeros(n, np.float32), desc, desc.dtype == np.uint8)


def _brute(d1: np.ndarray, d2: np.ndarray) -> np.ndarray:
    return np.linalg.norm(d1[:, None].astype(np.float64) - d2[None].astype(np.float64), axis=2)


@pytest.mark.parametrize("ratio,mutual", [(0.8, False), (None, True), (0.9, True)])
def test_exact_matching_equals_brute_force_reference(ratio, mutual):
    rng = np.random.default_rng(0)
    d1 = rng.normal(size=(300, 64)).astype(np.float32)
    d1 /= np.linalg.norm(d1, axis=1, keepdims=True)
    perm = rng.permutation(300)
    d2 = d1[perm] + 0.03 * rng.normal(size=d1.shape).astype(np.float32)
    got = kp.match_features(_feats(d1), _feats(d2), ratio=ratio, mutual=mutual, exact=True)
    D = _brute(d1, d2)
    o = np.argsort(D, axis=1)
    keep = np.ones(300, bool)
    if ratio is not None:
        keep &= D[np.arange(300), o[:, 0]] < ratio * D[np.arange(300), o[:, 1]]
    if mutual:
        keep &= D.argmin(axis=0)[o[:, 0]] == np.arange(300)
    want = np.stack([np.flatnonzero(keep), o[keep, 0]], axis=1)
    np.testing.assert_array_equal(got, want)
    # the kept matches are the planted ones (noise of norm ~0.24 keeps them nearest)
    inv = np.argsort(perm)
    assert len(got) > 250 and np.mean(got[:, 1] == inv[got[:, 0]]) > 0.95


def test_exact_matching_binary_and_empty():
    rng = np.random.default_rng(1)
    b1 = rng.integers(0, 256, size=(50, 32), dtype=np.uint8)
    m = kp.match_features(_feats(b1), _feats(b1.copy()), ratio=None, mutual=True, exact=True)
    np.testing.assert_array_equal(m, np.stack([np.arange(50), np.arange(50)], 1))
    empty = _feats(np.zeros((0, 64), np.float32))
    assert kp.match_features(empty, _feats(np.ones((3, 64), np.float32)), exact=True).shape == (0, 2)


def _scene(seed: int, n: int = 150, outliers: float = 0.4):
    rng = np.random.default_rng(seed)
    K = sd.synthetic.intrinsics_for(160, 120, 70.0)
    uv = rng.uniform([0, 0], [159, 119], size=(n, 2))
    X = (np.c_[uv, np.ones(n)] @ np.linalg.inv(K).T) * rng.uniform(1.5, 6.0, n)[:, None]
    R, _ = cv2.Rodrigues(np.array([0.01, -0.03, 0.02]))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [0.12, -0.03, 0.08]
    Y = X @ R.T + T[:3, 3]
    x = (Y @ K.T)[:, :2] / Y[:, 2:]
    x += rng.normal(scale=0.2, size=x.shape)
    bad = rng.random(n) < outliers
    x[bad] = rng.uniform([0, 0], [159, 119], size=(int(bad.sum()), 2))
    return X, x, K, T


@pytest.mark.parametrize("pnp", P.PNP_METHODS)
def test_every_pnp_solver_recovers_the_pose_with_outliers(pnp):
    X, x, K, T = _scene(0)
    est = P.pose_from_correspondences(X, x, K, pnp=pnp)
    assert est.ok, est.reason
    assert P.rotation_error_deg(est.T_s_t, T) < 0.2 and P.translation_error_m(est.T_s_t, T) < 0.01
    again = P.pose_from_correspondences(X, x, K, pnp=pnp)
    np.testing.assert_array_equal(again.T_s_t, est.T_s_t)  # deterministic


def test_pnp_option_validation():
    with pytest.raises(ValueError, match="pnp"):
        P.PoseOptions(pnp="p3p-magic")


@pytest.mark.parametrize("pnp", P.PNP_METHODS)
def test_every_failure_kind_has_its_reason(pnp):
    X, x, K, _ = _scene(2, n=60, outliers=0.0)
    rng = np.random.default_rng(3)
    assert P.pose_from_correspondences(X[:8], x[:8], K, pnp=pnp).reason.startswith("too few 3-D points")
    junk = rng.uniform([0, 0], [159, 119], size=(60, 2))
    r = P.pose_from_correspondences(X, junk, K, pnp=pnp)
    assert not r.ok and r.T_s_t is None and r.reason.startswith("too few inliers")
    # a line of points: the spread / uncertainty checks flag it as degenerate
    Xl = np.c_[np.linspace(-1, 1, 60), np.zeros(60), np.full(60, 3.0)]
    xl = (Xl @ K.T)[:, :2] / Xl[:, 2:]
    d = P.pose_from_correspondences(Xl, xl, K, pnp=pnp)
    assert not d.ok and d.T_s_t is None and d.reason.split(":")[0] in ("degenerate", "too few inliers")
    img = np.full((120, 160, 3), 128, np.uint8)
    m = P.estimate_pose(img, img, np.ones((120, 160), np.float32), K, pnp=pnp, exact_matching=True)
    assert not m.ok and m.reason.startswith("too few matches")
    for e in (r, d, m):
        assert e.reason.split(":")[0] in P.FAILURE_REASONS


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("posedata")
    sd.synthetic.write_synthetic_dataset(root, 1, seed=0, frames=6)
    return root


def test_precompute_detects_each_frame_once(tiny_dataset, monkeypatch, tmp_path):
    calls = []
    real = kp.detect_and_describe

    def counting(img, *a, **kw):
        calls.append(img.shape)
        return real(img, *a, **kw)

    monkeypatch.setattr(kp, "detect_and_describe", counting)
    seq_dir = sd.io.find_sequences(tiny_dataset)[0]
    PC.precompute_poses(seq_dir, offsets=(-3, -1, 1, 3), overwrite=True, progress=False)
    assert len(calls) == 6  # 6 frames, 16 pairs, one detection per frame
    cache = PC.read_pose_cache(seq_dir)
    assert cache.valid.sum() >= 14


def test_pose_bench_data_on_a_tiny_synthetic_folder(tiny_dataset, capsys):
    spec = importlib.util.spec_from_file_location("pose_bench", BENCH)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    assert bench.main(["--data", str(tiny_dataset), "--steps", "1", "2", "--methods", "xfeat",
                       "--set", "pnp=epnp", "radius=none"]) == 0
    out = capsys.readouterr().out
    assert "step 1" in out and "step 2" in out and "ms/frame" in out and "failure reasons" in out
    res = bench.bench_data(tiny_dataset, [1], ["xfeat"], None, {})
    r = res[1]["xfeat"]
    assert r["stats"].n_pairs == 5 and r["stats"].ok_rate >= 0.8 and r["stats"].rot_median_deg < 1.0
    assert set(r["reasons"]) == set(P.FAILURE_REASONS) and r["motion_m"] > 0
    assert bench._parse_set(["ratio=none", "mutual=true", "radius=6", "pnp=magsac", "detector.upscale=3"]) == \
        {"ratio": None, "mutual": True, "radius": 6, "pnp": "magsac", "detector": {"upscale": 3}}


# ----------------------------------------------------------------------------- faster paths: same answers


def _lift_reference(uv, sparse, K, radius, max_depth_spread=None):
    """lift_keypoints' rule written as plain loops over every pixel (the definition, not the fast path)."""
    h, w = sparse.shape
    pts, valid = np.full((len(uv), 3), np.nan), np.zeros(len(uv), bool)
    Kinv = np.linalg.inv(K)
    for n, (u, v) in enumerate(uv):
        cu, cv = int(np.floor(u + 0.5)), int(np.floor(v + 0.5))
        cands = []
        for j in range(h):
            for i in range(w):
                z = sparse[j, i]
                d = np.hypot(i - u, j - v)
                if np.isfinite(z) and z > 0 and (d <= radius + 1e-9 or (i == cu and j == cv)):
                    cands.append((d, (j - cv) * 1000 + (i - cu), float(z)))  # ties: row-major window order
        if not cands:
            continue
        zs = [c[2] for c in cands]
        if max_depth_spread is not None and max(zs) - min(zs) > max_depth_spread * min(zs):
            continue
        valid[n] = True
        pts[n] = min(cands)[2] * (Kinv @ [u, v, 1.0])
    return pts, valid


@pytest.mark.parametrize("seed", range(6))
def test_lift_keypoints_equals_the_pixel_loop_definition(seed):
    rng = np.random.default_rng(seed)
    h, w = int(rng.integers(6, 25)), int(rng.integers(6, 25))
    sparse = np.where(rng.random((h, w)) < [0.02, 0.1, 0.4][seed % 3], rng.uniform(0.5, 5, (h, w)), 0.0)
    sparse = sparse.astype(np.float32)
    if seed % 2:
        sparse[rng.random((h, w)) < 0.03] = np.nan  # NaN is no depth
        sparse = np.round(sparse)  # equal depths
    uv = np.c_[rng.uniform(-6, w + 6, 40), rng.uniform(-6, h + 6, 40)]
    uv[::3] = np.round(uv[::3] * 2) / 2  # equal distances
    K = sd.synthetic.intrinsics_for(w, h, 60.0)
    for radius in (0.0, 1.0, 2.5, 4.0):
        for spread in (None, 0.1):
            X, valid = P.lift_keypoints(uv, sparse, K, radius, spread)
            Xr, vr = _lift_reference(uv, sparse, K, radius, spread)
            np.testing.assert_array_equal(valid, vr)
            np.testing.assert_allclose(X[valid], Xr[vr], rtol=1e-12)
            assert np.isnan(X[~valid]).all()
    X, valid = P.lift_keypoints(np.zeros((0, 2)), sparse, K, 2.0)  # no keypoints
    assert X.shape == (0, 3) and valid.shape == (0,)


@pytest.mark.parametrize("seed", range(4))
def test_strict_maxima_equal_kornia_nms(seed):
    import torch
    from kornia.geometry.subpix import nms2d

    rng = np.random.default_rng(seed)
    heat = torch.from_numpy(rng.random((40, 56)).astype(np.float32)) ** 4
    heat[10:13, 20:23] = 0.9  # a plateau: no pixel of it is a strict maximum
    h, w = 37, 50  # maxima only inside the first h rows and w columns (the rest is padding)
    v, u = kp._strict_maxima(heat, 0.05, h, w)
    want = (nms2d(heat[None, None], (5, 5), mask_only=True)[0, 0] & (heat > 0.05))[:h, :w]
    wv, wu = torch.nonzero(want, as_tuple=True)
    assert len(v) > 20
    assert torch.equal(v, wv) and torch.equal(u, wu)  # same maxima, same (row-major) order


def test_xfeat_enlargement_rule():
    # tiny images: the nearest integer to 640 / long side; others: the largest multiple of 0.5 that keeps the
    # long side within XFEAT_MIN_SIZE, at least 1
    sizes = {(120, 160): 4.0, (150, 200): 3.0, (180, 240): 2.0, (240, 320): 1.5, (180, 270): 1.5,
             (480, 640): 1.0, (375, 1242): 1.0}
    for (h, w), s in sizes.items():
        assert kp._xfeat_upscale(h, w, None) == s, (h, w)
        if max(h, w) > kp.XFEAT_TINY_SIZE:
            assert max(h, w) * s <= max(kp.XFEAT_MIN_SIZE, max(h, w)) < max(h, w) * (s + 0.5)
    assert kp._xfeat_upscale(120, 160, 2) == 2.0
    with pytest.raises(ValueError, match="upscale"):
        kp._xfeat_upscale(120, 160, 0)


def test_refinement_recovers_the_pose_from_a_rough_start():
    X, x, K, T = _scene(4, n=200, outliers=0.3)
    rvec0, _ = cv2.Rodrigues(T[:3, :3])
    rvec = rvec0 + np.array([[0.012], [-0.009], [0.006]])  # about 1 degree and 3 cm off
    tvec = T[:3, 3:] + np.array([[0.03], [0.024], [-0.03]])
    start = np.flatnonzero(P._reprojection(X, x, K, rvec, tvec)[0] < 1.0)  # a rough pose's inliers: some
    true = np.flatnonzero(P._reprojection(X, x, K, rvec0, T[:3, 3:])[0] < 1.0)
    assert len(start) < 0.7 * len(true)
    for widen in (1.0, 2.0):
        r, t = P.refine_pose(X, x, K, rvec, tvec, start, 1.0, widen)
        Rr, _ = cv2.Rodrigues(r)
        Te = np.eye(4)
        Te[:3, :3], Te[:3, 3] = Rr, t.reshape(3)
        assert P.rotation_error_deg(Te, T) < 0.1 and P.translation_error_m(Te, T) < 0.005, widen
        final = np.flatnonzero(P._reprojection(X, x, K, r, t)[0] < 1.0)
        assert len(final) >= 0.95 * len(true)  # the inliers the rough pose missed came back
    # a set that would fall below min_inliers is not taken: the pose refined on the start set is returned
    r, t = P.refine_pose(X, x, K, rvec, tvec, start, 1.0, 2.0, min_inliers=len(X) + 1)
    r1, t1 = cv2.solvePnPRefineLM(X[start], x[start], K, None, rvec, tvec, P._LM_CRITERIA)
    np.testing.assert_allclose(r, r1)
    np.testing.assert_allclose(t, t1)


def test_options_without_overrides_are_reused_and_old_caches_are_flagged():
    opt = P.PoseOptions(radius=3.0)
    assert P.PoseOptions.make(opt) is opt and P.PoseOptions.make(None) == P.PoseOptions()
    assert P.PoseOptions.make(opt, seed=2).seed == 2 and opt.seed == 0
    stored = P.PoseOptions().to_json()
    for name in P.LEGACY_OPTIONS:
        del stored[name]  # a cache written before these fields existed
    completed = P.PoseOptions.json_defaults(stored)
    assert completed != P.PoseOptions().to_json()  # made the old way: precompute asks to recompute
    assert {k: completed[k] for k in P.LEGACY_OPTIONS} == P.LEGACY_OPTIONS
    with pytest.raises(ValueError, match="refine_widen"):
        P.PoseOptions(refine_widen=0.5)

"""Tests for selfdeco_lite.data: geometry bookkeeping under resize / crop / flip, poses, augmentation, errors.

The central check: whatever the dataset does to the images, the ``K``, ``T_s_t`` and ``gt`` it returns
must still warp each source onto the target (:func:`selfdeco_lite.warp.inverse_warp` with gt depth) with
a small photometric error -- about as small as on the untransformed frames. Synthetic scenes are
Lambertian with a fixed light and (here) no moving object, so brightness constancy holds.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from selfdeco_lite import data, io, pose_cache, synthetic
from selfdeco_lite.data import AugmentConfig, SequenceDataset
from selfdeco_lite.warp import inverse_warp

NO_JITTER = dict(brightness=0.0, contrast=0.0, saturation=0.0, hue=0.0)
F = np.diag([-1.0, 1.0, 1.0, 1.0])
# A correct transform warps within 1.15x the untransformed error here; a K or pose that is off by a
# crop, a resize or a flip gives >= 1.6x (see the controls).
TOL = 1.35


W0, H0 = 80, 60  # stored size of the test sequence


@pytest.fixture(scope="module")
def static_root(tmp_path_factory) -> Path:
    """One static synthetic sequence, 4 frames (2 targets with both sources), with an off-centre principal
    point: rendered at 96x72 and cropped to its top-left 80x60, so c = (47.5, 35.5), not the centre."""
    root = tmp_path_factory.mktemp("static")
    seq = synthetic.generate_sequence(frames=4, width=96, height=72, moving_object=False)
    crop = (slice(0, H0), slice(0, W0))
    io.write_sequence(root / "seq_000", seq.K, [x[crop] for x in seq.rgb], [x[crop] for x in seq.sparse],
                      gts=[x[crop] for x in seq.gt], poses=list(seq.poses), timestamps=seq.timestamps)
    return root


def warp_errors(item: dict, K: torch.Tensor | None = None, T: torch.Tensor | None = None) -> list[tuple[float, float]]:
    """Per source: (mean L1 of the gt-depth warp, mean L1 without warping) on pixels the warp covers."""
    K = item["K"] if K is None else K
    T = item["T_s_t"] if T is None else T
    target, depth = item["rgb"][None], item["gt"][None]
    out = []
    for s, src in enumerate(item["sources"]):
        warped, valid = inverse_warp(src[None], depth, T[s][None], K[None])
        valid = valid & (depth > 0)
        assert valid.float().mean() > 0.5, "the warp should cover most of the target"
        err = (warped - target).abs().mean(1, keepdim=True)[valid].mean().item()
        err0 = (src[None] - target).abs().mean(1, keepdim=True)[valid].mean().item()
        out.append((err, err0))
    return out


@pytest.fixture(scope="module")
def reference_error(static_root) -> float:
    """Mean warp error on the untransformed frames."""
    ds = SequenceDataset(static_root, pose="gt", with_gt=True)
    return float(np.mean([e for i in range(len(ds)) for e, _ in warp_errors(ds[i])]))


CASES = {
    "none": dict(),
    "resize_down": dict(size=(48, 64)),
    "resize_up_anisotropic": dict(size=(60, 128)),
    "resize_centre_crop": dict(size=(48, 64), crop=(40, 48)),
    "resize_random_crop": dict(size=(48, 64), crop=(32, 40), augment=AugmentConfig(flip=False, crop=True, **NO_JITTER)),
    "resize_crop_flip": dict(size=(60, 80), crop=(40, 64), augment=AugmentConfig(flip=True, crop=True, **NO_JITTER)),
}


@pytest.mark.parametrize("case", list(CASES))
def test_transformed_batch_still_warps_with_gt(static_root, reference_error, case):
    for seed in range(3):  # several augmentation draws
        ds = SequenceDataset(static_root, pose="gt", with_gt=True, seed=seed, **CASES[case])
        for i in range(len(ds)):
            item = ds[i]
            h, w = item["rgb"].shape[-2:]
            want = CASES[case].get("crop") or CASES[case].get("size") or (H0, W0)  # (H, W)
            assert (h, w) == tuple(want)
            assert item["sources"].shape == (2, 3, h, w) and item["gt"].shape == item["sparse"].shape == (1, h, w)
            for err, err0 in warp_errors(item):
                assert err < 0.4 * err0, f"{case}: warp error {err:.4f} vs unwarped {err0:.4f}"
                assert err < TOL * reference_error, (f"{case}: warp error {err:.4f} vs {reference_error:.4f} "
                                                     "untransformed")
        if "augment" not in CASES[case]:
            break


def _find_flipped(static_root, size=(48, 64)) -> tuple[dict, dict]:
    """An item that the flip augmentation mirrored (found by comparing with the un-augmented item)."""
    plain = SequenceDataset(static_root, pose="gt", with_gt=True, size=size)
    for seed in range(20):
        ds = SequenceDataset(static_root, pose="gt", with_gt=True, size=size, seed=seed,
                             augment=AugmentConfig(flip=True, crop=False, **NO_JITTER))
        for i in range(len(ds)):
            a, b = ds[i], plain[i]
            if torch.equal(a["rgb"], b["rgb"].flip(-1)):
                return a, b
            assert torch.equal(a["rgb"], b["rgb"]), "flip-only augmentation changed an image without mirroring it"
    raise AssertionError("no flipped item in 20 seeds: the flip never happens")


def test_horizontal_flip_mirrors_everything_and_keeps_geometry(static_root, reference_error):
    a, b = _find_flipped(static_root)
    w = a["rgb"].shape[-1]
    for key in ("sources", "sparse", "gt"):
        assert torch.equal(a[key], b[key].flip(-1)), key
    assert torch.equal(a["rgb_aug"], a["rgb"])  # no colour jitter configured
    np.testing.assert_allclose(a["K"][0, 2].item(), w - 1 - b["K"][0, 2].item(), atol=1e-5)
    torch.testing.assert_close(a["K"][1:], b["K"][1:])
    torch.testing.assert_close(a["T_s_t"].double(), torch.from_numpy(F @ b["T_s_t"].double().numpy() @ F))
    assert abs(a["K"][0, 2] - b["K"][0, 2]) > 5  # the principal point is off-centre, so the flip moves it
    for err, err0 in warp_errors(a):
        assert err < 0.4 * err0 and err < TOL * reference_error
    # Controls (the check above has teeth): the mirrored images with the un-mirrored pose or K do not warp.
    for err, err0 in warp_errors(a, T=b["T_s_t"]):
        assert err > 0.8 * err0
    for err, _err0 in warp_errors(a, K=b["K"]):
        assert err > TOL * reference_error


def test_wrong_intrinsics_are_detected(static_root, reference_error):
    """Controls for the warp check: K of the stored size, or K ignoring a crop, fail it clearly."""
    full = SequenceDataset(static_root, pose="gt", with_gt=True)
    small = SequenceDataset(static_root, pose="gt", with_gt=True, size=(48, 64))
    crop = SequenceDataset(static_root, pose="gt", with_gt=True, size=(48, 64), crop=(30, 40))
    for i in range(len(full)):
        assert all(e > TOL * reference_error for e, _ in warp_errors(small[i], K=full[i]["K"]))
        assert all(e > TOL * reference_error for e, _ in warp_errors(crop[i], K=small[i]["K"]))


@pytest.mark.parametrize("size", [(48, 64), (50, 40), (144, 192)])
def test_sparse_resize_moves_points_without_mixing(static_root, size):
    seq = io.read_sequence(static_root / "seq_000")
    ds = SequenceDataset(static_root, pose="gt", size=size)
    sx, sy = size[1] / W0, size[0] / H0
    for i in range(len(ds)):
        orig = seq.frame(ds.items[i][1]).sparse
        s = ds[i]["sparse"][0].numpy()
        v0, u0 = np.nonzero(orig)
        # The documented geometry: a measurement moves to the new pixel that contains its pixel centre.
        dest = {}
        for u, v, z in zip(np.floor((u0 + 0.5) * sx).astype(int), np.floor((v0 + 0.5) * sy).astype(int), orig[v0, u0]):
            dest.setdefault((v, u), []).append(z)
        v1, u1 = np.nonzero(s)
        assert len(v1) == len(dest), "every destination pixel gets exactly one measurement"
        for v, u in zip(v1, u1):
            assert s[v, u] == min(dest[(v, u)]), "a resized depth must be the nearest measurement landing there"
        if sx >= 1 and sy >= 1:  # upscaling: no measurement is lost
            assert len(v1) == len(v0)


def test_gt_resize_samples_the_pixel_centre(make_sequence):
    """Dense gt resized by nearest sampling must take the source pixel whose centre is nearest
    (the geometry of resize_intrinsics / resize_sparse_depth): here gt = 1 + column index."""
    root = make_sequence(n=3, height=12, width=24, name="ramp")
    for stem in ("000000", "000001", "000002"):
        io.write_depth_png(root / "gt" / f"{stem}.png", np.tile(1.0 + np.arange(24, dtype=np.float32), (12, 1)))
    item = SequenceDataset([root], pose="gt", with_gt=True, size=(8, 16))[0]
    u_src = (np.arange(16) + 0.5) * 24 / 16 - 0.5  # 0.25, 1.75, ...: no ties
    np.testing.assert_array_equal(item["gt"][0, 0].numpy(), 1.0 + np.round(u_src))


def test_custom_pose_reader_validity_is_passed_through(static_root):
    def reader(seq, offsets):
        T, valid = data.gt_pose_reader(seq, offsets)
        valid = valid.copy()
        valid[1, 0] = valid[2, 1] = False  # frame 1's t-1 and frame 2's t+1 "failed"
        T = np.where(valid[..., None, None], T, np.nan)
        return T, valid

    ds = SequenceDataset(static_root, pose=reader, with_gt=True)
    gt = SequenceDataset(static_root, pose="gt", with_gt=True)
    assert [t for _, t in ds.items] == [1, 2]
    a, b = ds[0], ds[1]
    assert a["pose_valid"].tolist() == [False, True] and b["pose_valid"].tolist() == [True, False]
    assert a["pose_valid"].dtype == torch.bool
    torch.testing.assert_close(a["T_s_t"][0], torch.eye(4))
    torch.testing.assert_close(b["T_s_t"][1], torch.eye(4))
    torch.testing.assert_close(a["T_s_t"][1], gt[0]["T_s_t"][1])
    torch.testing.assert_close(b["T_s_t"][0], gt[1]["T_s_t"][0])
    assert torch.isfinite(a["T_s_t"]).all() and torch.isfinite(b["T_s_t"]).all()


def test_offsets_select_targets_with_all_sources(static_root):
    ds = SequenceDataset(static_root, offsets=(-2, 1), pose="gt")
    assert [t for _, t in ds.items] == [2]
    assert ds[0]["sources"].shape[0] == 2 and ds[0]["T_s_t"].shape == (2, 4, 4)


def test_errors_are_clear(static_root, make_sequence, tmp_path):
    with pytest.raises(ValueError, match="offsets"):
        SequenceDataset(static_root, offsets=(-1, 0, 1), pose="gt")
    with pytest.raises(ValueError, match="offsets"):
        SequenceDataset(static_root, offsets=(), pose="gt")
    with pytest.raises(ValueError, match="too short"):
        SequenceDataset(static_root, offsets=(-2, 2), pose="gt")
    with pytest.raises(ValueError, match="pose"):
        SequenceDataset(static_root, pose="orb-slam")
    with pytest.raises(ValueError, match="crop"):
        SequenceDataset(static_root, pose="gt", size=(48, 64), crop=(40, 80))
    short = make_sequence(n=2, name="short")
    with pytest.raises(ValueError, match="too short"):
        SequenceDataset([short], pose="gt")
    no_poses = make_sequence(n=3, poses=False, name="no_poses")
    with pytest.raises(ValueError, match="poses.txt"):
        SequenceDataset([no_poses], pose="gt")
    no_gt = make_sequence(n=3, gt=False, name="no_gt")
    with pytest.raises(ValueError, match="gt"):
        SequenceDataset([no_gt], pose="gt", with_gt=True)
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no sequence folders"):
        SequenceDataset(tmp_path / "empty", pose="gt")


def test_augmentation_is_a_function_of_seed_epoch_index(static_root):
    def items(seed, epoch):
        ds = SequenceDataset(static_root, pose="gt", size=(48, 64), crop=(40, 48), augment=AugmentConfig(), seed=seed)
        ds.set_epoch(epoch)
        return [ds[i] for i in range(len(ds))]

    def same(x, y):
        keys = ("rgb", "rgb_aug", "sources", "sparse", "K", "T_s_t")
        return all(torch.equal(a[k], b[k]) for a, b in zip(x, y) for k in keys)

    e0 = items(0, 0)
    assert same(e0, items(0, 0))
    ds = SequenceDataset(static_root, pose="gt", size=(48, 64), crop=(40, 48), augment=AugmentConfig(), seed=0)
    assert same(e0, [ds[i] for i in reversed(range(len(ds)))][::-1])  # independent of the loading order
    assert not same(e0, items(0, 1)) and not same(e0, items(1, 0))
    ds.set_epoch(1)
    assert same(items(0, 1), [ds[i] for i in range(len(ds))])


def test_colour_jitter_only_changes_the_network_input(static_root):
    plain = SequenceDataset(static_root, pose="gt", size=(48, 64))
    aug = SequenceDataset(static_root, pose="gt", size=(48, 64), augment=AugmentConfig(flip=False, crop=False))
    for i in range(len(plain)):
        a, b = aug[i], plain[i]
        assert torch.equal(a["rgb"], b["rgb"]) and torch.equal(a["sources"], b["sources"])
        assert torch.equal(a["sparse"], b["sparse"]) and torch.equal(a["K"], b["K"])
        assert (a["rgb_aug"] - a["rgb"]).abs().mean() > 0.005
        assert a["rgb_aug"].min() >= 0 and a["rgb_aug"].max() <= 1
    assert torch.equal(plain[0]["rgb_aug"], plain[0]["rgb"])  # no augmentation: the input is the target


def test_collate_and_no_gt_for_training(static_root):
    ds = SequenceDataset(static_root, pose="gt", size=(48, 64))
    batch = data.collate([ds[1], ds[0]])
    assert "gt" not in batch  # training never reads gt/
    assert batch["rgb"].shape == (2, 3, 48, 64) and batch["sources"].shape == (2, 2, 3, 48, 64)
    assert batch["sparse"].shape == (2, 1, 48, 64) and batch["K"].shape == (2, 3, 3)
    assert batch["T_s_t"].shape == (2, 2, 4, 4) and batch["pose_valid"].shape == (2, 2)
    assert batch["index"].tolist() == [1, 0]


def test_flip_pose_is_the_mirror_conjugation():
    rng = np.random.default_rng(0)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    T = np.eye(4)
    T[:3, :3] = q * np.sign(np.linalg.det(q))
    T[:3, 3] = rng.normal(size=3)
    Tf = data.flip_pose(T)
    np.testing.assert_allclose(data.flip_pose(Tf), T, atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(Tf[:3, :3]), 1.0, atol=1e-12)  # still a rotation
    X = np.append(rng.normal(size=3), 1.0)
    np.testing.assert_allclose(Tf @ (F @ X), F @ (T @ X), atol=1e-12)  # mirrored points move mirrored
    np.testing.assert_allclose(data.flip_pose(np.stack([T, T]))[1], Tf)


@pytest.fixture(scope="module")
def pnp_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("pnp")
    synthetic.write_synthetic(root / "seq_000", frames=4, width=96, height=72, moving_object=False)
    pose_cache.precompute_poses(root, method="sift", progress=False)
    return root


def test_pnp_pose_cache_is_read(pnp_root):
    cache = pose_cache.read_pose_cache(pnp_root / "seq_000", method="sift", offsets=(-1, 1))
    ds = SequenceDataset(pnp_root, pose="pnp", pnp_method="sift", with_gt=True)
    for i, (_, t) in enumerate(ds.items):
        item = ds[i]
        assert item["pose_valid"].tolist() == cache.valid[t].tolist()
        for j in range(2):
            want = cache.T_s_t[t, j] if cache.valid[t, j] else np.eye(4)
            np.testing.assert_allclose(item["T_s_t"][j].numpy(), want, atol=1e-6)


def test_pnp_missing_cache_is_a_clear_error(static_root):
    with pytest.raises(FileNotFoundError, match="pose cache"):
        SequenceDataset(static_root, pose="pnp", pnp_method="orb")


def test_fresh_points_draw_exactly_n_gt_pixels_anew_each_epoch_reproducibly(synthetic_rooms, tmp_path):
    """Ma and Karaman's NYUv2 loader: new points every load, here seeded by (seed, epoch, frame)."""
    from selfdeco_lite.data import AugmentConfig, SequenceDataset

    kw = dict(pose="gt", with_gt=True, augment=AugmentConfig(), seed=3, prior="linear")
    ds = SequenceDataset(synthetic_rooms, fresh_points=100, **kw)
    a = ds[2]
    assert int((a["sparse"] > 0).sum()) == 100 and torch.equal(a["sparse"], a["sparse_all"])
    on = a["sparse"] > 0
    torch.testing.assert_close(a["sparse"][on], a["gt"][on])  # the drawn depths are the gt's, in the same view
    assert torch.equal(ds[2]["sparse"], a["sparse"]), "the same epoch and frame: the same draw"
    ds.set_epoch(1)
    b = ds[2]
    assert int((b["sparse"] > 0).sum()) == 100 and not torch.equal(b["sparse"], a["sparse"])
    again = SequenceDataset(synthetic_rooms, fresh_points=100, **kw)
    again.set_epoch(1)
    assert torch.equal(again[2]["sparse"], b["sparse"])
    torch.testing.assert_close(again[2]["prior"], b["prior"])  # the fill of the same draw (to float round-off)
    stored = SequenceDataset(synthetic_rooms, **kw)[2]["sparse"]
    assert not torch.equal(stored, a["sparse"])
    with pytest.raises(ValueError, match="fresh_points"):
        SequenceDataset(synthetic_rooms, fresh_points=0, pose="gt")
    no_gt = tmp_path / "no_gt"
    shutil.copytree(sorted(p for p in synthetic_rooms.iterdir() if p.is_dir())[0], no_gt)
    shutil.rmtree(no_gt / "gt")
    with pytest.raises(ValueError, match="no gt/ folder"):
        SequenceDataset(no_gt, fresh_points=100, pose="gt")

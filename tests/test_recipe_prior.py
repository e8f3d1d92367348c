"""Tests for the pieces that make short CPU training count (issue: the learned model must win).

Recipes and the generated command line, the linear-fill baseline, the fill prior of the network, the
decoder's full-resolution skip, SSIM next to invalid warped pixels, the photometric switch, point
hold-out, multiplicative brightness jitter, crops reaching the dataset with exact K.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from selfdeco_lite import cli, io, predict, synthetic, train
from selfdeco_lite.baselines import linear_fill, make_baseline, nearest_fill, prior_maps
from selfdeco_lite.data import AugmentConfig, SequenceDataset
from selfdeco_lite.geometry import crop_intrinsics, resize_intrinsics
from selfdeco_lite.losses import erode_valid, photometric, total_loss
from selfdeco_lite.model import SelfDeco, sigmoid_to_inv_depth


@pytest.fixture(scope="module")
def data_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("recipe_data")
    synthetic.write_synthetic_dataset(root, 1, frames=6, width=64, height=48)
    return root


# ----------------------------------------------------------------------------- linear fill


def test_linear_fill_reproduces_a_plane_inside_the_hull_and_keeps_points():
    rng = np.random.default_rng(0)
    h, w = 30, 40
    v, u = np.mgrid[0:h, 0:w]
    plane = (2.0 + 0.03 * u - 0.02 * v).astype(np.float32)
    sparse = np.zeros((h, w), np.float32)
    idx = rng.choice(h * w, 60, replace=False)
    sparse.flat[idx] = plane.flat[idx]
    for corner in [(0, 0), (0, w - 1), (h - 1, 0), (h - 1, w - 1)]:  # hull = the whole image
        sparse[corner] = plane[corner]
    out = linear_fill(sparse)
    assert out.dtype == np.float32 and out.shape == (h, w)
    np.testing.assert_allclose(out, plane, atol=1e-5)
    nn = nearest_fill(sparse)
    assert np.abs(nn - plane).max() > 0.05  # the nearest fill is piecewise constant: it cannot


def test_linear_fill_outside_the_hull_and_degenerate_inputs_fall_back_to_nearest():
    s = np.zeros((20, 30), np.float32)
    s[5, 5], s[5, 15], s[15, 10] = 1.0, 2.0, 3.0
    out = linear_fill(s)
    outside = (0, 29)
    assert out[outside] == nearest_fill(s)[outside]
    assert out[5, 10] == pytest.approx(1.5, abs=1e-5)  # on the edge between the first two points
    line = np.zeros((10, 10), np.float32)
    line[3, 1], line[3, 5], line[3, 8] = 1.0, 2.0, 4.0  # collinear: no triangle
    np.testing.assert_array_equal(linear_fill(line), nearest_fill(line))
    with pytest.raises(ValueError, match="no measured pixel"):
        linear_fill(np.zeros((4, 4), np.float32))
    assert make_baseline("linear")(None, s, None).shape == s.shape


# ----------------------------------------------------------------------------- network


def _inputs(b=2, h=40, w=56, seed=0):
    g = torch.Generator().manual_seed(seed)
    rgb = torch.rand(b, 3, h, w, generator=g)
    sparse = torch.zeros(b, 1, h, w)
    sparse[:, :, 2::6, 3::7] = 1 + 3 * torch.rand(b, 1, len(range(2, h, 6)), len(range(3, w, 7)), generator=g)
    return rgb, sparse


def _untrained(variant: str, **kw):
    """A seeded quarter-width model in eval mode, its inputs and its output (no gradients)."""
    torch.manual_seed(0)
    model = SelfDeco(variant, "resnet18", width=0.25, **kw).eval()
    rgb, sparse = _inputs()
    with torch.no_grad():
        out = model(rgb, sparse)
    return model, rgb, sparse, out


@pytest.mark.parametrize("variant", ["1e-1d", "2es-1dp"])
def test_untrained_prior_model_outputs_the_fill_inside_the_hull_and_init_depth_outside(variant):
    model, rgb, sparse, out = _untrained(variant, prior="linear", init_depth=3.0, prior_reach=0.0)
    expected = torch.stack([torch.from_numpy(prior_maps(s[0].numpy(), "linear", 0.0)) for s in sparse])
    inside = expected[:, 1:] == 1
    torch.testing.assert_close(out["fill"], expected[:, :1])
    torch.testing.assert_close(out["fill_mask"], expected[:, 1:])
    assert 0.3 < float(inside.float().mean()) < 0.95  # the points leave the image border outside the hull
    torch.testing.assert_close(out["depth"][inside], expected[:, :1][inside], rtol=1e-5, atol=1e-5)
    free = out["depth"][expected[:, 1:] == 0]
    assert free.numel() > 50
    assert 1.5 < float(free.median()) < 6.0  # the free output starts near init_depth = 3 m
    with torch.no_grad():
        torch.testing.assert_close(model(rgb, sparse, expected)["depth"], out["depth"])  # a given prior == computed


def test_with_an_outside_bound_the_untrained_model_is_the_fill_everywhere():
    model, rgb, sparse, out = _untrained("2es-1dp", prior="linear", outside_bound=3.0, prior_reach=0.0)
    assert float(out["fill_mask"].mean()) < 0.95
    torch.testing.assert_close(out["depth"], out["fill"], rtol=1e-5, atol=1e-5)
    for head in model.decoder.heads:  # saturate: inside exp(1) x the fill, outside exp(3) x
        torch.nn.init.constant_(head.bias, 50.0)
    with torch.no_grad():
        out = model(rgb, sparse)
    factor = torch.where(out["fill_mask"] > 0.5, math.exp(1.0), math.exp(3.0))
    torch.testing.assert_close(out["depth"], (out["fill"] * factor).clamp(max=10.0), rtol=1e-5, atol=1e-5)


def test_prior_maps_mark_the_convex_hull():
    s = np.zeros((20, 30), np.float32)
    s[5, 5], s[5, 25], s[15, 5], s[15, 25] = 1.0, 2.0, 3.0, 4.0
    fill, mask = prior_maps(s, "linear", reach=0.0)
    assert mask[5:16, 5:26].all() and mask.sum() == 11 * 21  # the hull is the rectangle
    _, w = prior_maps(s, "linear", reach=0.2)  # r = 0.2 * hypot(20, 30) = 7.2 px
    assert ((w[5:16, 5:26] == 1).all() and 0 < w[0, 29] < 1
            and w[0, 0] == pytest.approx(1 - np.hypot(5, 5) / (0.2 * np.hypot(20, 30)), abs=1e-5))
    r = 0.2 * np.hypot(20, 30)
    assert w[5, 28] == pytest.approx(1 - 3 / r, abs=1e-5)  # 3 px right of the point (5, 25)
    assert w[19, 0] == pytest.approx(max(0.0, 1 - np.hypot(4, 5) / r), abs=1e-5)
    np.testing.assert_array_equal(fill, linear_fill(s))
    np.testing.assert_array_equal(prior_maps(s, "nearest")[0], nearest_fill(s))
    line = np.zeros((10, 10), np.float32)
    line[3, 1], line[3, 5] = 1.0, 2.0
    assert prior_maps(line, reach=0.0)[1].sum() == 0  # no triangle, no interpolation
    with pytest.raises(ValueError, match="method"):
        prior_maps(s, "cubic")


def test_prior_correction_is_bounded_and_trainable():
    torch.manual_seed(0)
    model = SelfDeco("2es-1d", "resnet18", width=0.25, prior="nearest", prior_bound=0.5, prior_reach=0.0)
    for head in model.decoder.heads:  # push every sigmoid to saturation
        torch.nn.init.constant_(head.bias, 50.0)
    rgb, sparse = _inputs()
    out = model(rgb, sparse)
    inside, far = out["fill_mask"] == 1, out["fill_mask"] == 0
    torch.testing.assert_close(out["depth"][inside], (out["fill"] * math.exp(0.5))[inside], rtol=1e-5, atol=1e-5)
    assert int(far.sum()) > 50
    torch.testing.assert_close(out["depth"][far], torch.full_like(out["depth"][far], 0.1))  # sigma_f = 1
    model = SelfDeco("2es-1d", "resnet18", width=0.25, prior="linear")
    model(rgb, sparse)["depth"].mean().backward()
    assert model.decoder.heads[-1].weight.grad[0].abs().sum() > 0  # zero-initialised residual, but it learns


def test_prior_argument_errors():
    with pytest.raises(ValueError, match="prior"):
        SelfDeco("2es-1d", prior="bilinear")
    with pytest.raises(ValueError, match="outside_bound"):
        SelfDeco("2es-1d", prior="linear", outside_bound=0.0)
    with pytest.raises(ValueError, match="prior_reach"):
        SelfDeco("2es-1d", prior="linear", prior_reach=-1.0)
    with pytest.raises(ValueError, match="prior_reach"):
        train.load_config(data="d", prior_reach=-0.1)
    rgb, sparse = _inputs(b=1)
    with pytest.raises(ValueError, match="no prior"):
        SelfDeco("2es-1d", "resnet18", width=0.25)(rgb, sparse, torch.cat([sparse, sparse], 1))
    with pytest.raises(ValueError, match=r"prior.*expected"):
        SelfDeco("2es-1d", "resnet18", width=0.25, prior="linear")(rgb, sparse, sparse)
    with pytest.raises(ValueError, match="without any measurement"):
        SelfDeco("2es-1d", "resnet18", width=0.25, prior="linear")(rgb, torch.zeros_like(sparse))


@pytest.mark.parametrize("variant, expected", [("1e-1d", 4), ("2e-1d", 8), ("2es-1dp", 8)])
def test_decoder_has_a_full_resolution_skip(variant, expected):
    model = SelfDeco(variant, "resnet18", width=0.25).eval()
    assert model.decoder.full_channels == expected  # 16 x 0.25 image channels (+ as many stem channels)
    seen = {}
    model.decoder.heads[-1].register_forward_hook(lambda m, i, o: seen.setdefault("x", i[0]))
    rgb, sparse = _inputs(b=1, h=64, w=64)
    model(rgb, sparse)
    assert seen["x"].shape[-2:] == (64, 64) and seen["x"].shape[1] == 4 + expected
    assert SelfDeco(variant, "resnet18", width=0.25, full_res=False).decoder.full_channels == 0
    with pytest.raises(ValueError, match="full-resolution skip"):
        model.decoder.logits([torch.zeros(1)] * 5, None)


def test_full_resolution_features_reach_the_finest_head():
    torch.manual_seed(0)
    model = SelfDeco("2es-1d", "resnet18", width=0.25).eval()
    rgb, sparse = _inputs(b=1, h=64, w=64)
    base = model(rgb, sparse)["inv_depth"][0]
    with torch.no_grad():
        model.rgb_full[0].weight.mul_(3.0)  # only the full-resolution branch changes
    changed = model(rgb, sparse)["inv_depth"]
    assert (changed[0] - base).abs().max() > 1e-4


# ----------------------------------------------------------------------------- losses


def test_erode_valid_and_ssim_next_to_invalid_pixels():
    valid = torch.ones(1, 1, 6, 8, dtype=torch.bool)
    valid[..., 5:] = False
    er = erode_valid(valid)
    assert er[..., :4].all() and not er[..., 4:].any()
    assert er.dtype == torch.bool and er.shape == valid.shape


def test_a_perfect_warp_with_out_of_view_pixels_has_no_photometric_error():
    """Fronto-parallel plane at 2 m, x-translation moving every pixel exactly 3 px: the warp is exact
    wherever it is in view; SSIM must not read the zero-filled out-of-view neighbours."""
    g = torch.Generator().manual_seed(0)
    h, w, shift, depth = 24, 32, 3, 2.0
    target = torch.rand(1, 3, h, w, generator=g)
    source = torch.rand(1, 3, h, w, generator=g)
    source[..., shift:] = target[..., :-shift]  # source(u + 3) = target(u)
    f = 20.0
    K = torch.tensor([[[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]]])
    T = torch.eye(4)[None].clone()
    T[0, 0, 3] = shift * depth / f
    inv = torch.full((1, 1, h, w), 1 / depth)
    _, parts = total_loss(target, [source], [T], None, K, torch.zeros(1, 1, h, w), [inv],
                          automask=False, lambda_s=0.0)
    assert float(parts["photo"]) < 1e-5
    # the pixels next to the out-of-view columns would count 0.3+ without the erosion
    err = photometric(torch.cat([target[..., :-shift], torch.zeros(1, 3, h, shift)], -1), target)
    assert float(err[..., w - shift - 1].mean()) > 0.05


def test_lambda_p_zero_switches_the_photometric_term_off(data_root):
    cfg = train.load_config(None, recipe="cpu", data=str(data_root), out="unused", size=(48, 64), pose="gt",
                            batch_size=2, lambda_p=0.0, progress=False)
    tr = train.Trainer.__new__(train.Trainer)  # only the loss, no run folder
    tr.cfg = cfg
    ds = SequenceDataset(data_root, pose="gt", prior="linear")
    batch = {k: v for k, v in train.collate([ds[0], ds[1]]).items()}
    model = train.build_model(cfg)
    tr.net = model
    loss, parts = tr.loss(batch)
    assert float(parts["photo"]) == 0.0 and torch.isfinite(loss)


# ----------------------------------------------------------------------------- data


def test_holdout_hides_a_fraction_of_points_from_the_input_only(data_root):
    aug = AugmentConfig(flip=False, crop=False, brightness=0, contrast=0, saturation=0, hue=0, holdout=(0.2, 0.4))
    ds = SequenceDataset(data_root, pose="gt", augment=aug, prior="linear", seed=3)
    item = ds[1]
    s_in, s_all = item["sparse"][0], item["sparse_all"][0]
    n_all, n_in = int((s_all > 0).sum()), int((s_in > 0).sum())
    assert 0.6 * n_all - 1 <= n_in <= 0.8 * n_all + 1
    assert torch.equal(s_in[s_in > 0], s_all[s_in > 0])  # kept points unchanged
    torch.testing.assert_close(item["prior"], torch.from_numpy(prior_maps(s_in.numpy())))  # of the input (reach 0.05)
    assert torch.equal(ds[1]["sparse"], s_in[None])  # a function of (seed, epoch, index)
    plain = SequenceDataset(data_root, pose="gt")[1]
    assert torch.equal(plain["sparse"], plain["sparse_all"]) and "prior" not in plain
    with pytest.raises(ValueError, match="holdout"):
        SequenceDataset(data_root, pose="gt", augment=AugmentConfig(holdout=(0.5, 1.0)))


def test_holdout_top_hides_every_point_above_a_row_from_the_input_only(data_root):
    aug = AugmentConfig(flip=False, crop=False, brightness=0, contrast=0, saturation=0, hue=0, holdout_top=(0.3, 0.6))
    ds = SequenceDataset(data_root, pose="gt", augment=aug, prior="linear", seed=5)
    for index in range(len(ds)):
        item = ds[index]
        s_in, s_all = item["sparse"][0], item["sparse_all"][0]
        rows_all = torch.nonzero((s_all > 0).any(1))[:, 0]
        rows_in = torch.nonzero((s_in > 0).any(1))[:, 0]
        top, bottom = int(rows_all[0]), int(rows_all[-1])
        kept_top = int(rows_in[0])
        # the cut row lies in [top + 0.3 (bottom - top), top + 0.6 (bottom - top)]; every row below it is intact
        assert top + 0.3 * (bottom - top) - 1 <= kept_top
        assert torch.equal(s_in[math.ceil(top + 0.6 * (bottom - top)):], s_all[math.ceil(top + 0.6 * (bottom - top)):])
        assert torch.equal(s_in[kept_top:], s_all[kept_top:]) and not (s_in[:kept_top] > 0).any()
        assert torch.equal(s_in[kept_top], s_all[kept_top]) and int(rows_in[-1]) == bottom
        torch.testing.assert_close(item["prior"], torch.from_numpy(prior_maps(s_in.numpy())))
    with pytest.raises(ValueError, match="holdout_top"):
        SequenceDataset(data_root, pose="gt", augment=AugmentConfig(holdout_top=(0.2, 1.0)))
    with pytest.raises(ValueError, match="holdout_top"):
        train.TrainConfig(data=str(data_root), holdout_top=(0.7, 0.2)).validate()


def test_holdout_top_keeps_the_bottom_row_when_the_cut_reaches_it():
    ds = SequenceDataset.__new__(SequenceDataset)
    ds.augment = AugmentConfig(holdout_top=(0.99, 0.99))
    sparse = np.zeros((10, 8), np.float32)
    sparse[2, 1], sparse[9, 3], sparse[9, 5] = 1.0, 2.0, 3.0
    out = ds._holdout(sparse, np.random.default_rng(0))
    assert out[2, 1] == 0 and out[9, 3] == 2.0 and out[9, 5] == 3.0 and sparse[2, 1] == 1.0


def test_an_input_the_holdout_leaves_whole_takes_its_prior_from_the_cache(data_root):
    aug = AugmentConfig(flip=False, crop=False, brightness=0, contrast=0, saturation=0, hue=0, holdout_top=(0.0, 0.6),
                        holdout_top_p=0.0)
    ds = SequenceDataset(data_root, pose="gt", augment=aug, prior="linear", seed=5)
    item = ds[0]
    assert torch.equal(item["sparse"], item["sparse_all"])
    assert any(key[0] == "prior" for key in ds._cache)
    torch.testing.assert_close(item["prior"], torch.from_numpy(prior_maps(item["sparse"][0].numpy())))
    torch.testing.assert_close(ds[0]["prior"], item["prior"])


def test_an_unsupervised_holdout_drops_the_hidden_points_from_the_losses_too(data_root):
    aug = dict(flip=False, crop=False, brightness=0, contrast=0, saturation=0, hue=0, holdout_top=(0.5, 0.5))
    kept = SequenceDataset(data_root, pose="gt", augment=AugmentConfig(**aug), seed=5)[0]
    dropped = SequenceDataset(data_root, pose="gt", augment=AugmentConfig(**aug, holdout_supervised=False), seed=5)[0]
    assert torch.equal(kept["sparse"], dropped["sparse"])  # the same input
    assert (kept["sparse_all"] > 0).sum() > (kept["sparse"] > 0).sum()  # the hidden points stay in the loss
    assert torch.equal(dropped["sparse_all"], dropped["sparse"])  # ... or leave it with the input
    cfg = train.load_config(None, data=str(data_root), holdout_top=(0.5, 0.5), holdout_supervised=False)
    assert cfg.holdout_supervised is False


def test_holdout_top_p_hides_the_top_of_that_share_of_samples_only():
    ds = SequenceDataset.__new__(SequenceDataset)
    sparse = np.zeros((10, 8), np.float32)
    sparse[2, 1], sparse[5, 4], sparse[9, 3] = 1.0, 1.5, 2.0
    hidden = {}
    for p in (0.0, 0.3, 1.0):
        ds.augment = AugmentConfig(holdout_top=(0.5, 0.5), holdout_top_p=p)
        rng = np.random.default_rng(0)
        outs = [ds._holdout(sparse, rng) for _ in range(400)]
        assert all(np.array_equal(o, sparse) or np.array_equal(o[:6], 0 * o[:6]) and o[9, 3] == 2.0 for o in outs)
        hidden[p] = np.mean([not np.array_equal(o, sparse) for o in outs])
    assert hidden[0.0] == 0 and hidden[1.0] == 1 and 0.24 < hidden[0.3] < 0.36
    # p = 1 draws nothing more than the cut row: the same stream as before the probability existed
    ds.augment = AugmentConfig(holdout_top=(0.0, 0.6), holdout_top_p=1.0)
    a, b = np.random.default_rng(3), np.random.default_rng(3)
    ds._holdout(sparse, a)
    b.uniform(0.0, 0.6)
    assert a.uniform() == b.uniform()
    with pytest.raises(ValueError, match="holdout_top_p"):
        train.TrainConfig(data="x", holdout_top=(0.0, 0.6), holdout_top_p=1.5).validate()


def test_brightness_jitter_is_a_factor(data_root):
    aug = AugmentConfig(flip=False, crop=False, brightness=0.2, contrast=0, saturation=0, hue=0)
    ds = SequenceDataset(data_root, pose="gt", augment=aug)
    for i in range(3):
        item = ds[i]
        x, y = item["rgb"], item["rgb_aug"]
        ok = (x > 0.05) & (y < 0.999) & (y > 0.001)
        ratio = y[ok] / x[ok]
        assert 0.8 - 1e-5 <= float(ratio.mean()) <= 1.2 + 1e-5
        assert float(ratio.std()) < 1e-4  # one factor for the whole image, not an offset


def test_crop_reaches_the_dataset_with_exact_intrinsics(data_root, tmp_path):
    cfg = train.load_config(None, recipe="cpu", data=str(data_root), out=str(tmp_path / "run"), size=(48, 64),
                            crop=(32, 48), pose="gt", batch_size=2, progress=False, augment=False)
    tr = train.Trainer(cfg)
    assert tr.dataset.crop == (32, 48)
    item = tr.dataset[0]
    assert item["rgb"].shape == (3, 32, 48) and item["prior"].shape == (2, 32, 48)
    seq = tr.dataset.sequences[0]
    K = crop_intrinsics(resize_intrinsics(seq.K, seq.image_size, (48, 64)), (48 - 32) // 2, (64 - 48) // 2)
    np.testing.assert_allclose(item["K"].numpy(), K, rtol=1e-6)


def test_batch_larger_than_the_data_is_a_clear_error(data_root, tmp_path):
    cfg = train.load_config(None, recipe="cpu", data=str(data_root), out=str(tmp_path / "run"), size=(48, 64),
                            pose="gt", batch_size=5, progress=False)
    with pytest.raises(ValueError, match="batch_size: 5 is more than the 4 training samples"):
        train.Trainer(cfg)


# ----------------------------------------------------------------------------- recipes and the CLI


def test_cli_flags_are_exactly_the_config_fields():
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if isinstance(a, type(parser._subparsers._group_actions[0])))
    t = sub.choices["train"]
    dests = {a.dest for a in t._actions} - {"help", "data", "out", "config", "resume"}
    fields = {f.name for f in dataclasses.fields(train.TrainConfig)} - {"data", "out", "config_version"}
    assert dests == fields
    help_text = t.format_help()
    for f in dataclasses.fields(train.TrainConfig):
        if f.name not in ("data", "out", "recipe"):
            shown = "none" if f.default is None else (" ".join(map(str, f.default)) if isinstance(f.default, tuple)
                                                      else str(f.default))
            assert f"default: {shown}" in " ".join(help_text.split()), f.name
    assert "cpu recipe: linear" in " ".join(help_text.split())


def test_recipe_auto_follows_the_device(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert train.resolve_recipe("auto") == "paper"
    assert train.resolve_recipe("auto", "cpu") == "cpu"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert train.resolve_recipe("auto") == "cpu" and train.resolve_recipe("auto", "cuda:1") == "paper"
    cfg = train.load_config(data="d", recipe="auto")
    assert cfg.recipe == "cpu" and cfg.prior == "linear" and cfg.width == 0.25
    cfg = train.load_config(data="d", recipe="cpu", width=0.5)  # explicit values win over the recipe
    assert cfg.width == 0.5 and cfg.encoder == "resnet18"
    assert train.load_config(data="d").recipe == "paper" and train.load_config(data="d").prior is None
    with pytest.raises(ValueError, match="recipe"):
        train.load_config(data="d", recipe="gpu")


def test_cli_train_uses_the_recipe_and_none_clears_a_field(data_root, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    out = tmp_path / "run"
    code = cli.main(["train", str(data_root), "--out", str(out), "--steps", "1", "--size", "64x48", "--pose", "gt",
                     "--batch-size", "2", "--quiet", "--prior", "none", "--holdout", "none", "--init-depth", "3",
                     "--crop", "48x32", "--no-full-res"])
    assert code == 0
    assert "recipe: cpu" in capsys.readouterr().out
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["recipe"] == "cpu" and cfg["prior"] is None and cfg["holdout"] is None and cfg["init_depth"] == 3.0
    assert cfg["crop"] == [32, 48] and cfg["size"] == [48, 64] and cfg["full_res"] is False and cfg["width"] == 0.25
    with pytest.raises(SystemExit):
        cli.main(["train", str(data_root), "--out", str(out), "--holdout", "0.1"])


def test_predictor_warns_when_the_density_differs_from_training(data_root, tmp_path):
    import warnings

    cfg = train.load_config(None, recipe="cpu", data=str(data_root), out=str(tmp_path / "run"), size=(48, 64),
                            pose="gt", batch_size=2, steps=1, progress=False)
    train.Trainer(cfg).fit()
    ckpt = train.load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    lo, hi = ckpt["density"]  # the (min, max) measured-pixel fraction of the training inputs
    assert 0 < lo <= hi < 1
    pred = predict.ModelPredictor(tmp_path / "run" / "checkpoint.pt")
    item = SequenceDataset(data_root, pose="gt", size=(48, 64))[0]
    rgb = (item["rgb"].permute(1, 2, 0).numpy() * 255).astype(np.uint8)
    sparse = item["sparse"][0].numpy()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        pred(rgb, sparse)  # the training density: no warning
    few = np.zeros_like(sparse)
    few[10:40:10, 10:60:10] = 2.0  # 15 points: far below the training density
    assert (few > 0).mean() < lo / predict.ModelPredictor.DENSITY_TOLERANCE
    pred = predict.ModelPredictor(tmp_path / "run" / "checkpoint.pt")
    with pytest.warns(UserWarning, match="training data's range"):
        for _ in range(predict.ModelPredictor.MIN_INPUTS):  # consistently too sparse: warns by the 5th input
            pred(rgb, few)


def test_predictor_runs_the_network_at_the_training_size_and_returns_the_inputs_size(data_root, tmp_path):
    import torch.nn.functional as F

    from selfdeco_lite.data import _resize_rgb
    from selfdeco_lite.geometry import resize_sparse_depth

    cfg = train.load_config(None, recipe="cpu", data=str(data_root), out=str(tmp_path / "run"), size=(24, 32),
                            pose="gt", batch_size=2, steps=1, progress=False)
    train.Trainer(cfg).fit()
    path = tmp_path / "run" / "checkpoint.pt"
    frame = io.read_sequence(next(iter(io.find_sequences(data_root)))).frame(2)  # stored at 64x48
    at_train = predict.ModelPredictor(path, size="train")
    assert at_train.size == (24, 32) and "32x24" in at_train.describe()
    depth = at_train(frame.rgb, frame.sparse)
    assert depth.shape == (48, 64)
    x = torch.from_numpy(_resize_rgb(frame.rgb, (24, 32))).permute(2, 0, 1)[None].float() / 255
    s = torch.from_numpy(resize_sparse_depth(frame.sparse, (24, 32)))[None, None]
    with torch.no_grad():
        small = at_train.model(x, s)["depth"]
    torch.testing.assert_close(torch.from_numpy(depth)[None, None],
                               F.interpolate(small, size=(48, 64), mode="bilinear", align_corners=False))
    own = predict.ModelPredictor(path)(frame.rgb, frame.sparse)  # the default: the network at the input's size
    assert own.shape == (48, 64) and not np.allclose(own, depth)
    np.testing.assert_array_equal(predict.ModelPredictor(path, size=(48, 64))(frame.rgb, frame.sparse), own)
    with pytest.raises(ValueError, match="size"):
        predict.ModelPredictor(path, size=(0, 32))
    assert cli._net_size("train") == "train" and cli._net_size("32x24") == (24, 32)


def test_predictor_density_check_uses_the_training_range_and_reads_old_checkpoints(tmp_path):
    """A frame as sparse as the sparsest training frame does not warn (one sequence varies 7x); a
    checkpoint from before the range was stored (a float mean) still gets a check, 3x around the mean."""
    import warnings

    def fresh():
        pred = predict.ModelPredictor.__new__(predict.ModelPredictor)
        pred.checkpoint, pred._warned, pred._densities, pred.train_density = "x", False, [], (0.025, 0.17)
        return pred

    def sparse_every(k):
        s = np.zeros((100, 100), np.float32)
        s.flat[::k] = 1.0
        return s

    pred = fresh()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for k in (40, 40, 200, 40, 40, 40):  # 2.5 % frames and one 0.5 % frame: the median stays in range
            pred._check_density(sparse_every(k))
    pred = fresh()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for _ in range(4):
            pred._check_density(sparse_every(200))  # 0.5 %: < 2.5 % / 3, but not a gross (6x) mismatch yet
    with pytest.warns(UserWarning, match="the 5 sparse inputs so far have a median of 0.50%.*outside 3x"):
        pred._check_density(sparse_every(200))
    with pytest.warns(UserWarning, match="the sparse input has 0.25%.*outside 6x"):
        fresh()._check_density(sparse_every(400))  # one grossly sparse frame warns at once
    assert predict.ModelPredictor.density_range(0.1) == pytest.approx((0.1 / 1.5, 0.15))
    assert predict.ModelPredictor.density_range([0.02, 0.2]) == (0.02, 0.2)
    assert predict.ModelPredictor.density_range(None) is None


@pytest.mark.parametrize("in_encoder", [True, False])
def test_pac_placement_inside_the_depth_encoder(in_encoder):
    """The paper's PACs sit in the depth encoder: stage 2 reads stage 1's PAC-filtered features."""
    torch.manual_seed(0)
    model = SelfDeco("2es-1dp", "resnet18", width=0.25, pac_in_encoder=in_encoder).eval()
    rgb, sparse = _inputs(b=1, h=64, w=64)
    seen = []
    model.depth_encoder.stages[1].register_forward_hook(lambda m, i, o: seen.append(i[0].clone()))
    with torch.no_grad():
        model(rgb, sparse)
        model.fusion[0].pac.weight.mul_(2.0)  # change only the first PAC
        model(rgb, sparse)
    assert (not torch.equal(seen[0], seen[1])) == in_encoder


def test_training_data_beyond_max_depth_is_a_clear_error(data_root, tmp_path):
    cfg = train.load_config(None, recipe="cpu", data=str(data_root), out=str(tmp_path / "run"), size=(48, 64),
                            pose="gt", batch_size=2, steps=1, progress=False, max_depth=1.0, min_depth=0.05)
    with pytest.raises(ValueError, match="max-depth 90"):
        train.Trainer(cfg)


def test_prior_reach_blends_the_free_output_in_with_the_distance():
    model, rgb, sparse, out = _untrained("2es-1d", prior="linear", init_depth=3.0, prior_reach=0.15)
    w = out["fill_mask"]
    between = (w > 0) & (w < 1)
    assert int(between.sum()) > 20 and bool((w == 1).any())
    seen = {}
    logits = model.decoder.logits
    model.decoder.logits = lambda *a: seen.setdefault("z", logits(*a))
    with torch.no_grad():
        model(rgb, sparse)
    sig = torch.sigmoid(seen["z"][0])[..., :40, :56]  # the finest scale, cropped from the padded size
    free = 1 / sigmoid_to_inv_depth(sig[:, 1:], 0.1, 10.0)
    corrected = out["fill"] * torch.exp(2 * sig[:, :1] - 1)  # b = 1; exactly the fill untrained
    torch.testing.assert_close(corrected, out["fill"])
    expected = w * corrected + (1 - w) * free
    torch.testing.assert_close(out["depth"][between], expected[between], rtol=1e-5, atol=1e-5)


def test_cpu_recipe_is_the_fill_correction_everywhere():
    cfg = train.load_config(data="d", recipe="cpu")
    assert cfg.prior == "linear" and cfg.outside_bound == 1.0 and cfg.prior_reach == 0.0 and cfg.init_depth is None


def test_cli_recipe_from_a_config_file_is_not_overridden_by_the_flag_default(data_root, tmp_path, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    conf = tmp_path / "run.json"
    conf.write_text(json.dumps({"recipe": "paper", "encoder": "resnet18", "width": 0.125}))
    out = tmp_path / "run"
    assert cli.main(["train", str(data_root), "--out", str(out), "--config", str(conf), "--steps", "1",
                     "--size", "64x48", "--pose", "gt", "--batch-size", "2", "--quiet"]) == 0
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["recipe"] == "paper" and cfg["prior"] is None and cfg["lr"] == 1e-4  # the file's recipe, on a CPU

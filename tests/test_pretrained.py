"""The shipped synthetic-rooms model: checksum, loading, and its recorded metrics reproduced."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from selfdeco_lite import evaluate, predict, pretrained, synthetic, train


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("pretrained_data")
    synthetic.write_synthetic_dataset(root, 1, frames=4, width=64, height=48)
    return root


def test_shipped_weights_match_the_model_card_and_are_small():
    card = pretrained.card()
    assert pretrained.verify() == card["sha256"]
    assert pretrained.path().stat().st_size == card["bytes"] <= 4_000_000, "at most 4 MB in the repository"
    ckpt = train.load_checkpoint(pretrained.path())
    assert ckpt["dtype"] == "float16" and "optimizer" not in ckpt
    assert all(v.dtype == torch.float16 for v in ckpt["model"].values() if v.is_floating_point())
    assert json.loads(ckpt["config"])["recipe"] == "cpu" and card["steps"] == pretrained.RECIPE["steps"]
    assert (pretrained.ROOT / "MODEL_CARD.md").read_text().count(card["sha256"]) == 1


def test_shipped_model_reproduces_its_recorded_metrics_and_beats_the_nearest_fill(tmp_path):
    card = pretrained.card()
    pretrained.evaluation_rooms(tmp_path)
    got = pretrained.evaluate_rooms({"pretrained (float16)": pretrained.load(),
                                     "nearest fill": evaluate.make_predictor(baseline="nn")}, tmp_path)
    for name, metrics in got.items():
        for key in ("rmse", "mae", "delta1", "rmse_far"):
            assert metrics[key] == pytest.approx(card["metrics"][name][key], rel=1e-3, abs=1e-4), (name, key)
    assert got["pretrained (float16)"]["rmse"] < got["nearest fill"]["rmse"]
    assert got["pretrained (float16)"]["rmse_far"] < got["nearest fill"]["rmse_far"], "no blobs far from the points"


def test_a_modified_weights_file_fails_the_checksum(tmp_path, monkeypatch):
    bad = tmp_path / "synthetic_rooms.pt"
    data = bytearray(pretrained.path().read_bytes())
    data[len(data) // 2] ^= 0xFF  # one flipped byte
    bad.write_bytes(bytes(data))
    monkeypatch.setattr(pretrained, "WEIGHTS", bad)
    with pytest.raises(ValueError, match="sha256"):
        pretrained.verify()
    monkeypatch.setattr(pretrained, "WEIGHTS", tmp_path / "missing.pt")
    with pytest.raises(FileNotFoundError, match="make pretrained"):
        pretrained.path()


def test_export_halves_the_weights_and_loads_like_a_trainer_checkpoint(tmp_path, data_root):
    cfg = train.load_config(None, recipe="cpu", data=str(data_root), out=str(tmp_path / "run"), size=(48, 64),
                            pose="gt", batch_size=2, steps=1, progress=False)
    train.Trainer(cfg).fit()
    out = pretrained.export(tmp_path / "run" / "checkpoint.pt", tmp_path / "w.pt")
    full, half = predict.load_model(tmp_path / "run" / "checkpoint.pt"), predict.load_model(out)
    rgb, sparse = torch.rand(1, 3, 48, 64), torch.zeros(1, 1, 48, 64)
    sparse[..., ::6, ::5] = 2.0
    with torch.no_grad():
        a, b = full(rgb, sparse)["depth"], half(rgb, sparse)["depth"]
    assert out.stat().st_size < 0.6 * (tmp_path / "run" / "checkpoint.pt").stat().st_size
    np.testing.assert_allclose(b.numpy(), a.numpy(), rtol=2e-2)


def test_evaluate_regions_scores_the_far_pixels_and_needs_gt(tmp_path, data_root):
    nn = evaluate.make_predictor(baseline="nn")
    res = evaluate.evaluate_regions({"nn": nn}, data_root, far_radius=2.0)["nn"]
    whole = evaluate.evaluate_folder(data_root, nn, progress=False)["mean"]
    assert res["images"] == whole["n_images"] and res["rmse"] == pytest.approx(whole["rmse"])
    assert res["rmse_far"] > res["rmse"], "far from the points the fill is worse than on average"
    with pytest.raises(ValueError, match="gt/"):
        evaluate.evaluate_regions({"nn": nn}, tmp_path)


# ----------------------------------------------------------------------------- the real-frames model

needs_real = pytest.mark.skipif(not pretrained.REAL_WEIGHTS.is_file(), reason="no shipped real model")


@needs_real
def test_real_weights_match_their_card_and_are_small():
    card = pretrained.card("real")
    assert pretrained.verify("real") == card["sha256"]
    assert pretrained.path("real").stat().st_size == card["bytes"] <= 4_000_000, "at most 4 MB in the repository"
    ckpt = train.load_checkpoint(pretrained.path("real"))
    assert ckpt["dtype"] == "float16" and "optimizer" not in ckpt and ckpt["step"] == card["steps"]
    config = json.loads(ckpt["config"])
    assert config["recipe"] == "cpu" and card["steps"] == pretrained.REAL_RECIPE["steps"]
    # trained with the recipe's overrides; a field the stored config lacks is newer than it and reads as its default
    defaults = {f.name: f.default for f in dataclasses.fields(train.TrainConfig)}
    for key, value in pretrained.REAL_RECIPE["overrides"].items():
        assert config.get(key, defaults[key]) == (list(value) if isinstance(value, tuple) else value), key
    assert (pretrained.ROOT / "MODEL_CARD_real.md").read_text().count(card["sha256"]) == 1


@needs_real
def test_real_model_reproduces_its_card_on_the_shipped_frames(tmp_path):
    card = pretrained.card("real")
    sets = pretrained.real_evaluation_sets(tmp_path)
    assert set(sets) == {"shipped frames, LiDAR", "shipped frames, 500 uniform"} <= set(card["metrics"])
    got = pretrained.evaluate_real({"pretrained (float16)": pretrained.load("real")}, sets)
    for key, methods in got.items():
        assert set(methods) == set(card["metrics"][key])
        for name, metrics in methods.items():
            for m in ("rmse", "mae", "rmse_far", "rmse_beyond", "mae_beyond"):
                assert metrics[m] == pytest.approx(card["metrics"][key][name][m], rel=1e-3, abs=1e-4), (key, name, m)
    lidar = got["shipped frames, LiDAR"]
    assert lidar["linear fill"]["images_beyond"] == 36, "the LiDAR pattern leaves every frame a region beyond it"


def test_unknown_model_names_are_refused():
    with pytest.raises(ValueError, match="shipped models are"):
        pretrained.load("kitti")


def test_real_evaluation_sets_resample_the_shipped_frames(tmp_path):
    from selfdeco_lite import io, sample_data

    sets = pretrained.real_evaluation_sets(tmp_path)
    lidar, given = io.read_sequence(sets["shipped frames, LiDAR"]), io.read_sequence(sample_data.real_indoor())
    assert len(lidar) == len(given) == 36 and lidar.stems == given.stems
    f, g = lidar.frame(0), given.frame(0)
    np.testing.assert_array_equal(f.gt, g.gt)
    rows = np.nonzero((f.sparse > 0).any(axis=1))[0]
    assert rows.min() > g.gt.shape[0] * 0.4, "nothing above the top beam (1 degree below the optical axis)"
    assert (f.sparse > 0).sum() > 500 and np.all(f.sparse[f.sparse > 0] == f.gt[f.sparse > 0])
    copied = pretrained._copy_frames(sample_data.real_indoor(), tmp_path / "part", range(2, 5))
    part = io.read_sequence(copied)
    assert part.stems == given.stems[2:5] and part.poses.shape[0] == 3
    np.testing.assert_array_equal(part.frame(1).sparse, given.frame(3).sparse)

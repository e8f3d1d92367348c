"""Evaluation protocols (folder, NYUv2, KITTI), predictors and the evaluate command."""

from __future__ import annotations

import argparse
import json
import shutil

import numpy as np
import pytest
import torch
from helpers import DRIVE, nyu_frame, write_official_layout, write_selection

from selfdeco_lite import cli, io, metrics, predict
from selfdeco_lite import evaluate as ev
from selfdeco_lite.datasets import kitti, nyuv2


class Recorder:
    """A predictor that remembers its inputs and returns a constant offset from a known answer."""

    def __init__(self, answer=None):
        self.calls, self.answer = [], answer

    def __call__(self, rgb, sparse, K):
        self.calls.append((rgb.shape, sparse.copy(), np.array(K)))
        return np.full(sparse.shape, 5.0, np.float32) if self.answer is None else self.answer(sparse)


# ----------------------------------------------------------------------------- predictors


def test_make_predictor_sources(tmp_path, monkeypatch):
    assert ev.make_predictor(baseline="nn").describe() == "nn"
    assert ev.make_predictor(baseline="ipbasic", max_depth=10.0).describe() == "ipbasic(max_depth=10.0)"
    fn = lambda rgb, sparse, K: sparse  # noqa: E731
    assert ev.make_predictor(predictor=fn) is fn
    with pytest.raises(ValueError, match="exactly one"):
        ev.make_predictor(baseline="nn", predictor=fn)
    with pytest.raises(ValueError, match="callable"):
        ev.make_predictor(predictor=3)
    with pytest.raises(FileNotFoundError):
        ev.make_predictor(checkpoint=tmp_path / "none.pt")
    ckpt = tmp_path / "checkpoint.pt"
    ckpt.write_bytes(b"")
    with pytest.raises(ValueError, match="not a selfdeco_lite checkpoint|checkpoint"):
        ev.make_predictor(checkpoint=ckpt)  # an empty file: the loader says what is wrong
    calls = []
    monkeypatch.setattr(predict, "load_predictor", lambda path, device, size: calls.append((path, device, size))
                        or (lambda rgb, sparse, K: sparse + 1))
    p = ev.make_predictor(checkpoint=ckpt, device="cpu")
    assert p(None, np.zeros(2), None).tolist() == [1.0, 1.0] and calls == [(ckpt, "cpu", None)]
    ev.make_predictor(checkpoint=ckpt, size="train")
    assert calls[-1] == (ckpt, "cpu", "train")


def test_predict_checks_output():
    sparse = np.ones((4, 6), np.float32)
    out = ev.predict(lambda r, s, K: torch.ones(1, 1, 4, 6, dtype=torch.float64), None, sparse, None)
    assert out.shape == (4, 6) and out.dtype == np.float32
    with pytest.raises(ValueError, match="shape"):
        ev.predict(lambda r, s, K: np.ones((6, 4)), None, sparse, None)


def test_kitti_interpolate_background_by_hand():
    d = np.array([[0, 2, 0, 0, 5, 0],
                  [0, 0, 0, 0, 0, 0],
                  [7, 0, 3, 0, 0, 0]], np.float32)
    out = ev.kitti_interpolate_background(d)
    np.testing.assert_array_equal(out, [[2, 2, 2, 2, 5, 5],  # gap -> min(2, 5); ends extrapolated
                                        [2, 2, 2, 2, 3, 3],  # empty row: min of above and below
                                        [7, 3, 3, 3, 3, 3]])
    full = np.arange(1, 7, dtype=np.float32).reshape(2, 3)
    np.testing.assert_array_equal(ev.kitti_interpolate_background(full), full)
    assert (ev.kitti_interpolate_background(np.zeros((2, 2))) == 0).all()


# ----------------------------------------------------------------------------- folder protocol


def test_evaluate_folder(make_sequence):
    root = make_sequence(n=3, name="a").parent
    make_sequence(n=2, name="b")
    res = ev.evaluate_folder(root, ev.make_predictor(baseline="nn"), progress=False)
    assert res["protocol"] == "folder" and res["mean"]["n_images"] == 5
    assert [(r["sequence"], r["stem"]) for r in res["per_image"]][:2] == [("a", "000000"), ("a", "000001")]
    assert set(metrics.METRIC_KEYS) <= set(res["mean"]) and res["units"]["rmse"] == "m"
    assert res["units"]["delta1"] == "%"
    assert res["mean"]["rmse"] == pytest.approx(np.mean([r["rmse"] for r in res["per_image"]]))
    # by hand for the first frame
    f = io.read_sequence(root / "a").frame(0)
    from selfdeco_lite.baselines import nearest_fill

    want = metrics.depth_metrics(nearest_fill(f.sparse), f.gt)
    assert res["per_image"][0]["rmse"] == pytest.approx(want["rmse"])
    assert res["per_image"][0]["delta1"] == pytest.approx(100 * want["delta1"])
    lim = ev.evaluate_folder(root, ev.make_predictor(baseline="nn"), limit=2, max_depth=40.0, progress=False)
    assert lim["mean"]["n_images"] == 2 and lim["settings"]["max_depth"] == 40.0


def test_evaluate_folder_perfect_prediction(tmp_path):
    gt = np.random.default_rng(0).uniform(1, 9, (3, 10, 12)).astype(np.float32)
    io.write_sequence(tmp_path / "s", np.array([[10.0, 0, 6], [0, 10, 5], [0, 0, 1]]),
                      list(np.zeros((3, 10, 12, 3), np.uint8)), list(gt), gts=list(gt))
    res = ev.evaluate_folder(tmp_path, ev.make_predictor(baseline="nn"), progress=False)
    assert res["mean"]["rmse"] == pytest.approx(0.0, abs=1e-7) and res["mean"]["delta1"] == 100.0


def test_evaluate_folder_needs_gt(make_sequence):
    root = make_sequence(gt=False).parent
    with pytest.raises(ValueError, match="gt"):
        ev.evaluate_folder(root, ev.make_predictor(baseline="nn"))


# ----------------------------------------------------------------------------- NYUv2 protocol


@pytest.fixture
def nyu(tmp_path):
    mat = tmp_path / "nyu_depth_v2_labeled.mat"
    frames = write_official_layout(mat, n=3)
    (tmp_path / "test.txt").write_text("1 3\n")  # 1-based: images 0 and 2
    return mat, tmp_path / "test.txt", frames


def test_evaluate_nyuv2_protocol(nyu):
    mat, split, frames = nyu
    rec = Recorder()
    res = ev.evaluate_nyuv2(mat, rec, split_path=split, samples=200, seed=1, progress=False)
    assert [r["index"] for r in res["per_image"]] == [0, 2]
    assert res["settings"]["split"] == str(split) and res["units"]["rmse"] == "m"
    for shape, sparse, K in rec.calls:
        assert shape == (228, 304, 3) and sparse.shape == (228, 304)
        assert int((sparse > 0).sum()) == 200  # exactly N samples
        _, _, K_want = nyuv2.nyuv2_protocol(*nyu_frame(0), nyuv2.NYU_K)
        np.testing.assert_allclose(K, K_want)
    # constant 5 m against the protocol's gt, by hand
    _, gt, _ = nyuv2.nyuv2_protocol(*frames[2], nyuv2.NYU_K)
    assert res["per_image"][1]["mae"] == pytest.approx(np.abs(5.0 - gt).mean(), rel=1e-6)
    # same seed, same points; a subset in another order draws the same points per image
    rec2 = Recorder()
    ev.evaluate_nyuv2(mat, rec2, indices=[2], samples=200, seed=1, progress=False)
    np.testing.assert_array_equal(rec2.calls[0][1], rec.calls[1][1])
    rec3 = Recorder()
    ev.evaluate_nyuv2(mat, rec3, indices=[2], samples=200, seed=2, progress=False)
    assert not np.array_equal(rec3.calls[0][1] > 0, rec.calls[1][1] > 0)


def test_evaluate_nyuv2_cap_clamp_and_native(nyu):
    mat, _, frames = nyu
    far = Recorder(answer=lambda s: np.full(s.shape, 50.0, np.float32))
    res = ev.evaluate_nyuv2(mat, far, samples=50, size="native", max_depth=6.0, progress=False, limit=1)
    assert far.calls[0][0] == (480, 640, 3)
    gt = frames[0][1]
    inside = gt[gt <= 6.0]
    assert res["per_image"][0]["n_valid"] == inside.size  # cap on the ground truth
    assert res["per_image"][0]["mae"] == pytest.approx(np.abs(6.0 - inside).mean(), rel=1e-5)  # clamped to 6 m
    assert int((far.calls[0][1] > 6.0).sum()) == 0  # samples only from the capped gt
    assert res["settings"]["split"].startswith("all 3 images")


def test_evaluate_nyuv2_baselines(nyu):
    mat, split, _ = nyu
    for b in ("nn", "ipbasic"):
        res = ev.evaluate_nyuv2(mat, ev.make_predictor(baseline=b, max_depth=10.0), split_path=split,
                                progress=False)
        assert res["mean"]["n_images"] == 2 and 0 < res["mean"]["rmse"] < 1.0


# ----------------------------------------------------------------------------- KITTI protocol


def test_evaluate_kitti_devkit_steps(tmp_path):
    keys = [(DRIVE, 5, "image_02"), (DRIVE, 6, "image_02")]
    write_selection(tmp_path, keys)
    gts = [io.read_depth_png(tmp_path / "depth_selection" / "val_selection_cropped" / "groundtruth_depth" /
                             kitti.kitti_selection_filename(*k, "groundtruth_depth")) for k in keys]

    def answers(hole: bool):
        it = iter(gts)

        def fn(rgb, sparse, K):  # gt + 0.1 m (30 m where there is no gt); optionally column 0 missing
            gt = next(it)
            out = np.where(gt > 0, gt + 0.1, 30.0).astype(np.float32)
            if hole:
                out[:, 0] = 0.0
            return out
        return fn

    res = ev.evaluate_kitti(tmp_path, answers(hole=False), progress=False)
    assert res["units"]["rmse"] == "mm" and res["units"]["irmse"] == "1/km"
    assert [r["name"] for r in res["per_image"]] == [f"{DRIVE}_0000000005_image_02", f"{DRIVE}_0000000006_image_02"]
    # 0.1 m = 25.6/256 m; the submission format (uint16 PNG, 1/256 m) makes it 26/256 m = 101.5625 mm
    for r in res["per_image"]:
        assert r["rmse"] == pytest.approx(101.5625, rel=1e-6) and r["mae"] == pytest.approx(101.5625, rel=1e-6)
    raw = ev.evaluate_kitti(tmp_path, answers(hole=False), quantize=False, progress=False)
    assert raw["mean"]["rmse"] == pytest.approx(100.0, rel=1e-5) and raw["settings"]["quantize"] is False
    # a missing first column is filled from the first valid pixel of each row (devkit interpolateBackground)
    holes = ev.evaluate_kitti(tmp_path, answers(hole=True), quantize=False, progress=False)
    for r, gt in zip(holes["per_image"], gts):
        pred = np.where(gt > 0, gt + 0.1, 30.0).astype(np.float32)
        pred[:, 0] = pred[:, 1]
        assert r["rmse"] == pytest.approx(1000 * metrics.depth_metrics(pred, gt)["rmse"], rel=1e-5)


def test_real_kitti_frame_through_the_protocol(shared_dir, tmp_path):
    """The real frame cropped like val_selection_cropped (1216x352: 13 px left, 23 px top), both baselines."""
    src = shared_dir / "data" / "kitti_dc_sample" / "depth_completion"
    sel = tmp_path / "val_selection_cropped"
    crop = (slice(23, None), slice(13, 13 + 1216))
    io.write_rgb(sel / "image" / kitti.kitti_selection_filename(DRIVE, 5, "image_02", "image"),
                 io.read_rgb(src / "test_image.png")[crop])
    for kind, name in (("velodyne_raw", "velodyne_raw_image_02.png"),
                       ("groundtruth_depth", "groundtruth_image_02.png")):
        io.write_depth_png(sel / kind / kitti.kitti_selection_filename(DRIVE, 5, "image_02", kind),
                           io.read_depth_png(src / name)[crop])
    (sel / "intrinsics").mkdir()
    shutil.copy(src / "intrinsics.txt",
                sel / "intrinsics" / kitti.kitti_selection_filename(DRIVE, 5, "image_02", "intrinsics"))
    res = {b: ev.evaluate_kitti(tmp_path, ev.make_predictor(baseline=b), progress=False) for b in ("nn", "ipbasic")}
    print()
    print(ev.format_table(list(res.values())))
    for r in res.values():
        assert 300.0 < r["mean"]["rmse"] < 3000.0
    assert res["ipbasic"]["mean"]["rmse"] < res["nn"]["mean"]["rmse"]


# ----------------------------------------------------------------------------- CLI


def _parser() -> argparse.ArgumentParser:
    return cli.build_parser()


def test_cli_folder_json(make_sequence, tmp_path, capsys):
    root = make_sequence(n=2).parent
    out = tmp_path / "res.json"
    args = _parser().parse_args(["evaluate", str(root), "--baseline", "ipbasic", "--json", str(out), "--quiet"])
    assert args.func(args) == 0
    printed = capsys.readouterr().out
    assert "| ipbasic(max_depth=100.0) |" in printed and "rmse [m]" in printed
    res = json.loads(out.read_text())
    assert set(res) >= {"mean", "per_image", "units"} and len(res["per_image"]) == 2
    assert set(metrics.METRIC_KEYS) <= set(res["mean"])


def test_cli_nyuv2_folder_layout(nyu, capsys):
    mat, split, _ = nyu
    args = _parser().parse_args(["evaluate", str(mat.parent), "--protocol", "nyuv2", "--baseline", "nn",
                                 "--samples", "200", "--split", str(split), "--quiet"])
    assert args.func(args) == 0
    assert "nyuv2: 2 images" in capsys.readouterr().out
    args = _parser().parse_args(["evaluate", str(mat), "--protocol", "nyuv2", "--baseline", "nn", "--quiet",
                                 "--limit", "1"])
    assert args.func(args) == 0
    assert "not the official" in capsys.readouterr().err


def test_cli_checkpoint_that_is_not_one(tmp_path, capsys):
    ckpt = tmp_path / "checkpoint.pt"
    ckpt.write_bytes(b"")
    assert cli.main(["evaluate", str(tmp_path), "--checkpoint", str(ckpt)]) == cli.EXIT_ERROR
    assert "error:" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        _parser().parse_args(["evaluate", str(tmp_path), "--checkpoint", str(ckpt), "--baseline", "nn"])
    with pytest.raises(SystemExit):
        _parser().parse_args(["evaluate", str(tmp_path)])


def test_evaluate_folder_regions_match_the_per_image_region_metrics(tiny_sequence):
    seq = io.read_sequence(tiny_sequence)
    pred = Recorder()
    res = ev.evaluate_folder(tiny_sequence, pred, regions=True, far_radius=1.5, progress=False)
    plain = ev.evaluate_folder(tiny_sequence, pred, progress=False)
    assert res["regions"]["all"]["rmse"] == pytest.approx(plain["mean"]["rmse"])
    assert set(res["regions"]) == set(metrics.REGIONS) and res["settings"]["far_radius"] == 1.5
    expect = [metrics.region_metrics(np.full(f.gt.shape, 5.0), f.gt, f.sparse, 1.5) for f in seq]
    beyond = [e["beyond"]["rmse"] for e in expect if e["beyond"] is not None]
    assert res["regions"]["beyond"]["n_images"] == len(beyond)
    if beyond:
        assert res["regions"]["beyond"]["rmse"] == pytest.approx(np.mean(beyond))
    assert res["per_image"][0]["regions"]["all"]["rmse"] == pytest.approx(expect[0]["all"]["rmse"])
    table = ev.format_region_table([res, res], names=["a", "b"])
    assert "beyond the sensor" in table and table.count("\n") == 3
    with pytest.raises(ValueError, match="regions=True"):
        ev.format_region_table(plain)

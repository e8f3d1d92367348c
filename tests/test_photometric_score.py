"""The gt-free score: the photometric error of the neighbouring views warped with a predicted depth, per region."""

import json
import shutil

import numpy as np
import pytest
import torch

from selfdeco_lite import evaluate, io, metrics
from selfdeco_lite.cli import main


def _gt_predictor(root):
    """A predictor that returns the frame's gt (looked up by its sparse input)."""
    frames = []
    for seq in map(io.read_sequence, io.find_sequences(root)):
        frames += [seq.frame(i) for i in range(len(seq))]

    def predict(rgb, sparse, K):
        f = next(f for f in frames if np.array_equal(f.sparse, sparse) and np.array_equal(f.rgb, rgb))
        return np.where(f.gt > 0, f.gt, np.median(f.gt[f.gt > 0])).astype(np.float32)

    return predict


def test_gt_depth_scores_below_wrong_depths_and_the_fill(synthetic_rooms):
    gt = _gt_predictor(synthetic_rooms)
    scale = lambda s: (lambda rgb, sparse, K: s * gt(rgb, sparse, K))  # noqa: E731
    res = {name: evaluate.evaluate_photometric(synthetic_rooms, p, pose="gt", progress=False)
           for name, p in [("gt", gt), ("x1.5", scale(1.5)), ("x0.7", scale(0.7)),
                           ("nn", evaluate.make_predictor(baseline="nn"))]}
    all_ = {k: r["regions"]["all"]["photometric"] for k, r in res.items()}
    # tiny, partly textureless rooms moving little between frames: the margins are a few per cent
    assert all_["gt"] < 0.97 * min(all_["x1.5"], all_["x0.7"]), all_
    assert all_["gt"] < 0.98 * all_["nn"], all_
    r = res["gt"]
    assert r["protocol"] == "photometric" and r["settings"]["pose"] == "gt" and r["settings"]["offsets"] == [-1, 1]
    assert len(r["per_image"]) == 2 * 3  # 5 frames per room, the first and last lack a source
    for region in ("far", "beyond"):
        assert r["regions"][region] is None or r["regions"][region]["n_images"] <= len(r["per_image"])
    table = evaluate.format_photometric_table(list(res.values()), names=list(res))
    assert table.count("\n") == 1 + len(res) and "beyond the sensor" in table


def test_regions_of_one_image_by_hand():
    torch.manual_seed(0)
    h, w = 12, 16
    rgb = torch.rand(3, h, w)
    K = torch.tensor([[10.0, 0, 7.5], [0, 10.0, 5.5], [0, 0, 1]])
    sparse = np.zeros((h, w), np.float32)
    sparse[8, :] = 2.0  # one scan line: rows 0-7 lie beyond the sensor
    eye = torch.eye(4).expand(2, 4, 4)
    other = torch.rand(3, h, w)
    # an identity pose onto the target itself costs nothing anywhere; the other source never wins the minimum
    out = metrics.photometric_regions(torch.full((h, w), 3.0), rgb, torch.stack([rgb, other]), eye,
                                       torch.tensor([True, True]), K, sparse)
    assert set(out) == {"all", "far", "beyond"}
    assert all(abs(v) < 1e-5 for v in out.values()), out
    # only the other source usable: the error is its photometric error, averaged over each region
    from selfdeco_lite.losses import photometric

    out = metrics.photometric_regions(torch.full((h, w), 3.0), rgb, torch.stack([rgb, other]), eye,
                                       torch.tensor([False, True]), K, sparse)
    e = photometric(other[None], rgb[None])[0, 0]
    assert out["all"] == pytest.approx(float(e.mean()), rel=1e-5)
    assert out["beyond"] == pytest.approx(float(e[:8].mean()), rel=1e-5)
    # no usable source: no score
    out = metrics.photometric_regions(torch.full((h, w), 3.0), rgb, torch.stack([rgb, other]), eye,
                                       torch.tensor([False, False]), K, sparse)
    assert out == {"all": None, "far": None, "beyond": None}


def test_bad_depth_is_refused():
    rgb, K = torch.rand(3, 6, 8), torch.eye(3)
    src, T, ok = rgb[None], torch.eye(4)[None], torch.tensor([True])
    sparse = np.zeros((6, 8), np.float32)
    with pytest.raises(ValueError, match=r"depth: expected \(H, W\) = \(6, 8\)"):
        metrics.photometric_regions(torch.ones(6, 7), rgb, src, T, ok, K, sparse)
    with pytest.raises(ValueError, match="positive, finite"):
        metrics.photometric_regions(torch.zeros(6, 8), rgb, src, T, ok, K, sparse)


def test_cli_scores_a_folder_without_gt(synthetic_rooms, tmp_path, capsys):
    data = tmp_path / "rooms"
    shutil.copytree(synthetic_rooms, data)
    with_gt = tmp_path / "with_gt.json"
    assert main(["evaluate", str(data), "--baseline", "nn", "--photometric", "--pose", "gt", "--quiet",
                 "--json", str(with_gt)]) == 0
    both = json.loads(with_gt.read_text())
    assert both["protocol"] == "folder" and both["photometric"]["protocol"] == "photometric"
    for seq in io.find_sequences(data):
        shutil.rmtree(seq / "gt")
    no_gt = tmp_path / "no_gt.json"
    assert main(["evaluate", str(data), "--baseline", "nn", "--photometric", "--pose", "gt", "--quiet",
                 "--json", str(no_gt)]) == 0
    alone = json.loads(no_gt.read_text())
    assert alone["protocol"] == "photometric"
    assert alone["regions"] == both["photometric"]["regions"]  # the score reads no gt
    assert "no gt read" in capsys.readouterr().out
    assert main(["evaluate", str(data), "--baseline", "nn", "--photometric", "--protocol", "kitti"]) == 2
    # PnP poses were never cached for this copy: the error says how to make them
    assert main(["evaluate", str(data), "--baseline", "nn", "--photometric", "--quiet"]) == 1
    assert "poses" in capsys.readouterr().err

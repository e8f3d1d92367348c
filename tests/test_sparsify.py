"""Sparse-depth patterns read off ground truth: beam geometry, the lidar and uniform patterns, sequence and
dataset writers, the ``sparsify`` command and the patterns on the real HoloLens sequence."""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from selfdeco_lite import io
from selfdeco_lite.cli import build_parser, main
from selfdeco_lite.geometry import sample_sparse
from selfdeco_lite.sparsify import (
    SPARSIFY_FILE,
    beam_elevations,
    frame_rng,
    lidar_beam_rows,
    lidar_pattern,
    sparsify_dataset,
    sparsify_sequence,
    uniform_pattern,
)

H, W = 48, 64
K = np.array([[50.0, 0.0, 31.3], [0.0, 46.0, 22.6], [0.0, 0.0, 1.0]])  # fx != fy, off-centre principal point


def elevation_deg(u, v, K=K):
    """Elevation of pixel (u, v)'s ray, from its back-projection: atan2(-y, sqrt(x^2 + z^2)) with z = 1."""
    x, y = (np.asarray(u, float) - K[0, 2]) / K[0, 0], (np.asarray(v, float) - K[1, 2]) / K[1, 1]
    return np.degrees(np.arctan2(-y, np.hypot(x, 1.0)))


def holes(gt: np.ndarray, seed: int = 0) -> np.ndarray:
    """gt with 40 % random holes and a 10x20 block of none across the upper middle."""
    out = np.where(np.random.default_rng(seed).random(gt.shape) < 0.4, 0.0, gt).astype(np.float32)
    out[8:18, 20:40] = 0
    return out


def top_beam_row(K, hi_deg, u):
    return np.floor(K[1, 2] - K[1, 1] * np.tan(np.radians(hi_deg)) * np.sqrt(1 + ((u - K[0, 2]) / K[0, 0]) ** 2) + 0.5)


# ----------------------------------------------------------------------------- beam geometry


@pytest.mark.parametrize("step", [1, 3])
@pytest.mark.parametrize("theta", np.linspace(-40.0, 35.0, 16).tolist())
def test_beam_rows_hold_the_pixels_whose_elevation_is_the_beams(theta, step):
    u, v = lidar_beam_rows(K, (H, W), [theta], column_step=step)
    # the beam's elevation lies within the pixel's vertical extent (half a pixel's angle either side)
    assert (elevation_deg(u, v + 0.5) <= theta + 1e-9).all() and (theta <= elevation_deg(u, v - 0.5) + 1e-9).all()
    # and every sampled column whose image holds that elevation has exactly one point
    cols = np.arange(0, W, step)
    inside = (elevation_deg(cols, H - 0.5) < theta) & (theta <= elevation_deg(cols, -0.5))
    assert sorted(u.tolist()) == cols[inside].tolist()
    assert u.dtype == v.dtype == np.int64 and ((v >= 0) & (v < H)).all()


def test_beams_above_the_optical_axis_are_rows_above_cy():
    _, up = lidar_beam_rows(K, (H, W), [10.0])
    _, down = lidar_beam_rows(K, (H, W), [-10.0])
    _, level = lidar_beam_rows(K, (H, W), [0.0])
    assert len(up) and (up < K[1, 2]).all() and len(down) and (down > K[1, 2]).all()
    assert (level == np.floor(K[1, 2] + 0.5)).all() and len(level) == W


def test_beams_curve_away_from_the_horizon_towards_the_edges():
    u, v = lidar_beam_rows(K, (H, W), [-8.0])
    centre, edge = v[np.argmin(np.abs(u - K[0, 2]))], v[u == 0][0]
    assert edge > centre  # a down-looking beam sits lower at the image edge


def test_beam_elevations_are_evenly_spaced_and_inclusive():
    e = beam_elevations(16, (-31.0, -1.0))
    assert e[0] == -31.0 and e[-1] == -1.0 and np.allclose(np.diff(e), 2.0)
    assert beam_elevations(1, (-5.0, -5.0)).tolist() == [-5.0]


# ----------------------------------------------------------------------------- patterns


@pytest.mark.parametrize("kind", ["constant", "holes"])
def test_lidar_pattern_reads_gt_on_the_beams_and_nothing_above_the_top_beam(kind):
    hi = -3.0
    bu, bv = lidar_beam_rows(K, (H, W), beam_elevations(8, (-30.0, hi)), 2)
    gt = np.full((H, W), 2.5, np.float32)
    if kind == "holes":
        gt = holes(gt * np.linspace(1, 3, W, dtype=np.float32))
        gt[bv[::5], bu[::5]], gt[bv[2::5], bu[2::5]], gt[bv[3::5], bu[3::5]] = -1.0, np.nan, np.inf  # invalid
    sparse = lidar_pattern(gt, K, beams=8, elevation=(-30.0, hi), column_step=2)
    assert sparse.dtype == np.float32 and sparse.shape == (H, W) and np.isfinite(sparse).all()
    v, u = np.nonzero(sparse)
    assert len(u) > 0 and (u % 2 == 0).all()
    assert (gt[v, u] > 0).all() and (sparse[v, u] == gt[v, u]).all()
    assert (v >= top_beam_row(K, hi, u)).all()
    assert len(u) == int((np.isfinite(gt[bv, bu]) & (gt[bv, bu] > 0)).sum())  # every beam pixel with gt, once
    if kind == "constant":
        assert len(u) == len(bu)


def test_uniform_pattern_keeps_exactly_n_valid_pixels():
    gt = holes(np.random.default_rng(1).uniform(0.5, 8.0, (H, W)).astype(np.float32))
    sparse = uniform_pattern(gt, points=300, seed=4)
    nz = sparse > 0
    assert int(nz.sum()) == 300 and (gt[nz] > 0).all() and (sparse[nz] == gt[nz]).all()
    assert np.array_equal(sparse, sample_sparse(gt, 300, 4))  # the NYUv2 protocol's draw
    assert np.array_equal(sparse, uniform_pattern(gt, 300, 4))
    assert not np.array_equal(nz, uniform_pattern(gt, 300, 5) > 0)


def test_uniform_pattern_keeps_every_valid_pixel_when_there_are_fewer():
    gt = np.zeros((H, W), np.float32)
    gt[5, 7], gt[30, 60], gt[47, 0] = 1.0, 2.0, 3.0
    assert np.array_equal(uniform_pattern(gt, 500, 0), gt)
    assert not uniform_pattern(np.zeros((H, W), np.float32), 500, 0).any()


@pytest.mark.parametrize("call, name", [
    (lambda gt: lidar_pattern(gt[None], K), "gt"),
    (lambda gt: lidar_pattern(gt.astype(np.uint16), K), "gt"),
    (lambda gt: lidar_pattern(gt, K[:2]), "K"),
    (lambda gt: lidar_pattern(gt, K + np.array([[0, 0.5, 0], [0, 0, 0], [0, 0, 0]])), "K"),
    (lambda gt: lidar_pattern(gt, K * np.array([[0], [1], [1]])), "K"),
    (lambda gt: lidar_pattern(gt, np.diag([50.0, 46.0, 1.0]) + [[0, 0, 200], [0, 0, 20], [0, 0, 0]]), "K"),
    (lambda gt: lidar_pattern(gt, K, beams=0), "beams"),
    (lambda gt: lidar_pattern(gt, K, beams=2.5), "beams"),
    (lambda gt: lidar_pattern(gt, K, beams=1), "elevation"),
    (lambda gt: lidar_pattern(gt, K, elevation=(-1.0, -31.0)), "elevation"),
    (lambda gt: lidar_pattern(gt, K, elevation=(-90.0, 0.0)), "elevation"),
    (lambda gt: lidar_pattern(gt, K, elevation=(0.0, 95.0)), "elevation"),
    (lambda gt: lidar_pattern(gt, K, column_step=0), "column_step"),
    (lambda gt: lidar_beam_rows(K, (H, W), [90.0]), "elevations_deg"),
    (lambda gt: lidar_beam_rows(K, (0, W), [0.0]), "image_size"),
    (lambda gt: uniform_pattern(gt, points=0), "points"),
    (lambda gt: uniform_pattern(gt[..., None], points=5), "gt"),
])
def test_invalid_inputs_raise_naming_the_argument(call, name):
    with pytest.raises(ValueError, match=f"^{name}:"):
        call(np.ones((H, W), np.float32))


# ----------------------------------------------------------------------------- sequence folders


def _files(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def test_sparsify_sequence_copies_rgb_gt_poses_and_replaces_sparse(synthetic_rooms, tmp_path):
    src = synthetic_rooms / "seq_000"
    out = sparsify_sequence(src, tmp_path / "lidar", "lidar", beams=16, elevation=(-31.0, -1.0), column_step=2,
                            progress=False)
    for sub in ("rgb", "gt"):
        assert _files(out / sub) == _files(src / sub), sub
    for name in ("intrinsics.txt", "poses.txt"):
        assert (out / name).read_bytes() == (src / name).read_bytes(), name
    a, b = io.read_sequence(src), io.read_sequence(out)
    assert b.stems == a.stems and b.has_gt and np.array_equal(b.poses, a.poses)
    counts = []
    for fa, fb in zip(a, b):
        nz = fb.sparse > 0
        assert nz.any() and (fb.gt[nz] > 0).all() and (fb.sparse[nz] == fb.gt[nz]).all()
        assert np.array_equal(fb.sparse, lidar_pattern(fa.gt, a.K, 16, (-31.0, -1.0), 2))
        assert not np.array_equal(fb.sparse, fa.sparse)
        counts.append(int(nz.sum()))
    info = json.loads((out / SPARSIFY_FILE).read_text())
    assert info["pattern"] == "lidar" and info["frames"] == len(a) and info["points"] == counts
    assert info["params"]["beams"] == 16 and info["params"]["elevation_deg"] == [-31.0, -1.0]
    assert info["params"]["column_step"] == 2 and len(info["params"]["beam_elevations_deg"]) == 16
    assert info["points_per_frame"]["mean"] == pytest.approx(np.mean(counts))


def test_uniform_sequence_is_reproducible_and_independent_of_the_frames_written(synthetic_rooms, tmp_path):
    src = synthetic_rooms / "seq_000"
    kw = dict(points=200, progress=False)
    full = sparsify_sequence(src, tmp_path / "a", "uniform", seed=7, **kw)
    again = sparsify_sequence(src, tmp_path / "b", "uniform", seed=7, **kw)
    other = sparsify_sequence(src, tmp_path / "c", "uniform", seed=8, **kw)
    part = sparsify_sequence(src, tmp_path / "d", "uniform", seed=7, frames=[3, 1], **kw)
    assert _files(full / "sparse") == _files(again / "sparse")
    assert all(x != y for x, y in zip(_files(full / "sparse").values(), _files(other / "sparse").values()))
    sub = _files(full / "sparse")
    assert _files(part / "sparse") == {k: sub[k] for k in ("000001.png", "000003.png")}
    for f in io.read_sequence(full):
        assert int((f.sparse > 0).sum()) == 200
    a, p = io.read_sequence(src), io.read_sequence(part)
    assert p.stems == ["000001", "000003"] and np.array_equal(p.poses, a.poses[[1, 3]])
    assert np.array_equal(p.timestamps, a.timestamps[[1, 3]])
    assert json.loads((part / SPARSIFY_FILE).read_text())["source_frames"] == [1, 3]


def test_frame_rng_depends_on_seed_index_and_key_only():
    draw = lambda *a: frame_rng(*a).integers(0, 2**31, 4).tolist()
    assert draw(0, 3) == draw(0, 3) == np.random.default_rng([0, 3]).integers(0, 2**31, 4).tolist()
    assert len({str(draw(0, 3)), str(draw(1, 3)), str(draw(0, 4)), str(draw(0, 3, "seq_001"))}) == 4


def test_sparsify_sequence_refuses_bad_sources_and_outputs(synthetic_rooms, make_sequence, tmp_path):
    src = synthetic_rooms / "seq_000"
    with pytest.raises(FileNotFoundError, match="gt/"):
        sparsify_sequence(make_sequence(gt=False, name="nogt"), tmp_path / "x", progress=False)
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "note.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="not empty"):
        sparsify_sequence(src, busy, progress=False)
    assert [p.name for p in busy.iterdir()] == ["note.txt"]
    with pytest.raises(ValueError, match="overlaps"):
        sparsify_sequence(src, src, progress=False, overwrite=True)
    with pytest.raises(ValueError, match="overlaps"):
        sparsify_sequence(src, src / "lidar", progress=False)
    with pytest.raises(ValueError, match="^pattern:"):
        sparsify_sequence(src, tmp_path / "y", "grid", progress=False)
    with pytest.raises(ValueError, match="^frames:"):
        sparsify_sequence(src, tmp_path / "y", frames=[5], progress=False)
    assert not (tmp_path / "y").exists()


def test_overwrite_leaves_no_stale_frames(synthetic_rooms, tmp_path):
    src = synthetic_rooms / "seq_000"
    out = sparsify_sequence(src, tmp_path / "o", progress=False)
    sparsify_sequence(src, out, frames=[0, 2], overwrite=True, progress=False)
    seq = io.read_sequence(out)
    assert seq.stems == ["000000", "000002"] and len(seq.poses) == 2
    assert sorted(p.name for p in (out / "rgb").iterdir()) == ["000000.png", "000002.png"]


def test_sparsify_dataset_keeps_the_layout_and_draws_per_sequence(synthetic_rooms, tmp_path):
    outs = sparsify_dataset(synthetic_rooms, tmp_path / "u", "uniform", points=150, progress=False)
    assert [p.relative_to(tmp_path / "u").as_posix() for p in outs] == ["seq_000", "seq_001"]
    a, b = (io.read_sequence(p).frame(0).sparse > 0 for p in outs)
    assert a.sum() == b.sum() == 150 and not np.array_equal(a, b)  # dense gt in both: different pixels
    assert json.loads((outs[1] / SPARSIFY_FILE).read_text())["params"]["sequence_key"] == "seq_001"
    single = sparsify_dataset(synthetic_rooms / "seq_000", tmp_path / "one", progress=False)
    assert single == [tmp_path / "one"] and io.read_sequence(single[0]).has_gt


def test_sparsify_dataset_checks_every_source_before_writing(synthetic_rooms, make_sequence, tmp_path):
    make_sequence(gt=False, name="root/b_nogt")
    shutil.copytree(synthetic_rooms / "seq_000", tmp_path / "root" / "a")
    with pytest.raises(FileNotFoundError, match="b_nogt"):
        sparsify_dataset(tmp_path / "root", tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()
    with pytest.raises(ValueError, match="overlaps"):
        sparsify_dataset(tmp_path / "root", tmp_path / "root" / "out", progress=False)


# ----------------------------------------------------------------------------- command line


def test_cli_sparsify_writes_the_folder(synthetic_rooms, tmp_path, capsys):
    out = tmp_path / "cli"
    assert main(["sparsify", str(synthetic_rooms), str(out), "--pattern", "lidar", "--beams", "16",
                 "--elevation=-31:-1", "--column-step", "2", "--quiet"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 2 and all("5 frames" in s and "points per frame" in s for s in lines)
    info = json.loads((out / "seq_001" / SPARSIFY_FILE).read_text())
    assert info["params"]["elevation_deg"] == [-31.0, -1.0] and info["params"]["beams"] == 16
    assert main(["sparsify", str(synthetic_rooms / "seq_000"), str(tmp_path / "u"), "--pattern", "uniform",
                 "--points", "100", "--seed", "3", "--quiet"]) == 0
    assert all(int((f.sparse > 0).sum()) == 100 for f in io.read_sequence(tmp_path / "u"))
    assert main(["sparsify", str(synthetic_rooms), str(out), "--quiet"]) == 1  # exists, no --overwrite
    err = capsys.readouterr().err
    assert err.startswith("error:") and "--overwrite" in err and len(err.strip().splitlines()) == 1
    assert main(["sparsify", str(synthetic_rooms), str(out), "--overwrite", "--quiet"]) == 0


@pytest.mark.parametrize("args", [["--elevation=-31"], ["--elevation=a:b"], ["--elevation=-1:-31"],
                                  ["--elevation=-95:0"], ["--elevation", "-31:-1"], ["--pattern", "grid"]])
def test_cli_sparsify_rejects_bad_arguments(synthetic_rooms, tmp_path, capsys, args):
    with pytest.raises(SystemExit) as e:
        main(["sparsify", str(synthetic_rooms), str(tmp_path / "x"), *args])
    assert e.value.code == 2 and capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_cli_sparsify_help_documents_every_flag(capsys):
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    with pytest.raises(SystemExit) as e:
        main(["sparsify", "--help"])
    text = capsys.readouterr().out
    assert e.value.code == 0 and "LO:HI" in text
    for action in sub.choices["sparsify"]._actions:
        assert all(flag in text for flag in action.option_strings) and action.help


# ----------------------------------------------------------------------------- real data


def test_lidar_pattern_on_the_hololens_sequence(shared_dir):
    root = shared_dir / "data" / "real_indoor" / "hololens_train"
    if not root.is_dir():
        pytest.skip(f"real-data test: {root} is absent")
    seq = io.read_sequence(root)
    fy, cy = seq.K[1, 1], seq.K[1, 2]
    for i in range(3):
        sparse = lidar_pattern(seq.frame(i).gt, seq.K, beams=16, elevation=(-31.0, -1.0), column_step=2)
        v, u = np.nonzero(sparse)
        assert 300 <= len(v) <= 16 * seq.image_size[1] // 2
        # elevation <= -1 degree: at least fy tan(1 deg) below cy in every column (minus the rounding)
        assert (v > cy).all() and (v >= cy + fy * np.tan(np.radians(1.0)) - 0.5).all()


def test_docstring_examples():
    import doctest

    from selfdeco_lite import sparsify

    result = doctest.testmod(sparsify)
    assert result.attempted >= 1 and result.failed == 0

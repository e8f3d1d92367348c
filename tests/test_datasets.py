"""NYUv2 and KITTI readers on fixtures written in exactly the official formats."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
from helpers import (
    DRIVE,
    mat5_bytes,
    nyu_frame,
    write_h5,
    write_kitti_drive,
    write_official_layout,
    write_selection,
)

from selfdeco_lite import io
from selfdeco_lite.datasets import kitti, mat5, nyuv2
from selfdeco_lite.geometry import crop_intrinsics, resize_intrinsics

H, W = 480, 640


@pytest.fixture
def nyu_mat(tmp_path) -> tuple[Path, list]:
    p = tmp_path / "nyu_depth_v2_labeled.mat"
    return p, write_official_layout(p)


def test_read_nyuv2_labeled_undoes_matlab_axes(nyu_mat):
    path, frames = nyu_mat
    with h5py.File(path) as f:
        assert f["images"].shape == (3, 3, W, H) and f["depths"].shape == (3, W, H)
    out = list(nyuv2.read_nyuv2_labeled(path))
    assert [o["index"] for o in out] == [0, 1, 2]
    for o, (rgb, depth) in zip(out, frames):
        assert o["rgb"].shape == (H, W, 3) and o["rgb"].dtype == np.uint8
        assert o["depth"].shape == (H, W) and o["depth"].dtype == np.float32
        np.testing.assert_array_equal(o["rgb"], rgb)
        np.testing.assert_array_equal(o["depth"], depth)
    # the classic bug -- reshaping instead of transposing -- gives a different image
    with h5py.File(path) as f:
        naive = np.asarray(f["images"][0]).reshape(H, W, 3)
    assert not np.array_equal(naive, frames[0][0])


def test_read_nyuv2_labeled_indices_and_errors(nyu_mat, tmp_path):
    path, frames = nyu_mat
    out = list(nyuv2.read_nyuv2_labeled(path, indices=[2, 0]))
    assert [o["index"] for o in out] == [2, 0]
    np.testing.assert_array_equal(out[0]["depth"], frames[2][1])
    assert nyuv2.nyuv2_labeled_count(path) == 3
    with pytest.raises(IndexError, match="0-based"):
        list(nyuv2.read_nyuv2_labeled(path, indices=[3]))
    with pytest.raises(FileNotFoundError):
        list(nyuv2.read_nyuv2_labeled(tmp_path / "missing.mat"))
    v5 = tmp_path / "v5.mat"
    v5.write_bytes(mat5_bytes({"x": (np.ones((1, 1)), 9)}))
    with pytest.raises(ValueError, match="v5"):
        list(nyuv2.read_nyuv2_labeled(v5))
    wrong = tmp_path / "wrong.mat"
    with h5py.File(wrong, "w") as f:
        f["images"] = np.zeros((2, H, W, 3), np.uint8)
        f["depths"] = np.zeros((2, W, H), np.float32)
    with pytest.raises(ValueError, match="MATLAB writes"):
        list(nyuv2.read_nyuv2_labeled(wrong))


def test_float64_depths_are_read_as_float32(tmp_path):
    p = tmp_path / "d64.mat"
    frames = write_official_layout(p, n=1, depth_dtype=np.float64)
    (o,) = nyuv2.read_nyuv2_labeled(p)
    assert o["depth"].dtype == np.float32
    np.testing.assert_allclose(o["depth"], frames[0][1], rtol=1e-6)


def test_write_nyuv2_labeled_matches_the_official_layout(tmp_path):
    frames = [nyu_frame(i) for i in range(2)]
    p = nyuv2.write_nyuv2_labeled(tmp_path / "tiny.mat", [f[0] for f in frames], [f[1] for f in frames])
    head = p.read_bytes()[:128]
    assert head.startswith(b"MATLAB 7.3 MAT-file") and head[126:128] == b"IM"
    with h5py.File(p) as f:
        np.testing.assert_array_equal(f["images"][1], frames[1][0].transpose(2, 1, 0))
        np.testing.assert_array_equal(f["depths"][0], frames[0][1].T)
    out = list(nyuv2.read_nyuv2_labeled(p))
    np.testing.assert_array_equal(out[1]["rgb"], frames[1][0])


# ----------------------------------------------------------------------------- MATLAB v5, written byte by byte

@pytest.mark.parametrize("compress", [False, True])
@pytest.mark.parametrize("endian", ["<", ">"])
def test_read_mat5_numeric_arrays(tmp_path, compress, endian):
    m = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.5]])  # column-major on disk: 1 4 2 5 3 6.5
    test_idx = np.array([[3], [1], [300], [7]], dtype=float)  # double class stored compactly as uint16
    p = tmp_path / "v.mat"
    p.write_bytes(mat5_bytes({"M": (m, "double"), "note": ("hi there", "char"), "testNdxs": (test_idx, "uint16"),
                         "s": (np.array([[-2]]), "int32")}, compress=compress, e=endian))
    got = mat5.read_mat5(p)
    assert sorted(got) == ["M", "s", "testNdxs"]  # the char array is skipped
    np.testing.assert_array_equal(got["M"], m)
    assert got["testNdxs"].dtype == np.float64 and got["testNdxs"].shape == (4, 1)
    np.testing.assert_array_equal(got["testNdxs"], test_idx)
    assert got["s"].shape == (1, 1) and got["s"][0, 0] == -2.0


def test_read_mat5_rejects_other_files(tmp_path):
    p = tmp_path / "x.mat"
    p.write_bytes(b"not a mat file".ljust(200, b"\0"))
    with pytest.raises(ValueError, match="not a MATLAB v5"):
        mat5.read_mat5(p)
    h = tmp_path / "h.mat"
    with h5py.File(h, "w") as f:
        f["a"] = np.zeros(3)
    with pytest.raises(ValueError, match="h5py"):
        mat5.read_mat5(h)
    t = tmp_path / "t.mat"
    t.write_bytes(mat5_bytes({"M": (np.arange(20.0), "double")})[:-16])
    with pytest.raises(ValueError, match="truncated"):
        mat5.read_mat5(t)


def test_read_nyuv2_split_mat_and_text(tmp_path):
    test_1b = np.array([[2], [5], [1]], dtype=float)
    train_1b = np.array([[3], [4]], dtype=float)
    p = tmp_path / "splits.mat"
    p.write_bytes(mat5_bytes({"trainNdxs": (train_1b, "uint8"), "testNdxs": (test_1b, "uint8")}, compress=True))
    s = nyuv2.read_nyuv2_split(p)
    np.testing.assert_array_equal(s["test"], [1, 4, 0])  # 1-based -> 0-based
    np.testing.assert_array_equal(s["train"], [2, 3])
    t = tmp_path / "test.txt"
    t.write_text("# NYUv2 test indices, 1-based\n2 5\n1\n")
    np.testing.assert_array_equal(nyuv2.read_nyuv2_split(t)["test"], [1, 4, 0])
    for bad in ("0 1", "1.5", "2 2", "a b"):
        t.write_text(bad)
        with pytest.raises(ValueError):
            nyuv2.read_nyuv2_split(t)
    p.write_bytes(mat5_bytes({"trainNdxs": (train_1b, "uint8")}))
    with pytest.raises(ValueError, match="testNdxs"):
        nyuv2.read_nyuv2_split(p)


# ----------------------------------------------------------------------------- NYUv2 protocol


def test_nyuv2_protocol_crop_geometry():
    rgb, _ = nyu_frame(0)
    r, c = np.mgrid[:H, :W]
    depth = (1000.0 * r + c).astype(np.float32) / 1000.0  # encodes the source pixel
    rgb2, d2, K2 = nyuv2.nyuv2_protocol(rgb, depth, nyuv2.NYU_K, size="crop")
    assert rgb2.shape == (228, 304, 3) and d2.shape == (228, 304)
    # nearest resize picks source pixel 2x; the crop starts 6 rows / 8 columns in
    y, x = np.mgrid[:228, :304]
    np.testing.assert_allclose(d2, depth[2 * (y + 6), 2 * (x + 8)])
    fx, fy, cx, cy = nyuv2.NYU_K[0, 0], nyuv2.NYU_K[1, 1], nyuv2.NYU_K[0, 2], nyuv2.NYU_K[1, 2]
    np.testing.assert_allclose(K2, [[fx / 2, 0, (cx + 0.5) / 2 - 0.5 - 8],
                                    [0, fy / 2, (cy + 0.5) / 2 - 0.5 - 6],
                                    [0, 0, 1]])
    np.testing.assert_allclose(K2, crop_intrinsics(resize_intrinsics(nyuv2.NYU_K, (H, W), (240, 320)), 6, 8))
    # colour is a 2x2 box average
    np.testing.assert_allclose(rgb2[0, 0], rgb[12:14, 16:18].reshape(4, 3).mean(0), atol=1)
    rgb3, d3, K3 = nyuv2.nyuv2_protocol(rgb, depth, size="native")
    np.testing.assert_array_equal(d3, depth)
    np.testing.assert_array_equal(K3, nyuv2.NYU_K)
    with pytest.raises(ValueError, match="size"):
        nyuv2.nyuv2_protocol(rgb, depth, size="eigen")


def test_sampler_exact_count_and_seeding():
    _, depth = nyu_frame(0)
    from selfdeco_lite.geometry import sample_sparse

    a = sample_sparse(depth, 500, nyuv2.nyuv2_sample_seed(0, 7))
    b = sample_sparse(depth, 500, nyuv2.nyuv2_sample_seed(0, 7))
    c = sample_sparse(depth, 500, nyuv2.nyuv2_sample_seed(0, 8))
    assert int((a > 0).sum()) == 500
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a > 0, c > 0)
    np.testing.assert_array_equal(a[a > 0], depth[a > 0])


# ----------------------------------------------------------------------------- sparse-to-dense HDF5


def test_convert_nyuv2_h5(tmp_path):
    src = tmp_path / "nyudepthv2"
    frames = {name: [nyu_frame(i + k) for i in range(3)] for k, name in enumerate(["kitchen_0001a", "office_0002"])}
    for name, fr in frames.items():
        for i, (rgb, depth) in zip((2, 10, 1), fr):  # file names sort naturally as 1, 2, 10
            write_h5(src / "train" / name / f"{i}.h5", rgb, depth)
    out = tmp_path / "seq"
    import inspect

    assert inspect.signature(nyuv2.convert_nyuv2_h5).parameters["size"].default == "crop"  # the evaluation geometry
    paths = nyuv2.convert_nyuv2_h5(src, out, samples=200, seed=3, size="native", progress=False)
    assert [p.name for p in paths] == ["kitchen_0001a", "office_0002"]
    seq = io.read_sequence(paths[0])
    assert len(seq) == 3 and seq.image_size == (H, W) and seq.poses is None
    np.testing.assert_allclose(seq.K, nyuv2.NYU_K)
    order = [2, 0, 1]  # files 1.h5, 2.h5, 10.h5 hold frames 2, 0, 1
    for j, f in enumerate(seq):
        rgb, depth = frames["kitchen_0001a"][order[j]]
        np.testing.assert_array_equal(f.rgb, rgb)
        assert int((f.sparse > 0).sum()) == 200
        np.testing.assert_allclose(f.gt, depth, atol=1 / 512)
    meta = json.loads((paths[0] / "source.json").read_text())
    assert meta["files"] == ["1.h5", "2.h5", "10.h5"] and meta["settings"]["samples"] == 200
    stamp = (paths[0] / "rgb" / "000000.png").stat().st_mtime_ns
    assert nyuv2.convert_nyuv2_h5(src, out, samples=200, seed=3, size="native", progress=False) == paths  # resumable
    assert (paths[0] / "rgb" / "000000.png").stat().st_mtime_ns == stamp
    assert nyuv2.read_nyuv2_h5(src / "train" / "office_0002" / "2.h5")["rgb"].shape == (H, W, 3)
    with pytest.raises(FileNotFoundError, match="val"):
        nyuv2.convert_nyuv2_h5(src, out, split="val")


# ----------------------------------------------------------------------------- KITTI val_selection_cropped

def test_official_selection_names():
    assert kitti.kitti_selection_filename(DRIVE, 5, "image_02", "image") == \
        "2011_09_26_drive_0002_sync_image_0000000005_image_02.png"
    assert kitti.kitti_selection_filename(DRIVE, 5, "image_02", "velodyne_raw") == \
        "2011_09_26_drive_0002_sync_velodyne_raw_0000000005_image_02.png"
    assert kitti.kitti_selection_filename(DRIVE, 5, "image_02", "groundtruth_depth") == \
        "2011_09_26_drive_0002_sync_groundtruth_depth_0000000005_image_02.png"
    assert kitti.kitti_selection_filename(DRIVE, 5, "image_02", "intrinsics") == \
        "2011_09_26_drive_0002_sync_image_0000000005_image_02.txt"


def test_list_and_read_kitti_val_selection(tmp_path):
    keys = [(DRIVE, 5, "image_03"), (DRIVE, 5, "image_02"), ("2011_10_03_drive_0047_sync", 761, "image_02")]
    truth = write_selection(tmp_path, keys)
    frames = kitti.list_kitti_val_selection(tmp_path)  # found below depth_selection/
    assert [f.name for f in frames] == ["2011_09_26_drive_0002_sync_0000000005_image_02",
                                        "2011_09_26_drive_0002_sync_0000000005_image_03",
                                        "2011_10_03_drive_0047_sync_0000000761_image_02"]
    for f in frames:
        got, want = kitti.read_kitti_selection_frame(f), truth[(f.drive, f.frame, f.camera)]
        np.testing.assert_array_equal(got["rgb"], want["rgb"])
        np.testing.assert_allclose(got["gt"], want["gt"], atol=1 / 512)
        np.testing.assert_allclose(got["sparse"], want["sparse"], atol=1 / 512)
        np.testing.assert_allclose(got["K"], want["K"], atol=1e-6)
    sel = kitti.find_kitti_val_selection(tmp_path)
    assert kitti.list_kitti_val_selection(sel) == frames
    (sel / "intrinsics" / kitti.kitti_selection_filename(DRIVE, 5, "image_03", "intrinsics")).unlink()
    with pytest.raises(ValueError, match="image_03 has no \\['intrinsics'\\]"):
        kitti.list_kitti_val_selection(tmp_path)
    (sel / "image" / "0000000005.png").write_bytes(b"")
    with pytest.raises(ValueError, match="official"):
        kitti.list_kitti_val_selection(tmp_path)
    with pytest.raises(FileNotFoundError, match="val_selection_cropped"):
        kitti.find_kitti_val_selection(tmp_path / "depth_selection" / "image")


# ----------------------------------------------------------------------------- KITTI raw drives -> sequences


def test_convert_kitti_drive_splits_on_gaps(tmp_path):
    raw, dep, truth = write_kitti_drive(tmp_path, ids_depth=[5, 6, 7, 9, 10], ids_rgb=range(16))
    assert kitti.list_kitti_dc_drives(dep) == {DRIVE: "train"}
    paths = kitti.convert_kitti_drive(raw, dep, DRIVE, tmp_path / "seq", progress=False)
    assert [p.name for p in paths] == [f"{DRIVE}_image_02", f"{DRIVE}_image_02_part1"]
    seq = io.read_sequence(paths[0])
    np.testing.assert_allclose(seq.K, [[20, 0, 7.5], [0, 21, 5.5], [0, 0, 1]])
    assert len(seq) == 3 and json.loads((paths[0] / "source.json").read_text())["frames"] == [5, 6, 7]
    for f, i in zip(seq, [5, 6, 7]):
        np.testing.assert_array_equal(f.rgb, truth[i]["rgb"])
        np.testing.assert_allclose(f.sparse, truth[i]["sparse"], atol=1 / 512)
        np.testing.assert_allclose(f.gt, truth[i]["gt"], atol=1 / 512)
    assert json.loads((paths[1] / "source.json").read_text())["frames"] == [9, 10]


def test_convert_kitti_drive_errors(tmp_path):
    raw, dep, _ = write_kitti_drive(tmp_path, ids_depth=[5, 6], ids_rgb=[5])
    with pytest.raises(FileNotFoundError, match="0000000006.png"):
        kitti.convert_kitti_drive(raw, dep, DRIVE, tmp_path / "seq")
    with pytest.raises(FileNotFoundError, match="neither train"):
        kitti.convert_kitti_drive(raw, dep, "2011_09_26_drive_0099_sync", tmp_path / "seq")
    with pytest.raises(FileNotFoundError, match="proj_depth"):
        kitti.list_kitti_dc_drives(tmp_path / "nothing")

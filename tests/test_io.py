"""I/O: depth PNG codec, RGB images, intrinsics and TUM pose files, sequence folders, KITTI raw readers."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest
import torch
from helpers import tiny_frames, tiny_K, tiny_poses

from selfdeco_lite import geometry, io
from selfdeco_lite.datasets import kitti

# ----------------------------------------------------------------------------- depth PNG


def test_depth_png_round_trip_exact_on_the_1_256_grid(tmp_path):
    rng = np.random.default_rng(0)
    d = rng.integers(0, 65536, size=(7, 9)).astype(np.float64) / 256.0
    d[0, 0], d[0, 1] = 0.0, io.MAX_DEPTH_PNG
    io.write_depth_png(tmp_path / "d.png", d)
    raw = cv2.imread(str(tmp_path / "d.png"), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.shape == (7, 9)
    np.testing.assert_array_equal(raw, np.round(d * 256).astype(np.uint16))
    back = io.read_depth_png(tmp_path / "d.png")
    assert back.dtype == np.float32 and back.shape == (7, 9)
    np.testing.assert_array_equal(back, d.astype(np.float32))
    assert back[0, 0] == 0 and back[0, 1] == pytest.approx(255.996, abs=1e-3)


def test_depth_png_rounds_to_nearest_1_256(tmp_path):
    d = np.array([[1.0 + 0.3 / 256, 1.0 + 0.7 / 256, 2.0 - 0.49 / 256, 0.6 / 256]])
    io.write_depth_png(tmp_path / "d.png", d)
    back = io.read_depth_png(tmp_path / "d.png")
    np.testing.assert_array_equal(back, np.array([[1.0, 1.0 + 1 / 256, 2.0, 1 / 256]], dtype=np.float32))
    rng = np.random.default_rng(1)
    d = rng.uniform(0, 100, size=(20, 20))
    io.write_depth_png(tmp_path / "r.png", d)
    assert np.abs(io.read_depth_png(tmp_path / "r.png") - d).max() <= 0.5 / 256 + 1e-6


@pytest.mark.parametrize(
    ("depth", "match"),
    [
        (np.full((2, 2), 256.0), r"exceeds 255\.99\d* m"),
        (np.array([[1.0, 255.999]]), r"exceeds 255\.99\d* m"),
        (np.array([[1.0, -0.01]]), "negative values"),
        (np.array([[1.0, 0.4 / 256]]), r"1 positive value\(s\) up to 0\.00195 m .* stored as 0 = 'no measurement'"),
        (np.array([[1.0, 1 / 512]], np.float32), r"1 positive value\(s\) up to 0\.00195 m"),  # rounds half to 0
        (np.array([[1.0, np.nan]]), "NaN or inf"),
        (np.array([[np.inf, 1.0]]), "NaN or inf"),
        (np.ones((2, 2, 1)), r"depth: expected an \(H, W\) array in metres"),
    ],
)
def test_write_depth_png_rejects_bad_depth_and_writes_nothing(tmp_path, depth, match):
    with pytest.raises(ValueError, match=match):
        io.write_depth_png(tmp_path / "d.png", depth)
    assert list(tmp_path.iterdir()) == []


def test_read_depth_png_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="depth PNG not found"):
        io.read_depth_png(tmp_path / "missing.png")
    cv2.imwrite(str(tmp_path / "u8.png"), np.zeros((4, 4), np.uint8))
    with pytest.raises(ValueError, match=r"expected a single-channel uint16 depth PNG .* got dtype uint8"):
        io.read_depth_png(tmp_path / "u8.png")
    cv2.imwrite(str(tmp_path / "rgb16.png"), np.zeros((4, 4, 3), np.uint16))
    with pytest.raises(ValueError, match=r"single-channel uint16 .* shape \(4, 4, 3\)"):
        io.read_depth_png(tmp_path / "rgb16.png")
    (tmp_path / "bad.png").write_bytes(b"\x89PNG\r\n\x1a\n this is not a png")
    with pytest.raises(ValueError, match="could not read depth PNG"):
        io.read_depth_png(tmp_path / "bad.png")


# ----------------------------------------------------------------------------- RGB


def test_rgb_round_trip_keeps_channel_order(tmp_path):
    rgb = tiny_frames(1, 5, 6)["rgb"][0]
    rgb[0, 0] = [255, 0, 0]  # pure red
    io.write_rgb(tmp_path / "a.png", rgb)
    assert cv2.imread(str(tmp_path / "a.png"))[0, 0].tolist() == [0, 0, 255]  # BGR on disk
    back = io.read_rgb(tmp_path / "a.png")
    assert back.dtype == np.uint8
    np.testing.assert_array_equal(back, rgb)


def test_read_rgb_grey_and_rgba(tmp_path):
    cv2.imwrite(str(tmp_path / "g.png"), np.full((3, 4), 77, np.uint8))
    assert io.read_rgb(tmp_path / "g.png").shape == (3, 4, 3)
    assert (io.read_rgb(tmp_path / "g.png") == 77).all()
    bgra = np.zeros((3, 4, 4), np.uint8)
    bgra[..., 0], bgra[..., 3] = 200, 255  # blue, opaque
    cv2.imwrite(str(tmp_path / "a.png"), bgra)
    assert io.read_rgb(tmp_path / "a.png")[0, 0].tolist() == [0, 0, 200]


def test_read_rgb_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="image not found"):
        io.read_rgb(tmp_path / "missing.png")
    (tmp_path / "bad.png").write_bytes(b"garbage")
    with pytest.raises(ValueError, match=r"could not read image \(corrupt or not an image\)"):
        io.read_rgb(tmp_path / "bad.png")
    cv2.imwrite(str(tmp_path / "d16.png"), np.zeros((3, 3, 3), np.uint16))
    with pytest.raises(ValueError, match="expected an 8-bit colour image, got dtype uint16"):
        io.read_rgb(tmp_path / "d16.png")


@pytest.mark.parametrize("bad", [np.zeros((4, 4), np.uint8), np.zeros((4, 4, 3), np.float32),
                                 np.zeros((4, 4, 4), np.uint8)])
def test_write_rgb_errors(tmp_path, bad):
    with pytest.raises(ValueError, match=r"rgb: expected an \(H, W, 3\) uint8 RGB image"):
        io.write_rgb(tmp_path / "x.png", bad)


# ----------------------------------------------------------------------------- intrinsics


def test_intrinsics_round_trip(tmp_path):
    K = np.array([[721.5377, 0.0, 609.5593], [0.0, 721.5377, 172.854], [0.0, 0.0, 1.0]])
    io.write_intrinsics(tmp_path / "K.txt", K)
    assert len((tmp_path / "K.txt").read_text().strip().splitlines()) == 3
    back = io.read_intrinsics(tmp_path / "K.txt", image_size=(375, 1242))
    assert back.dtype == np.float64
    np.testing.assert_array_equal(back, K)
    rng = np.random.default_rng(0)
    K2 = np.array([[rng.uniform(50, 900), 0.0, rng.uniform(0, 100)],
                   [0.0, rng.uniform(50, 900), rng.uniform(0, 100)],
                   [0, 0, 1]])
    io.write_intrinsics(tmp_path / "K2.txt", K2)
    np.testing.assert_allclose(io.read_intrinsics(tmp_path / "K2.txt"), K2, rtol=1e-9)


def test_read_intrinsics_any_layout(tmp_path):
    (tmp_path / "K.txt").write_text("721.5377 0 596.5593 0 721.5377 149.854 0 0 1\n")
    K = io.read_intrinsics(tmp_path / "K.txt")
    assert K[0, 2] == 596.5593 and K[1, 1] == 721.5377


@pytest.mark.parametrize(
    ("text", "size", "match"),
    [
        ("100 0 50 0 80 40 0 0", None, "expected 9 numbers .* found 8"),
        ("100 0 50 0 80 40 0 0 1 0", None, "expected 9 numbers .* found 10"),
        ("100 0 50 0 80 40 0 0 one", None, "intrinsics must be 9 numbers"),
        ("100 0 50 0 80 40 0 0 2", None, "not a pinhole matrix"),
        ("100 0 50 0 80 40 0 1 1", None, "not a pinhole matrix"),
        ("0 0 50 0 80 40 0 0 1", None, "focal lengths must be positive"),
        ("100 0 50 0 -80 40 0 0 1", None, "focal lengths must be positive"),
        ("nan 0 50 0 80 40 0 0 1", None, "NaN or inf"),
        ("100 0 50 0 80 40 0 0 1", (40, 30), r"principal point .* outside a 30x40 image"),
    ],
)
def test_read_intrinsics_errors(tmp_path, text, size, match):
    (tmp_path / "K.txt").write_text(text)
    with pytest.raises(ValueError, match=match):
        io.read_intrinsics(tmp_path / "K.txt", image_size=size)


def test_intrinsics_file_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="intrinsics file not found"):
        io.read_intrinsics(tmp_path / "missing.txt")
    with pytest.raises(ValueError, match="focal lengths must be positive"):
        io.write_intrinsics(tmp_path / "K.txt", np.diag([-1.0, 1.0, 1.0]))
    assert not (tmp_path / "K.txt").exists()


# ----------------------------------------------------------------------------- TUM poses


def test_tum_round_trip(tmp_path):
    P = tiny_poses(6, seed=2)
    ts = np.linspace(1.3e9, 1.3e9 + 0.5, 6)
    io.write_tum_poses(tmp_path / "p.txt", P, ts)
    ts2, P2 = io.read_tum_poses(tmp_path / "p.txt")
    np.testing.assert_allclose(P2, P, atol=1e-8)
    np.testing.assert_allclose(ts2, ts, atol=1e-6)
    lines = [ln for ln in (tmp_path / "p.txt").read_text().splitlines() if not ln.startswith("#")]
    rows = np.array([ln.split() for ln in lines], dtype=np.float64)
    assert rows.shape == (6, 8)
    assert (rows[:, 7] >= 0).all()  # qw >= 0 on disk
    np.testing.assert_allclose(np.linalg.norm(rows[:, 4:], axis=1), 1.0, atol=1e-8)
    np.testing.assert_allclose(rows[:, 1:4], P[:, :3, 3], atol=1e-8)


def test_tum_default_timestamps(tmp_path):
    io.write_tum_poses(tmp_path / "p.txt", tiny_poses(3))
    assert io.read_tum_poses(tmp_path / "p.txt")[0].tolist() == [0.0, 1.0, 2.0]


def test_read_tum_hand_written_file(tmp_path):
    s = np.sqrt(0.5)
    (tmp_path / "p.txt").write_text(
        "# comment line\n\n"
        f"0.5 1 2 3 0 0 {s} {s}\n"  # +90 deg about z
        f"  0.6 0 0 0 0 0 {-s} {-s}  \n"  # the same rotation, negated quaternion
        "0.7 0 0 0 0 0 0 1.0004\n"  # slightly unnormalised: normalised on read
    )
    ts, P = io.read_tum_poses(tmp_path / "p.txt")
    Rz = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    np.testing.assert_allclose(ts, [0.5, 0.6, 0.7])
    np.testing.assert_allclose(P[0, :3, :3], Rz, atol=1e-12)
    np.testing.assert_allclose(P[0, :3, 3], [1, 2, 3])
    np.testing.assert_allclose(P[1], np.block([[Rz, np.zeros((3, 1))], [np.zeros((1, 3)), 1]]), atol=1e-12)
    np.testing.assert_allclose(P[2], np.eye(4), atol=1e-12)
    np.testing.assert_allclose(P[:, 3], [[0, 0, 0, 1]] * 3)


@pytest.mark.parametrize(
    ("line", "match"),
    [
        ("0 1 2 3 0 0 0", r"p.txt:2: expected 8 values 'timestamp tx ty tz qx qy qz qw', got 7"),
        ("0 1 2 3 0 0 0 1 9", r"p.txt:2: expected 8 values .* got 9"),
        ("0 1 2 x 0 0 0 1", r"p.txt:2: not a number in '0 1 2 x 0 0 0 1'"),
        ("0 1 2 nan 0 0 0 1", "NaN or inf in poses"),
        ("0 1 2 3 0 0 0 2", "quaternion on pose line 2 has norm 2.0000, expected 1"),
        ("0 1 2 3 0 0 0 0", "quaternion on pose line 2 has norm 0.0000"),
    ],
)
def test_read_tum_malformed_lines(tmp_path, line, match):
    (tmp_path / "p.txt").write_text("0 0 0 0 0 0 0 1\n" + line + "\n")
    with pytest.raises(ValueError, match=match):
        io.read_tum_poses(tmp_path / "p.txt")


def test_tum_file_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="pose file not found"):
        io.read_tum_poses(tmp_path / "missing.txt")
    with pytest.raises(ValueError, match=r"poses: expected \(N, 4, 4\), got \(4, 4\)"):
        io.write_tum_poses(tmp_path / "p.txt", np.eye(4))
    with pytest.raises(ValueError, match=r"timestamps: expected shape \(2,\), got \(3,\)"):
        io.write_tum_poses(tmp_path / "p.txt", tiny_poses(2), np.zeros(3))
    P = tiny_poses(2)
    P[1, :3, :3] *= 1.1
    with pytest.raises(ValueError, match="rotation blocks are not orthonormal"):
        io.write_tum_poses(tmp_path / "p.txt", P)
    assert not (tmp_path / "p.txt").exists()


def test_write_tum_poses_rejects_reflection(tmp_path):
    """A det -1 'rotation' is orthonormal but has no quaternion; it must not be written as another pose."""
    P = tiny_poses(2)
    P[1, :3, 0] *= -1  # a reflection
    with pytest.raises(ValueError, match="poses"):
        io.write_tum_poses(tmp_path / "p.txt", P)


# ----------------------------------------------------------------------------- sequence folders


def test_write_sequence_read_sequence_round_trip(tmp_path):
    n, h, w = 4, 12, 16
    f, K, P = tiny_frames(n, h, w, seed=5), tiny_K(h, w), tiny_poses(n, seed=5)
    ts = [0.0, 0.1, 0.2, 0.35]
    root = io.write_sequence(tmp_path / "seq", K, list(f["rgb"]), list(f["sparse"]), list(f["gt"]), list(P), ts)
    assert sorted(p.name for p in root.iterdir()) == ["gt", "intrinsics.txt", "poses.txt", "rgb", "sparse"]
    seq = io.read_sequence(root)
    assert len(seq) == n and seq.stems == [f"{i:06d}" for i in range(n)]
    assert seq.image_size == (h, w) and seq.has_gt and seq.name == "seq"
    np.testing.assert_allclose(seq.K, K, rtol=1e-9)
    np.testing.assert_allclose(seq.poses, P, atol=1e-8)
    np.testing.assert_allclose(seq.timestamps, ts, atol=1e-9)
    for i, fr in enumerate(seq):
        assert fr.index == i and fr.stem == f"{i:06d}"
        assert fr.rgb.dtype == np.uint8 and fr.sparse.dtype == np.float32 and fr.gt.dtype == np.float32
        np.testing.assert_array_equal(fr.rgb, f["rgb"][i])
        np.testing.assert_array_equal(fr.sparse,
                                      (np.round(f["sparse"][i].astype(np.float64) * 256) / 256).astype(np.float32))
        np.testing.assert_allclose(fr.gt, f["gt"][i], atol=0.5 / 256 + 1e-6)
        np.testing.assert_array_equal(seq.pose(i), seq.poses[i])
    np.testing.assert_array_equal(seq.frame(-1).rgb, f["rgb"][-1])
    assert seq.frame(-1).index == n - 1
    assert "frames=4" in repr(seq) and "size=16x12" in repr(seq)


def test_sequence_writer_streaming_without_gt_and_poses(tmp_path):
    f = tiny_frames(2, 12, 16)
    with io.SequenceWriter(tmp_path / "s", tiny_K()) as w:
        stems = [w.add(f["rgb"][i], f["sparse"][i]) for i in range(2)]
    assert stems == ["000000", "000001"]
    seq = io.read_sequence(tmp_path / "s")
    assert len(seq) == 2 and seq.poses is None and seq.timestamps is None and not seq.has_gt
    assert seq.frame(0).gt is None
    with pytest.raises(ValueError, match="no poses.txt"):
        seq.pose(0)
    with pytest.raises(IndexError, match="frame index 2 out of range for a sequence of 2 frames"):
        seq.frame(2)


def test_sequence_writer_jpeg(tmp_path):
    v, u = np.mgrid[0:12, 0:16]
    rgb = np.stack([u * 10, v * 10, np.full_like(u, 128)], -1).astype(np.uint8)  # smooth: JPEG keeps it close
    with io.SequenceWriter(tmp_path / "s", tiny_K(), suffix=".jpg") as w:
        w.add(rgb, np.zeros((12, 16)))
    assert (tmp_path / "s" / "rgb" / "000000.jpg").is_file()
    back = io.read_sequence(tmp_path / "s").frame(0).rgb
    assert np.abs(back.astype(int) - rgb).mean() < 4


def test_find_sequences(tmp_path, make_sequence):
    make_sequence(name="b")
    make_sequence(name="a/nested")
    (tmp_path / "not_a_sequence").mkdir()
    (tmp_path / "not_a_sequence" / "intrinsics.txt").write_text("1 0 0 0 1 0 0 0 1")
    assert io.find_sequences(tmp_path) == [tmp_path / "a" / "nested", tmp_path / "b"]
    with pytest.raises(FileNotFoundError, match="data folder not found"):
        io.find_sequences(tmp_path / "missing")


def test_read_sequence_missing_folders(tmp_path, tiny_sequence):
    with pytest.raises(FileNotFoundError, match="sequence folder not found"):
        io.read_sequence(tmp_path / "nope")
    for sub in ("rgb", "sparse"):
        broken = tmp_path / f"no_{sub}"
        shutil.copytree(tiny_sequence, broken)
        shutil.rmtree(broken / sub)
        with pytest.raises(FileNotFoundError, match=rf"missing folder {sub}/"):
            io.read_sequence(broken)


def test_read_sequence_missing_intrinsics(tiny_sequence):
    (tiny_sequence / "intrinsics.txt").unlink()
    with pytest.raises(FileNotFoundError, match="intrinsics file not found"):
        io.read_sequence(tiny_sequence)


def test_read_sequence_empty_rgb(tiny_sequence):
    for p in (tiny_sequence / "rgb").iterdir():
        p.unlink()
    with pytest.raises(ValueError, match="rgb: no images"):
        io.read_sequence(tiny_sequence)


def test_read_sequence_mismatched_stems_names_them(tiny_sequence):
    (tiny_sequence / "sparse" / "000001.png").unlink()
    shutil.copy(tiny_sequence / "rgb" / "000000.png", tiny_sequence / "rgb" / "000009.png")
    shutil.copy(tiny_sequence / "gt" / "000000.png", tiny_sequence / "gt" / "000009.png")
    msg = r"stems differ between rgb/ and sparse/: 2 frame\(s\) in rgb/ missing from sparse/: \['000001', '000009'\]"
    with pytest.raises(ValueError, match=msg):
        io.read_sequence(tiny_sequence)


def test_read_sequence_two_files_one_stem(tiny_sequence):
    """rgb/000003.png next to rgb/000003.jpg: an error naming both, not a silent pick of one."""
    rgb = tiny_sequence / "rgb"
    png = sorted(rgb.glob("*.png"))[1]
    cv2.imwrite(str(png.with_suffix(".jpg")), cv2.imread(str(png)))
    s = png.stem
    with pytest.raises(ValueError, match=rf"{s}\.jpg and {s}\.png are both frame '{s}'; keep one"):
        io.read_sequence(tiny_sequence)


def test_read_sequence_extra_sparse_stem(tiny_sequence):
    shutil.copy(tiny_sequence / "sparse" / "000000.png", tiny_sequence / "sparse" / "000042.png")
    with pytest.raises(ValueError, match=r"1 frame\(s\) in sparse/ missing from rgb/: \['000042'\]"):
        io.read_sequence(tiny_sequence)


def test_read_sequence_mismatched_gt_stems(tiny_sequence):
    (tiny_sequence / "gt" / "000002.png").unlink()
    with pytest.raises(ValueError, match=r"stems differ between rgb/ and gt/: .*\['000002'\]"):
        io.read_sequence(tiny_sequence)


def test_read_sequence_wrong_image_sizes(tiny_sequence):
    seq = io.read_sequence(tiny_sequence)
    io.write_rgb(tiny_sequence / "rgb" / "000001.png", np.zeros((12, 15, 3), np.uint8))
    io.write_depth_png(tiny_sequence / "sparse" / "000002.png", np.zeros((11, 16)))
    with pytest.raises(ValueError, match=r"rgb/000001.png: image is 15x12 but the sequence is 16x12"):
        seq.frame(1)
    with pytest.raises(ValueError, match=r"sparse/000002.png: image is 16x11 but the sequence is 16x12"):
        seq.frame(2)


def test_read_sequence_intrinsics_for_another_size(tiny_sequence):
    io.write_intrinsics(tiny_sequence / "intrinsics.txt", np.array([[20.0, 0, 30.0], [0, 20.0, 6.0], [0, 0, 1]]))
    with pytest.raises(ValueError, match=r"principal point .* outside a 16x12 image"):
        io.read_sequence(tiny_sequence)


def test_read_sequence_bad_intrinsics(tiny_sequence):
    (tiny_sequence / "intrinsics.txt").write_text("20 0 8 0 18 6 0 0 1 1")
    with pytest.raises(ValueError, match="expected 9 numbers"):
        io.read_sequence(tiny_sequence)


def test_read_sequence_pose_count_mismatch(tiny_sequence):
    lines = (tiny_sequence / "poses.txt").read_text().splitlines()
    (tiny_sequence / "poses.txt").write_text("\n".join(lines[:-1]) + "\n")
    with pytest.raises(ValueError, match=r"poses.txt has 2 poses but the sequence has 3 frames"):
        io.read_sequence(tiny_sequence)


def test_read_sequence_unreadable_images(tiny_sequence):
    (tiny_sequence / "rgb" / "000002.png").write_bytes(b"not an image")
    (tiny_sequence / "gt" / "000001.png").write_bytes(b"\x89PNG broken")
    seq = io.read_sequence(tiny_sequence)
    with pytest.raises(ValueError, match=r"could not read image .*rgb/000002.png"):
        seq.frame(2)
    with pytest.raises(ValueError, match=r"could not read depth PNG .*gt/000001.png"):
        seq.frame(1)
    (tiny_sequence / "rgb" / "000000.png").write_bytes(b"")
    with pytest.raises(ValueError, match="could not read image"):
        io.read_sequence(tiny_sequence)


def test_read_sequence_non_uint16_sparse(tiny_sequence):
    cv2.imwrite(str(tiny_sequence / "sparse" / "000000.png"), np.zeros((12, 16), np.uint8))
    with pytest.raises(ValueError, match=r"sparse/000000.png: expected a single-channel uint16 depth PNG"):
        io.read_sequence(tiny_sequence).frame(0)


def test_sequence_writer_errors(tmp_path):
    f = tiny_frames(2, 12, 16)
    with pytest.raises(ValueError, match="suffix: expected one of"):
        io.SequenceWriter(tmp_path / "a", tiny_K(), suffix=".bmp")
    with pytest.raises(ValueError, match="focal lengths must be positive"):
        io.SequenceWriter(tmp_path / "b", np.diag([0.0, 1.0, 1.0]))
    w = io.SequenceWriter(tmp_path / "c", tiny_K(120, 160))  # principal point far outside 16x12
    with pytest.raises(ValueError, match="principal point"):
        w.add(f["rgb"][0], f["sparse"][0])
    w = io.SequenceWriter(tmp_path / "d", tiny_K())
    with pytest.raises(ValueError, match=r"sparse: shape \(12, 15\) does not match the sequence size \(12, 16\)"):
        w.add(f["rgb"][0], f["sparse"][0][:, :15])
    w = io.SequenceWriter(tmp_path / "e", tiny_K())
    w.add(f["rgb"][0], f["sparse"][0], gt=f["gt"][0], pose=np.eye(4))
    with pytest.raises(ValueError, match=r"gt: shape \(11, 16\) does not match"):
        w.add(f["rgb"][1], f["sparse"][1], gt=f["gt"][1][:11], pose=np.eye(4))
    with pytest.raises(ValueError, match="gt: give it for every frame or for none"):
        w.add(f["rgb"][1], f["sparse"][1], pose=np.eye(4))
    with pytest.raises(ValueError, match="pose: give it for every frame or for none"):
        w.add(f["rgb"][1], f["sparse"][1], gt=f["gt"][1])
    w = io.SequenceWriter(tmp_path / "f", tiny_K())
    w.add(f["rgb"][0], f["sparse"][0])
    with pytest.raises(ValueError, match="pose: give it for every frame or for none"):
        w.add(f["rgb"][1], f["sparse"][1], pose=np.eye(4))
    with pytest.raises(ValueError, match=r"depth: max .* exceeds"):
        w.add(f["rgb"][1], f["sparse"][1] * 10)


def test_write_sequence_length_mismatch(tmp_path):
    f = tiny_frames(2, 12, 16)
    with pytest.raises(ValueError, match="must have the same length"):
        io.write_sequence(tmp_path / "s", tiny_K(), list(f["rgb"]), list(f["sparse"])[:1])
    with pytest.raises(ValueError, match="must have the same length"):
        io.write_sequence(tmp_path / "s", tiny_K(), list(f["rgb"]), list(f["sparse"]), poses=[np.eye(4)])


def test_atomic_write_leaves_target_untouched_on_error(tmp_path):
    target = tmp_path / "x.txt"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with io.atomic_write(target) as tmp:
            tmp.write_text("new")
            raise RuntimeError("boom")
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.txt"]
    with io.atomic_write(target) as tmp:
        assert tmp.suffix == ".txt" and tmp.parent == tmp_path
        tmp.write_text("new")
    assert target.read_text() == "new"


# ----------------------------------------------------------------------------- KITTI raw


def test_read_kitti_velodyne(tmp_path):
    pts = np.random.default_rng(0).normal(size=(10, 4)).astype(np.float32)
    pts.tofile(tmp_path / "scan.bin")
    back = kitti.read_kitti_velodyne(tmp_path / "scan.bin")
    assert back.dtype == np.float32 and back.shape == (10, 4)
    np.testing.assert_array_equal(back, pts)


def test_read_kitti_velodyne_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="velodyne scan not found"):
        kitti.read_kitti_velodyne(tmp_path / "missing.bin")
    np.zeros(10, np.float32).tofile(tmp_path / "bad.bin")
    with pytest.raises(ValueError, match="10 float32 values is not a multiple of 4"):
        kitti.read_kitti_velodyne(tmp_path / "bad.bin")


def _fmt(a) -> str:
    return " ".join(f"{x:.12e}" for x in np.ravel(a))


@pytest.fixture
def kitti_calib_files(tmp_path):
    """Hand-made KITTI-format calibration files with a non-trivial R_rect_00 and baseline."""
    R_rect, _ = cv2.Rodrigues(np.array([0.004, -0.007, 0.01]))
    R_velo, _ = cv2.Rodrigues(np.array([1.2, -1.2, 1.2]))
    t_velo = np.array([-0.004, -0.076, -0.272])
    P2 = np.array([[721.5, 0.0, 609.6, 44.86], [0.0, 721.5, 172.9, 0.216], [0.0, 0.0, 1.0, 0.00275]])
    cam = tmp_path / "calib_cam_to_cam.txt"
    velo = tmp_path / "calib_velo_to_cam.txt"
    cam.write_text(
        "calib_time: 09-Jan-2012 13:57:47\ncorner_dist: 9.95e-02\n"
        f"R_rect_00: {_fmt(R_rect)}\nP_rect_00: {_fmt(np.c_[np.eye(3), np.zeros(3)])}\n"
        f"S_rect_02: 1.242e+03 3.75e+02\nP_rect_02: {_fmt(P2)}\n"
    )
    velo.write_text(f"calib_time: 15-Mar-2012 11:37:16\nR: {_fmt(R_velo)}\nT: {_fmt(t_velo)}\n")
    return cam, velo, {"R_rect": R_rect, "R_velo": R_velo, "t_velo": t_velo, "P2": P2}


def test_read_kitti_calib_reproduces_the_kitti_projection(kitti_calib_files):
    cam, velo, ref = kitti_calib_files
    calib = kitti.read_kitti_calib(cam, velo)
    np.testing.assert_allclose(calib.K, ref["P2"][:, :3], rtol=1e-12)
    assert calib.image_size == (375, 1242)
    T = calib.T_cam2_velo
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
    np.testing.assert_allclose(T[3], [0, 0, 0, 1])
    # KITTI devkit: x = P_rect_02 @ R_rect_00 @ T_cam0_velo @ X
    R4, Tv = np.eye(4), np.eye(4)
    R4[:3, :3] = ref["R_rect"]
    Tv[:3, :3], Tv[:3, 3] = ref["R_velo"], ref["t_velo"]
    X = np.c_[np.random.default_rng(0).uniform([5, -10, -2], [60, 10, 2], size=(50, 3)), np.ones(50)]
    x_kitti = (ref["P2"] @ R4 @ Tv @ X.T).T
    x_ours = ((calib.K @ (T @ X.T)[:3]).T)
    np.testing.assert_allclose(x_ours[:, :2] / x_ours[:, 2:], x_kitti[:, :2] / x_kitti[:, 2:], atol=1e-9)
    depth = geometry.lidar_to_sparse_depth(X[:, :3], T, calib.K, calib.image_size)
    assert np.count_nonzero(depth) > 0


@pytest.mark.parametrize(
    ("which", "key", "replacement", "match"),
    [
        ("cam", "P_rect_02", None, r"missing or malformed entry 'P_rect_02' \(expected 12 numbers\)"),
        ("cam", "R_rect_00", None, r"missing or malformed entry 'R_rect_00'"),
        ("cam", "S_rect_02", None, r"missing or malformed entry 'S_rect_02'"),
        ("cam", "P_rect_02", "P_rect_02: 1 2 3", r"'P_rect_02' \(expected 12 numbers\)"),
        ("velo", "R", None, r"calib_velo_to_cam.txt: missing or malformed entry 'R' \(expected 9 numbers\)"),
        ("velo", "T", "T: 0 0 x", r"missing or malformed entry 'T' \(expected 3 numbers\)"),
    ],
)
def test_read_kitti_calib_missing_keys(kitti_calib_files, which, key, replacement, match):
    cam, velo, _ = kitti_calib_files
    path = cam if which == "cam" else velo
    lines = [ln for ln in path.read_text().splitlines() if not ln.startswith(f"{key}:")]
    if replacement:
        lines.append(replacement)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=match):
        kitti.read_kitti_calib(cam, velo)


def test_read_kitti_calib_missing_files(kitti_calib_files, tmp_path):
    cam, velo, _ = kitti_calib_files
    with pytest.raises(FileNotFoundError, match="KITTI calibration file not found"):
        kitti.read_kitti_calib(tmp_path / "nope.txt", velo)
    with pytest.raises(FileNotFoundError, match="KITTI calibration file not found"):
        kitti.read_kitti_calib(cam, tmp_path / "nope.txt")


def test_read_kitti_calib_bad_intrinsics(kitti_calib_files):
    cam, velo, ref = kitti_calib_files
    P = ref["P2"].copy()
    P[0, 0] = -P[0, 0]
    text = "\n".join(ln for ln in cam.read_text().splitlines() if not ln.startswith("P_rect_02:"))
    cam.write_text(text + f"\nP_rect_02: {_fmt(P)}\n")
    with pytest.raises(ValueError, match=r"P_rect_02: focal lengths must be positive"):
        kitti.read_kitti_calib(cam, velo)


def test_tum_poses_agree_with_torch_helpers(tmp_path):
    """The file's quaternion, converted by geometry.quaternion_to_matrix, is the written rotation."""
    P = tiny_poses(3, seed=9)
    io.write_tum_poses(tmp_path / "p.txt", P)
    rows = np.loadtxt(tmp_path / "p.txt", comments="#")
    R = geometry.quaternion_to_matrix(torch.from_numpy(rows[:, 4:])).numpy()
    np.testing.assert_allclose(R, P[:, :3, :3], atol=1e-8)

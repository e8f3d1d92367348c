"""The real indoor sample shipped inside the package: format, provenance, licence."""

import numpy as np

from selfdeco_lite import io, sample_data


def test_real_indoor_sample_is_a_sequence_folder_with_500_sparse_gt_samples_per_frame():
    seq = io.read_sequence(sample_data.real_indoor())
    assert len(seq) == 36 and seq.image_size == (180, 270)
    assert seq.poses is not None and seq.poses.shape == (36, 4, 4)
    assert seq.K[0, 0] > 200 and seq.K[0, 2] == np.float64(134.501449)
    for i in (0, 17, 35):
        f = seq.frame(i)
        assert f.rgb.shape == (180, 270, 3) and f.rgb.dtype == np.uint8
        m = f.sparse > 0
        assert m.sum() == 500, "the NYUv2 500-sample protocol"
        np.testing.assert_array_equal(f.sparse[m], f.gt[m], err_msg="sparse samples are gt pixels")
        assert 0.2 < f.gt[f.gt > 0].min() and f.gt.max() < 10.0, "metres, indoor range"
        assert 0.3 < (f.gt > 0).mean() < 1.0, "semi-dense sensor gt"
    steps = np.linalg.norm(np.diff(seq.poses[:, :3, 3], axis=0), axis=1)
    assert 0 < np.median(steps) < 0.1, "consecutive video frames: centimetres apart"


def test_real_indoor_sample_carries_its_licence_and_attribution():
    root = sample_data.ROOT
    assert "MIT License" in (root / "LICENSE-deep-video-mvs.txt").read_text()
    manifest = (root / "MANIFEST.md").read_text()
    assert "deep-video-mvs" in manifest and "frames 244-279" in manifest
    assert sorted(p.stem for p in (sample_data.real_indoor() / "rgb").glob("*.png"))[0] == "000244"

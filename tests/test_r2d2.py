"""R2D2 network rebuilt for the official weights, its keypoints, and the weights download script."""

from __future__ import annotations

import importlib.util
import re
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import FakeResponse

import selfdeco_lite as sd
from selfdeco_lite import keypoints as kp

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(__file__).resolve().parents[2] / "shared"
WEIGHTS = SHARED / "weights" / "r2d2" / "r2d2_WASF_N16.pt"
SHAPES = SHARED / "weights" / "r2d2" / "state_dict_shapes.txt"
KITTI_DC = SHARED / "data" / "kitti_dc_sample" / "raw" / "sync_rect"
needs_weights = pytest.mark.skipif(not WEIGHTS.is_file(), reason=f"needs the R2D2 weights at {WEIGHTS} (../shared)")


def _load_script():
    spec = importlib.util.spec_from_file_location("download_r2d2", ROOT / "data_scripts" / "download_r2d2.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# ----------------------------------------------------------------------------- network


def test_architecture_matches_the_documented_layers():
    net = kp.R2D2Net()
    # the MANIFEST's count of every state_dict element (BatchNorm running statistics included)
    assert sum(v.numel() for v in net.state_dict().values()) == 485_803
    convs = [(i, m) for i, m in enumerate(net.ops) if isinstance(m, torch.nn.Conv2d)]
    assert [i for i, _ in convs] == [0, 3, 6, 9, 12, 15, 18, 20, 22]
    assert [m.dilation[0] for _, m in convs] == [1, 1, 1, 2, 2, 4, 4, 8, 16]
    out = net.eval()(torch.rand(1, 3, 37, 53))  # odd sizes: no downsampling anywhere
    assert out["descriptors"].shape == (1, 128, 37, 53)


@pytest.mark.skipif(not SHAPES.is_file(), reason=f"needs {SHAPES} (../shared)")
def test_state_dict_names_and_shapes_match_the_official_file():
    text = SHAPES.read_text()
    block = text.split("== r2d2_WASF_N16.pt")[1].split("==")[0]
    official = {name.removeprefix("module."): tuple(int(x) for x in re.findall(r"\d+", shape))
                for name, _, shape in re.findall(r"(\S+)\s+(float32|int64)\s+(\(.*?\))", block)}
    ours = {k: tuple(v.shape) for k, v in kp.R2D2Net().state_dict().items()}
    assert ours == official


@needs_weights
def test_official_weights_load_strictly_and_outputs_have_the_expected_shapes():
    assert kp.sha256_file(WEIGHTS) == kp.R2D2_SHA256
    net = kp.load_r2d2(WEIGHTS)
    assert net is kp.load_r2d2(WEIGHTS)  # cached: one load per process
    ckpt = torch.load(WEIGHTS, map_location="cpu", weights_only=True)
    for k, v in ckpt["state_dict"].items():
        torch.testing.assert_close(net.state_dict()[k.removeprefix("module.")], v)
    with torch.inference_mode():
        out = net(torch.randn(2, 3, 48, 64))
    assert out["descriptors"].shape == (2, 128, 48, 64)
    torch.testing.assert_close(out["descriptors"].norm(dim=1), torch.ones(2, 48, 64))
    for key in ("reliability", "repeatability"):
        assert out[key].shape == (2, 1, 48, 64)
        assert out[key].min() >= 0 and out[key].max() <= 1


def test_wrong_or_missing_weights(tmp_path):
    with pytest.raises(FileNotFoundError, match="download_r2d2.py"):
        kp.load_r2d2(tmp_path / "r2d2_WASF_N16.pt")
    bad = tmp_path / "other.pt"
    torch.save({"net": "Fast_Quad_L2Net_ConfCFS()", "state_dict": kp.R2D2Net().state_dict()}, bad)
    with pytest.raises(ValueError, match="Quad_L2Net_ConfCFS"):
        kp.load_r2d2(bad)


def _kitti_pair(scale=0.5):
    import cv2

    imgs = [sd.io.read_rgb(KITTI_DC / f"cam_0{c}.png") for c in (2, 3)]
    h, w = imgs[0].shape[:2]
    return [cv2.resize(im, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_AREA) for im in imgs]


@pytest.mark.slow
@needs_weights
@pytest.mark.skipif(not KITTI_DC.is_dir(), reason=f"needs {KITTI_DC} (../shared)")
def test_keypoints_on_a_real_rectified_stereo_pair():
    left, right = _kitti_pair(0.5)  # 621x188
    h, w = left.shape[:2]
    fl = kp.detect_and_describe(left, "r2d2", 1000, weights=WEIGHTS)
    fr = kp.detect_and_describe(right, "r2d2", 1000, weights=WEIGHTS)
    assert len(fl) >= 300
    assert fl.descriptors.shape == (len(fl), 128)
    assert fl.scores.min() >= 0.49 and fl.scores.max() <= 1  # both maps >= 0.7
    u, v = fl.keypoints.T
    assert (u >= 0).all() and (u <= w - 1).all() and (v >= 0).all() and (v <= h - 1).all()
    assert len(np.unique((u // (w / 8)).astype(int))) == 8  # spread over the whole width
    # the pair is rectified: true matches share a row and have a non-negative disparity
    m = kp.match_features(fl, fr, mutual=True)
    dv = fr.keypoints[m[:, 1], 1] - fl.keypoints[m[:, 0], 1]
    disparity = fl.keypoints[m[:, 0], 0] - fr.keypoints[m[:, 1], 0]
    good = (np.abs(dv) < 1.0) & (disparity > -1.0)
    assert len(m) >= 150 and good.mean() > 0.85, (len(m), good.mean())


@pytest.mark.slow
@needs_weights
def test_multiscale_and_subpixel_options():
    img = sd.synthetic.generate_sequence(frames=1, seed=0, width=320, height=240).rgb[0]
    single = kp.detect_and_describe(img, "r2d2", 5000, weights=WEIGHTS)
    integer = kp.detect_and_describe(img, "r2d2", 5000, weights=WEIGHTS, subpixel=False)
    multi = kp.detect_and_describe(img, "r2d2", 5000, weights=WEIGHTS, multiscale=True)
    assert len(single) == len(integer) > 50
    np.testing.assert_array_equal(integer.keypoints, np.round(integer.keypoints))
    assert np.abs(single.keypoints - np.round(single.keypoints)).max() <= 0.5 + 1e-6
    assert len(multi) > len(single)  # levels 320, 269, 226, ... add keypoints
    assert (multi.keypoints >= -0.5).all() and (multi.keypoints[:, 0] <= 319.5).all()


def test_pyramid_scales():
    assert kp._r2d2_scales(120, 160, True, 2**0.25, 256, 1024) == [1.0]  # small images: their own scale only
    s = kp._r2d2_scales(480, 640, True, 2**0.25, 256, 1024)
    assert s[0] == 1.0 and min(s) * 640 >= 256 - 1e-3 and len(s) == 6
    big = kp._r2d2_scales(1500, 2000, True, 2**0.25, 256, 1024)
    assert max(big) * 2000 <= 1024 + 1e-3


# ----------------------------------------------------------------------------- download script


@pytest.fixture()
def no_network(monkeypatch):
    def refuse(*a, **k):
        raise AssertionError("the network was used")

    monkeypatch.setattr(urllib.request, "urlopen", refuse)


def test_dry_run_prints_licence_and_plan_without_network(tmp_path, capsys, no_network):
    mod = _load_script()
    out = tmp_path / "w" / "r2d2_WASF_N16.pt"
    assert mod.main(["--dry-run", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "NON-COMMERCIAL" in text and "CC BY-NC-SA 3.0" in text
    assert mod.URL in text and mod.URL.startswith("https://raw.githubusercontent.com/naver/r2d2/")
    assert "would download 1950677 bytes" in text and not out.parent.exists()
    mod.part_path(out).parent.mkdir(parents=True)
    mod.part_path(out).write_bytes(b"x" * 1000)
    assert any("resume" in line and "from byte 1000" in line for line in mod.plan(out))


def test_verify_detects_wrong_files(tmp_path):
    mod = _load_script()
    f = tmp_path / "r2d2_WASF_N16.pt"
    assert mod.verify(f) == (False, f"{f}: not found")
    f.write_bytes(b"\0" * 10)
    ok, msg = mod.verify(f)
    assert not ok and "10 bytes" in msg
    f.write_bytes(b"\0" * mod.SIZE)
    ok, msg = mod.verify(f)
    assert not ok and "sha256" in msg
    if WEIGHTS.is_file():
        assert mod.verify(WEIGHTS)[0]


@needs_weights
def test_download_resumes_and_verifies(tmp_path):
    mod = _load_script()
    payload = WEIGHTS.read_bytes()
    requests = []

    def opener(req, timeout):
        requests.append(req.headers.get("Range"))
        rng = req.headers.get("Range")
        start = int(rng.split("=")[1].rstrip("-")) if rng else 0
        return FakeResponse(payload[start:], 206 if rng else 200, start, len(payload))

    out = tmp_path / "r2d2_WASF_N16.pt"
    mod.part_path(out).write_bytes(payload[:700_000])  # an interrupted earlier download
    assert mod.download(out, progress=False, opener=opener) == out
    assert requests == ["bytes=700000-"] and mod.verify(out)[0] and not mod.part_path(out).exists()
    corrupt = tmp_path / "c.pt"
    with pytest.raises(ValueError, match="sha256"):
        mod.download(corrupt, progress=False, opener=lambda req, timeout: FakeResponse(payload[::-1], 200))
    assert not corrupt.exists() and not mod.part_path(corrupt).exists()

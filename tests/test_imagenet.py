"""torchvision ImageNet weights: the cache, the hash check, ``imagenet_weights="auto"`` and the download script,
on a small state dict in torchvision's format (no network)."""

from __future__ import annotations

import dataclasses
import importlib.util
import urllib.request
from pathlib import Path

import pytest
import torch
from helpers import FakeResponse

from selfdeco_lite.datasets import imagenet
from selfdeco_lite.model import ResNetEncoder, SelfDeco, load_imagenet_weights
from selfdeco_lite.utils import sha256_file

ROOT = Path(__file__).resolve().parents[1]


def _load_script():
    spec = importlib.util.spec_from_file_location("download_imagenet_resnet",
                                                  ROOT / "data_scripts" / "download_imagenet_resnet.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture()
def caches(tmp_path, monkeypatch):
    """Empty selfdeco_lite and torch.hub caches under tmp_path; the network refused."""
    monkeypatch.setenv(imagenet.CACHE_ENV, str(tmp_path / "sd"))
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))

    def refuse(*a, **k):
        raise AssertionError("the network was used")

    monkeypatch.setattr(urllib.request, "urlopen", refuse)
    return tmp_path


def _torchvision_file(folder: Path, arch: str = "resnet18") -> tuple[Path, dict]:
    """A state dict in torchvision's format (the encoder's keys + ``fc.*``), saved as ``<arch>-<sha8>.pth``."""
    torch.manual_seed(0)
    state = {k: v.clone() for k, v in ResNetEncoder(arch).state_dict().items()}
    state["fc.weight"], state["fc.bias"] = torch.randn(10, 512), torch.randn(10)
    folder.mkdir(parents=True, exist_ok=True)
    tmp = folder / "tmp.pth"
    torch.save(state, tmp)
    path = folder / f"{arch}-{sha256_file(tmp)[:8]}.pth"
    tmp.rename(path)
    return path, state


def test_the_official_names_carry_their_hash_prefix():
    for arch, spec in imagenet.TORCHVISION_RESNETS.items():
        assert spec.url.startswith("https://download.pytorch.org/models/") and spec.filename.startswith(arch + "-")
        assert len(spec.hash_prefix) == 8 and all(len(imagenet._hash_prefix(a)) == 8 for a in spec.aliases)
    with pytest.raises(ValueError, match="no '-<hex>'"):
        imagenet._hash_prefix("resnet34.pth")


def test_resolve_without_weights_says_it_trains_from_scratch(caches):
    assert imagenet.resolve_imagenet_weights(None, "resnet34")[0] is None
    path, msg = imagenet.resolve_imagenet_weights("auto", "resnet34")
    assert path is None and "random initialisation" in msg and "download_imagenet_resnet.py --arch resnet34" in msg
    assert str(imagenet.cache_dir()) in msg and str(imagenet.torch_hub_dir()) in msg
    path, msg = imagenet.resolve_imagenet_weights("auto", "resnet18", width=0.25)
    assert path is None and "width 1.0" in msg and "0.25" in msg
    with pytest.raises(FileNotFoundError, match="nope.pth"):
        imagenet.resolve_imagenet_weights(str(caches / "nope.pth"), "resnet34")
    with pytest.raises(ValueError, match="resnet50"):
        imagenet.candidates("resnet50")


def test_auto_finds_torch_hub_files_checks_them_and_they_load(caches, monkeypatch):
    hub = imagenet.torch_hub_dir()
    real, state = _torchvision_file(hub)
    spec = dataclasses.replace(imagenet.TORCHVISION_RESNETS["resnet18"], url="https://x/" + real.name)
    monkeypatch.setitem(imagenet.TORCHVISION_RESNETS, "resnet18", spec)
    path, msg = imagenet.resolve_imagenet_weights("auto", "resnet18")
    assert path == real and str(real) in msg
    model = SelfDeco("2es-1dp", "resnet18", width=1.0)
    assert load_imagenet_weights(model, path) == len(state) - 2
    assert torch.equal(model.rgb_encoder.conv1.weight, state["conv1.weight"])
    ours = imagenet.cache_dir() / real.name  # this package's cache is looked at first
    ours.parent.mkdir(parents=True)
    ours.write_bytes(b"damaged")
    with pytest.raises(ValueError, match=r"does not start with .*download it again"):
        imagenet.resolve_imagenet_weights("auto", "resnet18")


def test_script_dry_run_download_resume_and_hash_check(caches, monkeypatch, capsys):
    mod = _load_script()
    assert mod.main(["--dry-run"]) == 0
    text = capsys.readouterr().out
    assert "ImageNet" in text and "non-commercial" in text and imagenet.TORCHVISION_RESNETS["resnet34"].url in text
    assert "would download" in text and not imagenet.cache_dir().exists()

    src, _ = _torchvision_file(caches / "server")
    payload = src.read_bytes()
    spec = dataclasses.replace(imagenet.TORCHVISION_RESNETS["resnet18"], url="https://x/" + src.name)
    monkeypatch.setitem(imagenet.TORCHVISION_RESNETS, "resnet18", spec)
    requests = []

    def opener(req, timeout):
        rng = req.headers.get("Range")
        requests.append(rng)
        start = int(rng.split("=")[1].rstrip("-")) if rng else 0
        return FakeResponse(payload[start:], 206 if rng else 200, start, len(payload))

    out = imagenet.cache_dir() / src.name
    part = Path(str(mod.unverified_path(out)) + ".part")
    part.parent.mkdir(parents=True)
    part.write_bytes(payload[:5000])  # an interrupted earlier download
    assert mod.download("resnet18", out, progress=False, opener=opener) == out
    assert requests == ["bytes=5000-"] and out.read_bytes() == payload and not part.exists()
    assert imagenet.resolve_imagenet_weights("auto", "resnet18")[0] == out
    assert mod.main(["--arch", "resnet18"]) == 0 and "already present and verified" in capsys.readouterr().out

    bad = caches / "bad" / src.name
    with pytest.raises(ValueError, match="does not start with"):
        mod.download("resnet18", bad, progress=False, opener=lambda req, timeout: FakeResponse(payload[::-1], 200))
    assert not bad.exists() and list(bad.parent.iterdir()) == []


def test_the_paper_recipe_starts_from_imagenet_when_present_and_says_so(caches, monkeypatch, capsys):
    from selfdeco_lite import synthetic, train

    data = caches / "data"
    synthetic.write_synthetic_dataset(data, 1, frames=4, width=64, height=48)
    kw = dict(data=str(data), size=(48, 64), pose="gt", batch_size=2, steps=1, progress=False, encoder="resnet18")
    assert train.load_config(None, recipe="paper", **kw).imagenet_weights == "auto"
    assert train.load_config(None, recipe="cpu", **kw).imagenet_weights is None  # width 0.25: no such weights
    cfg = train.load_config(None, recipe="paper", out=str(caches / "a"), **kw)
    train.Trainer(cfg)
    assert "random initialisation -- no ImageNet resnet18 weights" in capsys.readouterr().out
    real, state = _torchvision_file(imagenet.torch_hub_dir())
    spec = dataclasses.replace(imagenet.TORCHVISION_RESNETS["resnet18"], url="https://x/" + real.name)
    monkeypatch.setitem(imagenet.TORCHVISION_RESNETS, "resnet18", spec)
    trainer = train.Trainer(train.load_config(None, recipe="paper", out=str(caches / "b"), **kw))
    assert f"ImageNet weights from {real}" in capsys.readouterr().out
    assert torch.equal(trainer.model.rgb_encoder.layer1[0].conv1.weight, state["layer1.0.conv1.weight"])
    train.Trainer(train.load_config(None, ["imagenet_weights"], recipe="paper", out=str(caches / "c"), **kw))
    assert "ImageNet" not in capsys.readouterr().out

"""SelfDeco network: torchvision-compatible ResNet keys, ImageNet loading, variants, sizes."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from torch.testing import assert_close

from selfdeco_lite.model import (
    VARIANTS,
    DepthEncoder,
    ResNetEncoder,
    SelfDeco,
    count_macs,
    count_parameters,
    load_imagenet_weights,
)
from selfdeco_lite.pac import PacConv2d
from selfdeco_lite.sparse_conv import SparseConv2d


def torchvision_resnet_keys(name: str) -> dict[str, tuple[int, ...]]:
    """The state-dict keys and shapes of torchvision's ``resnet18`` / ``resnet34``, from the architecture
    rules (He et al. 2016, torchvision ``BasicBlock``), including ``fc``."""
    blocks = {"resnet18": (2, 2, 2, 2), "resnet34": (3, 4, 6, 3)}[name]

    def bn(prefix: str, c: int) -> dict:
        return {f"{prefix}.weight": (c,), f"{prefix}.bias": (c,), f"{prefix}.running_mean": (c,),
                f"{prefix}.running_var": (c,), f"{prefix}.num_batches_tracked": ()}

    keys = {"conv1.weight": (64, 3, 7, 7), **bn("bn1", 64)}
    inplanes = 64
    for li, (n, planes) in enumerate(zip(blocks, (64, 128, 256, 512))):
        for bi in range(n):
            p = f"layer{li + 1}.{bi}"
            cin = inplanes if bi == 0 else planes
            keys[f"{p}.conv1.weight"] = (planes, cin, 3, 3)
            keys.update(bn(f"{p}.bn1", planes))
            keys[f"{p}.conv2.weight"] = (planes, planes, 3, 3)
            keys.update(bn(f"{p}.bn2", planes))
            if bi == 0 and li > 0:  # stride 2 and a channel change
                keys[f"{p}.downsample.0.weight"] = (planes, inplanes, 1, 1)
                keys.update(bn(f"{p}.downsample.1", planes))
        inplanes = planes
    keys["fc.weight"], keys["fc.bias"] = (1000, 512), (1000,)
    return keys


def _fake_torchvision_state(name: str, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    state = {}
    for k, shape in torchvision_resnet_keys(name).items():
        state[k] = torch.tensor(7) if k.endswith("num_batches_tracked") else torch.randn(shape, generator=g)
    return state


@pytest.mark.parametrize("name,n_params", [("resnet18", 11_176_512), ("resnet34", 21_284_672)])
def test_resnet_keys_and_shapes_match_torchvision(name, n_params):
    enc = ResNetEncoder(name)
    want = {k: v for k, v in torchvision_resnet_keys(name).items() if not k.startswith("fc.")}
    got = {k: tuple(v.shape) for k, v in enc.state_dict().items()}
    assert got == want
    # torchvision: resnet18 11,689,512 and resnet34 21,797,672 parameters, of which fc has 513,000
    assert count_parameters(enc) == n_params


def test_resnet_feature_shapes_and_width():
    enc = ResNetEncoder("resnet18", width=0.25)
    assert enc.channels == (16, 16, 32, 64, 128)
    feats = enc(torch.randn(1, 3, 64, 96))
    want = [(1, c, 64 // s, 96 // s) for c, s in zip(enc.channels, (2, 4, 8, 16, 32))]
    assert [tuple(f.shape) for f in feats] == want


def test_load_imagenet_weights_round_trip(tmp_path):
    state = _fake_torchvision_state("resnet18")
    path = tmp_path / "resnet18.pth"
    torch.save(state, path)
    model = SelfDeco("2es-1dp", "resnet18", width=1.0)
    n = load_imagenet_weights(model, path)
    assert n == len(state) - 2  # everything but fc.weight, fc.bias
    for k, v in model.rgb_encoder.state_dict().items():
        assert torch.equal(v, state[k]), k
    early = ResNetEncoder("resnet18", in_channels=4)  # variant 1e-1d: RGB filters + zero depth filters
    load_imagenet_weights(early, path)
    assert torch.equal(early.conv1.weight[:, :3], state["conv1.weight"])
    assert early.conv1.weight[:, 3:].abs().max() == 0


def test_load_imagenet_weights_without_num_batches_tracked(tmp_path):
    state = {k: v for k, v in _fake_torchvision_state("resnet18").items() if not k.endswith("num_batches_tracked")}
    torch.save(state, tmp_path / "old.pth")
    enc = ResNetEncoder("resnet18")
    load_imagenet_weights(enc, tmp_path / "old.pth")
    assert torch.equal(enc.layer4[1].bn2.running_var, state["layer4.1.bn2.running_var"])


def test_load_imagenet_weights_errors(tmp_path):
    state = _fake_torchvision_state("resnet18")
    good = tmp_path / "r18.pth"
    torch.save(state, good)
    with pytest.raises(ValueError, match="width"):
        load_imagenet_weights(SelfDeco("2es-1d", "resnet18", width=0.25), good)
    with pytest.raises(FileNotFoundError):
        load_imagenet_weights(ResNetEncoder("resnet18"), tmp_path / "nope.pth")
    with pytest.raises(ValueError, match="missing"):  # a resnet18 file for a resnet34 encoder
        load_imagenet_weights(ResNetEncoder("resnet34"), good)
    torch.save(_fake_torchvision_state("resnet34"), tmp_path / "r34.pth")
    with pytest.raises(ValueError, match="unexpected"):
        load_imagenet_weights(ResNetEncoder("resnet18"), tmp_path / "r34.pth")
    bad = dict(state)
    bad["layer2.0.conv1.weight"] = torch.randn(128, 32, 3, 3)
    torch.save(bad, tmp_path / "bad.pth")
    with pytest.raises(ValueError, match=r"layer2\.0\.conv1\.weight"):
        load_imagenet_weights(ResNetEncoder("resnet18"), tmp_path / "bad.pth")
    with pytest.raises(ValueError, match="model"):
        load_imagenet_weights(torch.nn.Linear(2, 2), good)


def _inputs(b=2, h=97, w=131, seed=0):
    g = torch.Generator().manual_seed(seed)
    rgb = torch.rand(b, 3, h, w, generator=g)
    sparse = torch.where(torch.rand(b, 1, h, w, generator=g) < 0.05,
                         0.5 + 8 * torch.rand(b, 1, h, w, generator=g), torch.zeros(b, 1, h, w))
    return rgb, sparse


@pytest.mark.parametrize("variant", VARIANTS)
def test_every_variant_at_odd_size(variant):
    torch.manual_seed(0)
    model = SelfDeco(variant, "resnet18", min_depth=0.2, max_depth=8.0, width=0.125)
    rgb, sparse = _inputs()
    out = model(rgb, sparse)
    assert [tuple(t.shape) for t in out["inv_depth"]] == [(2, 1, math.ceil(97 / s), math.ceil(131 / s))
                                                          for s in (1, 2, 4, 8)]
    assert out["depth"].shape == (2, 1, 97, 131)
    for inv in out["inv_depth"]:
        assert torch.isfinite(inv).all()
        assert inv.min() >= 1 / 8.0 - 1e-6 and inv.max() <= 1 / 0.2 + 1e-6
    assert_close(out["depth"], 1 / out["inv_depth"][0])
    loss = sum(inv.mean() for inv in out["inv_depth"])
    loss.backward()
    grads = {n: p.grad for n, p in model.named_parameters()}
    assert all(g is not None and torch.isfinite(g).all() for g in grads.values())
    if variant == "2es-1dp":
        assert any(g.abs().sum() > 0 for n, g in grads.items() if "fusion" in n and "guide" in n)


def test_variants_have_the_documented_parts():
    kinds = {v: {type(m) for m in SelfDeco(v, "resnet18", width=0.125).modules()} for v in VARIANTS}
    assert DepthEncoder not in kinds["1e-1d"]
    assert SparseConv2d not in kinds["2e-1d"] and DepthEncoder in kinds["2e-1d"]
    assert SparseConv2d in kinds["2es-1d"] and PacConv2d not in kinds["2es-1d"]
    assert SparseConv2d in kinds["2es-1dp"] and PacConv2d in kinds["2es-1dp"]
    assert SelfDeco("1e-1d", "resnet18", width=0.125).rgb_encoder.conv1.in_channels == 4


def test_sparse_variants_ignore_values_where_there_is_no_measurement():
    """Only the mask and the measured depths enter the sparse depth encoder."""
    enc = DepthEncoder((4, 4, 4, 4, 4, 4))
    _, sparse = _inputs(1, 64, 64)
    mask = (sparse > 0).float()
    noise = torch.randn(sparse.shape, generator=torch.Generator().manual_seed(3))
    a = enc(sparse, mask)
    b = enc(torch.where(mask > 0, sparse, noise), mask)
    for fa, fb in zip(a, b):
        assert_close(fa, fb)


def test_padding_convention_bottom_right():
    """Internal padding = replicate the image and add no measurements at the bottom/right, then crop."""
    torch.manual_seed(0)
    model = SelfDeco("2es-1dp", "resnet18", width=0.125).eval()
    rgb, sparse = _inputs(1, 50, 70)
    padded_rgb = F.pad(rgb, (0, 26, 0, 14), mode="replicate")
    padded_sparse = F.pad(sparse, (0, 26, 0, 14))
    with torch.no_grad():
        out = model(rgb, sparse)
        full = model(padded_rgb, padded_sparse)
    for a, b in zip(out["inv_depth"], full["inv_depth"]):
        assert_close(a, b[:, :, :a.shape[2], :a.shape[3]])


def test_input_normalisation_uses_max_depth():
    """Scaling depths and max_depth together leaves the sigmoid outputs unchanged (depth / max_depth)."""
    torch.manual_seed(0)
    m1 = SelfDeco("2es-1d", "resnet18", min_depth=0.1, max_depth=10.0, width=0.125).eval()
    m2 = SelfDeco("2es-1d", "resnet18", min_depth=0.2, max_depth=20.0, width=0.125).eval()
    m2.load_state_dict(m1.state_dict())
    rgb, sparse = _inputs(1, 64, 64)
    with torch.no_grad():
        d1, d2 = m1(rgb, sparse)["depth"], m2(rgb, 2 * sparse)["depth"]
    assert_close(d2, 2 * d1, rtol=1e-5, atol=1e-5)


def test_count_macs_on_known_layers():
    class Toy(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.conv = torch.nn.Conv2d(3, 8, 3, stride=2, padding=1)
            self.up = torch.nn.ConvTranspose2d(8, 4, 3, 2, 1, output_padding=1)
            self.sparse = SparseConv2d(4, 6, 5)
            self.pac = PacConv2d(6, 2, 3)

        def forward(self, x, guide, mask):
            y = self.up(self.conv(x))
            y, _ = self.sparse(y, mask)
            return self.pac(y, guide)

    x, guide, mask = torch.randn(1, 3, 10, 12), torch.randn(1, 5, 10, 12), torch.ones(1, 1, 10, 12)
    got = count_macs(Toy(), inputs=(x, guide, mask), breakdown=True)
    assert got == {"Conv2d": 5 * 6 * 8 * 3 * 9, "ConvTranspose2d": 5 * 6 * 8 * 4 * 9,
                   "SparseConv2d": 10 * 12 * 6 * 4 * 25, "PacConv2d": 10 * 12 * (2 * 6 * 9 + 9 * 5)}


def test_model_size_ordering():
    sizes = {v: (count_parameters(m := SelfDeco(v, "resnet18", width=0.25)), count_macs(m, 96, 128)) for v in VARIANTS}
    assert sizes["2e-1d"] == sizes["2es-1d"]  # sparse convolutions add no parameters and no multiply-adds
    assert sizes["2es-1dp"][0] > sizes["2es-1d"][0] > sizes["1e-1d"][0]
    assert sizes["2es-1dp"][1] > sizes["2es-1d"][1] > sizes["1e-1d"][1]
    breakdown = count_macs(SelfDeco("2es-1dp", "resnet18", width=0.25), 96, 128, breakdown=True)
    assert breakdown["PacConv2d"] > 0 and breakdown["SparseConv2d"] > 0


def test_validation():
    with pytest.raises(ValueError, match="variant"):
        SelfDeco("3e-1d")
    with pytest.raises(ValueError, match="name"):
        SelfDeco(encoder="resnet50")
    with pytest.raises(ValueError, match="min_depth"):
        SelfDeco(min_depth=5.0, max_depth=1.0)
    model = SelfDeco("2es-1d", "resnet18", width=0.125)
    rgb, sparse = _inputs(1, 32, 32)
    with pytest.raises(ValueError, match=r"rgb: expected shape \(B, 3, H, W\), got \(1, 2, 32, 32\)"):
        model(rgb[:, :2], sparse)
    with pytest.raises(ValueError, match=r"sparse: expected shape \(1, 1, 32, 32\) to match rgb, got \(1, 1, 16, 32\)"):
        model(rgb, sparse[:, :, :16])
    with pytest.raises(ValueError, match=r"sparse: expected a torch.Tensor of shape \(B, 1, H, W\), got ndarray"):
        model(rgb, sparse.numpy())
    with pytest.raises(ValueError, match="prior: this model has no prior"):
        model(rgb, sparse, torch.zeros(1, 2, 32, 32))
    with_prior = SelfDeco("2es-1d", "resnet18", width=0.125, prior="linear")
    with pytest.raises(ValueError, match=r"prior \(fill, mask\): expected shape \(1, 2, 32, 32\), got \(1, 1, "):
        with_prior(rgb, sparse, torch.zeros(1, 1, 32, 32))


def test_init_depth_starts_the_output_near_that_depth():
    torch.manual_seed(0)
    rgb, sparse = torch.rand(1, 3, 48, 64), torch.zeros(1, 1, 48, 64)
    default = SelfDeco(variant="2es-1dp", encoder="resnet18", width=0.125)(rgb, sparse)["depth"]
    torch.manual_seed(0)
    model = SelfDeco(variant="2es-1dp", encoder="resnet18", width=0.125, init_depth=3.0)
    depth = model(rgb, sparse)["depth"]
    assert float(default.detach().median()) < 0.5  # the sigmoid midpoint: ~0.2 m
    assert 2.0 < float(depth.detach().median()) < 4.5
    with pytest.raises(ValueError, match="init_depth"):
        SelfDeco(encoder="resnet18", width=0.125, init_depth=20.0)

"""torchvision's ImageNet ResNet-18 / ResNet-34 weights: where they live on this machine, how they are checked.

The paper's RGB encoder is an ImageNet-pretrained ResNet-34. selfdeco_lite never downloads at run time:
``python data_scripts/download_imagenet_resnet.py --arch resnet34`` fetches torchvision's file once into
:func:`cache_dir`, and ``TrainConfig(imagenet_weights="auto")`` (the paper recipe's default) finds it there --
or in torch's own hub cache, where ``torchvision.models.resnet34(weights="IMAGENET1K_V1")`` puts it.

Files are torchvision's ``IMAGENET1K_V1`` state dicts, named ``<arch>-<hash>.pth`` where ``<hash>`` is the
first 8 hex digits of the file's SHA-256 (torch.hub's ``check_hash`` convention); :func:`verify_hash_prefix`
checks exactly that. The older names of the same weights (``resnet18-5c106cde.pth``, ``resnet34-333f7ec4.pth``,
torchvision before 0.13) are found too.

Licence: the weights are published by the PyTorch project with torchvision (BSD-3-Clause code); they were
trained on ImageNet, whose terms allow non-commercial research and educational use -- check them before any
other use. selfdeco_lite never ships the files.

Loading into a model: :func:`selfdeco_lite.model.load_imagenet_weights` (width 1.0 only).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from ..utils import sha256_file

__all__ = ["CACHE_ENV", "ImagenetWeights", "TORCHVISION_RESNETS", "cache_dir", "torch_hub_dir", "candidates",
           "find_imagenet_weights", "verify_hash_prefix", "resolve_imagenet_weights"]

CACHE_ENV = "SELFDECO_CACHE"
"""Environment variable that moves selfdeco_lite's cache (default ``~/.cache/selfdeco_lite``)."""


@dataclass(frozen=True)
class ImagenetWeights:
    """One torchvision weights file: ``url``; ``filename`` (``<arch>-<hash>.pth``); older ``aliases``."""

    arch: str
    url: str
    aliases: tuple[str, ...] = ()

    @property
    def filename(self) -> str:
        return self.url.rsplit("/", 1)[1]

    @property
    def hash_prefix(self) -> str:
        """The SHA-256 prefix in the file name (torch.hub's convention)."""
        return _hash_prefix(self.filename)


TORCHVISION_RESNETS: dict[str, ImagenetWeights] = {
    "resnet18": ImagenetWeights("resnet18", "https://download.pytorch.org/models/resnet18-f37072fd.pth",
                                aliases=("resnet18-5c106cde.pth",)),
    "resnet34": ImagenetWeights("resnet34", "https://download.pytorch.org/models/resnet34-b627a593.pth",
                                aliases=("resnet34-333f7ec4.pth",)),
}
"""torchvision's ``IMAGENET1K_V1`` ResNet weights, by encoder name (``TrainConfig.encoder``)."""


def _hash_prefix(filename: str) -> str:
    stem = filename.rsplit(".", 1)[0]
    prefix = stem.rsplit("-", 1)[-1]
    if not prefix or any(c not in "0123456789abcdef" for c in prefix):
        raise ValueError(f"{filename}: no '-<hex>' SHA-256 prefix in the name")
    return prefix


def cache_dir() -> Path:
    """``$SELFDECO_CACHE/imagenet``, else ``~/.cache/selfdeco_lite/imagenet``."""
    root = os.environ.get(CACHE_ENV)
    return (Path(root) if root else Path.home() / ".cache" / "selfdeco_lite") / "imagenet"


def torch_hub_dir() -> Path:
    """torch.hub's checkpoint folder: ``$TORCH_HOME/hub/checkpoints``, else ``~/.cache/torch/hub/checkpoints``
    (``$XDG_CACHE_HOME/torch`` when that is set), as ``torch.hub.get_dir`` computes it."""
    home = os.environ.get("TORCH_HOME")
    if not home:
        xdg = os.environ.get("XDG_CACHE_HOME")
        home = str(Path(xdg) / "torch") if xdg else str(Path.home() / ".cache" / "torch")
    return Path(home) / "hub" / "checkpoints"


def _spec(arch: str) -> ImagenetWeights:
    if arch not in TORCHVISION_RESNETS:
        raise ValueError(f"arch: ImageNet weights exist for {sorted(TORCHVISION_RESNETS)}, got {arch!r}")
    return TORCHVISION_RESNETS[arch]


def candidates(arch: str) -> list[Path]:
    """Where :func:`find_imagenet_weights` looks, in order: this package's cache, then torch.hub's."""
    spec = _spec(arch)
    names = (spec.filename, *spec.aliases)
    return [folder / name for folder in (cache_dir(), torch_hub_dir()) for name in names]


def verify_hash_prefix(path: str | os.PathLike, expected: str | None = None) -> None:
    """Check that ``path``'s SHA-256 starts with ``expected`` (default: the prefix in its own file name).

    Raises:
        FileNotFoundError: no such file.
        ValueError: the digest does not match (the message names the file and both values).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"ImageNet weights not found: {path}")
    expected = expected or _hash_prefix(path.name)
    digest = sha256_file(path)
    if not digest.startswith(expected):
        raise ValueError(f"{path}: sha256 {digest[:16]}... does not start with {expected} (a damaged or "
                         "different file); delete it and download it again")


def find_imagenet_weights(arch: str) -> Path | None:
    """The first existing file of :func:`candidates` (not yet verified), or ``None``."""
    return next((p for p in candidates(arch) if p.is_file()), None)


def resolve_imagenet_weights(value: str | None, arch: str, width: float = 1.0) -> tuple[Path | None, str]:
    """What ``TrainConfig.imagenet_weights`` means for an encoder: ``(file or None, one line saying so)``.

    Args:
        value: ``None`` (train from scratch), ``"auto"`` (the cached torchvision file when present, else from
            scratch) or a path to a torchvision-format state dict.
        arch: ``"resnet18"`` or ``"resnet34"`` (``TrainConfig.encoder``).
        width: the network's channel width; ImageNet weights exist for 1.0 only, so ``"auto"`` with another
            width trains from scratch (and says so).

    Raises:
        FileNotFoundError: an explicit path that does not exist.
        ValueError: a file found by ``"auto"`` whose SHA-256 does not match its name.
    """
    if value is None:
        return None, "RGB encoder: random initialisation (imagenet_weights = none)"
    if value != "auto":
        path = Path(value)
        if not path.is_file():
            raise FileNotFoundError(f"imagenet_weights: {path} not found (or use 'auto' / 'none')")
        return path, f"RGB encoder: ImageNet weights from {path}"
    if width != 1.0:
        return None, (f"RGB encoder: random initialisation -- ImageNet weights exist for width 1.0, this network "
                      f"has width {width:g}")
    found = find_imagenet_weights(arch)
    if found is None:
        return None, (f"RGB encoder: random initialisation -- no ImageNet {arch} weights in {cache_dir()} or "
                      f"{torch_hub_dir()}; `python data_scripts/download_imagenet_resnet.py --arch {arch}` "
                      "fetches them (the paper starts from them)")
    verify_hash_prefix(found)
    return found, f"RGB encoder: ImageNet weights from {found}"

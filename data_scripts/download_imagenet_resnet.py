"""Download torchvision's ImageNet ResNet-18 / ResNet-34 weights (the paper's encoder start), hash-checked.

    python data_scripts/download_imagenet_resnet.py                    # resnet34 into ~/.cache/selfdeco_lite/imagenet/
    python data_scripts/download_imagenet_resnet.py --arch resnet18
    python data_scripts/download_imagenet_resnet.py --dry-run          # say what would happen; no network

Training with ``--imagenet-weights auto`` (the paper recipe's default) then finds the file
(:func:`selfdeco_lite.datasets.imagenet.resolve_imagenet_weights`); a file torchvision already downloaded into
torch's hub cache is found as well, so this script says so and downloads nothing.

The files are torchvision's ``IMAGENET1K_V1`` state dicts from download.pytorch.org. Their names carry the first
8 hex digits of their SHA-256 (torch.hub's convention), which is checked before the file is moved into place.
The download resumes from a ``.part`` file after an interruption (HTTP Range).

Licence: published by the PyTorch project with torchvision (BSD-3-Clause); trained on ImageNet, whose terms
allow non-commercial research and educational use. selfdeco_lite never ships them.
"""

from __future__ import annotations

import argparse
import os
import sys
import urllib.request
from pathlib import Path

from selfdeco_lite.datasets import download as dl
from selfdeco_lite.datasets import imagenet

LICENCE_NOTICE = """\
torchvision ImageNet weights (IMAGENET1K_V1), https://download.pytorch.org/models/
Published with torchvision (BSD-3-Clause); trained on ImageNet: its terms allow non-commercial research and
educational use. Do not commit the file to a repository.
"""


def unverified_path(out: Path) -> Path:
    """Where the bytes land before the hash check (its ``.part`` sibling holds an interrupted transfer)."""
    return out.with_name(out.name + ".unverified")


def plan(arch: str, out: Path) -> list[str]:
    """What a download of ``arch`` to ``out`` would do, without touching the network (``--dry-run``)."""
    spec = imagenet.TORCHVISION_RESNETS[arch]
    lines = [f"url:         {spec.url}", f"destination: {out}", f"expected:    sha256 starting with {spec.hash_prefix}"]
    found = imagenet.find_imagenet_weights(arch)
    if found is not None:
        lines.append(f"already present: {found} (would verify it and download nothing)")
        return lines
    part = Path(str(unverified_path(out)) + ".part")
    lines.append(f"would resume {part} from byte {part.stat().st_size}" if part.exists() else
                 f"would download to {part}, check the hash, then rename to {out.name}")
    return lines


def download(arch: str, out: Path, progress: bool = True, opener=urllib.request.urlopen,
             timeout: float = 60.0, url: str | None = None) -> Path:
    """Fetch ``arch``'s file to ``out`` (resumable), check its SHA-256 prefix, then move it into place.

    A file that fails the check is deleted and raises ``ValueError``; ``out`` never holds unchecked bytes.
    ``opener`` is ``urllib.request.urlopen`` (a fake server in tests), ``url`` overrides the official one (tests).
    """
    spec = imagenet.TORCHVISION_RESNETS[arch]
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = unverified_path(out)
    dl.download(url or spec.url, tmp, progress=progress, timeout=timeout, opener=opener)
    try:
        imagenet.verify_hash_prefix(tmp, spec.hash_prefix)
    except ValueError:
        tmp.unlink()
        raise
    os.replace(tmp, out)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--arch", choices=sorted(imagenet.TORCHVISION_RESNETS), default="resnet34",
                    help="encoder (default resnet34, the paper's)")
    ap.add_argument("--out", type=Path, default=None,
                    help="destination file (default: the cache, where --imagenet-weights auto looks)")
    ap.add_argument("--dry-run", action="store_true", help="print what would happen; no network access")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    spec = imagenet.TORCHVISION_RESNETS[args.arch]
    out = args.out or imagenet.cache_dir() / spec.filename
    print(LICENCE_NOTICE)
    if args.dry_run:
        print("\n".join(plan(args.arch, out)))
        return 0
    found = out if out.is_file() else (imagenet.find_imagenet_weights(args.arch) if args.out is None else None)
    if found is not None:
        try:
            imagenet.verify_hash_prefix(found, spec.hash_prefix)
        except ValueError as e:
            print(f"error: {e}", file=sys.stderr)
            return 1
        print(f"already present and verified: {found}")
        return 0
    try:
        path = download(args.arch, out, progress=not args.quiet)
    except (OSError, ValueError) as e:  # URLError, HTTPError, timeouts, disk errors; a wrong hash
        print(f"error: download of {spec.url} failed: {e}. Rerun to resume.", file=sys.stderr)
        return 1
    print(f"saved {path} (verified). `train --imagenet-weights auto` finds it; or pass the path.")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Download the official R2D2 keypoint weights ``r2d2_WASF_N16.pt`` (naver/r2d2), sha256-verified.

    python data_scripts/download_r2d2.py                 # to ~/.cache/selfdeco_lite/weights/
    python data_scripts/download_r2d2.py --out PATH.pt
    python data_scripts/download_r2d2.py --dry-run       # say what would happen; no network

The weights are licensed **CC BY-NC-SA 3.0 (non-commercial use only)** by NAVER Corp.; selfdeco_lite
never ships them and you download them yourself. The file comes from a pinned commit of the official
repository, so its bytes are known: the download resumes from a ``.part`` file after an interruption
(HTTP Range), is checked for size and sha256, and only then is renamed into place.

Use it with ``selfdeco_lite.keypoints.detect_and_describe(img, "r2d2", weights=PATH)`` or
``python -m selfdeco_lite poses DATA --method r2d2 --weights PATH``.
"""

from __future__ import annotations

import argparse
import sys
import urllib.request
from pathlib import Path

from selfdeco_lite.datasets import download as dl
from selfdeco_lite.keypoints import R2D2_SHA256
from selfdeco_lite.utils import sha256_file

COMMIT = "0ff8f6afcbea91f19613d0cb7d93143a977830f5"
URL = f"https://raw.githubusercontent.com/naver/r2d2/{COMMIT}/models/r2d2_WASF_N16.pt"
SHA256 = R2D2_SHA256  # the library checks the same bytes when it loads them
SIZE = 1950677
DEFAULT_OUT = Path.home() / ".cache" / "selfdeco_lite" / "weights" / "r2d2_WASF_N16.pt"

LICENCE_NOTICE = f"""\
R2D2 weights (Revaud et al., NeurIPS 2019), https://github.com/naver/r2d2 at commit {COMMIT[:7]}
Licence: CC BY-NC-SA 3.0 -- NON-COMMERCIAL use only, share-alike, attribution to NAVER Corp.
Anything derived from these weights inherits that licence. Do not commit the file to a repository.
"""


def verify(path: Path, sha256: str = SHA256, size: int = SIZE) -> tuple[bool, str]:
    """Whether ``path`` holds the expected bytes; the message says what differs."""
    path = Path(path)
    if not path.is_file():
        return False, f"{path}: not found"
    n = path.stat().st_size
    if n != size:
        return False, f"{path}: {n} bytes, expected {size}"
    got = sha256_file(path)
    if got != sha256:
        return False, f"{path}: sha256 {got}, expected {sha256}"
    return True, f"{path}: ok (sha256 {sha256[:12]}..., {size} bytes)"


def part_path(out: Path) -> Path:
    return out.with_name(out.name + ".part")


def plan(out: Path) -> list[str]:
    """What a download to ``out`` would do, without touching the network (``--dry-run``)."""
    out = Path(out)
    lines = [f"url:         {URL}", f"destination: {out}", f"expected:    {SIZE} bytes, sha256 {SHA256}"]
    if out.exists():
        ok, msg = verify(out)
        lines.append(f"existing file verifies: {msg}" if ok else f"existing file is WRONG ({msg}); rerun with --force")
        return lines
    part = part_path(out)
    if part.exists():
        n = part.stat().st_size
        lines.append(f"would resume {part} from byte {n} of {SIZE}" if n < SIZE else
                     f"{part} is complete ({n} bytes): would verify it and move it into place")
    else:
        lines.append(f"would download {SIZE} bytes to {part}, verify, then rename to {out.name}")
    return lines


def download(out: Path, url: str = URL, sha256: str = SHA256, size: int = SIZE, progress: bool = True,
             opener=urllib.request.urlopen, timeout: float = 60.0) -> Path:
    """Download ``url`` to ``out`` with the library's resumable, verified download
    (:func:`selfdeco_lite.datasets.download.download`: through ``out.part``, HTTP Range resume, retries, size and
    sha256 checked before the rename). ``opener`` is ``urllib.request.urlopen`` (a fake server in tests)."""
    return dl.download(url, out, size=size, sha256=sha256, progress=progress, timeout=timeout, opener=opener)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="destination file (default: %(default)s)")
    ap.add_argument("--dry-run", action="store_true", help="print what would happen; no network access")
    ap.add_argument("--force", action="store_true", help="replace an existing file that fails verification")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    print(LICENCE_NOTICE)
    if args.dry_run:
        print("\n".join(plan(args.out)))
        return 0
    if args.out.exists():
        ok, msg = verify(args.out)
        if ok:
            print(f"already present: {msg}")
            return 0
        if not args.force:
            print(f"error: {msg}; rerun with --force to replace it", file=sys.stderr)
            return 1
        args.out.unlink()
    try:
        path = download(args.out, progress=not args.quiet)
    except (OSError, ValueError) as e:  # URLError, HTTPError, timeouts, disk errors (OSError); bad size/checksum
        print(f"error: download of {URL} failed: {e}. Rerun to resume from {part_path(args.out)}.", file=sys.stderr)
        return 1
    print(f"saved {path} (verified). Use it with weights={str(path)!r}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

#!/usr/bin/env python
"""Download and prepare NYU Depth v2 for selfdeco_lite.

Steps (``--what``, comma separated; default ``labeled``):

  labeled    nyu_depth_v2_labeled.mat (~2.8 GB, MATLAB v7.3) + splits.mat -> ROOT/
             (the 654 official test images; ``evaluate ROOT --protocol nyuv2``)
  sequences  Ma and Karaman's sparse-to-dense HDF5 archive nyudepthv2.tar.gz (~32 GB) -> ROOT/nyudepthv2/,
             then sequence folders ROOT/sequences/train/<scene>/ (temporally ordered frames, exactly
             --samples sparse points each, K = the NYU colour camera) for self-supervised training

    python data_scripts/prepare_nyuv2.py --root data/nyuv2 --dry-run
    python data_scripts/prepare_nyuv2.py --root data/nyuv2 --what labeled
    python data_scripts/prepare_nyuv2.py --root data/nyuv2 --what sequences --samples 500 --yes

Downloads resume when re-run; the archive is extracted safely and only once. NYU Depth v2: Silberman,
Hoiem, Kohli and Fergus, ECCV 2012 -- research use, cite the paper (the page states no formal licence).
The HDF5 archive is derived from it by Ma and Karaman (ICRA 2018); their repository states no licence.
Its server is often down: point --mirror-hdf5 at a copy (URL or file:///path/nyudepthv2.tar.gz).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from selfdeco_lite.datasets import download as dl
from selfdeco_lite.datasets import nyuv2

NYU = "http://horatio.cs.nyu.edu/mit/silberman"
NYU_LICENCE = "NYU Depth V2 (Silberman et al., ECCV 2012): research use, cite the paper; no formal licence stated"
HDF5_LICENCE = "derived from NYU Depth V2 by Ma and Karaman (sparse-to-dense, ICRA 2018); no licence stated"
GB = 1_000_000_000

LABELED = dl.Resource("nyuv2-labeled", f"{NYU}/nyu_depth_v2/nyu_depth_v2_labeled.mat", "nyu_depth_v2_labeled.mat",
                      approx_size=int(2.8 * GB), licence=NYU_LICENCE, note="1449 labelled frames, MATLAB v7.3 (HDF5)")
SPLITS = dl.Resource("nyuv2-splits", f"{NYU}/indoor_seg_sup/splits.mat", "splits.mat", approx_size=3_000,
                     licence=NYU_LICENCE, note="trainNdxs (795) and testNdxs (654), 1-based, MATLAB v5")
HDF5 = dl.Resource("nyuv2-sparse-to-dense", "http://datasets.lids.mit.edu/sparse-to-dense/data/nyudepthv2.tar.gz",
                   "nyudepthv2.tar.gz", approx_size=32 * GB, licence=HDF5_LICENCE,
                   note="nyudepthv2/{train/<scene>,val/official}/*.h5; the server is often down: use --mirror-hdf5")


def _with_url(r: dl.Resource, url: str | None) -> dl.Resource:
    if not url:
        return r
    return dl.Resource(r.name, url, r.filename, r.approx_size, r.size, r.sha256, r.md5, r.licence, r.note)


def _labeled_resources(args) -> list[dl.Resource]:
    base = args.mirror.rstrip("/") if args.mirror else None
    return [_with_url(LABELED, f"{base}/{LABELED.filename}" if base else None),
            _with_url(SPLITS, f"{base}/{SPLITS.filename}" if base else None)]


def verify_labeled(mat: Path, splits: Path) -> list[str]:
    """Check what can be checked: 1449 images of 480x640, a 654 / 795 split covering them. Returns problems."""
    problems = []
    n = nyuv2.nyuv2_labeled_count(mat)
    if n != nyuv2.NYU_NUM_LABELED:
        problems.append(f"{mat}: {n} images, expected {nyuv2.NYU_NUM_LABELED}")
    first = next(nyuv2.read_nyuv2_labeled(mat, [0]))
    if first["rgb"].shape != (*nyuv2.NYU_SIZE, 3):
        problems.append(f"{mat}: images are {first['rgb'].shape}, expected (480, 640, 3)")
    split = nyuv2.read_nyuv2_split(splits)
    if split["test"].size != nyuv2.NYU_NUM_TEST:
        problems.append(f"{splits}: {split['test'].size} test indices, expected {nyuv2.NYU_NUM_TEST}")
    if "train" in split:
        both = np.concatenate([split["train"], split["test"]])
        if np.unique(both).size != both.size or both.size != n:
            problems.append(f"{splits}: train and test do not partition the {n} images")
    if split["test"].max() >= n:
        problems.append(f"{splits}: test index {split['test'].max() + 1} beyond the {n} images")
    return problems


def step_labeled(args) -> int:
    res = _labeled_resources(args)
    if not dl.confirm(res, args.root, assume_yes=args.yes):
        return 1
    mat, splits = (dl.download(r.url, args.root / r.filename, size=r.size, progress=not args.quiet) for r in res)
    problems = verify_labeled(mat, splits)
    for p in problems:
        print(f"error: {p}", file=sys.stderr)
    if problems:
        return 1
    print(f"NYUv2 labeled: {nyuv2.NYU_NUM_LABELED} images, {nyuv2.NYU_NUM_TEST} official test indices in {args.root}")
    print(f"evaluate with: python -m selfdeco_lite evaluate {args.root} "
          "--protocol nyuv2 --baseline ipbasic --samples 500")
    return 0


def step_sequences(args) -> int:
    downloads = args.root / "downloads"
    r = _with_url(HDF5, args.mirror_hdf5)
    if not dl.confirm([r], downloads, assume_yes=args.yes):
        return 1
    archive = dl.download(r.url, downloads / r.filename, progress=not args.quiet)
    dl.extract_once(archive, args.root, progress=not args.quiet)
    src = args.root / "nyudepthv2"
    n_val = sum(1 for _ in (src / "val" / "official").glob("*.h5")) if (src / "val" / "official").is_dir() else 0
    scenes = sorted(p for p in (src / "train").iterdir() if p.is_dir()) if (src / "train").is_dir() else []
    n_train = sum(sum(1 for _ in s.glob("*.h5")) for s in scenes)
    print(f"HDF5 archive: {len(scenes)} training scenes with {n_train} frames, {n_val} val/official frames")
    if n_val != nyuv2.NYU_NUM_TEST or not scenes:
        print(f"error: expected {nyuv2.NYU_NUM_TEST} files in val/official and training scenes in {src}",
              file=sys.stderr)
        return 1
    if args.delete_archives:
        archive.unlink(missing_ok=True)
    paths = nyuv2.convert_nyuv2_h5(src, args.root / "sequences", split="train", samples=args.samples, seed=args.seed,
                                size=args.size, scenes=args.scenes, max_frames=args.max_frames,
                                progress=not args.quiet)
    print(f"{len(paths)} sequence folders under {args.root / 'sequences' / 'train'}; train with: "
          f"python -m selfdeco_lite train {args.root / 'sequences' / 'train'} --out runs/nyuv2")
    return 0


def dry_run(args) -> int:
    print(f"NYU Depth v2 -> {args.root}  (nothing is downloaded with --dry-run)")
    if "labeled" in args.what:
        dl.print_plan(_labeled_resources(args), args.root)
    if "sequences" in args.what:
        dl.print_plan([_with_url(HDF5, args.mirror_hdf5)], args.root / "downloads",
                      extra=[f"then: safe extraction to {args.root / 'nyudepthv2'}, sequence folders under "
                             f"{args.root / 'sequences' / 'train'} ({args.samples} samples per frame, "
                             f"size {args.size})"])
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", type=Path, default=Path("data/nyuv2"), help="where everything goes (default data/nyuv2)")
    p.add_argument("--what", default="labeled", help="comma-separated steps: labeled, sequences (default labeled)")
    p.add_argument("--samples", type=int, default=500, help="sequences: sparse points per frame (default 500)")
    p.add_argument("--seed", type=int, default=0, help="sequences: sampling seed (default 0)")
    p.add_argument("--size", choices=("native", "crop"), default="crop",
                   help="sequences: the 228x304 crop of the evaluation protocol (default: the same point density "
                        "as the test) or native 480x640")
    p.add_argument("--scenes", nargs="*", default=None, metavar="SCENE", help="sequences: only these scenes")
    p.add_argument("--max-frames", type=int, default=None, help="sequences: at most N frames per scene")
    p.add_argument("--mirror", default=None, metavar="URL",
                   help="labeled: a base URL (or file:///dir) holding nyu_depth_v2_labeled.mat and splits.mat")
    p.add_argument("--mirror-hdf5", default=None, metavar="URL", help="sequences: another URL for nyudepthv2.tar.gz")
    dl.add_common_arguments(p, "the archive")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    args.what = [w.strip() for w in args.what.split(",") if w.strip()]
    bad = sorted(set(args.what) - {"labeled", "sequences"})
    if bad:
        raise SystemExit(f"error: unknown step {bad}")
    if args.dry_run:
        return dry_run(args)
    for name, step in (("labeled", step_labeled), ("sequences", step_sequences)):
        if name in args.what:
            rc = step(args)
            if rc:
                return rc
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

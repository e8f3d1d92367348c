#!/usr/bin/env python
"""Download and prepare KITTI depth completion for selfdeco_lite.

Steps (``--what``, comma separated; default ``selection``):

  selection  data_depth_selection.zip (~2 GB) -> ROOT/depth_selection/val_selection_cropped/
             (1000 validation frames; the evaluation protocol: ``evaluate ROOT --protocol kitti``)
  depth      data_depth_annotated.zip (~14 GB) + data_depth_velodyne.zip (~5 GB) -> ROOT/depth/{train,val}/
  raw        the raw synced drives those archives annotate (+ per-date calibration) -> ROOT/raw/, then
             sequence folders ROOT/sequences/{train,val}/<drive>_image_02/ for self-supervised training

    python data_scripts/prepare_kitti.py --root data/kitti --dry-run
    python data_scripts/prepare_kitti.py --root data/kitti --what selection --yes
    python data_scripts/prepare_kitti.py --root data/kitti --what depth,raw --split val --yes

Downloads resume when re-run; archives are extracted safely (no path traversal, no links out of the
target) and only once. KITTI is licensed CC BY-NC-SA 3.0 (non-commercial); cite Geiger et al. (IJRR
2013) and Uhrig et al. (3DV 2017).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from selfdeco_lite.datasets import download as dl
from selfdeco_lite.datasets import kitti
from selfdeco_lite.utils import progress_bar

S3 = "https://s3.eu-central-1.amazonaws.com/avg-kitti"
LICENCE = "KITTI, CC BY-NC-SA 3.0 (non-commercial, share-alike); cite Geiger et al. 2013 and Uhrig et al. 2017"
GB = 1_000_000_000

SELECTION = dl.Resource("kitti-depth-selection", f"{S3}/data_depth_selection.zip", "data_depth_selection.zip",
                        approx_size=2 * GB, licence=LICENCE,
                        note="val_selection_cropped (1000 frames) + the anonymous test sets")
ANNOTATED = dl.Resource("kitti-depth-annotated", f"{S3}/data_depth_annotated.zip", "data_depth_annotated.zip",
                        approx_size=14 * GB, licence=LICENCE, note="proj_depth/groundtruth for train and val drives")
VELODYNE = dl.Resource("kitti-depth-velodyne", f"{S3}/data_depth_velodyne.zip", "data_depth_velodyne.zip",
                       approx_size=5 * GB, licence=LICENCE, note="proj_depth/velodyne_raw for train and val drives")
SELECTION_COUNT = 1000


def raw_drive(drive: str) -> dl.Resource:
    """``2011_09_26_drive_0001_sync`` -> ``raw_data/2011_09_26_drive_0001/2011_09_26_drive_0001_sync.zip``."""
    base = drive[: -len("_sync")] if drive.endswith("_sync") else drive
    return dl.Resource(f"kitti-raw-{base}", f"{S3}/raw_data/{base}/{base}_sync.zip", f"{base}_sync.zip",
                       licence=LICENCE, note="size not listed in advance (0.1-4 GB per drive)")


def raw_calib(date: str) -> dl.Resource:
    return dl.Resource(f"kitti-calib-{date}", f"{S3}/raw_data/{date}_calib.zip", f"{date}_calib.zip",
                       approx_size=5_000, licence=LICENCE)


def _mirrored(r: dl.Resource, mirror: str | None) -> dl.Resource:
    if not mirror:
        return r
    return dl.Resource(r.name, r.url.replace(S3, mirror.rstrip("/")), r.filename, r.approx_size, r.size, r.sha256,
                       r.md5, r.licence, r.note)


def _fetch(resources: list[dl.Resource], downloads: Path, args) -> list[Path] | None:
    resources = [_mirrored(r, args.mirror) for r in resources]
    if not dl.confirm(resources, downloads, assume_yes=args.yes):
        return None
    return [dl.download(r.url, downloads / r.filename, size=r.size, sha256=r.sha256, md5=r.md5,
                        progress=not args.quiet) for r in resources]


def _done(archive: Path, args) -> None:
    if args.delete_archives:
        archive.unlink(missing_ok=True)


def step_selection(args) -> int:
    root, downloads = args.root, args.root / "downloads"
    got = _fetch([SELECTION], downloads, args)
    if got is None:
        return 1
    dl.extract_once(got[0], root, progress=not args.quiet)
    sel = kitti.find_kitti_val_selection(root)
    counts = {d: sum(1 for _ in (sel / d).iterdir())
              for d in ("image", "velodyne_raw", "groundtruth_depth", "intrinsics")}
    if set(counts.values()) != {SELECTION_COUNT}:
        print(f"error: expected {SELECTION_COUNT} files in each folder of {sel}, found {counts}", file=sys.stderr)
        return 1
    frames = kitti.list_kitti_val_selection(sel)  # checks the official names and that every frame is complete
    print(f"val_selection_cropped: {len(frames)} complete frames in {sel}")
    print(f"evaluate with: python -m selfdeco_lite evaluate {root} --protocol kitti --baseline ipbasic")
    _done(got[0], args)
    return 0


def _depth_root(root: Path) -> Path:
    return root / "depth"


def step_depth(args) -> int:
    downloads = args.root / "downloads"
    got = _fetch([ANNOTATED, VELODYNE], downloads, args)
    if got is None:
        return 1
    for archive in got:
        dl.extract_once(archive, _depth_root(args.root), progress=not args.quiet)
    drives = kitti.list_kitti_dc_drives(_depth_root(args.root))
    n = {s: sum(1 for v in drives.values() if v == s) for s in ("train", "val")}
    print(f"depth archives: {n['train']} train and {n['val']} val drives under {_depth_root(args.root)}")
    for archive in got:
        _done(archive, args)
    return 0


def _selected_drives(args) -> dict[str, str]:
    drives = kitti.list_kitti_dc_drives(_depth_root(args.root))
    drives = {d: s for d, s in drives.items() if s in args.split}
    if args.drives:
        unknown = sorted(set(args.drives) - set(drives))
        if unknown:
            raise SystemExit(f"error: drives not in the depth archives (split {args.split}): {unknown[:5]}")
        drives = {d: drives[d] for d in args.drives}
    return drives


def step_raw(args) -> int:
    root, downloads = args.root, args.root / "downloads"
    drives = _selected_drives(args)
    dates = sorted({d[:10] for d in drives})
    resources = [raw_calib(date) for date in dates] + [raw_drive(d) for d in drives]
    pending = [r for r in resources if not (downloads / r.filename).is_file()]
    if pending:
        print(f"note: {len(drives)} drive(s); raw drive sizes are not listed in advance (0.1-4 GB each), so "
              "the disk check below cannot count them: leave room", file=sys.stderr)
        if not dl.confirm([_mirrored(r, args.mirror) for r in pending], downloads, assume_yes=args.yes, large=0):
            return 1
    for date in dates:
        r = _mirrored(raw_calib(date), args.mirror)
        dl.extract_once(dl.download(r.url, downloads / r.filename, progress=not args.quiet), root / "raw",
                        progress=not args.quiet)
    for drive, split in progress_bar(list(drives.items()), desc="drives", enabled=not args.quiet):
        r = _mirrored(raw_drive(drive), args.mirror)
        archive = dl.download(r.url, downloads / r.filename, progress=not args.quiet)
        dl.extract_once(archive, root / "raw", progress=not args.quiet)
        paths = kitti.convert_kitti_drive(root / "raw", _depth_root(root), drive, root / "sequences" / split,
                                       camera=args.camera, max_frames=args.max_frames, progress=not args.quiet)
        print(f"{drive}: {', '.join(p.name for p in paths)}")
        _done(archive, args)
    print(f"sequence folders under {root / 'sequences'}; train with: python -m selfdeco_lite train "
          f"{root / 'sequences' / 'train'} --out runs/kitti")
    return 0


def dry_run(args) -> int:
    downloads = args.root / "downloads"
    print(f"KITTI depth completion -> {args.root}  (nothing is downloaded with --dry-run)")
    plan = []
    if "selection" in args.what:
        plan += [SELECTION]
    if "depth" in args.what:
        plan += [ANNOTATED, VELODYNE]
    extra = []
    if "raw" in args.what:
        try:
            drives = _selected_drives(args)
            plan += [raw_calib(d) for d in sorted({d[:10] for d in drives})] + [raw_drive(d) for d in drives]
        except FileNotFoundError:
            extra.append("raw: the drive list comes from the depth archives (run --what depth first); each drive is "
                         f"{S3}/raw_data/<date>_drive_<NNNN>/<date>_drive_<NNNN>_sync.zip plus <date>_calib.zip")
    dl.print_plan([_mirrored(r, args.mirror) for r in plan], downloads, extra=extra)
    print("then: safe extraction into", args.root, "and, for raw, sequence folders under", args.root / "sequences")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", type=Path, default=Path("data/kitti"), help="where everything goes (default data/kitti)")
    p.add_argument("--what", default="selection",
                   help="comma-separated steps: selection, depth, raw (default selection)")
    p.add_argument("--split", default="train,val", help="raw: which splits' drives (default train,val)")
    p.add_argument("--drives", nargs="*", default=None, metavar="DRIVE",
                   help="raw: only these drives, e.g. 2011_09_26_drive_0002_sync")
    p.add_argument("--camera", type=int, choices=(2, 3), default=2, help="raw: colour camera 2 (left) or 3")
    p.add_argument("--max-frames", type=int, default=None, help="raw: convert at most N frames per drive")
    p.add_argument("--mirror", default=None, metavar="URL",
                   help=f"base URL replacing {S3} (a mirror, or file:///path for archives you already have)")
    dl.add_common_arguments(p, "each archive")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    args.what = [w.strip() for w in args.what.split(",") if w.strip()]
    args.split = [s.strip() for s in args.split.split(",") if s.strip()]
    bad = sorted(set(args.what) - {"selection", "depth", "raw"}) + sorted(set(args.split) - {"train", "val"})
    if bad:
        raise SystemExit(f"error: unknown step or split {bad}")
    if args.dry_run:
        return dry_run(args)
    steps = {"selection": step_selection, "depth": step_depth, "raw": step_raw}
    for name in ("selection", "depth", "raw"):
        if name in args.what:
            rc = steps[name](args)
            if rc:
                return rc
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The project's Table I on real frames: fills, the CPU recipe, its lambda_p = 0 ablation and the levers, per region.

    python benchmarks/real_bench.py --data TRAIN --val-data VAL                          # recipe + no-photo, 3 seeds
    python benchmarks/real_bench.py --data TRAIN --val-data VAL --pattern lidar --budget 1500
    python benchmarks/real_bench.py --data TRAIN --val-data VAL --runs recipe free-outside smooth-0.01 --seeds 0

``TRAIN`` is a folder of sequence folders (with ``gt/`` when ``--pattern`` resamples them; training itself never
reads gt); ``VAL`` holds sequence folders with ``gt/`` that training never sees (e.g. frames 0-209 of the real
indoor video for training, 210-279 for validation).

``--pattern`` chooses the sparse input: ``given`` (the folders' own ``sparse/``), ``uniform`` (``--points``
pixels drawn uniformly from the gt, the NYUv2 protocol) or ``lidar`` (a virtual multi-beam LiDAR at the camera,
``--beams`` over ``--elevation`` degrees, every ``--column-step`` columns; nothing above the top beam). The
resampled folders go to ``OUT/data/PATTERN/{train,val}`` and the PnP pose cache of the training folders is
computed there (offsets of every run), once.

Every run trains self-supervised (PnP poses, no gt) with the CPU recipe plus the run's overrides (``RUNS``) for
``--budget`` seconds per seed, then is scored on ``VAL`` in three regions (metres, means over images): every gt
pixel, pixels farther than ``--far`` px from every sparse point, and pixels **beyond the sensor** (above the top
measured pixel of their column). Each region's RMSE is divided by the **best** classical fill's RMSE in that
region (nearest, linear, IP-Basic), and by its lambda_p = 0 ablation's where that was run (``<run>-no-photo`` when it
is in the table, else ``no-photo``). Seeds give mean +- standard deviation. Finished runs are kept
(``OUT/<run>_s<seed>/result.json``) and reused, so an interrupted benchmark continues where it stopped; ``--fresh``
retrains. A run that chooses its weights without gt (``select_frames``, on in the CPU recipe) is scored with the
weights it chose (``RUN/best.pt``, ``best_step`` in its result); ``last-weights`` and ``--set select_frames=0
ema_decay=null`` score the last step's weights instead.

Every run is also scored on the frames it trained on (``fit_*`` keys, a second table): training never reads their
gt, so this measures what the self-supervised objective taught the network about those very frames, next to what
carries over to frames it never saw. ``--train-on val`` trains on ``VAL``'s own frames instead (again without
reading their gt) and scores on them: self-supervised fitting of the very video to be completed, which a
self-supervised method allows and a supervised one does not. It is a different protocol from the held-out one,
and its rows are named ``<run>@val``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from selfdeco_lite import evaluate, io, train
from selfdeco_lite.predict import ModelPredictor
from selfdeco_lite.utils import markdown_table

RUNS: dict[str, dict] = {
    "recipe": {},
    "no-photo": {"lambda_p": 0.0},
    "free-outside": {"outside_bound": None, "init_depth": 3.0},
    "smooth-0.01": {"lambda_s": 0.01},
    "smooth-0.001": {"lambda_s": 0.001},
    "offsets-2": {"offsets": (-2, 2)},
    "offsets-3": {"offsets": (-3, 3)},
    "offsets-1-3": {"offsets": (-3, -1, 1, 3)},
    "reference-poses": {"pose": "gt"},
    "holdout": {"holdout": (0.1, 0.4), "lambda_d": 1e-2},
    "holdout-top": {"holdout_top": (0.0, 0.6)},
    "holdout-top-no-photo": {"holdout_top": (0.0, 0.6), "lambda_p": 0.0},
    "holdout-top-unsupervised": {"holdout_top": (0.0, 0.6), "holdout_supervised": False},
    "no-automask": {"automask": False},
    "holdout-top-no-automask": {"holdout_top": (0.0, 0.6), "automask": False},
    "size-180x120": {"size": (120, 180)},
    "holdout-top-size-180x120": {"holdout_top": (0.0, 0.6), "size": (120, 180)},
    "1-scale": {"loss_scales": 1},
    "holdout-top-1-scale": {"holdout_top": (0.0, 0.6), "loss_scales": 1},
    "holdout-top-1-scale-no-photo": {"holdout_top": (0.0, 0.6), "loss_scales": 1, "lambda_p": 0.0},
    "holdout-top-own-res": {"holdout_top": (0.0, 0.6), "photo_full_res": False},
    "holdout-top-offsets-1-3": {"holdout_top": (0.0, 0.6), "offsets": (-3, -1, 1, 3)},
    "no-try": {"try_holdout_top": None},
    "no-try-no-photo": {"try_holdout_top": None, "lambda_p": 0.0},
    "lowest-score": {"try_select_tolerance": 0.0},
    "lowest-score-no-photo": {"try_select_tolerance": 0.0, "lambda_p": 0.0},
    "last-weights": {"select_frames": 0.0, "ema_decay": None},
    "select": {"ema_decay": None},
    "ema": {"select_frames": 0.0},
    "holdout-top-last-weights": {"holdout_top": (0.0, 0.6), "select_frames": 0.0, "ema_decay": None},
    "lambda-d-3e-2": {"lambda_d": 3e-2},
    "nearest-prior": {"prior": "nearest"},
    "no-full-res": {"full_res": False},
    "paper-net": {"prior": None, "outside_bound": None, "prior_reach": 0.15, "init_depth": 3.0},
    "1e-1d": {"variant": "1e-1d"}, "2e-1d": {"variant": "2e-1d"}, "2es-1d": {"variant": "2es-1d"},
    "2es-1dp": {"variant": "2es-1dp"},
}
"""Run name -> :class:`selfdeco_lite.train.TrainConfig` overrides on top of the CPU recipe."""

FILLS = {"nearest fill": "nn", "linear fill": "linear", "IP-Basic": "ipbasic"}
REGION_KEYS = (("all", "rmse"), ("far", "rmse_far"), ("beyond", "rmse_beyond"))


def prepare(args: argparse.Namespace, offsets: set[int]) -> tuple[Path, Path]:
    """The training and validation folders of ``--pattern``, resampled once; the pose cache of the folders that
    will be trained on (``--train-on``)."""
    from selfdeco_lite.pose_cache import precompute_poses

    if args.pattern == "given":
        train_dir, val_dir = args.data, args.val_data
    else:
        from selfdeco_lite import sparsify

        base = args.out / "data" / args.pattern
        kw = ({"points": args.points} if args.pattern == "uniform" else
              {"beams": args.beams, "elevation": tuple(args.elevation), "column_step": args.column_step})
        train_dir, val_dir = base / "train", base / "val"
        for src, dst in ((args.data, train_dir), (args.val_data, val_dir)):
            if not dst.is_dir():
                sparsify.sparsify_dataset(src, dst, pattern=args.pattern, seed=args.seed_data, **kw)
    precompute_poses(val_dir if args.train_on == "val" else train_dir, offsets=sorted(offsets), progress=False)
    return train_dir, val_dir


def run_name(name: str, args: argparse.Namespace) -> str:
    """The run's name in tables and folders: ``<run>@val`` when it trains on the validation frames."""
    return name + ("@val" if args.train_on == "val" else "")


def predictor(run: Path) -> ModelPredictor:
    """A run's model (``best.pt`` when it chose its weights, ``select_frames``; else its last ones), its network at
    its training size (``--size``), its depth at the frames' own size."""
    return ModelPredictor(train.kept_weights(run), size="train")


def run_once(name: str, seed: int, train_dir: Path, val_dir: Path, args: argparse.Namespace, extra: dict) -> dict:
    """Train one run for one seed (or reuse its result) and score it per region, on ``VAL`` and on the frames it
    trained on (``fit_*``; a result written before those keys existed gets them from its checkpoint)."""
    label = run_name(name, args)
    out = args.out / f"{args.pattern}_{label}{args.tag}_s{seed}"
    done = out / "result.json"
    fit_dir = val_dir if args.train_on == "val" else train_dir
    if done.is_file() and not args.fresh:
        res = json.loads(done.read_text())
    else:
        overrides = {**RUNS[name], **extra}
        if overrides.get("holdout_top") is not None:  # the run hides the top itself: no candidate to try
            overrides.setdefault("try_holdout_top", None)
        cfg = train.load_config(None, recipe="cpu", clear=[k for k, v in overrides.items() if v is None],
                                data=str(fit_dir), out=str(out), time_limit=args.budget, steps=10**9,
                                checkpoint_every=10**9, progress=False, seed=seed, **overrides)
        t0 = time.perf_counter()
        last = train.train(cfg)
        seconds = time.perf_counter() - t0
        steps = (last["step"] if last["candidate"] is None else  # every candidate's steps took the time
                 sum(c["steps"] for c in json.loads((out / "choice.json").read_text())["candidates"].values()))
        res = {"run": label, "seed": seed, "steps": last["step"], "images_per_s": steps * cfg.batch_size / seconds,
               **({"best_step": last["best_step"]} if last["best_step"] is not None else {}),
               **({"candidate": last["candidate"]} if last["candidate"] is not None else {}),
               **evaluate.evaluate_regions({"run": predictor(out)}, val_dir, args.far)["run"]}
    if "fit_rmse" not in res:
        fit = (res if fit_dir == val_dir else
               evaluate.evaluate_regions({"run": predictor(out)}, fit_dir, args.far)["run"])
        res.update({f"fit_{k}": v for k, v in fit.items() if k in dict(REGION_KEYS).values() or k == "images"})
        with io.atomic_write(done) as tmp:
            tmp.write_text(json.dumps(res, indent=1))
    return res


def figure(checkpoint: Path, val_dir: Path, path: Path) -> None:
    """Input, linear fill, model and gt on the middle validation frame (one depth range), and both error maps;
    the dashed line bounds the region beyond the sensor."""
    from selfdeco_lite import viz

    seq = io.read_sequence(io.find_sequences(val_dir)[0])
    f = seq.frame(len(seq) // 2)
    model = evaluate.predict(predictor(checkpoint.parent), f.rgb, f.sparse, seq.K)
    fill = evaluate.predict(evaluate.make_predictor(baseline="linear"), f.rgb, f.sparse, seq.K)
    lo, hi = viz.depth_range(f.gt)
    gt = np.where(f.gt > 0, f.gt, np.nan)
    err = lambda d: np.where(f.gt > 0, np.abs(d - f.gt), np.nan)  # noqa: E731
    depth = viz.depth_panels([("sparse input", viz.overlay_sparse(f.rgb, f.sparse, lo, hi)), ("linear fill", fill),
                              ("model", model), ("gt", gt)], vmin=lo, vmax=hi)
    errors = viz.error_panels([("|linear fill - gt|", err(fill)), ("|model - gt|", err(model))])
    viz.save_figure(viz.mark_sensor_top(depth, f.sparse), path)
    viz.save_figure(viz.mark_sensor_top(errors, f.sparse), path.with_name(path.stem + "_error.png"))


def ablation_of(run: str, runs) -> str | None:
    """The lambda_p = 0 ablation a row is divided by: the run's own (``<run>-no-photo``, the same overrides
    without the photometric term) when it was run, else ``no-photo``; trained on the same frames (``@val``)."""
    base, at = (run[:-4], "@val") if run.endswith("@val") else (run, "")
    own, plain = f"{base}-no-photo{at}", f"no-photo{at}"
    return own if own in runs else plain if plain in runs else None


def summarise(results: list[dict], fills: dict[str, dict], prefix: str = "") -> list[dict]:
    """One row per run: mean +- std over seeds per region, the ratio to the best fill and to ``no-photo``
    (``prefix="fit_"``: the scores on the frames each run trained on, against the fills there)."""
    best = {key: min(f[key] for f in fills.values()) for _, key in REGION_KEYS}
    runs = list(dict.fromkeys(r["run"] for r in results))
    mean = {run: {key: float(np.mean([r[prefix + key] for r in results if r["run"] == run])) for _, key in REGION_KEYS}
            for run in runs}
    rows = []
    for name, f in fills.items():
        rows.append({"method": name, "seeds": "-", "steps": "-", "img/s": "-",
                     **{f"{reg} rmse": f"{f[key]:.3f}" for reg, key in REGION_KEYS},
                     **{f"{reg} / best fill": f"{f[key] / best[key]:.3f}" for reg, key in REGION_KEYS}})
    for run in runs:
        rs = [r for r in results if r["run"] == run]
        row = {"method": run, "seeds": len(rs), "steps": int(np.mean([r["steps"] for r in rs])),
               "img/s": f"{np.mean([r['images_per_s'] for r in rs]):.2f}"}
        for reg, key in REGION_KEYS:
            v = np.array([r[prefix + key] for r in rs])
            row[f"{reg} rmse"] = f"{v.mean():.3f} +- {v.std():.3f}" if len(v) > 1 else f"{v.mean():.3f}"
        for reg, key in REGION_KEYS:
            row[f"{reg} / best fill"] = f"{mean[run][key] / best[key]:.3f}"
        ablation = ablation_of(run, mean)
        if ablation is not None:
            for reg, key in REGION_KEYS:
                row[f"{reg} / no-photo"] = f"{mean[run][key] / mean[ablation][key]:.3f}"
        rows.append(row)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, required=True, help="training sequence folders (gt/ needed by --pattern)")
    ap.add_argument("--val-data", type=Path, required=True, help="held-out sequence folders with gt/")
    ap.add_argument("--pattern", choices=("given", "uniform", "lidar"), default="given",
                    help="sparse input: the folders' own, uniform gt samples, or a virtual LiDAR (default given)")
    ap.add_argument("--points", type=int, default=500, help="uniform: points per frame (default 500)")
    ap.add_argument("--beams", type=int, default=16, help="lidar: beams (default 16)")
    ap.add_argument("--elevation", type=float, nargs=2, default=(-31.0, -1.0), metavar=("LO", "HI"),
                    help="lidar: lowest and highest beam elevation, degrees (default -31 -1)")
    ap.add_argument("--column-step", type=int, default=2, help="lidar: sample every N-th column (default 2)")
    ap.add_argument("--seed-data", type=int, default=0, help="uniform: seed of the point draws (default 0)")
    ap.add_argument("--runs", nargs="+", default=["recipe", "no-photo"], choices=sorted(RUNS))
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="training seeds (default 0 1 2)")
    ap.add_argument("--budget", type=float, default=300.0, help="training seconds per run and seed (default 300)")
    ap.add_argument("--far", type=float, default=5.0, help="radius in px of the far-from-points region (default 5)")
    ap.add_argument("--out", type=Path, default=Path("runs/real_bench"), help="data, run folders, figures, results")
    ap.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE",
                    help="extra TrainConfig overrides for every run, JSON values, sizes (H, W) "
                         "(e.g. lambda_p=0 crop=[96,128])")
    ap.add_argument("--train-on", choices=("train", "val"), default="train",
                    help="train on --data (default) or on the --val-data frames themselves, without their gt "
                         "(self-supervised fitting of the video to be completed; rows <run>@val)")
    ap.add_argument("--tag", default="", help="suffix of the run folders")
    ap.add_argument("--fresh", action="store_true", help="retrain runs that have a result already")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    extra = {k: json.loads(v) for k, v in (item.split("=", 1) for item in args.set)}
    offsets = {o for run in args.runs for o in {**RUNS[run], **extra}.get("offsets", train.CPU_RECIPE["offsets"])}
    train_dir, val_dir = prepare(args, offsets)

    def make_fills(folder: Path) -> dict[str, dict]:
        return evaluate.evaluate_regions({name: evaluate.make_predictor(baseline=b, max_depth=10.0)
                                          for name, b in FILLS.items()}, folder, args.far)

    fills = make_fills(val_dir)
    fit_fills = fills if args.train_on == "val" else make_fills(train_dir)
    results = []
    for run in args.runs:
        for seed in args.seeds:
            results.append(run_once(run, seed, train_dir, val_dir, args, extra))
            print(json.dumps(results[-1]), flush=True)
        label = run_name(run, args)
        figure(args.out / f"{args.pattern}_{label}{args.tag}_s{args.seeds[0]}" / "checkpoint.pt", val_dir,
               args.out / f"{args.pattern}_{label}{args.tag}_val_frame.png")
    rows, fit_rows = summarise(results, fills), summarise(results, fit_fills, "fit_")
    suffix = args.tag + ("_on-val" if args.train_on == "val" else "")
    with io.atomic_write(args.out / f"results_{args.pattern}{suffix}.json") as tmp:
        tmp.write_text(json.dumps({"fills": fills, "fit_fills": fit_fills, "runs": results, "table": rows,
                                   "fit_table": fit_rows, "budget_s": args.budget, "pattern": args.pattern,
                                   "train_on": args.train_on, "threads": args.threads}, indent=1))
    print(f"\n{val_dir}: pattern {args.pattern}, {args.budget:.0f} s of CPU training per run and seed, "
          f"{args.threads} threads, seeds {args.seeds} (RMSE in metres, mean over images; far: > {args.far:g} px "
          "from every sparse point; beyond: above the top sparse point of the column)\n")
    print(markdown_table(rows))
    if args.train_on == "train":
        print(f"\nThe same runs on the frames they trained on ({train_dir}; training never reads their gt), "
              "against the fills there:\n")
        print(markdown_table(fit_rows))


if __name__ == "__main__":
    main()

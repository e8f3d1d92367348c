"""Training throughput and accuracy-after-a-fixed-CPU-budget per SelfDeco variant, next to the baselines.

The project's own version of the paper's ablation table (Table I), at CPU scale:

    python benchmarks/train_bench.py                        # all four variants, 120 s each
    python benchmarks/train_bench.py --budget 300 --variants 2es-1dp 1e-1d --pose pnp

Synthesises training and held-out validation sequences (unless --data/--val-data are given), measures
training images/s at 160x120 for each variant, trains each for ``--budget`` seconds of wall time with
the CPU recipe of :data:`selfdeco_lite.train.CPU_RECIPE`, and evaluates on the held-out sequences
(RMSE, MAE, AbsRel, delta1; metres, mean over images) together with nearest-neighbour fill and
IP-Basic. Prints a Markdown table.

``--speed`` measures training speed only: images/s of the CPU recipe at ``--size`` on ``--data`` (or on
synthetic rooms rendered at that size), with and without the photometric term, optionally against another
checkout of the package (``--compare DIR``, e.g. ``git worktree add /tmp/old HEAD~5``) and with config
overrides (``--set photo_full_res=false``), every configuration timed step by step in turn, in one
process, so that all of them see the same machine load:

    python benchmarks/train_bench.py --speed --size 270x180 --data TRAIN --compare /tmp/old --threads 1
    python benchmarks/train_bench.py --speed --size 270x180 --set photo_full_res=false --steps 12

A step is what the trainer does per batch: load and collate the items, forward, loss, backward, Adam; the
median over ``--steps`` steps (after two warm-up steps) is reported, with its phases. ``--warm`` first loads
every item once (the steady state after the first epoch, when the dataset's cache holds frames and fills).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

from selfdeco_lite import evaluate, synthetic, train
from selfdeco_lite.cli import _size  # WxH text -> (H, W)
from selfdeco_lite.data import collate
from selfdeco_lite.pose_cache import precompute_poses
from selfdeco_lite.predict import ModelPredictor
from selfdeco_lite.utils import markdown_table

VARIANTS = ("1e-1d", "2e-1d", "2es-1d", "2es-1dp")


def throughput(cfg: train.TrainConfig, steps: int = 6, warmup: int = 2) -> float:
    """Training images per second (forward, loss, backward, step) on a fixed batch."""
    tr = train.Trainer(cfg)
    batch = collate([tr.dataset[i % len(tr.dataset)] for i in range(cfg.batch_size)])
    for _ in range(warmup):
        tr.train_step(batch)
    t0 = time.perf_counter()
    for _ in range(steps):
        tr.train_step(batch)
    return steps * cfg.batch_size / (time.perf_counter() - t0)


def load_package(path: Path, name: str = "selfdeco_lite_compare"):
    """Import another checkout's ``selfdeco_lite`` (``path`` = the repository or the package folder) under ``name``."""
    pkg = path / "selfdeco_lite" if (path / "selfdeco_lite" / "__init__.py").is_file() else path
    spec = importlib.util.spec_from_file_location(name, pkg / "__init__.py", submodule_search_locations=[str(pkg)])
    if spec is None or not (pkg / "__init__.py").is_file():
        raise SystemExit(f"--compare: no selfdeco_lite package at {path}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


class _TimedNet:
    """Wraps a trainer's network to time its forward pass (the trainer calls ``net(...)`` and ``net.train()``)."""

    def __init__(self, net, clock: dict):
        self.net, self.clock = net, clock

    def __call__(self, *args, **kwargs):
        t = time.perf_counter()
        out = self.net(*args, **kwargs)
        self.clock["forward"] = time.perf_counter() - t
        return out

    def train(self, mode: bool = True):
        return self.net.train(mode)


class SpeedCase:
    """One configuration of :func:`speed_table`: a trainer of some package version, stepped on demand."""

    def __init__(self, pkg, label: str, data: Path, size, overrides: dict, lambda_p: float, warm: bool, out: Path):
        fields = {f for f in pkg.train.TrainConfig.__dataclass_fields__}
        unknown = sorted(set(overrides) - fields)
        if unknown:
            raise SystemExit(f"--set: {label} has no config fields {unknown}")
        cfg = pkg.train.load_config(None, data=str(data), out=str(out), recipe="cpu", size=size, lambda_p=lambda_p,
                                    progress=False, **overrides)
        self.label, self.lambda_p, self.overrides = label, lambda_p, overrides
        self.tr = pkg.train.Trainer(cfg)
        self.collate = pkg.data.collate
        self.clock: dict = {}
        self.tr.net = _TimedNet(self.tr.net, self.clock)
        if warm:
            for i in range(len(self.tr.dataset)):
                self.tr.dataset[i]
        self.i = 0
        self.phases: list[dict] = []

    def step(self, record: bool) -> None:
        tr, n, b = self.tr, len(self.tr.dataset), self.tr.cfg.batch_size
        t0 = time.perf_counter()
        batch = self.collate([tr.dataset[(self.i + k) % n] for k in range(b)])
        self.i += b
        t1 = time.perf_counter()
        tr.net.train()
        loss, _ = tr.loss(batch)
        t2 = time.perf_counter()
        tr.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        t3 = time.perf_counter()
        tr.optimizer.step()
        tr.scheduler.step()
        t4 = time.perf_counter()
        if record:
            fwd = self.clock["forward"]
            self.phases.append({"data": t1 - t0, "forward": fwd, "loss": t2 - t1 - fwd, "backward": t3 - t2,
                                "optimiser": t4 - t3, "step": t4 - t0})

    def median(self, key: str) -> float:
        return statistics.median(p[key] for p in self.phases)


def _parse_set(items: list[str]) -> dict:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--set: expected NAME=VALUE, got {item!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def speed_table(args) -> None:
    """``--speed``: images/s of the CPU recipe per package version, override set and photometric switch."""
    torch.set_num_threads(args.threads)
    tmp = Path(tempfile.mkdtemp(prefix="selfdeco_train_speed_"))
    size = args.size or (180, 270)
    data = args.data
    if data is None:
        synthetic.write_synthetic_dataset(tmp / "train", args.train_sequences, seed=1000, frames=12, width=size[1],
                                          height=size[0])
        data = tmp / "train"
    pose = {} if args.data is not None else {"pose": "gt"}
    import selfdeco_lite

    versions = [("this checkout", selfdeco_lite)]
    if args.compare is not None:
        versions.insert(0, (f"{args.compare}", load_package(args.compare)))
    overrides = [{}] + ([_parse_set(args.set)] if args.set else [])
    cases = []
    for lambda_p in (1.0, 0.0):
        for v, (label, pkg) in enumerate(versions):
            for o in overrides if v == len(versions) - 1 else [{}]:
                cases.append(SpeedCase(pkg, label, data, size, {**pose, **o}, lambda_p, args.warm,
                                       tmp / f"run{len(cases)}"))
    for s in range(args.steps + 2):  # every case one step in turn: the same minutes for all
        for case in cases:
            case.step(record=s >= 2)
    rows = []
    for case in cases:
        ref = next(c for c in cases if c.lambda_p == case.lambda_p)
        ms = {k: 1000 * case.median(k) for k in ("data", "forward", "loss", "backward", "optimiser", "step")}
        rows.append({"code": case.label, "overrides": " ".join(f"{k}={v}" for k, v in case.overrides.items()
                                                               if k != "pose") or "-",
                     "photometric": "yes" if case.lambda_p else "no (lambda_p 0)",
                     **{f"{k} ms": round(v) for k, v in ms.items()},
                     "img/s": round(case.tr.cfg.batch_size / case.median("step"), 2),
                     "x": round(ref.median("step") / case.median("step"), 2)})
    where = f"{args.data}" if args.data is not None else f"{args.train_sequences} synthetic rooms"
    print(f"\nCPU recipe, {size[1]}x{size[0]}, {where}, {args.threads} threads, median of {args.steps} steps "
          f"({'after one pass over the data' if args.warm else 'first epoch'}); x: speed-up over the first row with "
          f"the same photometric setting\n")
    print(markdown_table(rows, digits=2))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--budget", type=float, default=120.0, help="training seconds per variant (default 120)")
    ap.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    ap.add_argument("--size", type=_size, default=None, help="training size WxH (default: the CPU recipe's)")
    ap.add_argument("--pose", choices=("gt", "pnp"), default="gt",
                    help="relative poses: gt, or pnp (XFeat + PnP-RANSAC, cached; computed here for synthesised data)")
    ap.add_argument("--data", type=Path, help="training sequence folders (default: synthesise)")
    ap.add_argument("--val-data", type=Path, help="held-out sequence folders with gt/ (default: synthesise)")
    ap.add_argument("--train-sequences", type=int, default=6)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--speed", action="store_true", help="only training images/s (see the module docstring)")
    ap.add_argument("--steps", type=int, default=8, help="--speed: timed steps per configuration (default 8)")
    ap.add_argument("--compare", type=Path, help="--speed: another checkout of the package to time alongside")
    ap.add_argument("--set", nargs="+", default=[], metavar="NAME=VALUE",
                    help="--speed: also time this checkout with these TrainConfig overrides")
    ap.add_argument("--warm", action="store_true", help="--speed: load every item once before timing")
    args = ap.parse_args()
    if args.speed:
        speed_table(args)
        return
    torch.set_num_threads(args.threads)

    tmp = Path(tempfile.mkdtemp(prefix="selfdeco_train_bench_"))
    data, val = args.data, args.val_data
    if data is None:
        synthetic.write_synthetic_dataset(tmp / "train", args.train_sequences, seed=1000, frames=20)
        data = tmp / "train"
        if args.pose == "pnp":
            t0 = time.perf_counter()
            precompute_poses(data, method="xfeat", offsets=(-1, 1), progress=False)
            print(f"PnP poses (xfeat) for the training sequences: {time.perf_counter() - t0:.0f} s", flush=True)
    if val is None:
        synthetic.write_synthetic_dataset(tmp / "val", 2, seed=2000, frames=10)
        val = tmp / "val"

    keys = ("rmse", "mae", "abs_rel", "delta1")
    rows = []
    for name in ("nn", "ipbasic"):
        predictor = evaluate.make_predictor(baseline=name, max_depth=synthetic.DEFAULT_MAX_DEPTH)
        res = evaluate.evaluate_folder(val, predictor, progress=False)
        rows.append({"method": name, "img/s (160x120)": "-", "steps": "-", **{k: res["mean"][k] for k in keys}})
    for variant in args.variants:
        recipe = {**train.CPU_RECIPE, "variant": variant, "pose": args.pose, "progress": False}
        if args.size is not None:
            recipe["size"] = args.size
        speed = throughput(train.load_config(None, data=str(data), out=str(tmp / f"speed_{variant}"),
                                             **{**recipe, "size": (120, 160)}))
        cfg = train.load_config(None, data=str(data), out=str(tmp / variant), time_limit=args.budget,
                                steps=10**9, checkpoint_every=10**9, **recipe)
        tr = train.Trainer(cfg)
        tr.fit()
        res = evaluate.evaluate_folder(val, ModelPredictor(train.kept_weights(tmp / variant)), progress=False)
        rows.append({"method": f"SelfDeco {variant}", "img/s (160x120)": f"{speed:.2f}", "steps": tr.step,
                     **{k: res["mean"][k] for k in keys}})
        print(rows[-1], flush=True)

    print(f"\nheld-out synthetic sequences, {args.budget:.0f} s of training per variant, pose={args.pose}, "
          f"{args.threads} threads (metres; delta1 in %)\n")
    print(markdown_table(rows))


if __name__ == "__main__":
    main()

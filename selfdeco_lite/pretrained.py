"""A small converged model, trained longer than a notebook can, by the project's own command.

``make pretrained`` (``python -m selfdeco_lite pretrained``) synthesises training and evaluation rooms
with fixed seeds (:data:`RECIPE`), caches XFeat + PnP-RANSAC poses on the training rooms, trains the CPU
recipe self-supervised (PnP poses, no ground truth) for a fixed number of steps, and exports the network
in float16 (:data:`WEIGHTS`, about 2.5 MB) with a model card beside it (``MODEL_CARD.md`` and
``synthetic_rooms.json``: the exact command, commit, seeds, training time, sha256 and the metrics it
reaches on its evaluation rooms next to the nearest and linear fills). ``tests/test_pretrained.py``
checks the checksum and that the shipped weights reproduce the recorded metrics.

    >>> from selfdeco_lite import pretrained                       # doctest: +SKIP
    >>> predictor = pretrained.load()                              # a ModelPredictor
    >>> depth = predictor(rgb, sparse)                             # (H, W) metres
"""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

import torch

from . import io, synthetic
from .utils import markdown_table, sha256_file

__all__ = ["RECIPE", "WEIGHTS", "CARD", "path", "card", "load", "verify", "evaluation_rooms", "evaluate_rooms",
           "export", "build"]

ROOT = Path(__file__).resolve().parent / "weights"
WEIGHTS = ROOT / "synthetic_rooms.pt"
"""The shipped float16 checkpoint (model weights, config and training-input density only)."""
CARD = ROOT / "synthetic_rooms.json"
"""Its machine-readable card: recipe, command, commit, seeds, time, sha256, metrics."""

RECIPE: dict = {
    "width": 96, "height": 72,  # the course's size (notebooks 07 and 08: selfdeco_lite.nb.LIVE)
    "train": {"sequences": 16, "frames": 16, "seed": 100},
    "eval": {"sequences": 3, "frames": 12, "seed": 900},
    "steps": 3000,
    "seed": 0,
    # on top of train.CPU_RECIPE: a slower learning-rate decay for a 3000-step run (400 suits 200-1500 steps)
    "overrides": {"lr_halve_every": 1000},
    "far_radius": 5.0,
}
"""Everything that defines the shipped model: image size, data seeds, steps, overrides of the CPU recipe."""


def path() -> Path:
    """Path of the shipped float16 checkpoint; ``FileNotFoundError`` if it is missing."""
    if not WEIGHTS.is_file():
        raise FileNotFoundError(f"{WEIGHTS}: the pretrained synthetic-rooms model is missing; build it with "
                                "`make pretrained` (python -m selfdeco_lite pretrained)")
    return WEIGHTS


def card() -> dict:
    """The model card (``synthetic_rooms.json``) as a dict."""
    if not CARD.is_file():
        raise FileNotFoundError(f"{CARD}: no model card; build the model with `make pretrained`")
    return json.loads(CARD.read_text())


def verify() -> str:
    """Check the shipped weights against the card's sha256; returns the digest, ``ValueError`` if it differs."""
    digest, expected = sha256_file(path()), card()["sha256"]
    if digest != expected:
        raise ValueError(f"{WEIGHTS}: sha256 {digest} differs from the model card's {expected} (a modified or "
                         "truncated file; rebuild with `make pretrained` or restore it from the repository)")
    return digest


def load(device: str | torch.device = "cpu"):
    """The shipped model as a :class:`selfdeco_lite.predict.ModelPredictor` (checksum verified first)."""
    from .predict import ModelPredictor

    verify()
    return ModelPredictor(WEIGHTS, device)


def evaluation_rooms(root: str | Path) -> list[Path]:
    """Write the card's evaluation rooms (sequence folders with ``gt/``) under ``root``; deterministic."""
    e = RECIPE["eval"]
    return synthetic.write_synthetic_dataset(root, e["sequences"], seed=e["seed"], frames=e["frames"],
                                             width=RECIPE["width"], height=RECIPE["height"])


def evaluate_rooms(predictors: dict, data: str | Path, far_radius: float = RECIPE["far_radius"]) -> dict:
    """The card's metrics (:func:`selfdeco_lite.evaluate.evaluate_regions`) for each named predictor on ``data``."""
    from .evaluate import evaluate_regions

    return evaluate_regions(predictors, data, far_radius)


def export(checkpoint: str | Path, out: str | Path = WEIGHTS) -> Path:
    """Write a trainer checkpoint's network as float16 weights + config (no optimiser state), atomically.

    :func:`selfdeco_lite.predict.load_model` reads it like any checkpoint (weights cast back to float32).
    """
    from .train import load_checkpoint

    ckpt = load_checkpoint(checkpoint)
    half = {k: v.half() if v.is_floating_point() else v for k, v in ckpt["model"].items()}
    payload = {"model": half, "config": ckpt["config"], "density": ckpt.get("density"), "step": ckpt["step"],
               "format": "selfdeco_lite/1", "dtype": "float16"}
    out = Path(out)
    with io.atomic_write(out) as tmp:
        torch.save(payload, tmp)
    return out


def _git_commit() -> str:
    """HEAD of the repository holding this file, ``+changes`` if library files differ from it."""
    try:
        run = lambda *a: subprocess.run(["git", *a], capture_output=True, text=True, check=True,  # noqa: E731
                                        cwd=Path(__file__).parent).stdout.strip()
        dirty = run("status", "--porcelain", "--", str(Path(__file__).parent), ":!weights")
        return run("rev-parse", "HEAD") + ("+changes" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _card_markdown(c: dict) -> str:
    rows = [{"method": k, **{m: f"{v[m]:.3f}" for m in ("rmse", "mae", "delta1", "rmse_far")},
             "rmse / nearest": f"{v['rmse'] / c['metrics']['nearest fill']['rmse']:.3f}"}
            for k, v in c["metrics"].items()]
    r = c["recipe"]
    return "\n".join([
        "# Model card: `synthetic_rooms.pt`", "",
        "A SelfDeco network (CPU recipe: quarter-width ResNet-18 RGB encoder, sparse-conv depth encoder with PACs,",
        "linear-fill prior) trained **self-supervised** (photometric + sparse-depth + smoothness losses, XFeat +",
        "PnP-RANSAC poses, no ground truth) on the project's synthetic rooms. It is a teaching artefact: it has",
        "seen only synthetic rooms with a simulated 16-beam LiDAR, not real sensors.", "",
        f"- Built by: `{c['command']}` (commit `{c['commit']}`), {c['train_seconds'] / 60:.1f} minutes of training "
        f"({c['threads']} thread{'s' if c['threads'] > 1 else ''}) for {c['steps']} steps "
        f"at {r['width']}x{r['height']}, "
        f"batch {c['config']['batch_size']}." + (f" {c['note']}" if c.get("note") else ""),
        f"- Training data: `synthetic.write_synthetic_dataset(..., {r['train']['sequences']}, seed="
        f"{r['train']['seed']}, frames={r['train']['frames']}, width={r['width']}, height={r['height']})`; "
        f"PnP poses: {c['poses_ok']} of {c['poses_total']} pairs ok.",
        f"- Evaluation data (never trained on): {r['eval']['sequences']} rooms x {r['eval']['frames']} frames, "
        f"seed {r['eval']['seed']} (`pretrained.evaluation_rooms`).",
        f"- Weights: float16, {c['bytes'] / 1e6:.2f} MB, sha256 `{c['sha256']}`.",
        f"- Training seed {r['seed']}; CPU recipe overrides {json.dumps(r['overrides'])}.", "",
        "## Metrics on the evaluation rooms (metres; delta1 as a fraction; mean over images)", "",
        "`rmse_far`: RMSE on pixels farther than 5 px from every sparse point.", "",
        markdown_table(rows), "",
        "Reproduce: `make pretrained` (rewrites this card and the weights); `tests/test_pretrained.py` checks the",
        "checksum and that the shipped weights reproduce these metrics.", ""])


def rewrite_card(note: str | None = None, **fields) -> dict:
    """Update the card's fields (e.g. a ``note`` on how the build ran) and rewrite both card files."""
    c = {**card(), **fields, **({"note": note} if note else {})}
    with io.atomic_write(CARD) as tmp:
        tmp.write_text(json.dumps(c, indent=1) + "\n")
    with io.atomic_write(ROOT / "MODEL_CARD.md") as tmp:
        tmp.write_text(_card_markdown(c))
    return c


def build(out: str | Path = ROOT, work: str | Path = Path("runs/pretrained"), steps: int | None = None,
          threads: int = 2, progress: bool = True, command: str = "make pretrained") -> dict:
    """Synthesise -> PnP poses -> train -> export float16 -> evaluate -> model card. Returns the card."""
    from .evaluate import make_predictor
    from .pose_cache import precompute_poses, read_pose_cache
    from .predict import ModelPredictor
    from .train import Trainer, load_config

    torch.set_num_threads(threads)
    out, work = Path(out), Path(work)
    r, steps = RECIPE, steps or RECIPE["steps"]
    t = r["train"]
    train_dir, eval_dir = work / "data" / "train", work / "data" / "eval"
    paths = synthetic.write_synthetic_dataset(train_dir, t["sequences"], seed=t["seed"], frames=t["frames"],
                                              width=r["width"], height=r["height"])
    evaluation_rooms(eval_dir)
    try:
        precompute_poses(train_dir, progress=progress)
    except ValueError as e:  # a cache from other pose options (another version): the old run used those poses
        print(f"{e}\n-> recomputing the poses and training from scratch", flush=True)
        precompute_poses(train_dir, progress=progress, overwrite=True)
        import shutil

        shutil.rmtree(work / "run", ignore_errors=True)
        (work / "train_seconds.txt").unlink(missing_ok=True)
    caches = [read_pose_cache(p) for p in paths]
    poses_ok = int(sum(c.valid.sum() for c in caches))
    poses_total = int(sum(c.valid.sum() + len(c.reasons) for c in caches))
    cfg = load_config(None, recipe="cpu", data=str(train_dir), out=str(work / "run"), steps=steps, pose="pnp",
                      seed=r["seed"], progress=progress, checkpoint_every=200, **r["overrides"])
    t0 = time.perf_counter()
    trainer = Trainer(cfg, resume=(work / "run" / "checkpoint.pt").is_file())
    trainer.fit()
    train_s = time.perf_counter() - t0 + _previous_seconds(work)
    (work / "train_seconds.txt").write_text(f"{train_s:.1f}\n")
    weights = export(work / "run" / "checkpoint.pt", out / WEIGHTS.name)
    metrics = evaluate_rooms({"pretrained (float16)": ModelPredictor(weights),
                              "nearest fill": make_predictor(baseline="nn"),
                              "linear fill": make_predictor(baseline="linear")}, eval_dir)
    c = {"recipe": r, "steps": trainer.step, "command": command, "commit": _git_commit(), "threads": threads,
         "train_seconds": round(train_s, 1), "config": json.loads((work / "run" / "config.json").read_text()),
         "poses_ok": poses_ok, "poses_total": poses_total,
         "sha256": sha256_file(weights), "bytes": weights.stat().st_size, "metrics": metrics}
    with io.atomic_write(out / CARD.name) as tmp:
        tmp.write_text(json.dumps(c, indent=1) + "\n")
    with io.atomic_write(out / "MODEL_CARD.md") as tmp:
        tmp.write_text(_card_markdown(c))
    return c


def _previous_seconds(work: Path) -> float:
    """Training seconds of an interrupted build (resumed runs add up)."""
    f = work / "train_seconds.txt"
    return float(f.read_text()) if f.is_file() else 0.0

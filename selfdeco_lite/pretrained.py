"""Two small converged models, trained longer than a notebook can, by the project's own commands.

* ``"synthetic"`` (:data:`WEIGHTS`): the CPU recipe on the project's synthetic rooms (``make pretrained``).
* ``"real"`` (:data:`REAL_WEIGHTS`): the CPU recipe on frames 0-209 of the real indoor HoloLens video, re-sampled
  with a virtual 16-beam LiDAR (``make pretrained-real``, :func:`build_real`; needs the video's frames 0-279,
  which are not shipped: ``--source``). Its card scores it on frames the training never saw: the 36 shipped
  frames (244-279, :mod:`selfdeco_lite.sample_data`) with the LiDAR pattern and with their 500 uniform points,
  and, where the source is at hand, on all validation frames 210-279 -- per region (all, far from the points,
  beyond the sensor), next to the nearest, linear and IP-Basic fills.

The synthetic model:

``make pretrained`` (``python -m selfdeco_lite pretrained``) synthesises training and evaluation rooms
with fixed seeds (:data:`RECIPE`), caches XFeat + PnP-RANSAC poses on the training rooms, trains the CPU
recipe self-supervised (PnP poses, no ground truth) for a fixed number of steps, and exports the network
in float16 (:data:`WEIGHTS`, about 2.5 MB) with a model card beside it (``MODEL_CARD.md`` and
``synthetic_rooms.json``: the exact command, commit, seeds, training time, sha256 and the metrics it
reaches on its evaluation rooms next to the nearest and linear fills). ``tests/test_pretrained.py``
checks the checksum and that the shipped weights reproduce the recorded metrics.

    >>> from selfdeco_lite import pretrained                       # doctest: +SKIP
    >>> predictor = pretrained.load()                              # a ModelPredictor
    >>> real = pretrained.load("real")                             # the real-frames model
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

__all__ = ["RECIPE", "WEIGHTS", "CARD", "REAL_RECIPE", "REAL_WEIGHTS", "REAL_CARD", "MODELS", "path", "card", "load",
           "verify", "evaluation_rooms", "evaluate_rooms", "real_evaluation_sets", "evaluate_real", "export", "build",
           "build_real"]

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
    # on top of train.CPU_RECIPE: a slower learning-rate decay for a 3000-step run (400 suits 200-1500 steps);
    # every frame trains and the last weights ship (a fixed step count; the card records what they score)
    "overrides": {"lr_halve_every": 1000, "select_frames": 0.0, "ema_decay": None},
    "far_radius": 5.0,
}
"""Everything that defines the shipped synthetic model: image size, data seeds, steps, overrides of the CPU recipe."""

REAL_WEIGHTS = ROOT / "real_indoor.pt"
"""The shipped float16 real-frames checkpoint."""
REAL_CARD = ROOT / "real_indoor.json"
"""Its machine-readable card (``MODEL_CARD_real.md`` beside it is the readable one)."""

REAL_RECIPE: dict = {
    "source": "hololens_train: frames 0-279 of DeepVideoMVS's HoloLens sequence 000 at 270x180 (MIT)",
    "train_frames": [0, 210], "val_frames": [210, 280],  # [start, stop) of the source's frames
    "lidar": {"beams": 16, "elevation": [-31.0, -1.0], "column_step": 2},  # sparsify --pattern lidar
    "steps": 1600, "seed": 0, "overrides": {"holdout_top": (0.0, 0.6), "select_frames": 0.0, "ema_decay": None},
    "far_radius": 5.0,
}
"""Everything that defines the shipped real model: the split, the LiDAR pattern, steps, seed, CPU-recipe overrides.
``holdout_top``: the top of each sample's scan is hidden from the network's input during training (the
``benchmarks/real_bench.py`` lever ``holdout-top``, which carries over to frames the model never saw). 1600 steps
are what ``real_bench.py --pattern lidar --budget 1500 --runs holdout-top`` reached for seed 0 on a 2-core machine;
a step count (not a time) keeps the build reproducible. Every training frame trains and the last weights ship
(``select_frames = 0``, no moving average): with the hold-out, the weights that the photometric score of held-out
frames chooses were no better by the gt than the last ones (``benchmarks/README.md``)."""

MODELS: dict[str, tuple[str, str, str, str]] = {
    "synthetic": ("WEIGHTS", "CARD", "MODEL_CARD.md", "make pretrained"),
    "real": ("REAL_WEIGHTS", "REAL_CARD", "MODEL_CARD_real.md", "make pretrained-real"),
}
"""Model name -> (weights attribute, card attribute, readable card file, the command that rebuilds it)."""


def _files(name: str) -> tuple[Path, Path, Path, str]:
    if name not in MODELS:
        raise ValueError(f"name: the shipped models are {sorted(MODELS)}, got {name!r}")
    w, c, md, cmd = MODELS[name]
    return globals()[w], globals()[c], ROOT / md, cmd


def path(name: str = "synthetic") -> Path:
    """Path of a shipped float16 checkpoint; ``FileNotFoundError`` if it is missing."""
    weights, _, _, cmd = _files(name)
    if not weights.is_file():
        raise FileNotFoundError(f"{weights}: the pretrained {name} model is missing; build it with `{cmd}`")
    return weights


def card(name: str = "synthetic") -> dict:
    """A shipped model's card (``synthetic_rooms.json`` / ``real_indoor.json``) as a dict."""
    _, card_path, _, cmd = _files(name)
    if not card_path.is_file():
        raise FileNotFoundError(f"{card_path}: no model card; build the model with `{cmd}`")
    return json.loads(card_path.read_text())


def verify(name: str = "synthetic") -> str:
    """Check shipped weights against their card's sha256; returns the digest, ``ValueError`` if it differs."""
    weights, _, _, cmd = _files(name)
    digest, expected = sha256_file(path(name)), card(name)["sha256"]
    if digest != expected:
        raise ValueError(f"{weights}: sha256 {digest} differs from the model card's {expected} (a modified or "
                         f"truncated file; rebuild with `{cmd}` or restore it from the repository)")
    return digest


def load(name: str = "synthetic", device: str | torch.device = "cpu"):
    """A shipped model (``"synthetic"`` or ``"real"``) as a :class:`selfdeco_lite.predict.ModelPredictor`,
    its checksum verified first."""
    from .predict import ModelPredictor

    verify(name)
    return ModelPredictor(path(name), device)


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
    """Write a trainer checkpoint's network (its moving average when it has one, as it predicts) as float16
    weights + config (no optimiser state), atomically.

    :func:`selfdeco_lite.predict.load_model` reads it like any checkpoint (weights cast back to float32).
    """
    from .train import load_checkpoint

    ckpt = load_checkpoint(checkpoint)
    weights = ckpt["ema"] if ckpt.get("ema") is not None else ckpt["model"]
    half = {k: v.half() if v.is_floating_point() else v for k, v in weights.items()}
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
    n_steps, train_s = _train_cpu_recipe(train_dir, work, steps, r["seed"], r["overrides"], progress)
    weights = export(work / "run" / "checkpoint.pt", out / WEIGHTS.name)
    metrics = evaluate_rooms({"pretrained (float16)": ModelPredictor(weights),
                              "nearest fill": make_predictor(baseline="nn"),
                              "linear fill": make_predictor(baseline="linear")}, eval_dir)
    c = {"recipe": r, "steps": n_steps, "command": command, "commit": _git_commit(), "threads": threads,
         "train_seconds": round(train_s, 1), "config": json.loads((work / "run" / "config.json").read_text()),
         "poses_ok": poses_ok, "poses_total": poses_total,
         "sha256": sha256_file(weights), "bytes": weights.stat().st_size, "metrics": metrics}
    with io.atomic_write(out / CARD.name) as tmp:
        tmp.write_text(json.dumps(c, indent=1) + "\n")
    with io.atomic_write(out / "MODEL_CARD.md") as tmp:
        tmp.write_text(_card_markdown(c))
    return c


def _train_cpu_recipe(train_dir: Path, work: Path, steps: int, seed: int, overrides: dict,
                      progress: bool) -> tuple[int, float]:
    """Train (or resume) the CPU recipe on ``train_dir`` into ``work/run``: ``(steps reached, training seconds)``,
    the seconds of interrupted earlier attempts included (``work/train_seconds.txt``)."""
    from .train import Trainer, load_config

    cfg = load_config(None, recipe="cpu", clear=[k for k, v in overrides.items() if v is None], data=str(train_dir),
                      out=str(work / "run"), steps=steps, pose="pnp", seed=seed, progress=progress,
                      checkpoint_every=200, **overrides)
    t0 = time.perf_counter()
    trainer = Trainer(cfg, resume=(work / "run" / "checkpoint.pt").is_file())
    trainer.fit()
    _stop_if_interrupted(trainer)
    train_s = time.perf_counter() - t0 + _previous_seconds(work)
    (work / "train_seconds.txt").write_text(f"{train_s:.1f}\n")
    return trainer.step, train_s


def _stop_if_interrupted(trainer) -> None:
    """A paused build (Ctrl-C: the trainer wrote its checkpoint) stops before exporting a half-trained model."""
    if getattr(trainer, "interrupted", None):
        raise KeyboardInterrupt(f"build stopped at step {trainer.step}; its checkpoint {trainer.checkpoint_path} is "
                                "written, and running the same command again resumes it")


def _previous_seconds(work: Path) -> float:
    """Training seconds of an interrupted build (resumed runs add up)."""
    f = work / "train_seconds.txt"
    return float(f.read_text()) if f.is_file() else 0.0


# ----------------------------------------------------------------------------- the real-frames model

REAL_FILLS = {"nearest fill": "nn", "linear fill": "linear", "IP-Basic": "ipbasic"}
"""The classical fills every real evaluation set scores next to the model (``evaluate.make_predictor``)."""


def _lidar_kw() -> dict:
    lidar = REAL_RECIPE["lidar"]
    return {"beams": lidar["beams"], "elevation": tuple(lidar["elevation"]), "column_step": lidar["column_step"]}


def real_evaluation_sets(work: str | Path, source: str | Path | None = None) -> dict[str, Path]:
    """The real model's evaluation folders (deterministic; written under ``work/eval`` once):

    * ``shipped frames, LiDAR``: the 36 shipped frames (244-279) re-sampled with :data:`REAL_RECIPE`'s LiDAR;
    * ``shipped frames, 500 uniform``: the same frames with their own 500 uniform points;
    * with ``source`` (the video's frames 0-279): ``validation frames, LiDAR`` and ``validation frames, 500
      uniform`` -- frames 210-279 the same two ways.
    """
    from . import sample_data, sparsify

    work = Path(work) / "eval"
    sets = {"shipped frames, LiDAR": work / "shipped_lidar",
            "shipped frames, 500 uniform": Path(sample_data.real_indoor())}
    if not sets["shipped frames, LiDAR"].is_dir():
        sparsify.sparsify_sequence(sample_data.real_indoor(), sets["shipped frames, LiDAR"], "lidar",
                                   progress=False, **_lidar_kw())
    if source is not None:
        lo, hi = REAL_RECIPE["val_frames"]
        for key, pattern in (("validation frames, LiDAR", "lidar"), ("validation frames, 500 uniform", "given")):
            folder = work / ("val_lidar" if pattern == "lidar" else "val_uniform")
            if not folder.is_dir():
                _split(source, folder, range(lo, hi), pattern)
            sets[key] = folder
    return sets


def _split(source: str | Path, out: Path, frames: range, pattern: str) -> Path:
    """Frames ``frames`` of ``source`` into ``out``: LiDAR-resampled (``"lidar"``) or with their own sparse maps."""
    from . import sparsify

    seq = io.read_sequence(source)
    if frames.stop > len(seq):
        raise ValueError(f"source: {source} has {len(seq)} frames; the real recipe needs frames 0-{frames.stop - 1} "
                         "(hololens_train)")
    if pattern == "lidar":
        return sparsify.sparsify_sequence(source, out, "lidar", frames=frames, progress=False, **_lidar_kw())
    return _copy_frames(source, out, frames)


def _copy_frames(source: str | Path, out: Path, frames: range) -> Path:
    """A sequence folder of ``frames`` of ``source`` as they are (rgb, sparse, gt, intrinsics, poses)."""
    import shutil

    source, tmp = Path(source), out.with_name(out.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    stems = io.read_sequence(source).stems
    for sub in ("rgb", "sparse", "gt"):
        (tmp / sub).mkdir(parents=True)
        for i in frames:
            src = next((source / sub).glob(f"{stems[i]}.*"))
            shutil.copy2(src, tmp / sub / src.name)
    shutil.copy2(source / "intrinsics.txt", tmp / "intrinsics.txt")
    if (source / "poses.txt").is_file():
        lines = (source / "poses.txt").read_text().splitlines()
        (tmp / "poses.txt").write_text("\n".join(lines[i] for i in frames) + "\n")
    tmp.rename(out)
    return out


def evaluate_real(predictors: dict, sets: dict[str, Path], far_radius: float = REAL_RECIPE["far_radius"]) -> dict:
    """``{set: {method: region metrics}}``: each predictor and each fill of :data:`REAL_FILLS` on every set."""
    from .evaluate import evaluate_regions, make_predictor

    fills = {name: make_predictor(baseline=b, max_depth=10.0) for name, b in REAL_FILLS.items()}
    return {key: evaluate_regions({**predictors, **fills}, folder, far_radius) for key, folder in sets.items()}


def _real_card_markdown(c: dict) -> str:
    r = c["recipe"]
    lines = [
        "# Model card: `real_indoor.pt`", "",
        "A SelfDeco network (CPU recipe: quarter-width ResNet-18 RGB encoder, sparse-conv depth encoder with PACs,",
        "linear-fill prior) trained **self-supervised** (photometric + sparse-depth + smoothness losses, XFeat +",
        f"PnP-RANSAC poses, no ground truth) on frames {r['train_frames'][0]}-{r['train_frames'][1] - 1} of a real "
        "indoor HoloLens video, their sparse input",
        f"re-sampled from the sensor depth by a virtual {r['lidar']['beams']}-beam LiDAR at the camera (beams "
        f"{-r['lidar']['elevation'][1]:g}-{-r['lidar']['elevation'][0]:g} degrees below the optical axis, every "
        f"{r['lidar']['column_step']} columns; nothing above the axis).", "",
        f"- Built by: `{c['command']}` (commit `{c['commit']}`), {c['train_seconds'] / 60:.1f} minutes of training "
        f"for {c['steps']} steps at 270x180, batch {c['config']['batch_size']}, seed {r['seed']}."
        + (f" CPU recipe overrides {json.dumps(r['overrides'])}." if r["overrides"] else "")
        + (f" {c['note']}" if c.get("note") else ""),
        f"- Training data: {r['source']}, frames {r['train_frames'][0]}-{r['train_frames'][1] - 1}; PnP poses: "
        f"{c['poses_ok']} of {c['poses_total']} pairs ok.",
        f"- Evaluation data (never trained on): frames {r['val_frames'][0]}-{r['val_frames'][1] - 1}; the 36 "
        "shipped frames (244-279) are among them.",
        f"- Weights: float16, {c['bytes'] / 1e6:.2f} MB, sha256 `{c['sha256']}`.", "",
        "## Metrics (metres, mean over images)", "",
        "Regions: `all` every gt pixel, `far` more than 5 px from every sparse point, `beyond` above the top sparse",
        "point of its column (the paper's ceiling case). The ratio divides by the best fill of that region.", ""]
    for key, metrics in c["metrics"].items():
        best = {k: min(v[k] for name, v in metrics.items() if name in REAL_FILLS)
                for k in ("rmse", "rmse_far", "rmse_beyond")}
        rows = [{"method": name, **{k: f"{v[k]:.3f}" for k in ("rmse", "rmse_far", "rmse_beyond", "mae_beyond")},
                 **{f"{k} / best fill": f"{v[k] / best[k]:.3f}" for k in ("rmse", "rmse_beyond")}}
                for name, v in metrics.items()]
        lines += [f"### {key}", "", markdown_table(rows), ""]
    lines += ["Reproduce: `make pretrained-real` (rewrites this card and the weights; needs the video's frames 0-279,",
              "`--source`); `tests/test_pretrained.py` checks the checksum and that the shipped weights reproduce",
              "the metrics on the shipped frames.", ""]
    return "\n".join(lines)


def build_real(source: str | Path, out: str | Path = ROOT, work: str | Path = Path("runs/pretrained_real"),
               steps: int | None = None, threads: int | None = None, progress: bool = True,
               command: str = "make pretrained-real", checkpoint: str | Path | None = None,
               note: str | None = None) -> dict:
    """Split + LiDAR-resample the real video -> PnP poses -> train -> export float16 -> evaluate -> model card.

    Args:
        source: the video's sequence folder with frames 0-279 (``hololens_train``; gt needed).
        checkpoint: export this trainer checkpoint instead of training (it must have been trained with
            :data:`REAL_RECIPE` on the same frames; its step count goes into the card), e.g. a
            ``benchmarks/real_bench.py`` run; ``command`` and ``note`` then say how it was trained.
    """
    from .pose_cache import precompute_poses, read_pose_cache
    from .predict import ModelPredictor
    from .train import load_checkpoint

    if threads is not None:
        torch.set_num_threads(threads)
    out, work, r = Path(out), Path(work), REAL_RECIPE
    train_dir = work / "data" / "train"
    if not train_dir.is_dir():
        _split(source, train_dir, range(*r["train_frames"]), "lidar")
    precompute_poses(train_dir, progress=progress)
    cache = read_pose_cache(train_dir)
    poses_ok, poses_total = int(cache.valid.sum()), int(cache.valid.sum() + len(cache.reasons))
    if checkpoint is None:
        n_steps, train_s = _train_cpu_recipe(train_dir, work, steps or r["steps"], r["seed"], r["overrides"], progress)
        checkpoint = work / "run" / "checkpoint.pt"
        config = json.loads((work / "run" / "config.json").read_text())
    else:
        ckpt = load_checkpoint(checkpoint)
        n_steps, config = int(ckpt["step"]), json.loads(ckpt["config"])
        train_s = float(config.get("time_limit") or "nan")  # a time-limited run trained for its limit
    weights = export(checkpoint, out / REAL_WEIGHTS.name)
    sets = real_evaluation_sets(work, source)
    metrics = evaluate_real({"pretrained (float16)": ModelPredictor(weights)}, sets)
    c = {"recipe": r, "steps": n_steps, "command": command, "commit": _git_commit(),
         "train_seconds": round(train_s, 1), "config": config, "poses_ok": poses_ok, "poses_total": poses_total,
         "sha256": sha256_file(weights), "bytes": weights.stat().st_size, "metrics": metrics,
         **({"note": note} if note else {})}
    with io.atomic_write(out / REAL_CARD.name) as tmp:
        tmp.write_text(json.dumps(c, indent=1) + "\n")
    with io.atomic_write(out / "MODEL_CARD_real.md") as tmp:
        tmp.write_text(_real_card_markdown(c))
    return c


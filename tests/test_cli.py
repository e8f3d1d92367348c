"""Smoke tests of ``python -m selfdeco_lite``: synth, train (+ resume), predict, evaluate, --help.

Commands run in-process through :func:`selfdeco_lite.cli.main` (fast); one subprocess checks the
``python -m`` entry point itself.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from selfdeco_lite import io, pose_cache
from selfdeco_lite.cli import COMMANDS, build_parser, main
from selfdeco_lite.model import SelfDeco
from selfdeco_lite.train import Trainer, load_checkpoint

TINY = ["--size", "64x48", "--batch-size", "2", "--encoder", "resnet18", "--width", "0.125", "--pose", "gt", "--quiet"]


@pytest.fixture(scope="module")
def data_root(synthetic_rooms) -> Path:
    """The session's two synthetic rooms (conftest), read only."""
    return synthetic_rooms


@pytest.fixture(scope="module")
def run(data_root, tmp_path_factory) -> Path:
    """A 2-step training run (``RUN/checkpoint.pt``)."""
    out = tmp_path_factory.mktemp("cli_run") / "run"
    assert main(["train", str(data_root), "--out", str(out), "--steps", "2", "--log-every", "1", *TINY]) == 0
    return out


def test_synth_writes_sequence_folders(data_root, tmp_path, capsys):
    assert main(["synth", str(tmp_path / "two"), "--sequences", "2", "--frames", "5", "--size", "64x48"]) == 0
    seqs = io.find_sequences(tmp_path / "two")
    assert [p.name for p in seqs] == ["seq_000", "seq_001"]
    seq = io.read_sequence(seqs[1])
    assert len(seq) == 5 and seq.image_size == (48, 64) and seq.has_gt and seq.poses is not None
    # the command writes what the library writes (the session fixture comes from the library)
    assert (seqs[1] / "rgb" / "000004.png").read_bytes() == (data_root / "seq_001" / "rgb" / "000004.png").read_bytes()
    assert main(["synth", str(tmp_path / "one"), "--frames", "2", "--size", "32x24", "--static"]) == 0
    assert "wrote" in capsys.readouterr().out
    assert io.read_sequence(tmp_path / "one").image_size == (24, 32)


@pytest.mark.parametrize("size, message", [("64", "WxH"), ("4x4", "at least 8x8"), ("axb", "WxH")])
def test_synth_rejects_a_bad_size(tmp_path, capsys, size, message):
    with pytest.raises(SystemExit) as e:
        main(["synth", str(tmp_path / "x"), "--size", size])
    assert e.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_train_writes_a_checkpoint_with_a_state_dict(run, capsys):
    ckpt = load_checkpoint(run / "checkpoint.pt")
    assert ckpt["step"] == 2
    state = ckpt["model"]
    assert isinstance(state, dict) and state and all(isinstance(v, torch.Tensor) for v in state.values())
    cfg = json.loads((run / "config.json").read_text())
    recipe = "paper" if torch.cuda.is_available() else "cpu"  # --recipe auto
    assert cfg["recipe"] == recipe and cfg["prior"] == {"paper": None, "cpu": "linear"}[recipe]
    SelfDeco("2es-1dp", encoder="resnet18", width=0.125, prior=cfg["prior"]).load_state_dict(state)  # strict
    for name in ("config.json", "log.csv", "curves.png"):
        assert (run / name).is_file(), name
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["size"] == [48, 64] and cfg["pose"] == "gt" and cfg["steps"] == 2


def test_train_resume_continues(run, data_root, tmp_path, capsys):
    out = tmp_path / "run"
    shutil.copytree(run, out)
    code = main(["train", str(data_root), "--out", str(out), "--steps", "3", "--log-every", "1", "--resume", *TINY])
    assert code == 0
    assert "done: step 3" in capsys.readouterr().out
    assert load_checkpoint(out / "checkpoint.pt")["step"] == 3
    steps = [line.split(",")[0] for line in (out / "log.csv").read_text().splitlines()[1:]]
    assert steps == ["1", "2", "3"]


def test_predict_writes_a_depth_png_of_the_input_size(run, data_root, tmp_path, capsys):
    seq = data_root / "seq_000"
    out = tmp_path / "pred.png"
    assert main(["predict", "--checkpoint", str(run / "checkpoint.pt"), "--rgb", str(seq / "rgb" / "000002.png"),
                 "--sparse", str(seq / "sparse" / "000002.png"), "--out", str(out)]) == 0
    assert "wrote" in capsys.readouterr().out
    depth = io.read_depth_png(out)
    assert depth.shape == (48, 64)
    assert depth.min() >= 0.1 - 1 / 256 and depth.max() <= 10.0 + 1 / 256  # the network's output range


def test_predict_rejects_mismatched_inputs(run, data_root, tmp_path, capsys):
    small = tmp_path / "small.png"
    io.write_depth_png(small, np.ones((24, 32), np.float32))
    rgb = data_root / "seq_000" / "rgb" / "000000.png"
    code = main(["predict", "--checkpoint", str(run / "checkpoint.pt"), "--rgb", str(rgb), "--sparse", str(small),
                 "--out", str(tmp_path / "p.png")])
    assert code == 1 and "--sparse" in capsys.readouterr().err
    seq = data_root / "seq_000"
    code = main(["predict", "--checkpoint", str(tmp_path / "none.pt"), "--rgb", str(seq / "rgb" / "000000.png"),
                 "--sparse", str(seq / "sparse" / "000000.png"), "--out", str(tmp_path / "p.png")])
    assert code == 1 and "not found" in capsys.readouterr().err


def test_predict_data_completes_every_frame_as_the_single_frame_command_does(run, data_root, tmp_path, capsys):
    out = tmp_path / "pred"
    assert main(["predict", "--checkpoint", str(run / "checkpoint.pt"), "--data", str(data_root), "--out",
                 str(out)]) == 0
    seqs = io.find_sequences(data_root)
    n = sum(len(io.read_sequence(s)) for s in seqs)
    assert f"wrote {n} depth PNGs of {len(seqs)} sequence(s)" in capsys.readouterr().out
    for s in seqs:
        stems = io.read_sequence(s).stems
        assert sorted(p.stem for p in (out / s.name).iterdir()) == stems
    one = tmp_path / "one.png"  # frame 3 of the second sequence, through the one-frame command
    seq = seqs[1]
    assert main(["predict", "--checkpoint", str(run / "checkpoint.pt"), "--rgb", str(seq / "rgb" / "000003.png"),
                 "--sparse", str(seq / "sparse" / "000003.png"), "--out", str(one)]) == 0
    assert (out / seq.name / "000003.png").read_bytes() == one.read_bytes()
    # one sequence folder as DATA: its frames go to OUT/<its name>/
    assert main(["predict", "--checkpoint", str(run / "checkpoint.pt"), "--data", str(seq), "--out",
                 str(tmp_path / "single")]) == 0
    assert (tmp_path / "single" / seq.name / "000003.png").read_bytes() == one.read_bytes()


def test_predict_data_names_the_frame_it_cannot_complete(run, data_root, tmp_path, capsys):
    data = tmp_path / "data"
    shutil.copytree(data_root / "seq_000", data / "seq_000")
    io.write_depth_png(data / "seq_000" / "sparse" / "000001.png", np.zeros((48, 64), np.float32))  # no points
    assert main(["predict", "--checkpoint", str(run / "checkpoint.pt"), "--data", str(data), "--out",
                 str(tmp_path / "pred")]) == 1
    err = capsys.readouterr().err
    assert "frame 000001" in err and "measurement" in err
    assert (tmp_path / "pred" / "seq_000" / "000000.png").is_file()  # the frames before it were written whole


@pytest.mark.parametrize("extra, message", [
    (["--data", "DATA", "--rgb", "x.png"], "either"),
    (["--rgb", "x.png"], "either"),
    (["--data", "EMPTY"], "no sequence folders"),
    (["--data", "DATA", "--out", "INSIDE"], "inside the input sequence"),
])
def test_predict_data_rejects_ambiguous_or_unsafe_requests(run, data_root, tmp_path, capsys, extra, message):
    (tmp_path / "empty").mkdir()
    subst = {"DATA": str(data_root), "EMPTY": str(tmp_path / "empty"), "INSIDE": str(data_root / "seq_000" / "pred")}
    extra = [subst.get(a, a) for a in extra]
    args = ["predict", "--checkpoint", str(run / "checkpoint.pt"), *extra]
    if "--out" not in extra:
        args += ["--out", str(tmp_path / "p")]
    assert main(args) == 1
    assert message in capsys.readouterr().err
    assert not (data_root / "seq_000" / "pred").exists()


@pytest.mark.parametrize("source", ["checkpoint", "baseline"])
def test_evaluate_prints_a_table_and_writes_json(run, data_root, tmp_path, capsys, source):
    args = ["--checkpoint", str(run / "checkpoint.pt")] if source == "checkpoint" else ["--baseline", "nn"]
    out = tmp_path / "metrics.json"
    assert main(["evaluate", str(data_root), *args, "--protocol", "folder", "--json", str(out), "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "| method" in text and "rmse" in text
    res = json.loads(out.read_text())
    assert {"mean", "per_image", "units"} <= set(res)
    assert res["mean"]["n_images"] == 10 and len(res["per_image"]) == 10
    assert 0 < res["mean"]["rmse"] < 10 and res["units"]["rmse"] == "m"
    assert ("checkpoint" in res["predictor"]) == (source == "checkpoint")


def test_evaluate_net_size_runs_the_network_at_that_size(run, data_root, tmp_path, capsys):
    out = tmp_path / "small.json"
    assert main(["evaluate", str(data_root), "--checkpoint", str(run / "checkpoint.pt"), "--net-size", "32x24",
                 "--json", str(out), "--quiet"]) == 0
    res = json.loads(out.read_text())
    assert "at 32x24" in res["predictor"] and res["mean"]["n_images"] == 10 and 0 < res["mean"]["rmse"] < 10
    assert main(["evaluate", str(data_root), "--baseline", "nn", "--net-size", "train"]) == 2
    assert "--net-size is for --checkpoint" in capsys.readouterr().err


def _subcommands() -> dict[str, argparse.ArgumentParser]:
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return dict(sub.choices)


@pytest.mark.parametrize("command", [name for name, _ in COMMANDS])
def test_help_documents_every_flag(command, capsys):
    parser = _subcommands()[command]
    with pytest.raises(SystemExit) as e:
        main([command, "--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    for action in parser._actions:
        for flag in action.option_strings:
            assert flag in text, f"{command} --help does not list {flag}"
        if not isinstance(action, argparse._HelpAction):
            assert action.help, f"{command}: {action.option_strings or action.dest} has no help text"


def test_top_level_help_lists_the_commands():
    out = subprocess.run([sys.executable, "-m", "selfdeco_lite", "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0
    for command, _ in COMMANDS:
        assert command in out.stdout


TORCH_FREE_HELP = """
import sys
from selfdeco_lite.cli import SUMMARIES, build_parser, main
for argv in (["--help"], *([command, "--help"] for command in SUMMARIES)):
    try:
        main(argv)
    except SystemExit as e:
        assert e.code == 0, (argv, e.code)
build_parser("train").parse_args(["train", "DATA", "--out", "RUN", "--steps", "3", "--skip-bad-frames"])
print("imported:", sorted(m for m in ("torch", "cv2", "numpy") if m in sys.modules))
"""


def test_help_and_the_train_parser_import_no_torch():
    """``--help`` and every command's ``--help`` build their parsers from selfdeco_lite.config."""
    out = subprocess.run([sys.executable, "-c", TORCH_FREE_HELP], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.splitlines()[-1] == "imported: []"
    assert "--skip-bad-frames" in out.stdout and "keypoints (default: xfeat)" in out.stdout


def test_the_choice_lists_have_one_definition():
    from selfdeco_lite import baselines, config, keypoints, model, sparsify, train

    assert train.TrainConfig is config.TrainConfig and train.load_config is config.load_config
    assert train.CPU_RECIPE is config.CPU_RECIPE and train.RECIPES is config.RECIPES
    assert model.VARIANTS is config.VARIANTS and model.RESNET_BLOCKS is config.RESNET_BLOCKS
    assert keypoints.METHODS is config.METHODS and keypoints.DEFAULT_METHOD == config.DEFAULT_METHOD
    assert baselines.BASELINES is config.BASELINES and baselines.FILLS is config.FILLS
    assert sparsify.PATTERNS is config.PATTERNS


def test_a_command_parser_declares_only_its_own_arguments():
    sub = next(a for a in build_parser("train")._actions if isinstance(a, argparse._SubParsersAction))
    declared = {name: len(p._actions) > 1 for name, p in sub.choices.items()}  # beyond -h
    assert declared == {name: name == "train" for name, _ in COMMANDS}


@pytest.mark.parametrize("command, module, function", [("demo", "demo", "run_demo")])
def test_commands_that_use_the_trained_model_stop_on_ctrl_c_instead_of_pausing(monkeypatch, tmp_path, capsys,
                                                                               command, module, function):
    """demo evaluates the model after ``Trainer.fit``: an interrupt must not pause it."""
    import importlib

    seen = []

    def fake(*args, **kwargs):
        seen.append(Trainer.pause_on_interrupt)
        raise KeyboardInterrupt

    monkeypatch.setattr(importlib.import_module(f"selfdeco_lite.{module}"), function, fake)
    assert main([command, "--out", str(tmp_path / "out")]) == 130
    assert seen == [False] and Trainer.pause_on_interrupt is True  # restored
    assert capsys.readouterr().err.strip() == "interrupted"


def test_pretrained_pauses_on_ctrl_c_and_stops_before_exporting(monkeypatch, tmp_path, capsys):
    """A pretrained build pauses like train (its checkpoint is written) and then stops: no half-trained export."""
    from selfdeco_lite import pretrained

    class Paused:
        interrupted, step, checkpoint_path = "SIGINT", 7, tmp_path / "run" / "checkpoint.pt"

    seen = []

    def fake(*args, **kwargs):
        seen.append(Trainer.pause_on_interrupt)
        pretrained._stop_if_interrupted(Paused())

    monkeypatch.setattr(pretrained, "build", fake)
    assert main(["pretrained", "--out", str(tmp_path / "out")]) == 130
    err = capsys.readouterr().err
    assert seen == [True] and "build stopped at step 7" in err and "resumes" in err
    assert main(["pretrained", "--model", "real"]) == 1 and "--source" in capsys.readouterr().err


def test_train_pnp_without_cache_fails_clearly(data_root, tmp_path, capsys):
    args = [a for a in TINY if a not in ("--pose", "gt")]
    code = main(["train", str(data_root), "--out", str(tmp_path / "run"), "--steps", "1", "--pose", "pnp",
                 "--method", "sift", *args])
    err = capsys.readouterr().err
    assert code == 1 and "pose cache not found" in err and "python -m selfdeco_lite poses" in err
    assert not (tmp_path / "run" / "checkpoint.pt").exists()


def test_train_with_cached_pnp_poses(data_root, tmp_path, capsys):
    data = tmp_path / "data"
    shutil.copytree(data_root, data)
    pose_cache.precompute_poses(data, method="sift", progress=False)
    args = [a for a in TINY if a not in ("--pose", "gt")]
    code = main(["train", str(data), "--out", str(tmp_path / "run"), "--steps", "1", "--pose", "pnp",
                 "--method", "sift", *args])
    assert code == 0, capsys.readouterr().err
    assert load_checkpoint(tmp_path / "run" / "checkpoint.pt")["step"] == 1


def test_the_poses_command_named_in_errors_exists(capsys):
    """The missing-cache message says to run ``python -m selfdeco_lite poses``: the CLI must have it."""
    with pytest.raises(SystemExit) as e:
        main(["poses", "--help"])
    assert e.value.code == 0 and "--method" in capsys.readouterr().out


def test_train_stops_on_a_non_finite_loss_with_exit_code_3(data_root, tmp_path, capsys, monkeypatch):
    original = Trainer.loss

    def nan_loss(self, batch):
        value, parts = original(self, batch)
        return value * float("nan"), parts

    monkeypatch.setattr(Trainer, "loss", nan_loss)
    code = main(["train", str(data_root), "--out", str(tmp_path / "run"), "--steps", "2", *TINY])
    assert code == 3 and "non-finite loss" in capsys.readouterr().err


def test_train_rejects_bad_settings(data_root, tmp_path, capsys):
    assert main(["train", str(data_root), "--out", str(tmp_path / "a"), "--steps", "0", *TINY]) == 1
    assert "positive" in capsys.readouterr().err
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"learning_rate": 1.0}))
    assert main(["train", str(data_root), "--out", str(tmp_path / "b"), "--config", str(bad), *TINY]) == 1
    assert "learning_rate" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["train", str(data_root), "--out", str(tmp_path / "c"), "--steps", "2", "--epochs", "2"])


def test_synth_default_size_is_160x120(tmp_path):
    """The default is WxH text too, converted like a given --size (a (W, H) tuple default would be read as (H, W))."""
    assert main(["synth", str(tmp_path / "d"), "--frames", "2", "--static"]) == 0
    assert io.read_sequence(tmp_path / "d").image_size == (120, 160)


def test_evaluate_regions_adds_the_region_table_and_json(data_root, tmp_path, capsys):
    out = tmp_path / "regions.json"
    assert main(["evaluate", str(data_root), "--baseline", "linear", "--regions", "--far-radius", "3",
                 "--json", str(out), "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "beyond the sensor" in text and "far from points" in text
    res = json.loads(out.read_text())
    assert set(res["regions"]) == {"all", "far", "beyond"} and res["settings"]["far_radius"] == 3.0
    assert res["regions"]["all"]["rmse"] == pytest.approx(res["mean"]["rmse"])
    assert res["regions"]["beyond"]["n_images"] >= 1, "the synthetic LiDAR never sees the ceiling"
    assert main(["evaluate", str(tmp_path / "x.mat"), "--baseline", "nn", "--protocol", "nyuv2", "--regions"]) == 2
    assert "folder protocol" in capsys.readouterr().err


def test_synth_textured_ceiling(tmp_path):
    assert main(["synth", str(tmp_path / "t"), "--frames", "1", "--size", "32x24", "--ceiling", "textured"]) == 0
    meta = json.loads((tmp_path / "t" / "meta.json").read_text())
    assert meta["config"]["ceiling"] == "textured"


def test_poses_matcher_flags_reach_the_pose_options_and_the_cache(data_root, tmp_path, capsys):
    """``--matcher flann-ratio --ratio --max-depth-spread --pnp``: the paper's matching from the command line."""
    data = tmp_path / "data"
    shutil.copytree(data_root, data)
    seq = sorted(p for p in data.iterdir() if p.is_dir())[0]
    assert main(["poses", str(seq), "--method", "sift", "--matcher", "flann-ratio", "--max-depth-spread", "0.5",
                 "--pnp", "epnp", "--quiet"]) == 0
    opts = pose_cache.read_pose_cache(seq, "sift").options
    assert (opts["ratio"], opts["mutual"], opts["exact_matching"]) == (0.8, False, False)
    assert opts["max_depth_spread"] == 0.5 and opts["pnp"] == "epnp"
    assert main(["poses", str(seq), "--method", "sift", "--quiet"]) == 1  # other options: refused, not mixed
    assert "--overwrite" in capsys.readouterr().err
    assert main(["poses", str(seq), "--method", "sift", "--overwrite", "--ratio", "0.9", "--quiet"]) == 0
    opts = pose_cache.read_pose_cache(seq, "sift").options
    assert (opts["ratio"], opts["mutual"], opts["exact_matching"]) == (0.9, True, True)  # mnn plus a ratio test
    assert main(["poses", str(seq), "--matcher", "flann-ratio", "--ratio", "1.5"]) == 1
    assert "--ratio" in capsys.readouterr().err


def test_train_with_fresh_points_from_gt(data_root, tmp_path):
    """``--fresh-points N``: the NYUv2 training protocol's new draw per load, through the generated flag."""
    assert main(["train", str(data_root), "--out", str(tmp_path / "run"), "--steps", "1", "--fresh-points", "60",
                 *TINY]) == 0
    assert json.loads((tmp_path / "run" / "config.json").read_text())["fresh_points"] == 60

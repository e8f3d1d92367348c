"""Choosing a run's weights without gt (``select_frames``): the split, the score, best.pt and exact resume.

Tiny runs on the session's two synthetic rooms (5 frames each, 64x48): with ``select_frames = 0.4`` the last two
frames of each room leave training, frame 3 of each is scored (frame 4 lacks its +1 source), and frame 1 of each
trains (frame 2's +1 source is a scoring frame).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from selfdeco_lite import metrics, train
from selfdeco_lite.predict import ModelPredictor
from selfdeco_lite.train import Trainer, load_checkpoint, load_config


def make_cfg(data, out, steps, **kw):
    opts = dict(data=str(data), out=str(out), encoder="resnet18", width=0.125, batch_size=2, pose="gt",
                progress=False, steps=steps, log_every=1, checkpoint_every=100, lr=1e-2, select_frames=0.4,
                select_every=1)
    return load_config(**{**opts, **kw})


def read_rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_scoring_frames_never_train(synthetic_rooms, tmp_path):
    tr = Trainer(make_cfg(synthetic_rooms, tmp_path / "run", 1))
    assert tr.dataset.items == [(0, 1), (1, 1)]
    assert tr.select_dataset.items == [(0, 3), (1, 3)]
    used = {(k, t + o) for k, t in tr.dataset.items for o in (0, *tr.cfg.offsets)}
    assert not used & {(k, t) for k in (0, 1) for t in (3, 4)}  # neither as a target nor as a source
    assert len(tr.sampler) == 2
    plain = Trainer(make_cfg(synthetic_rooms, tmp_path / "plain", 1, select_frames=0.0))
    assert plain.select_dataset is None and len(plain.dataset.items) == 6


def test_at_least_one_target_with_every_source_is_kept_out(synthetic_rooms, tmp_path):
    """0.1 of 5 frames rounds to 0; the two frames that give frame 3 both its sources leave training instead."""
    tr = Trainer(make_cfg(synthetic_rooms, tmp_path / "run", 1, select_frames=0.1))
    assert tr.select_dataset.items == [(0, 3), (1, 3)] and tr.dataset.items == [(0, 1), (1, 1)]


def test_too_little_data_for_a_choice_trains_every_frame_and_says_so(synthetic_rooms, tmp_path, capsys):
    tr = Trainer(make_cfg(synthetic_rooms, tmp_path / "run", 1, batch_size=3))
    err = capsys.readouterr().err
    assert "would leave 2 training and 2 scoring samples" in err and "at least 3 and 1 needed" in err
    assert tr.select_dataset is None and tr.select is None and len(tr.dataset.items) == 6
    tr.fit()
    assert not tr.best_path.exists() and not (tmp_path / "run" / "select.csv").exists()


def test_best_pt_holds_the_weights_of_the_best_scored_step(synthetic_rooms, tmp_path):
    tr = Trainer(make_cfg(synthetic_rooms, tmp_path / "run", 5))
    tr.fit()
    rows = read_rows(tmp_path / "run" / "select.csv")
    assert [int(r["step"]) for r in rows] == [0, 1, 2, 3, 4, 5]
    scores = [float(r["score"]) for r in rows]
    best = int(np.argmin(scores))
    assert tr.select["best_step"] == best and tr.select["best_score"] == pytest.approx(min(scores))
    assert len(set(scores)) > 1  # the weights changed what they predict
    ckpt = load_checkpoint(tmp_path / "run" / "best.pt")
    assert ckpt["step"] == best
    # scoring the loaded best weights again gives the logged score (the score is a function of the weights)
    tr.model.load_state_dict(ckpt["model"])
    assert tr.select_score() == pytest.approx(min(scores), rel=1e-6)
    # best.pt loads as a model like checkpoint.pt does, with those weights
    loaded = ModelPredictor(tmp_path / "run" / "best.pt").model.state_dict()
    assert all(torch.equal(loaded[k], ckpt["model"][k]) for k in loaded)


def test_the_cpu_recipe_chooses_its_weights_and_the_cli_names_them(synthetic_rooms, tmp_path, capsys):
    from selfdeco_lite import cli, sparsify
    from selfdeco_lite.train import kept_weights

    cfg = load_config(recipe="cpu", data=str(synthetic_rooms), out=str(tmp_path / "r"))
    assert cfg.select_frames == 0.1 and cfg.ema_decay == 0.99 and cfg.select_tolerance == 0.0
    assert cfg.try_select_tolerance == 1.0
    assert cfg.try_holdout_top == (0.0, 0.6) and cfg.try_min_blind_top == 0.1
    # 100 uniform points per frame reach the top rows: one run, said in one line
    uniform = tmp_path / "uniform"
    sparsify.sparsify_dataset(synthetic_rooms, uniform, pattern="uniform", points=100, progress=False)
    run = tmp_path / "cli"
    assert cli.main(["train", str(uniform), "--out", str(run), "--recipe", "cpu", "--pose", "gt",
                     "--batch-size", "2", "--steps", "2", "--width", "0.125", "--quiet"]) == 0
    captured = capsys.readouterr()
    assert "try_holdout_top: the sparse input reaches the top of the image (in the median frame 0.000 of the rows " \
           "lie above the top point, under try_min_blind_top 0.1); one run" in captured.err
    assert f"predict with the chosen weights, {run / 'best.pt'}" in captured.out
    assert "of the candidate" not in captured.out and not (run / "choice.json").exists()
    # the synthetic rooms' scan lines leave the top 0.156 of the rows blind: two candidates
    tried = tmp_path / "tried"
    assert cli.main(["train", str(synthetic_rooms), "--out", str(tried), "--recipe", "cpu", "--pose", "gt",
                     "--batch-size", "2", "--steps", "1", "--width", "0.125", "--quiet"]) == 0
    chosen = json.loads((tried / "choice.json").read_text())["chosen"]
    assert f"done: step 1 of the candidate {chosen}, checkpoint" in capsys.readouterr().out
    assert kept_weights(run) == run / "best.pt" and load_checkpoint(run / "best.pt")["step"] in (0, 2)
    assert [int(r["step"]) for r in read_rows(run / "select.csv")] == [0, 2]
    plain = tmp_path / "plain"
    assert cli.main(["train", str(synthetic_rooms), "--out", str(plain), "--recipe", "cpu", "--pose", "gt",
                     "--batch-size", "2", "--steps", "1", "--width", "0.125", "--quiet", "--select-frames", "0",
                     "--ema-decay", "none"]) == 0
    assert kept_weights(plain) == plain / "checkpoint.pt" and "chosen weights" not in capsys.readouterr().out
    assert "ema" not in load_checkpoint(plain / "checkpoint.pt")


def test_the_score_is_the_photometric_error_of_the_prediction(synthetic_rooms, tmp_path):
    """select_score = the mean over the scoring frames of metrics.photometric_regions of the network's depth."""
    tr = Trainer(make_cfg(synthetic_rooms, tmp_path / "run", 1))
    tr.model.eval()
    values = []
    for i in range(len(tr.select_dataset)):
        it = tr.select_dataset[i]
        with torch.no_grad():
            depth = tr.model(it["rgb"][None], it["sparse"][None], it.get("prior"))["depth"][0, 0]
        values.append(metrics.photometric_regions(depth, it["rgb"], it["sources"], it["T_s_t"], it["pose_valid"],
                                                   it["K"], it["sparse"][0].numpy())["all"])
    assert tr.select_score() == pytest.approx(float(np.mean(values)), rel=1e-6)
    np.testing.assert_allclose(tr.select_scores(), values, rtol=1e-6)  # one per scoring sample, in order


@pytest.mark.parametrize("tolerance", [0.0, 1e9])
def test_resume_keeps_the_best_and_reaches_the_same_choice(synthetic_rooms, tmp_path, tolerance):
    kw = dict(select_tolerance=tolerance, lr=0.1)  # a score that rises again after step 1
    a = Trainer(make_cfg(synthetic_rooms, tmp_path / "A", 3, **kw))
    a.fit()
    a = Trainer(make_cfg(synthetic_rooms, tmp_path / "A", 6, **kw), resume=True)
    assert a.select["scored_step"] == 3 and a.select["best_score"] < math.inf
    a.fit()
    b = Trainer(make_cfg(synthetic_rooms, tmp_path / "B", 6, **kw))
    b.fit()
    assert a.select == b.select
    assert (a.select["best_step"] == a.select["lowest_step"]) == (tolerance == 0)  # the tolerance chose
    ra, rb = read_rows(tmp_path / "A" / "select.csv"), read_rows(tmp_path / "B" / "select.csv")
    assert ra == rb and len(ra) == 7
    wa, wb = load_checkpoint(tmp_path / "A" / "best.pt")["model"], load_checkpoint(tmp_path / "B" / "best.pt")["model"]
    assert all(torch.equal(wa[k], wb[k]) for k in wb)


def test_within_tolerance_is_the_paired_standard_error_of_the_differences():
    lowest = np.array([1.0, 2.0, 3.0, np.nan])
    # differences 0.1, 0.3, 0.2 (the NaN sample drops out): mean 0.2, std 0.1, standard error 0.1 / sqrt(3)
    scores = lowest + np.array([0.1, 0.3, 0.2, 0.0])
    se = 0.1 / math.sqrt(3)
    assert train._within_tolerance(scores, lowest, 0.2 / se + 1e-6)
    assert not train._within_tolerance(scores, lowest, 0.2 / se - 1e-6)
    assert train._within_tolerance(lowest - 0.5, lowest, 0.0)  # lower on every sample: within any tolerance
    assert not train._within_tolerance(scores[:1], lowest[:1], 1e9)  # one sample has no standard error
    # differences correlated between neighbouring frames count as fewer samples: d = 0.1, 0.1, 0.1, 0.3, 0.3, 0.3
    # (mean 0.2, std sqrt(0.012)) has a lag-1 autocorrelation of 0.03 / 0.06 = 0.5, so n_eff = 6 (0.5 / 1.5) = 2
    d = np.array([0.1, 0.1, 0.1, 0.3, 0.3, 0.3])
    k = 0.2 / (math.sqrt(0.012) / math.sqrt(2))
    assert train._within_tolerance(d, np.zeros(6), k + 1e-6) and not train._within_tolerance(d, np.zeros(6), k - 1e-6)
    # the same values as two sequences: only neighbours within one count, rho = 0.04 / 0.06, n_eff = 1.2
    groups = np.array([0, 0, 0, 1, 1, 1])
    k = 0.2 / (math.sqrt(0.012) / math.sqrt(1.2))
    assert train._within_tolerance(d, np.zeros(6), k + 1e-6, groups)
    assert not train._within_tolerance(d, np.zeros(6), k - 1e-6, groups)


def test_a_tolerance_keeps_the_latest_weights_within_it(synthetic_rooms, tmp_path):
    """select_tolerance 0 keeps the lowest score; a tolerance that every step meets keeps the last step, while
    select.csv still names the lowest."""
    strict = Trainer(make_cfg(synthetic_rooms, tmp_path / "strict", 5, lr=0.1))  # a score that rises again
    strict.fit()
    rows = read_rows(tmp_path / "strict" / "select.csv")
    scores = [float(r["score"]) for r in rows]
    running = [int(np.argmin(scores[:i + 1])) for i in range(len(scores))]
    assert [int(r["lowest_step"]) for r in rows] == running == [int(r["best_step"]) for r in rows]
    assert running[-1] != 5  # the last step is not the lowest, so the tolerance below changes the choice
    loose = Trainer(make_cfg(synthetic_rooms, tmp_path / "loose", 5, lr=0.1, select_tolerance=1e9))
    loose.fit()
    rows = read_rows(tmp_path / "loose" / "select.csv")
    assert [float(r["score"]) for r in rows] == pytest.approx(scores, rel=1e-6)  # the same run, scored the same
    assert [int(r["lowest_step"]) for r in rows] == running
    assert [int(r["best_step"]) for r in rows] == list(range(6))
    assert loose.select["best_step"] == 5 and loose.select["lowest_step"] == running[-1]
    assert loose.select["best_score"] == pytest.approx(scores[5], rel=1e-6)
    assert load_checkpoint(tmp_path / "loose" / "best.pt")["step"] == 5


def test_bad_selection_settings_are_refused(synthetic_rooms, tmp_path):
    with pytest.raises(ValueError, match="select_tolerance"):
        make_cfg(synthetic_rooms, tmp_path / "r", 1, select_tolerance=-1.0)
    with pytest.raises(ValueError, match="select_frames"):
        make_cfg(synthetic_rooms, tmp_path / "r", 1, select_frames=0.5)
    with pytest.raises(ValueError, match="select_region"):
        make_cfg(synthetic_rooms, tmp_path / "r", 1, select_region="sky")
    tr = Trainer(make_cfg(synthetic_rooms, tmp_path / "r2", 1, select_frames=0.0))
    with pytest.raises(RuntimeError, match="no selection frames"):
        tr.select_score()


# ----------------------------------------------------------------------------- the moving average of the weights


def test_ema_averages_every_step_and_is_what_predicts(synthetic_rooms, tmp_path):
    d = 0.5
    tr = Trainer(make_cfg(synthetic_rooms, tmp_path / "run", 1, select_frames=0.0, ema_decay=d))
    tr.fit()
    first = {k: v.clone() for k, v in tr.model.state_dict().items()}
    assert all(torch.equal(first[k], v) for k, v in tr.ema_model.state_dict().items())  # starts at step 1's weights
    tr = Trainer(make_cfg(synthetic_rooms, tmp_path / "run", 2, select_frames=0.0, ema_decay=d), resume=True)
    tr.fit()
    w2 = tr.model.state_dict()
    ema = tr.ema_model.state_dict()
    for k, v in ema.items():
        want = d * first[k] + (1 - d) * w2[k] if v.is_floating_point() else w2[k]
        torch.testing.assert_close(v, want, rtol=0, atol=1e-6)
    assert any(not torch.equal(ema[k], w2[k]) for k in ema if ema[k].is_floating_point())
    # the checkpoint predicts with the average, and export keeps it
    from selfdeco_lite import pretrained

    loaded = ModelPredictor(tmp_path / "run" / "checkpoint.pt").model.state_dict()
    assert all(torch.equal(loaded[k], ema[k]) for k in loaded)
    half = torch.load(pretrained.export(tmp_path / "run" / "checkpoint.pt", tmp_path / "w.pt"), weights_only=True)
    assert all(torch.equal(half["model"][k].float(), ema[k].half().float()) for k in ema if ema[k].is_floating_point())


def test_with_ema_the_average_is_scored_and_kept(synthetic_rooms, tmp_path):
    tr = Trainer(make_cfg(synthetic_rooms, tmp_path / "run", 3, ema_decay=0.9))
    tr.fit()
    rows = read_rows(tmp_path / "run" / "select.csv")
    best = load_checkpoint(tmp_path / "run" / "best.pt")
    assert best["step"] == tr.select["best_step"]
    tr.ema_model.load_state_dict(best["ema"])
    assert tr.select_score() == pytest.approx(min(float(r["score"]) for r in rows), rel=1e-6)
    # resumed with the average, the run continues exactly
    b = Trainer(make_cfg(synthetic_rooms, tmp_path / "B", 2, ema_decay=0.9))
    b.fit()
    b = Trainer(make_cfg(synthetic_rooms, tmp_path / "B", 3, ema_decay=0.9), resume=True)
    b.fit()
    c = Trainer(make_cfg(synthetic_rooms, tmp_path / "C", 3, ema_decay=0.9))
    c.fit()
    eb, ec = b.ema_model.state_dict(), c.ema_model.state_dict()
    assert all(torch.equal(eb[k], ec[k]) for k in ec)
    assert read_rows(tmp_path / "B" / "select.csv") == read_rows(tmp_path / "C" / "select.csv")


def test_ema_decay_out_of_range_is_refused(synthetic_rooms, tmp_path):
    with pytest.raises(ValueError, match="ema_decay"):
        make_cfg(synthetic_rooms, tmp_path / "r", 1, ema_decay=1.0)


# ----------------------------------------------------------------------------- choosing whether to hide the top


def test_try_holdout_top_makes_two_candidates_with_half_the_time_each(synthetic_rooms, tmp_path, capsys):
    from selfdeco_lite.train import CANDIDATES, candidate_configs

    cfg = make_cfg(synthetic_rooms, tmp_path / "run", 4, try_holdout_top=(0.0, 0.6), time_limit=100.0)
    cands = candidate_configs(cfg)
    assert [n for n, _ in cands] == list(CANDIDATES) == ["no-holdout-top", "holdout-top"]
    (_, plain), (_, hidden) = cands
    assert plain.holdout_top is None and hidden.holdout_top == (0.0, 0.6)
    assert plain.time_limit == hidden.time_limit == 50.0 and plain.try_holdout_top is hidden.try_holdout_top is None
    assert [c.out for _, c in cands] == [str(tmp_path / "run" / "candidates" / n) for n in CANDIDATES]
    assert plain.select_tolerance == 0.0 and hidden.select_tolerance == cfg.try_select_tolerance == 1.0
    assert plain == dataclasses.replace(hidden, holdout_top=None, select_tolerance=0.0, out=plain.out)  # nothing else
    assert candidate_configs(dataclasses.replace(cfg, try_holdout_top=None)) is None
    assert capsys.readouterr().err == ""
    assert candidate_configs(dataclasses.replace(cfg, select_frames=0.0)) is None
    assert "no selection frames to choose by (select_frames 0); one run" in capsys.readouterr().err
    assert candidate_configs(dataclasses.replace(cfg, holdout_top=(0.1, 0.2))) is None
    assert "the run hides the top already (holdout_top (0.1, 0.2)); one run" in capsys.readouterr().err
    with pytest.raises(ValueError, match="try_holdout_top"):
        make_cfg(synthetic_rooms, tmp_path / "r", 1, try_holdout_top=(0.5, 0.2))


def test_the_try_needs_a_sensor_blind_at_the_top(synthetic_rooms, tmp_path, capsys):
    from selfdeco_lite import io, sparsify
    from selfdeco_lite.train import candidate_configs, input_blind_top

    frames = [io.read_depth_png(p) for p in sorted(synthetic_rooms.glob("*/sparse/*.png"))]
    tops = [int(np.flatnonzero((f > 0).any(1))[0]) / f.shape[0] for f in frames]
    assert input_blind_top(synthetic_rooms) == pytest.approx(np.median(tops)) and np.median(tops) > 0.1
    assert input_blind_top(synthetic_rooms, max_frames=2) == pytest.approx(np.median([tops[0], tops[-1]]))
    uniform = tmp_path / "uniform"
    sparsify.sparsify_dataset(synthetic_rooms, uniform, pattern="uniform", points=100, progress=False)
    assert input_blind_top(uniform) < 0.1
    cfg = make_cfg(uniform, tmp_path / "run", 4, try_holdout_top=(0.0, 0.6))
    assert candidate_configs(cfg) is None
    assert "the sparse input reaches the top of the image" in capsys.readouterr().err
    assert len(candidate_configs(dataclasses.replace(cfg, try_min_blind_top=0.0))) == 2  # 0: always try
    assert capsys.readouterr().err == ""
    blind = make_cfg(synthetic_rooms, tmp_path / "run", 4, try_holdout_top=(0.0, 0.6), try_min_blind_top=0.5)
    assert candidate_configs(blind) is None  # the rooms' 0.16 is under 0.5
    with pytest.raises(ValueError, match="try_min_blind_top"):
        make_cfg(synthetic_rooms, tmp_path / "r", 1, try_min_blind_top=1.0)


def test_blind_top_is_the_rows_above_the_top_point():
    s = np.zeros((10, 4), np.float32)
    assert math.isnan(metrics.blind_top(s))
    s[7, 0] = 2.0
    assert metrics.blind_top(s) == 0.7
    s[3, 3] = 1.0
    assert metrics.blind_top(torch.from_numpy(s)) == 0.3
    with pytest.raises(ValueError, match=r"expected \(H, W\)"):
        metrics.blind_top(s[None])


def test_train_keeps_the_candidate_that_scores_better(synthetic_rooms, tmp_path):
    run = tmp_path / "run"
    last = train.train(make_cfg(synthetic_rooms, run, 3, try_holdout_top=(0.0, 0.9)))
    record = json.loads((run / "choice.json").read_text())
    scores = {n: c["score"] for n, c in record["candidates"].items()}
    assert sorted(scores) == sorted(train.CANDIDATES) and scores["holdout-top"] != scores["no-holdout-top"]
    for n, c in record["candidates"].items():  # a candidate's score: the lowest its weights reached
        assert c["score"] == pytest.approx(min(float(r["score"]) for r in read_rows(run / "candidates" / n /
                                                                                  "select.csv")), rel=1e-9)
    chosen = min(scores, key=scores.get)
    assert record["chosen"] == last["candidate"] == chosen
    src = run / "candidates" / chosen
    for name in ("best.pt", "checkpoint.pt", "select.csv", "log.csv"):
        assert (run / name).read_bytes() == (src / name).read_bytes(), name
    assert train.kept_weights(run) == run / "best.pt"
    assert last["best_step"] == load_checkpoint(run / "best.pt")["step"] == record["candidates"][chosen]["best_step"]
    assert last["step"] == 3 and not last["interrupted"]
    # each candidate is its own run: the hidden top is in its config and nowhere else
    tops = {n: json.loads((run / "candidates" / n / "config.json").read_text())["holdout_top"] for n in scores}
    assert tops == {"no-holdout-top": None, "holdout-top": [0.0, 0.9]}
    assert json.loads((run / "config.json").read_text())["try_holdout_top"] == [0.0, 0.9]


def test_an_interrupted_choice_resumes_to_the_same_result(synthetic_rooms, tmp_path, monkeypatch, capsys):
    import os
    import signal

    cfg = dict(try_holdout_top=(0.0, 0.9), checkpoint_every=1)
    straight = train.train(make_cfg(synthetic_rooms, tmp_path / "A", 3, **cfg))
    original = Trainer.train_step

    def train_step(self, batch):  # SIGINT right after step 2 of the second candidate
        parts = original(self, batch)
        if self.step == 2 and self.out.name == "holdout-top":
            os.kill(os.getpid(), signal.SIGINT)
        return parts

    monkeypatch.setattr(Trainer, "train_step", train_step)
    run = tmp_path / "B"
    paused = train.train(make_cfg(synthetic_rooms, run, 3, **cfg))
    assert paused["interrupted"] and paused["candidate"] == "holdout-top" and not (run / "best.pt").exists()
    assert "train(cfg, resume=True)` continues" in capsys.readouterr().err
    assert list(json.loads((run / "choice.json").read_text())["candidates"]) == ["no-holdout-top"]
    monkeypatch.setattr(Trainer, "train_step", original)
    resumed = train.train(make_cfg(synthetic_rooms, run, 3, **cfg), resume=True)
    assert {k: resumed[k] for k in ("candidate", "step", "best_step")} == \
        {k: straight[k] for k in ("candidate", "step", "best_step")}
    a, b = (json.loads((r / "choice.json").read_text()) for r in (tmp_path / "A", run))
    for c in (*a["candidates"].values(), *b["candidates"].values()):
        del c["last"]["images_per_s"]  # a measured speed
    assert a == b
    wa, wb = (load_checkpoint(r / "best.pt")["model"] for r in (tmp_path / "A", run))
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def test_a_candidate_without_selection_frames_is_the_one_kept(synthetic_rooms, tmp_path, capsys):
    run = tmp_path / "run"
    last = train.train(make_cfg(synthetic_rooms, run, 1, batch_size=3, try_holdout_top=(0.0, 0.6)))
    record = json.loads((run / "choice.json").read_text())
    assert list(record["candidates"]) == ["no-holdout-top"] and record["chosen"] == "no-holdout-top"
    assert last["best_step"] is None and not (run / "best.pt").exists() and (run / "checkpoint.pt").is_file()
    assert not (run / "candidates" / "holdout-top").exists()

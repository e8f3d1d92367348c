"""The course's live run shared by notebooks 07 and 08 (selfdeco_lite.nb)."""

import json

import pytest

from selfdeco_lite import nb, train


def test_course_dir_is_per_library_version(monkeypatch, tmp_path):
    monkeypatch.setenv("SELFDECO_COURSE_DIR", str(tmp_path))
    d = nb.course_dir()
    assert d.parent == tmp_path and len(d.name) == 12 and d == nb.course_dir()


def test_live_config_is_the_cpu_recipe_with_pnp_poses_and_takes_overrides(tmp_path):
    cfg = nb.live_config(tmp_path, "abl", lambda_p=0.0)
    assert cfg.recipe == "cpu" and cfg.pose == "pnp" and cfg.augment and cfg.steps == nb.LIVE["steps"]
    assert cfg.lambda_p == 0.0 and cfg.out == str(tmp_path / "runs" / "abl")
    assert nb.live_config(tmp_path).outside_bound == 1.0  # the recipe's value, cleared only when asked
    assert nb.live_config(tmp_path, outside_bound=None).outside_bound is None


def test_live_run_reuses_a_finished_run_of_the_same_config_only(tmp_path, monkeypatch):
    monkeypatch.setitem(nb.LIVE, "steps", 2)
    monkeypatch.setitem(nb.LIVE, "frames", 6)
    monkeypatch.setitem(nb.LIVE, "val_frames", 3)
    monkeypatch.setitem(nb.LIVE, "train_sequences", 1)
    ckpt = nb.live_run(tmp_path, "tiny")
    stamp = ckpt.stat().st_mtime_ns
    assert train.load_checkpoint(ckpt)["step"] == 2
    assert nb.live_run(tmp_path, "tiny") == ckpt and ckpt.stat().st_mtime_ns == stamp, "reused"
    nb.live_run(tmp_path, "tiny", lambda_s=0.0)  # another config: retrained in place
    assert json.loads(train.load_checkpoint(ckpt)["config"])["lambda_s"] == 0.0
    with pytest.raises(ValueError):
        nb.live_config(tmp_path, "bad", batch_size=0)

"""Faults mid-run lose nothing: interrupts, damaged or missing checkpoints, a full disk, damaged frames and caches.

Each test injects the fault itself -- a signal sent from inside a training step, a truncated file, an
``OSError(ENOSPC)`` from the checkpoint writer, an all-zero sparse PNG -- on tiny runs: 2 synthetic sequences
of 5 frames at 64x48 (6 targets, 3 steps per epoch at batch 2), a ResNet-18 SelfDeco at width 0.125.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import torch

from selfdeco_lite import io, pose_cache, train
from selfdeco_lite.cli import EXIT_ERROR, EXIT_INTERRUPTED, main
from selfdeco_lite.data import SequenceDataset
from selfdeco_lite.train import CheckpointError, Trainer, TrainingAborted, load_checkpoint, load_config

TINY = ["--size", "64x48", "--batch-size", "2", "--encoder", "resnet18", "--width", "0.125", "--pose", "gt", "--quiet",
        "--recipe", "paper", "--device", "cpu"]


def make_cfg(data_root: Path, out: Path, steps: int, **kw) -> train.TrainConfig:
    opts = dict(data=str(data_root), out=str(out), encoder="resnet18", width=0.125, size=(48, 64), batch_size=2,
                pose="gt", progress=False, steps=steps, log_every=1, checkpoint_every=100,
                lr_schedule_unit="step", lr_halve_every=3)
    return load_config(**{**opts, **kw})


@pytest.fixture
def data_copy(synthetic_rooms, tmp_path) -> Path:
    """A writable copy of the session's two synthetic rooms (conftest)."""
    return Path(shutil.copytree(synthetic_rooms, tmp_path / "data"))


def signal_at(monkeypatch, step: int, sig: int = signal.SIGINT, times: int = 1) -> None:
    """Make :meth:`Trainer.train_step` send ``sig`` to this process ``times`` times right after step ``step``."""
    original = Trainer.train_step

    def train_step(self, batch):
        parts = original(self, batch)
        if self.step == step:
            for _ in range(times):
                os.kill(os.getpid(), sig)
        return parts

    monkeypatch.setattr(Trainer, "train_step", train_step)


def no_temporary_files(folder: Path) -> bool:
    return not [p.name for p in folder.iterdir() if ".tmp" in p.name]


def assert_same_training_state(a: Trainer, b: Trainer) -> None:
    sa, sb = a.model.state_dict(), b.model.state_dict()
    assert sa.keys() == sb.keys()
    differ = [k for k in sa if not torch.equal(sa[k], sb[k])]
    assert not differ, f"the resumed run differs from the straight run in {len(differ)} tensors, e.g. {differ[:3]}"
    for x, y in zip(a.optimizer.state_dict()["state"].values(), b.optimizer.state_dict()["state"].values()):
        assert all(torch.equal(x[k], y[k]) for k in x)
    assert (a.step, a.epoch, a.batch_in_epoch) == (b.step, b.epoch, b.batch_in_epoch)


# ----------------------------------------------------------------------------- interrupts


@pytest.mark.parametrize("sig, n", [(signal.SIGINT, 4), (signal.SIGTERM, 4), (signal.SIGINT, 3)],
                         ids=["sigint_mid_epoch", "sigterm_mid_epoch", "sigint_at_epoch_end"])
def test_an_interrupt_pauses_and_resume_reaches_the_uninterrupted_weights(synthetic_rooms, tmp_path, monkeypatch,
                                                                          capsys, sig, n):
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    signal_at(monkeypatch, n, sig)
    paused = Trainer(make_cfg(synthetic_rooms, tmp_path / "A", 2 * n))
    last = paused.fit()
    assert last["interrupted"] and paused.interrupted == signal.Signals(sig).name
    assert paused.step == n and load_checkpoint(tmp_path / "A" / "checkpoint.pt")["step"] == n
    err = capsys.readouterr().err
    assert f"stopped at step {n} ({signal.Signals(sig).name})" in err and "`Trainer(cfg, resume=True).fit()`" in err
    assert len(err.strip().splitlines()) == 1
    assert {s: signal.getsignal(s) for s in before} == before  # the handlers are fit()'s only
    monkeypatch.undo()

    resumed = Trainer(make_cfg(synthetic_rooms, tmp_path / "A", 2 * n), resume=True)
    assert resumed.step == n
    assert resumed.fit()["interrupted"] is False and resumed.interrupted is None
    straight = Trainer(make_cfg(synthetic_rooms, tmp_path / "B", 2 * n))
    straight.fit()
    assert_same_training_state(resumed, straight)
    steps = [line.split(",")[0] for line in (tmp_path / "A" / "log.csv").read_text().splitlines()[1:]]
    assert steps == [str(i) for i in range(1, 2 * n + 1)]  # every step logged once


def test_a_second_interrupt_aborts_at_once_and_keeps_the_last_checkpoint(synthetic_rooms, tmp_path, monkeypatch):
    before = signal.getsignal(signal.SIGINT)
    signal_at(monkeypatch, 2, times=2)
    run = tmp_path / "run"
    tr = Trainer(make_cfg(synthetic_rooms, run, 6, checkpoint_every=1))
    with pytest.raises(TrainingAborted, match=r"aborted at step 2 .*checkpoint\.pt \(step 1\)") as e:
        tr.fit()
    assert isinstance(e.value, KeyboardInterrupt)
    assert load_checkpoint(run / "checkpoint.pt")["step"] == 1 and no_temporary_files(run)
    assert signal.getsignal(signal.SIGINT) is before


def test_without_pausing_an_interrupt_stops_at_once(synthetic_rooms, tmp_path, monkeypatch):
    """``Trainer.pause_on_interrupt = False``: what demo and pretrained use, which go on after ``fit``."""
    monkeypatch.setattr(Trainer, "pause_on_interrupt", False)
    # Python's own SIGINT handler, whatever the test process inherited (a shell's background job ignores SIGINT)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    signal_at(monkeypatch, 2)
    run = tmp_path / "run"
    try:
        with pytest.raises(TrainingAborted, match=r"aborted at step 2 by an interrupt; .*checkpoint\.pt \(step 1\)"):
            Trainer(make_cfg(synthetic_rooms, run, 6, checkpoint_every=1)).fit()
    finally:
        signal.signal(signal.SIGINT, previous)
    assert load_checkpoint(run / "checkpoint.pt")["step"] == 1 and no_temporary_files(run)


def test_a_second_ctrl_c_on_the_command_line_is_one_line_and_exit_130(synthetic_rooms, tmp_path, monkeypatch,
                                                                      capsys):
    signal_at(monkeypatch, 1, times=2)
    out = tmp_path / "run"
    assert main(["train", str(synthetic_rooms), "--out", str(out), "--steps", "4", *TINY]) == EXIT_INTERRUPTED
    err = capsys.readouterr().err.strip()
    assert err == "interrupted: aborted at step 1 by a second interrupt; no checkpoint of this run has been written yet"
    assert not (out / "checkpoint.pt").exists() and no_temporary_files(out)


def test_the_command_line_exits_130_on_ctrl_c_and_resume_continues(synthetic_rooms, tmp_path, monkeypatch, capsys):
    out = tmp_path / "run"
    signal_at(monkeypatch, 2)
    assert main(["train", str(synthetic_rooms), "--out", str(out), "--steps", "4", *TINY]) == EXIT_INTERRUPTED
    captured = capsys.readouterr()
    assert "stopped at step 2 (SIGINT)" in captured.err and "`--resume` continues" in captured.err
    assert "Traceback" not in captured.err and "done:" not in captured.out
    assert load_checkpoint(out / "checkpoint.pt")["step"] == 2
    monkeypatch.undo()
    assert main(["train", str(synthetic_rooms), "--out", str(out), "--steps", "4", "--resume", *TINY]) == 0
    assert "done: step 4" in capsys.readouterr().out


def test_data_loader_workers_leave_interrupts_to_the_main_process():
    code = ("import os, signal\n"
            "from selfdeco_lite.train import _workers_ignore_interrupts\n"
            "_workers_ignore_interrupts(0)\n"
            "os.kill(os.getpid(), signal.SIGINT)\n"
            "os.kill(os.getpid(), signal.SIGTERM)\n"
            "print('still running')\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.strip() == "still running", out.stderr[-2000:]


DDP_DRIVER = """
import os, signal, sys
import torch
torch.set_num_threads(1)
import torch.distributed as dist
from selfdeco_lite import train

data, out, result = sys.argv[1:4]
rank = int(os.environ["RANK"])
original = train.Trainer.train_step
def train_step(self, batch):  # only rank 1 is interrupted, after its step 2
    parts = original(self, batch)
    if rank == 1 and self.step == 2:
        os.kill(os.getpid(), signal.SIGTERM)
    return parts
train.Trainer.train_step = train_step
cfg = train.load_config(data=data, out=out, encoder="resnet18", width=0.125, size=(48, 64), batch_size=2,
                        pose="gt", progress=False, steps=6, log_every=1, checkpoint_every=100)
tr = train.Trainer(cfg)
last = tr.fit()
torch.save({"step": tr.step, "interrupted": last["interrupted"]}, f"{result}/rank{rank}.pt")
dist.destroy_process_group()
"""


@pytest.mark.slow
def test_under_torchrun_an_interrupt_of_one_rank_stops_every_rank_after_the_same_step(synthetic_rooms, tmp_path):
    torchrun = Path(sys.executable).parent / "torchrun"
    if not torchrun.is_file():
        pytest.skip(f"torchrun not found next to {sys.executable}")
    (tmp_path / "driver.py").write_text(DDP_DRIVER)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "SELFDECO_PROGRESS": "0"}
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    cmd = [str(torchrun), "--nproc_per_node=2", "--master_addr=127.0.0.1", f"--master_port={port}",
           str(tmp_path / "driver.py"), str(synthetic_rooms), str(tmp_path / "run"), str(tmp_path)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-4000:]
    r0, r1 = (torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in (0, 1))
    assert r0 == r1 == {"step": 2, "interrupted": True}  # no rank went on into a collective the other left
    assert load_checkpoint(tmp_path / "run" / "checkpoint.pt")["step"] == 2
    assert "stopped at step 2 (SIGTERM)" in proc.stderr


def test_outside_the_main_thread_no_handler_is_installed(synthetic_rooms, tmp_path):
    before = signal.getsignal(signal.SIGINT)
    seen: dict = {}

    def run() -> None:
        with train._PauseOnSignal() as pause:
            seen["installed"] = pause.installed
        seen["last"] = Trainer(make_cfg(synthetic_rooms, tmp_path / "run", 1)).fit()  # no "signal only works in main"

    worker = threading.Thread(target=run)
    worker.start()
    worker.join()
    assert seen["installed"] is False and seen["last"]["interrupted"] is False
    assert signal.getsignal(signal.SIGINT) is before


# ----------------------------------------------------------------------------- checkpoints


def test_the_previous_checkpoint_is_kept(synthetic_rooms, tmp_path):
    run = tmp_path / "run"
    Trainer(make_cfg(synthetic_rooms, run, 3, checkpoint_every=1)).fit()
    assert load_checkpoint(run / "checkpoint.pt")["step"] == 3
    assert load_checkpoint(run / "checkpoint.prev.pt")["step"] == 2
    assert no_temporary_files(run)


def test_a_new_run_in_an_old_run_folder_drops_the_old_previous_checkpoint(synthetic_rooms, tmp_path):
    run = tmp_path / "run"
    Trainer(make_cfg(synthetic_rooms, run, 2, checkpoint_every=1)).fit()
    Trainer(make_cfg(synthetic_rooms, run, 1, seed=5)).fit()  # not a resume: the folder's checkpoints are replaced
    assert load_checkpoint(run / "checkpoint.pt")["step"] == 1
    assert not (run / "checkpoint.prev.pt").exists(), "a fall-back to another run's checkpoint must not exist"


def test_a_failed_rename_leaves_a_complete_checkpoint(synthetic_rooms, tmp_path, monkeypatch):
    """The crash between keeping the previous checkpoint and renaming the new one into place."""
    run = tmp_path / "run"
    tr = Trainer(make_cfg(synthetic_rooms, run, 2, checkpoint_every=1))
    tr.fit()
    real_replace = os.replace

    def replace(src, dst):
        if Path(dst).name == "checkpoint.pt":
            raise OSError(errno.EIO, "Input/output error")
        return real_replace(src, dst)

    monkeypatch.setattr(io.os, "replace", replace)
    tr.step += 1  # a new state to save
    with pytest.raises(CheckpointError, match=r"could not write the checkpoint .*step 2"):
        tr.save()
    assert load_checkpoint(run / "checkpoint.pt")["step"] == 2 and no_temporary_files(run)


def test_a_full_disk_is_one_line_and_the_last_good_checkpoint_survives(synthetic_rooms, tmp_path, monkeypatch):
    run = tmp_path / "run"
    tr = Trainer(make_cfg(synthetic_rooms, run, 4, checkpoint_every=2))
    real_write = Path.write_bytes

    def write_bytes(self, data):
        if "checkpoint" in self.name and tr.step > 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_write(self, data)

    monkeypatch.setattr(Path, "write_bytes", write_bytes)
    with pytest.raises(CheckpointError) as e:
        tr.fit()
    message = str(e.value)
    assert isinstance(e.value, OSError) and "\n" not in message
    assert message.startswith(f"no space left in {run} for the checkpoint: ")
    need, free = (float(x) for x in (message.split(": ")[1].split(" MB needed, ")[0],
                                     message.split(" MB needed, ")[1].split(" MB free")[0]))
    assert need > 0.1 and free >= 0  # the serialised size, and what the folder's file system has left
    assert message.endswith(f"the last good checkpoint is {run / 'checkpoint.pt'} (step 2)")
    assert load_checkpoint(run / "checkpoint.pt")["step"] == 2 and no_temporary_files(run)


def test_a_full_disk_on_the_command_line_is_exit_1_without_traceback(synthetic_rooms, tmp_path, monkeypatch, capsys):
    real_write = Path.write_bytes

    def write_bytes(self, data):
        if "checkpoint" in self.name:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_write(self, data)

    monkeypatch.setattr(Path, "write_bytes", write_bytes)
    out = tmp_path / "run"
    assert main(["train", str(synthetic_rooms), "--out", str(out), "--steps", "1", *TINY]) == EXIT_ERROR
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: no space left in {out}") and "MB needed" in err and "MB free" in err
    assert err.endswith("no checkpoint of this run has been written yet") and len(err.splitlines()) == 1
    assert not (out / "checkpoint.pt").exists() and no_temporary_files(out)


def truncate(path: Path, keep: float = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])


def test_a_truncated_checkpoint_falls_back_to_the_previous_one(synthetic_rooms, tmp_path, capsys):
    run = tmp_path / "run"
    Trainer(make_cfg(synthetic_rooms, run, 3, checkpoint_every=1)).fit()
    truncate(run / "checkpoint.pt")
    resumed = Trainer(make_cfg(synthetic_rooms, run, 5, checkpoint_every=1), resume=True)
    err = capsys.readouterr().err.strip()
    assert resumed.step == 2 and len(err.splitlines()) == 1
    assert err.startswith(f"warning: {run / 'checkpoint.pt'}: not a readable torch checkpoint")
    assert err.endswith(f"resuming from the previous checkpoint {run / 'checkpoint.prev.pt'} (step 2)")
    resumed.fit()
    # the damaged file was replaced, never kept as the previous checkpoint
    assert load_checkpoint(run / "checkpoint.pt")["step"] == 5
    assert load_checkpoint(run / "checkpoint.prev.pt")["step"] == 4
    straight = Trainer(make_cfg(synthetic_rooms, tmp_path / "straight", 5))
    straight.fit()
    assert_same_training_state(resumed, straight)


def test_the_first_save_after_a_fall_back_keeps_the_good_previous_checkpoint(synthetic_rooms, tmp_path):
    run = tmp_path / "run"
    Trainer(make_cfg(synthetic_rooms, run, 3, checkpoint_every=1)).fit()
    truncate(run / "checkpoint.pt")
    resumed = Trainer(make_cfg(synthetic_rooms, run, 3, checkpoint_every=1), resume=True)
    resumed.fit()  # one step: its save replaces the damaged checkpoint.pt
    assert load_checkpoint(run / "checkpoint.pt")["step"] == 3
    assert load_checkpoint(run / "checkpoint.prev.pt")["step"] == 2


def test_two_damaged_checkpoints_are_one_error_naming_both(synthetic_rooms, tmp_path, capsys):
    run = tmp_path / "run"
    Trainer(make_cfg(synthetic_rooms, run, 2, checkpoint_every=1)).fit()
    truncate(run / "checkpoint.pt")
    truncate(run / "checkpoint.prev.pt", 0.3)
    with pytest.raises(ValueError, match=r"cannot resume: .*checkpoint\.pt: not a readable.*checkpoint\.prev\.pt"):
        Trainer(make_cfg(synthetic_rooms, run, 3), resume=True)
    code = main(["train", str(synthetic_rooms), "--out", str(run), "--steps", "3", "--resume", *TINY])
    err = capsys.readouterr().err.strip()
    assert code == EXIT_ERROR and len(err.splitlines()) == 1 and "checkpoint.prev.pt" in err
    # evaluate names the damaged file, and the previous one beside it
    assert main(["evaluate", str(synthetic_rooms), "--checkpoint", str(run / "checkpoint.pt"), "--quiet"]) == EXIT_ERROR
    err = capsys.readouterr().err.strip()
    assert f"{run / 'checkpoint.pt'}: not a readable torch checkpoint" in err and "checkpoint.prev.pt" in err


# ----------------------------------------------------------------------------- damaged frames


def test_a_truncated_frame_is_named_before_training(data_copy, tmp_path, capsys):
    bad = data_copy / "seq_001" / "sparse" / "000002.png"
    truncate(bad)
    run = tmp_path / "run"
    with pytest.raises(ValueError, match=rf"1 damaged file.*{bad}.*--skip-bad-frames"):
        Trainer(make_cfg(data_copy, run, 1))
    assert not (run / "checkpoint.pt").exists() and not (run / "log.csv").exists()
    assert main(["train", str(data_copy), "--out", str(run), "--steps", "1", *TINY]) == EXIT_ERROR
    err = capsys.readouterr().err
    assert str(bad) in err and "Traceback" not in err


def test_skip_bad_frames_leaves_out_and_lists_them(data_copy, tmp_path, capsys):
    truncate(data_copy / "seq_001" / "sparse" / "000002.png")  # a target: its sample goes
    truncate(data_copy / "seq_000" / "rgb" / "000000.png", 0.2)  # only a source: the sample of frame 1 goes
    tr = Trainer(make_cfg(data_copy, tmp_path / "run", 2, skip_bad_frames=True))
    err = capsys.readouterr().err
    assert "left out 2 training sample(s) of 2 damaged file(s) (--skip-bad-frames)" in err
    assert "seq_001/sparse/000002.png" in err and "seq_000/rgb/000000.png" in err
    kept = {(tr.dataset.sequences[k].name, t) for k, t in tr.dataset.items}
    assert kept == {("seq_000", 2), ("seq_000", 3), ("seq_001", 1), ("seq_001", 3)}
    assert tr.frame_check.kept == 4 and tr.frame_check.n_samples == 6
    assert tr.fit()["step"] == 2


def test_the_skip_flag_is_on_the_command_line(data_copy, tmp_path, capsys):
    truncate(data_copy / "seq_001" / "rgb" / "000003.png")
    out = tmp_path / "run"
    assert main(["train", str(data_copy), "--out", str(out), "--steps", "1", "--skip-bad-frames", *TINY]) == 0
    assert "seq_001/rgb/000003.png" in capsys.readouterr().err
    assert json.loads((out / "config.json").read_text())["skip_bad_frames"] is True


def test_the_poses_command_names_a_truncated_frame(data_copy, capsys):
    bad = data_copy / "seq_000" / "rgb" / "000001.png"
    truncate(bad)
    assert main(["poses", str(data_copy), "--method", "orb", "--quiet"]) == EXIT_ERROR
    assert str(bad) in capsys.readouterr().err


def test_a_truncated_jpeg_is_named(tmp_path):
    rgb = np.random.default_rng(0).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    path = tmp_path / "frame.jpg"
    io.write_rgb(path, rgb)
    assert io.read_rgb(path).shape == (48, 64, 3)
    truncate(path, 0.7)  # OpenCV decodes it anyway, filling the missing part with grey
    with pytest.raises(ValueError, match=rf"truncated JPEG.*{path}"):
        io.read_rgb(path)


# ----------------------------------------------------------------------------- frames without any sparse point


def test_a_frame_without_sparse_points_is_left_out_and_counted(data_copy, tmp_path, capsys):
    empty = data_copy / "seq_000" / "sparse" / "000002.png"
    io.write_depth_png(empty, np.zeros((48, 64), np.float32))  # a sensor drop-out
    cfg = load_config(None, recipe="cpu", data=str(data_copy), out=str(tmp_path / "run"), size=(48, 64), pose="gt",
                      batch_size=2, steps=3, progress=False, log_every=1, device="cpu", select_frames=0.0)
    assert cfg.prior == "linear"
    tr = Trainer(cfg)
    err = capsys.readouterr().err.strip()
    assert err == ("1 of 6 training frames have no sparse point and are not used as targets (they still serve as "
                   "source frames): seq_000/000002")
    assert ("seq_000", 2) not in {(tr.dataset.sequences[k].name, t) for k, t in tr.dataset.items}
    assert len(tr.dataset) == 5 and tr.frame_check.no_points == ["seq_000/000002"]
    last = tr.fit()
    assert last["step"] == 3 and np.isfinite(last["loss"])


def test_a_crop_without_points_gets_a_defined_prior(tmp_path):
    """Augmentation can crop away every point of a frame: the prior is then the whole frame's fill, weight 0."""
    h, w = 16, 20
    sparse = np.zeros((h, w), np.float32)
    sparse[0, 0], sparse[0, 1] = 2.0, 3.0  # points only in the top-left corner
    rgb = np.full((h, w, 3), 128, np.uint8)
    K = np.array([[20.0, 0, w / 2], [0, 20.0, h / 2], [0, 0, 1]])
    root = io.write_sequence(tmp_path / "seq", K, [rgb] * 3, [sparse] * 3, poses=[np.eye(4)] * 3)
    ds = SequenceDataset([root], pose="gt", crop=(8, 8), prior="linear", prior_reach=0.0)
    item = ds[0]
    assert not (item["sparse"] > 0).any()
    fill, weight = item["prior"]
    assert torch.all(weight == 0)  # no point in view: the fill only extrapolates
    assert torch.all(fill == 3.0)  # the nearest point of every pixel of the centred crop is the one at column 1


# ----------------------------------------------------------------------------- pose cache


def test_an_interrupted_pose_cache_finishes_what_is_missing(data_copy, monkeypatch):
    calls = {"n": 0}
    real = pose_cache.estimate_pose_from_features

    def crash_after_five(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] > 5:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(pose_cache, "estimate_pose_from_features", crash_after_five)
    seq = data_copy / "seq_000"
    with pytest.raises(KeyboardInterrupt):
        pose_cache.precompute_poses(seq, method="orb", progress=False, save_every=2)
    partial = json.loads(pose_cache.pose_cache_path(seq, "orb").read_text())
    assert partial["complete"] is False and len(partial["pairs"]) == 4  # the last save, after pair 4
    assert no_temporary_files(seq)
    monkeypatch.setattr(pose_cache, "estimate_pose_from_features", real)
    counted = {"n": 0}

    def count(*args, **kwargs):
        counted["n"] += 1
        return real(*args, **kwargs)

    monkeypatch.setattr(pose_cache, "estimate_pose_from_features", count)
    pose_cache.precompute_poses(seq, method="orb", progress=False, save_every=2)
    assert counted["n"] == 8 - 4  # 5 frames, offsets -1 and +1: 8 pairs, 4 of them cached
    cache = pose_cache.read_pose_cache(seq, "orb")
    assert cache.valid.shape == (5, 2)


def test_a_damaged_pose_cache_names_the_file_and_the_command_that_rebuilds_it(data_copy, tmp_path, capsys):
    seq = data_copy / "seq_000"
    pose_cache.precompute_poses(data_copy, method="orb", progress=False)
    path = pose_cache.pose_cache_path(seq, "orb")
    truncate(path)
    rebuild = f"`python -m selfdeco_lite poses {seq} --method orb --overwrite`"
    with pytest.raises(ValueError, match="damaged pose cache") as e:
        pose_cache.read_pose_cache(seq, "orb")
    assert str(e.value).startswith(f"{path}: damaged pose cache") and str(e.value).endswith(rebuild)
    args = [a for a in TINY if a not in ("--pose", "gt")]
    code = main(["train", str(data_copy), "--out", str(tmp_path / "run"), "--steps", "1", "--pose", "pnp",
                 "--method", "orb", *args])
    err = capsys.readouterr().err.strip()
    assert code == EXIT_ERROR and err.endswith(rebuild) and len(err.splitlines()) == 1
    assert main(["poses", str(seq), "--method", "orb", "--overwrite", "--quiet"]) == 0  # the command rebuilds it
    assert pose_cache.read_pose_cache(seq, "orb").valid.shape == (5, 2)


# ----------------------------------------------------------------------------- durable writes


@pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="names open files through /proc (Linux)")
@pytest.mark.parametrize("durable", [True, False])
def test_atomic_write_fsyncs_the_file_before_the_rename_and_the_folder_after(tmp_path, monkeypatch, durable):
    events: list[tuple[str, str]] = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        events.append(("fsync", os.path.realpath(f"/proc/self/fd/{fd}")))
        return real_fsync(fd)

    def replace(src, dst):
        events.append(("replace", os.path.realpath(dst)))
        return real_replace(src, dst)

    monkeypatch.setattr(io.os, "fsync", fsync)
    monkeypatch.setattr(io.os, "replace", replace)
    target = tmp_path / "out.json"
    with io.atomic_write(target, durable=durable) as tmp:
        tmp.write_text("{}")
        name = os.path.realpath(tmp)
    expected = [("replace", os.path.realpath(target))]
    if durable:
        expected = [("fsync", name), *expected, ("fsync", os.path.realpath(tmp_path))]
    assert events == expected and target.read_text() == "{}"

"""Tests for selfdeco_lite.train: data order, config, exact resume, checkpoints, non-finite stop, DDP.

Tiny runs: 2 synthetic sequences of 5 frames at 64x48 (6 targets, 3 steps per epoch at batch 2), a
ResNet-18 SelfDeco at width 0.125, gt poses.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from selfdeco_lite import predict, train
from selfdeco_lite.train import EpochSampler, NonFiniteLossError, Trainer, load_checkpoint, load_config


@pytest.fixture(scope="module")
def data_root(synthetic_rooms) -> Path:
    """The session's two synthetic rooms (conftest), read only."""
    return synthetic_rooms


def make_cfg(data_root: Path, out: Path, steps: int, **kw) -> train.TrainConfig:
    opts = dict(data=str(data_root), out=str(out), encoder="resnet18", width=0.125, size=(48, 64), batch_size=2,
                pose="gt", progress=False, steps=steps, log_every=1, checkpoint_every=100,
                lr_schedule_unit="step", lr_halve_every=3)  # the learning rate changes within the runs
    return load_config(**{**opts, **kw})


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def read_log(path: Path) -> list[dict]:
    import csv

    with open(path) as f:
        return list(csv.DictReader(f))


# ----------------------------------------------------------------------------- EpochSampler


def test_epoch_sampler_is_a_function_of_seed_and_epoch():
    s = EpochSampler(10, seed=3)
    s.set_epoch(0)
    e0 = list(s)
    assert sorted(e0) == list(range(10)) and len(s) == 10
    assert e0 == list(EpochSampler(10, seed=3))  # a fresh sampler, same (seed, epoch)
    s.set_epoch(1)
    assert list(s) != e0 and sorted(s) == list(range(10))
    assert list(EpochSampler(10, seed=4)) != e0
    s.set_epoch(0, start=4)
    assert list(s) == e0[4:] and len(s) == 6
    s.set_epoch(0, start=10)
    assert list(s) == [] and len(s) == 0


@pytest.mark.parametrize("n", [10, 7])
def test_epoch_sampler_splits_between_ranks(n):
    world = 2
    per_rank = math.ceil(n / world)
    ranks = []
    for r in range(world):
        s = EpochSampler(n, seed=0, rank=r, world=world)
        s.set_epoch(5)
        ranks.append(list(s))
        assert len(s) == per_rank == len(ranks[-1])
    assert set(ranks[0]) | set(ranks[1]) == set(range(n))  # together they cover every index
    assert len(set(ranks[0]) & set(ranks[1])) == per_rank * world - n  # disjoint up to the padding
    s = EpochSampler(n, seed=0, rank=1, world=world)
    s.set_epoch(5, start=2)
    assert list(s) == ranks[1][2:]


# ----------------------------------------------------------------------------- config


def test_load_config_from_files_and_overrides(tmp_path):
    toml = tmp_path / "run.toml"
    toml.write_text('config_version = 2\ndata = "d"\nsize = [48, 64]\nbatch_size = 3\nbetas = [0.8, 0.9]\n')
    cfg = load_config(toml, batch_size=None, lr=2e-4)
    assert cfg.size == (48, 64) and cfg.betas == (0.8, 0.9) and cfg.batch_size == 3 and cfg.lr == 2e-4
    other = tmp_path / "other.toml"  # a config of another convention is refused, never read with swapped axes
    other.write_text('config_version = 1\ndata = "d"\nsize = [64, 48]\n')
    with pytest.raises(ValueError, match=r"other.toml: config_version 1.*version 2"):
        load_config(other)
    assert load_config(toml.write_text('data = "d"\nsize = [48, 64]\n') and toml).size == (48, 64)
    js = tmp_path / "run.json"
    js.write_text(json.dumps({"data": "d", "offsets": [-2, 2]}))
    assert load_config(js, batch_size=5).offsets == (-2, 2)
    with pytest.raises(ValueError, match="unknown config keys"):
        load_config(js, learning_rate=1.0)
    with pytest.raises(FileNotFoundError, match="config file"):
        load_config(tmp_path / "missing.toml")
    with pytest.raises(ValueError, match="mode"):
        load_config(data="d", mode="unsupervised")
    with pytest.raises(ValueError, match="data"):
        load_config()


# ----------------------------------------------------------------------------- exact resume


@pytest.mark.parametrize("n", [4, 3], ids=["mid_epoch", "epoch_end"])
def test_resume_is_exact(data_root, tmp_path, n):
    """N steps + resume + N steps == 2N steps, bit for bit (augmentation, data order, Adam, schedule, BN)."""
    a = Trainer(make_cfg(data_root, tmp_path / "A", n))
    assert a.steps_per_epoch == 3
    a.fit()
    half = {k: v.clone() for k, v in a.model.state_dict().items()}
    ckpt = load_checkpoint(tmp_path / "A" / "checkpoint.pt")
    assert ckpt["step"] == n and ckpt["epoch"] * 3 + ckpt["batch_in_epoch"] == n
    a = Trainer(make_cfg(data_root, tmp_path / "A", 2 * n), resume=True)
    assert a.step == n
    a.fit()
    b = Trainer(make_cfg(data_root, tmp_path / "B", 2 * n))
    b.fit()
    sa, sb = a.model.state_dict(), b.model.state_dict()
    assert sa.keys() == sb.keys()
    differ = [k for k in sa if not torch.equal(sa[k], sb[k])]
    assert not differ, f"resumed run differs from the straight run in {len(differ)} tensors, e.g. {differ[:3]}"
    assert any(not torch.equal(half[k], sb[k]) for k in sb)  # the second half did train
    assert a.optimizer.param_groups[0]["lr"] == b.optimizer.param_groups[0]["lr"] == 1e-4 * 0.5 ** (2 * n // 3)
    for x, y in zip(a.optimizer.state_dict()["state"].values(), b.optimizer.state_dict()["state"].values()):
        assert all(torch.equal(x[k], y[k]) for k in x)
    la, lb = read_log(tmp_path / "A" / "log.csv"), read_log(tmp_path / "B" / "log.csv")
    assert [r["step"] for r in la] == [r["step"] for r in lb] == [str(i) for i in range(1, 2 * n + 1)]
    assert [r["loss"] for r in la] == [r["loss"] for r in lb]


def test_checkpoint_contents(data_root, tmp_path):
    cfg = make_cfg(data_root, tmp_path / "run", 4, checkpoint_every=2)
    tr = Trainer(cfg)
    tr.fit()
    path = tmp_path / "run" / "checkpoint.pt"
    ckpt = load_checkpoint(path)
    for key in ("model", "optimizer", "scheduler", "step", "epoch", "batch_in_epoch", "rng", "config"):
        assert key in ckpt, key
    assert (ckpt["step"], ckpt["epoch"], ckpt["batch_in_epoch"]) == (4, 1, 1)
    assert {"torch", "numpy", "python"} <= set(ckpt["rng"])
    assert json.loads(ckpt["config"])["steps"] == 4
    assert json.loads((tmp_path / "run" / "config.json").read_text())["size"] == [48, 64]
    model = train.build_model(cfg)
    model.load_state_dict(ckpt["model"])  # the "model" entry is a plain state dict
    for k, v in tr.model.state_dict().items():
        assert torch.equal(ckpt["model"][k], v)
    assert ckpt["optimizer"]["state"] and ckpt["scheduler"]["last_epoch"] == 4
    assert not [p for p in path.parent.iterdir() if ".tmp" in p.name]  # atomic: no temporary file left
    assert (tmp_path / "run" / "curves.png").is_file()
    loaded = predict.load_model(path)
    assert not loaded.training
    x, s = torch.rand(1, 3, 48, 64), torch.zeros(1, 1, 48, 64)
    with torch.no_grad():
        torch.testing.assert_close(loaded(x, s)["depth"], tr.model.eval()(x, s)["depth"])


def test_load_checkpoint_rejects_what_is_not_a_checkpoint(tmp_path):
    with pytest.raises(FileNotFoundError, match="checkpoint not found"):
        load_checkpoint(tmp_path / "missing.pt")
    other = tmp_path / "weights.pt"
    torch.save({"state_dict": {}}, other)
    with pytest.raises(ValueError, match="not a selfdeco_lite checkpoint"):
        load_checkpoint(other)
    text = tmp_path / "notes.pt"
    text.write_text("hello")
    with pytest.raises(ValueError, match="notes.pt"):  # a clear error, not torch's unpickling KeyError
        load_checkpoint(text)


def test_resume_without_checkpoint_is_a_clear_error(data_root, tmp_path):
    with pytest.raises(FileNotFoundError, match="checkpoint not found"):
        Trainer(make_cfg(data_root, tmp_path / "nothing", 2), resume=True)


# ----------------------------------------------------------------------------- non-finite loss


def test_non_finite_loss_stops_and_keeps_the_last_good_checkpoint(data_root, tmp_path, monkeypatch):
    k = 2
    run = tmp_path / "run"
    path = run / "checkpoint.pt"
    calls, seen = [0], {}
    original = Trainer.loss

    def loss(self, batch):
        calls[0] += 1
        if calls[0] > k:
            seen["hash"], seen["params"] = sha256(path), {n: v.clone() for n, v in self.model.named_parameters()}
        value, parts = original(self, batch)
        return (value * float("nan") if calls[0] > k else value), parts

    monkeypatch.setattr(Trainer, "loss", loss)
    tr = Trainer(make_cfg(data_root, run, 6, checkpoint_every=1))
    with pytest.raises(NonFiniteLossError, match=rf"non-finite loss nan at step {k}.*checkpoint"):
        tr.fit()
    assert sha256(path) == seen["hash"]  # untouched by the failure
    ckpt = load_checkpoint(path)
    assert ckpt["step"] == k
    for n, v in tr.model.named_parameters():  # the failed step changed no weight, and the checkpoint holds them
        assert torch.equal(v, seen["params"][n]) and torch.equal(ckpt["model"][n], v), n
    assert [r["step"] for r in read_log(run / "log.csv")] == ["1", "2"]
    assert not [p for p in run.iterdir() if ".tmp" in p.name]
    # The last good checkpoint resumes.
    monkeypatch.setattr(Trainer, "loss", original)
    again = Trainer(make_cfg(data_root, run, 3), resume=True)
    assert again.step == k
    again.fit()
    assert load_checkpoint(path)["step"] == 3


def test_train_step_with_infinite_loss_touches_nothing(data_root, tmp_path, monkeypatch):
    tr = Trainer(make_cfg(data_root, tmp_path / "run", 2))
    before = {n: v.clone() for n, v in tr.model.state_dict().items()}
    batch = next(iter(tr._loader()))
    inf = torch.tensor(float("inf"))
    monkeypatch.setattr(Trainer, "loss", lambda self, b: (inf.clone().requires_grad_(), {"loss": inf}))
    with pytest.raises(NonFiniteLossError, match="inf"):
        tr.train_step(batch)
    assert tr.step == 0 and not tr.optimizer.state_dict()["state"]
    assert all(torch.equal(v, before[n]) for n, v in tr.model.state_dict().items())


def test_loss_scales_is_the_objective_over_the_finest_scales_only(data_root, tmp_path):
    from selfdeco_lite.losses import total_loss

    tr = Trainer(make_cfg(data_root, tmp_path / "run", 2, loss_scales=2))
    tr.net.eval()  # no dropout or batch statistics between the two forwards
    batch = next(iter(tr._loader()))
    with torch.no_grad():
        loss, _ = tr.loss(batch)
        inv = tr.net(batch["rgb_aug"], batch["sparse"], batch.get("prior"))["inv_depth"]
        assert len(inv) == 4
        args = (batch["rgb"], list(batch["sources"].unbind(1)), list(batch["T_s_t"].unbind(1)), batch["pose_valid"],
                batch["K"], batch["sparse_all"])
        two, _ = total_loss(*args, inv[:2])
        four, _ = total_loss(*args, inv)
    torch.testing.assert_close(loss, two)
    assert not torch.allclose(loss, four)
    with pytest.raises(ValueError, match="loss_scales"):
        make_cfg(data_root, tmp_path / "bad", 2, loss_scales=0).validate()


@pytest.mark.parametrize("flag", ["automask", "min_reproj"])
def test_automask_and_min_reproj_switch_the_objectives_terms(data_root, tmp_path, flag):
    from selfdeco_lite.losses import total_loss

    tr = Trainer(make_cfg(data_root, tmp_path / "run", 2, **{flag: False}))
    tr.net.eval()
    batch = next(iter(tr._loader()))
    with torch.no_grad():
        loss, _ = tr.loss(batch)
        inv = tr.net(batch["rgb_aug"], batch["sparse"], batch.get("prior"))["inv_depth"]
        args = (batch["rgb"], list(batch["sources"].unbind(1)), list(batch["T_s_t"].unbind(1)), batch["pose_valid"],
                batch["K"], batch["sparse_all"], inv)
        off, _ = total_loss(*args, **{flag: False})
        on, _ = total_loss(*args)
    torch.testing.assert_close(loss, off)
    assert not torch.allclose(loss, on)
    cfg = load_config(data="d", **{flag: False})
    assert getattr(cfg, flag) is False and getattr(load_config(data="d"), flag) is True


# ----------------------------------------------------------------------------- modes and validation


@pytest.mark.parametrize("mode", ["l1-photo", "supervised"])
def test_comparison_modes_train_and_validate(data_root, tmp_path, mode):
    tr = Trainer(make_cfg(data_root, tmp_path / "run", 4, mode=mode, val_data=str(data_root)))
    before = {n: v.clone() for n, v in tr.model.named_parameters()}
    last = tr.fit()
    assert last["step"] == 4 and np.isfinite(last["loss"])
    assert any(not torch.equal(v, before[n]) for n, v in tr.model.named_parameters())
    val = read_log(tmp_path / "run" / "val.csv")
    assert [r["step"] for r in val] == ["3"] and 0 < float(val[0]["rmse"]) < 10  # after the first epoch


def test_validation_runs_after_every_epoch_including_the_last(data_root, tmp_path):
    tr = Trainer(make_cfg(data_root, tmp_path / "run", None, epochs=2, val_data=str(data_root)))
    assert tr.total_steps == 6
    tr.fit()
    val = read_log(tmp_path / "run" / "val.csv")
    assert [r["step"] for r in val] == ["3", "6"], "validation after the last epoch is missing"


# ----------------------------------------------------------------------------- DDP


DRIVER = textwrap.dedent("""
    import os, sys
    import torch
    torch.set_num_threads(1)
    import torch.distributed as dist
    from selfdeco_lite import io, train

    data, out, result = sys.argv[1:4]
    rank = int(os.environ["RANK"])
    writes = []  # every file this rank writes, through atomic_write or open()
    class Recording(io.atomic_write):
        def __enter__(self):
            writes.append(self.path.name)
            return super().__enter__()
    io.atomic_write = Recording
    train.open = lambda p, *a, **k: (writes.append(os.path.basename(p)), open(p, *a, **k))[1]
    cfg = train.load_config(data=data, out=out, encoder="resnet18", width=0.125, size=(48, 64), batch_size=2,
                            pose="gt", progress=False, steps=3, log_every=1, checkpoint_every=2)
    tr = train.Trainer(cfg)
    init = {k: v.clone() for k, v in tr.model.state_dict().items()}
    orders = []
    for epoch in range(3):
        tr.sampler.set_epoch(epoch)
        orders.append(list(tr.sampler))
    tr.fit()
    torch.save({"state": tr.model.state_dict(), "init": init, "orders": orders, "writes": writes,
                "world": tr.world, "ddp": isinstance(tr.net, torch.nn.parallel.DistributedDataParallel)},
               f"{result}/rank{rank}.pt")
    dist.destroy_process_group()
""")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_ddp_two_cpu_processes_hold_identical_weights(data_root, tmp_path):
    torchrun = Path(sys.executable).parent / "torchrun"
    if not torchrun.is_file():
        pytest.skip(f"torchrun not found next to {sys.executable}")
    (tmp_path / "driver.py").write_text(DRIVER)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "SELFDECO_PROGRESS": "0"}
    cmd = [str(torchrun), "--nproc_per_node=2", "--master_addr=127.0.0.1", f"--master_port={_free_port()}",
           str(tmp_path / "driver.py"), str(data_root), str(tmp_path / "run"), str(tmp_path)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-4000:]
    r0, r1 = (torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in (0, 1))
    assert r0["world"] == r1["world"] == 2 and r0["ddp"] and r1["ddp"]
    for e0, e1 in zip(r0["orders"], r1["orders"]):  # the ranks train on different samples
        assert not set(e0) & set(e1) and sorted(e0 + e1) == list(range(6))
    params = [k for k in r0["state"] if "running_" not in k and "num_batches" not in k]
    assert all(torch.equal(r0["init"][k], r1["init"][k]) for k in params)  # same initialisation
    differ = [k for k in params if not torch.equal(r0["state"][k], r1["state"][k])]
    assert not differ, f"ranks disagree on {differ[:3]}"
    assert any(not torch.equal(r0["state"][k], r0["init"][k]) for k in params)  # and they did train
    ckpt = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert ckpt["step"] == 3
    assert all(torch.equal(ckpt["model"][k], v) for k, v in r0["state"].items())
    assert r1["writes"] == []  # only rank 0 logs and checkpoints
    assert {"config.json", "log.csv", "checkpoint.pt", "curves.png"} <= set(r0["writes"])
    assert [r["step"] for r in read_log(tmp_path / "run" / "log.csv")] == ["1", "2", "3"]


def test_a_dominating_summed_sparse_term_warns_once(tmp_path):
    import warnings

    from selfdeco_lite import io, synthetic

    data = tmp_path / "data"
    synthetic.write_synthetic_dataset(data, 1, frames=4, width=64, height=48)
    seq = io.read_sequence(io.find_sequences(data)[0])
    n_true = np.mean([(seq.frame(i).sparse > 0).sum() for i in range(len(seq))])
    kw = dict(data=str(data), pose="gt", batch_size=2, steps=1, progress=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error", train.SparseTermWarning)
        quiet = train.Trainer(load_config(None, recipe="cpu", out=str(tmp_path / "a"), **kw))  # 1e-3 x N < 5
    n, weight = quiet.sparse_term_weight()
    assert n == pytest.approx(n_true, rel=0.05) and weight == pytest.approx(1e-3 * n)
    lam = 2 * train.SPARSE_TERM_WARN / n
    with pytest.warns(train.SparseTermWarning, match=r"lambda_d x N = 10\.0 .*--depth-reduction mean"):
        train.Trainer(load_config(None, recipe="cpu", out=str(tmp_path / "b"), lambda_d=lam, **kw))
    with warnings.catch_warnings():
        warnings.simplefilter("error", train.SparseTermWarning)
        train.Trainer(load_config(None, recipe="cpu", out=str(tmp_path / "c"), lambda_d=lam,
                                  depth_reduction="mean", **kw))


def test_a_fresh_run_in_a_used_folder_starts_its_logs_empty_and_resume_appends(data_root, tmp_path):
    def rows(path):
        return (tmp_path / "run" / "log.csv").read_text().strip().splitlines()[1:]

    cfg = dataclasses.replace(make_cfg(data_root, tmp_path / "run", 2), log_every=1)
    Trainer(cfg).fit()
    assert [r.split(",")[0] for r in rows(tmp_path)] == ["1", "2"]
    Trainer(cfg).fit()  # the same folder again, not resumed: a new run, whose log is its own
    assert [r.split(",")[0] for r in rows(tmp_path)] == ["1", "2"]
    Trainer(dataclasses.replace(cfg, steps=3), resume=True).fit()
    assert [r.split(",")[0] for r in rows(tmp_path)] == ["1", "2", "3"]

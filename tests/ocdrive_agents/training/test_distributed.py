"""Distributed training: real 2-process ``torchrun`` runs (gloo, CPU) train like one process with
the same global batch, write only through rank 0, resume after a ``kill -9`` to the same
weights, and refuse a batch size the processes cannot share in one line."""

import csv
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from ocdrive_env.spec import FRAME_HZ

from ocdrive_agents.data.collect import Settings, collect
from ocdrive_agents.data.dataset import open_dataset
from ocdrive_agents.policies import load_checkpoint
from ocdrive_agents.training.distributed import ENV_VARS
from ocdrive_agents.training.frames import InMemoryFrames, select_frames, shard_rows
from ocdrive_agents.training.rundir import RUN_FILES
from ocdrive_agents.training.train import TrainConfig, evaluate, main, train

EPISODE_FRAMES = 91
"""5 episodes of 91 frames, 2 held out: 273 training frames, so the last batch of 16 of every
epoch has 1 row and rank 1 has none of it (the empty share)."""
CFG = TrainConfig(model="sparse", epochs=3, batch_size=16, val_fraction=0.3, seed=0)
FLAGS = ["--model", CFG.model, "--epochs", str(CFG.epochs), "--batch-size", str(CFG.batch_size),
         "--val-fraction", str(CFG.val_fraction), "--log-every", "1", "--save-every", "5", "--quiet"]
LOSS_TOLERANCE = 1e-4
"""Largest difference allowed between a logged loss (6 decimals) of 2 processes and of 1 with the
same global batch over these 54 steps (measured: at most 2e-6; longer runs: the README's
"Distributed training" section)."""
WEIGHT_TOLERANCE = 1e-3
"""Largest difference allowed between a weight of the 2-process and the 1-process run (measured: 7e-5)."""
WAIT_S = 240


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    out = tmp_path_factory.mktemp("ddp") / "urban"
    collect(Settings(env_id="OCDrive-Urban-v0", frames=5 * EPISODE_FRAMES, seed=3, episode_s=EPISODE_FRAMES / FRAME_HZ,
                     image_size=(32, 48)), out, n_workers=2, quiet=True)
    return out


def _torchrun(*args: str) -> list[str]:
    return [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
            "-m", "ocdrive_agents.train", *args]


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ENV_VARS}
    env["OMP_NUM_THREADS"] = "1"
    return env


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(_torchrun(*args), env=_env(), capture_output=True, text=True, timeout=WAIT_S)


def _rows(out) -> list[list[str]]:
    """``metrics.csv`` without the timing columns (frames/s, elapsed)."""
    with open(out / "metrics.csv", newline="") as fh:
        return [r[:-2] for r in csv.reader(fh)]


@pytest.fixture(scope="module")
def ddp_run(data, tmp_path_factory):
    out = tmp_path_factory.mktemp("ddp-run") / "two"
    done = _run("--data", str(data), "--out", str(out), *FLAGS)
    assert done.returncode == 0, done.stderr[-3000:]
    return out, done


pytestmark = pytest.mark.usefixtures("one_thread")


def test_each_rank_takes_its_rows_of_the_same_global_batch():
    batch = np.array([7, 3, 9, 4, 1])
    parts = [shard_rows(batch, (r, 2)) for r in range(2)]
    assert sorted(np.concatenate(parts)) == sorted(batch) and list(parts[0]) == [7, 9, 1]
    assert list(shard_rows(batch[:1], (1, 2))) == [7]         # no row of its own: the first, counted zero
    assert shard_rows(batch, None) is batch


def test_two_processes_train_like_one_with_the_same_global_batch(data, ddp_run, tmp_path):
    out, done = ddp_run
    assert {p.name for p in out.iterdir()} == set(RUN_FILES) - {"train.lock"}    # rank 0's files, once
    assert done.stdout.count("trained sparse") == 1 and not done.stderr.count("error:")
    one = train(CFG, data, tmp_path / "one", log_every=1, save_every=5, progress=False, echo=lambda *a: None)
    two = json.loads((out / "train.json").read_text())
    assert two["distributed"] == {"world_size": 2, "backend": "gloo"} and "distributed" not in one
    assert two["split"] == one["split"] and two["history"][-1]["step"] == one["history"][-1]["step"] == 3 * 18
    assert one["split"]["train_frames"] % CFG.batch_size == 1          # the empty share was exercised
    # the loss curves: the same steps, splits and accuracies, losses within the tolerance
    a, b = _rows(tmp_path / "one"), _rows(out)
    assert [r[:3] for r in a] == [r[:3] for r in b] and len(a) == 1 + 54 + 3
    diff = max(abs(float(x[3]) - float(y[3])) for x, y in zip(a[1:], b[1:]))
    assert diff <= LOSS_TOLERANCE, diff
    # the checkpoint loads, to weights within the tolerance of one process's, and validates as logged
    m2, extra = load_checkpoint(out)
    m1, _ = load_checkpoint(tmp_path / "one")
    assert extra["epoch"] == 3
    for (k, v1), (_, v2) in zip(m1.state_dict().items(), m2.state_dict().items()):
        assert torch.allclose(v1, v2, rtol=0, atol=WEIGHT_TOLERANCE), k
    ds = open_dataset(data)
    _, val, _ = select_frames(ds, CFG)
    assert evaluate(m2, InMemoryFrames(ds, val, "gt"))["loss"] == pytest.approx(two["history"][-1]["val"]["loss"],
                                                                               rel=1e-5)


def _tree(pid: int) -> list[int]:
    """``pid`` and every process below it (torchrun starts its workers in sessions of their own,
    so a signal to its process group does not reach them)."""
    pids, i = [pid], 0
    while i < len(pids):
        for task in Path(f"/proc/{pids[i]}/task").glob("*"):
            try:
                pids += [int(c) for c in (task / "children").read_text().split()]
            except OSError:
                pass
        i += 1
    return pids


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_killed_run_resumes_to_the_weights_of_an_uninterrupted_one(data, ddp_run, tmp_path):
    full, _ = ddp_run
    out = tmp_path / "cut"
    args = ["--data", str(data), "--out", str(out), *FLAGS]
    proc = subprocess.Popen(_torchrun(*args), env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        t0 = time.monotonic()
        while not (out / "resume" / "state.safetensors").exists() and proc.poll() is None:
            assert time.monotonic() - t0 < WAIT_S
            time.sleep(0.01)
    finally:
        pids = _tree(proc.pid)
        for pid in pids:                              # kill -9 of torchrun and both ranks
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        proc.wait()
    assert len(pids) >= 3, pids
    t0 = time.monotonic()
    while any(_alive(p) for p in pids):
        assert time.monotonic() - t0 < 30
        time.sleep(0.05)
    assert not (out / "train.json").exists(), "the run finished before it was killed"
    done = _run(*[a for a in args if a != "--quiet"], "--resume")     # (-q would hide the "resuming" line)
    assert done.returncode == 0, done.stderr[-3000:]
    said = re.search(r"resuming .* \(step (\d+)\)", done.stderr)
    assert said and 0 < int(said.group(1)) < 54, done.stderr
    assert done.stderr.count("resuming") == 1 and done.stdout.count("trained sparse") == 1
    assert _rows(out) == _rows(full)                  # every step once, as uninterrupted
    a, _ = load_checkpoint(full)
    b, _ = load_checkpoint(out)
    for (k, va), (_, vb) in zip(a.state_dict().items(), b.state_dict().items()):
        assert torch.allclose(va, vb, rtol=0, atol=WEIGHT_TOLERANCE), k


def test_an_error_of_rank_0_stops_every_rank_in_one_line(data, ddp_run):
    out, _ = ddp_run
    before = {p.name: p.stat().st_mtime_ns for p in out.rglob("*")}
    done = _run("--data", str(data), "--out", str(out), *FLAGS)   # a second run into a finished one
    errors = [line for line in done.stderr.splitlines() if line.startswith("error:")]
    assert done.returncode != 0 and len(errors) == 1 and "already holds a run" in errors[0], done.stderr[-2000:]
    assert "ocdrive_agents/" not in done.stderr          # no traceback of ours (torchrun adds its own report)
    assert {p.name: p.stat().st_mtime_ns for p in out.rglob("*")} == before


def test_batch_size_not_divisible_by_the_processes_is_one_line(data, tmp_path, monkeypatch, capsys):
    out = tmp_path / "x"
    base = ["--model", "sparse", "--data", str(data), "--out", str(out)]
    for rank, lines in (("0", 1), ("1", 0)):          # rank 0 says it, the others leave quietly
        monkeypatch.setenv("WORLD_SIZE", "2")
        monkeypatch.setenv("LOCAL_RANK", rank)
        monkeypatch.setenv("RANK", rank)
        assert main(base + ["--batch-size", "15"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == lines, err
        if lines:
            assert "--batch-size 15 is not divisible by the 2 torchrun processes" in err[0] and "14 or 16" in err[0]
        assert main(base + ["--device", "cuda:1"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == lines and (not lines or "--device cuda" in err[0]), err
    monkeypatch.delenv("LOCAL_RANK")
    monkeypatch.setenv("RANK", "0")
    assert main(base) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not LOCAL_RANK" in err[0] and "torchrun" in err[0], err
    assert not out.exists()

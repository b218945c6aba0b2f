"""Fault injection for training and checkpoints, with real processes and real bytes: ``kill -9``
of ``python -m ocdrive_agents.train`` at seeded random moments then ``--resume`` (the same
weights and logs as an uninterrupted run), one torchrun rank killed, two runs into one ``--out``,
``--overwrite`` of what is not a run, unwritable and damaged paths, damaged and NaN checkpoints.
Every case recovers exactly or stops with one line, a non-zero exit code, and nothing already
written lost."""

import csv
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from ocdrive_agents.policies import CheckpointError, build_model, load_checkpoint, save_checkpoint
from ocdrive_agents.training.train import main
from processes import cmdline, descendants, environ, reaped, wait_for  # tests/faults/processes.py

pytestmark = pytest.mark.usefixtures("one_thread")

REPO = Path(__file__).resolve().parents[2]
STATE = Path("resume") / "state.safetensors"
RUN = ["--model", "baseline", "--epochs", "3", "--batch-size", "16", "--save-every", "1", "--log-every", "1",
       "--threads", "1", "--quiet"]
"""A run of a few seconds (about 12 steps an epoch) that saves its resume state and logs every step."""


@pytest.fixture(scope="module")
def data(collect_urban):
    return collect_urban("faults-train", frames=240, seed=5, episode_s=5.0, workers=1)


@pytest.fixture(scope="module")
def full(data, tmp_path_factory):
    """The uninterrupted run, in its own process."""
    out = tmp_path_factory.mktemp("faults-full") / "run"
    done = subprocess.run(train_cmd(data, out), cwd=REPO, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    return out


def train_cmd(data, out, *extra):
    return [sys.executable, "-m", "ocdrive_agents.train", "--data", str(data), "--out", str(out), *RUN, *extra]


def cli(capsys, *args):
    """``python -m ocdrive_agents.train`` in this process: (exit code, stderr lines)."""
    rc = main([str(a) for a in args])
    return rc, capsys.readouterr().err.strip().splitlines()


def stamp(path):
    try:
        st = path.stat()
    except FileNotFoundError:
        return None
    return st.st_ino, st.st_mtime_ns, st.st_size


def kill_when_running(cmd, ready, delay):
    """Start ``cmd``, wait until ``ready()`` holds, then ``delay`` seconds, then SIGKILL it (if it
    is still running). Returns whether it was killed."""
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    t0 = time.monotonic()
    while not ready() and proc.poll() is None and time.monotonic() - t0 < 120:
        time.sleep(0.005)
    time.sleep(delay)
    killed = proc.poll() is None
    if killed:
        proc.send_signal(signal.SIGKILL)
    _, err = proc.communicate(timeout=60)
    assert killed or proc.returncode == 0, err
    return killed


def metrics_rows(run):
    with open(run / "metrics.csv", newline="") as fh:
        rows = list(csv.reader(fh))
    return rows[0], rows[1:]


def scalars(run):
    """Every scalar in the raw TensorBoard event files of ``run``: ``[(tag, step, value)]``."""
    from tensorboard.backend.event_processing.event_file_loader import RawEventFileLoader
    from tensorboard.compat.proto.event_pb2 import Event

    found = []
    for path in sorted((run / "tb").iterdir()):
        for record in RawEventFileLoader(str(path)).Load():
            event = Event.FromString(record)
            found += [(v.tag, event.step, v.simple_value) for v in event.summary.value]
    return found


def assert_same_run(a, b):
    wa, wb = load_file(str(a / "model.safetensors")), load_file(str(b / "model.safetensors"))
    assert wa.keys() == wb.keys()
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k
    ha, hb = (json.loads((r / "train.json").read_text())["history"] for r in (a, b))
    assert ha == hb
    (head_a, rows_a), (head_b, rows_b) = metrics_rows(a), metrics_rows(b)
    assert head_a == head_b and head_a[:3] == ["epoch", "step", "split"]
    keys = [tuple(r[:3]) for r in rows_b]
    assert len(keys) == len(set(keys)), "a step logged twice"
    # the same rows, less the timing columns (frames/s, elapsed)
    assert [r[:-2] for r in rows_a] == [r[:-2] for r in rows_b]
    sa, sb = scalars(a), scalars(b)
    assert len({(tag, step) for tag, step, _ in sb}) == len(sb), "a step in TensorBoard twice"
    assert sorted(sa) == sorted(sb) and {tag for tag, _, _ in sb} >= {"train/loss", "val/accuracy"}


# ------------------------------------------------------------------------------ kill -9 and resume
def test_kill9_at_random_moments_resumes_to_the_uninterrupted_run(data, full, tmp_path, capsys):
    """Five kills at seeded random moments of one run, each followed by ``--resume`` (the first
    kill may come before any save; the last ``--resume``, to the end, in this process); the
    resumed run ends with the uninterrupted run's weights bit for bit, its history, and logs that
    hold every step once."""
    loop_s = json.loads((full / "train.json").read_text())["train_seconds"]
    rng = np.random.default_rng(14)
    out = tmp_path / "cut"
    kills = 0
    for i in range(5):
        before = stamp(out / "resume")
        if i == 0:
            ready = (lambda: (out / "metrics.csv").exists())
        else:                                         # a save of this process: it is in its loop
            ready = (lambda: stamp(out / "resume") not in (None, before))
        cmd = train_cmd(data, out) if i == 0 else train_cmd(data, out, "--resume")
        kills += kill_when_running(cmd, ready, rng.uniform(0.0, loop_s / 4))
    rc, err = cli(capsys, "--data", data, "--out", out, *RUN, "--resume")
    assert rc == 0, err
    assert kills >= 3
    assert_same_run(full, out)


def test_a_killed_torchrun_rank_leaves_the_other_one_line_and_resume_finishes(data, tmp_path):
    """``kill -9`` of rank 1 mid-epoch: rank 0 says in one line that it lost it (gloo's traceback
    before), and ``--resume`` under torchrun logs every step once to the end."""
    out = tmp_path / "ddp"
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
                "-m", "ocdrive_agents.train", "--data", str(data), "--out", str(out), *RUN, "--epochs", "10"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(torchrun, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    with reaped(proc):
        assert wait_for(lambda: stamp(out / STATE), 120, proc), "no resume state was saved"
        rank1 = [k for k in descendants(proc.pid)
                 if b"ocdrive_agents.train" in cmdline(k) and environ(k).get("RANK") == "1"]
        assert len(rank1) == 1, rank1
        os.kill(rank1[0], signal.SIGKILL)
        _, stderr = proc.communicate(timeout=120)           # the hang guard
    assert proc.returncode != 0 and not (out / "train.json").exists(), stderr[-3000:]
    assert "ocdrive_agents/" not in stderr, stderr[-3000:]           # no traceback of ours (torchrun adds its report)
    ours = [line for line in stderr.splitlines() if line.startswith(("error:", "interrupted"))]
    assert len(ours) == 1 and "--resume" in ours[0], stderr[-3000:]
    # rank 0 says it lost rank 1 (or that it was stopped, when torchrun's SIGTERM comes first)
    assert "lost the other torchrun process" in ours[0] or ours[0].startswith("interrupted"), ours
    done = subprocess.run(torchrun + ["--resume"], cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    _, rows = metrics_rows(out)
    steps = [int(r[1]) for r in rows if r[2] == "train"]
    last = json.loads((out / "train.json").read_text())["history"][-1]["step"]
    assert steps == list(range(1, last + 1)), steps                   # every step once, to the end


def test_two_runs_into_one_out_the_second_gets_one_line(data, tmp_path):
    """While a run writes in --out, a second one (--resume or --overwrite) is refused in one line
    with exit 1, touching nothing; the first goes on undisturbed."""
    out = tmp_path / "busy"
    first = subprocess.Popen(train_cmd(data, out, "--epochs", "400"), cwd=REPO, stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE, text=True)
    try:
        t0 = time.monotonic()
        while stamp(out / "resume") is None and first.poll() is None and time.monotonic() - t0 < 120:
            time.sleep(0.01)
        assert first.poll() is None
        second = [subprocess.Popen(train_cmd(data, out, flag, "--epochs", "400"), cwd=REPO,
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                  for flag in ("--resume", "--overwrite")]
        for proc in second:
            _, err = proc.communicate(timeout=120)
            lines = err.strip().splitlines()
            assert proc.returncode == 1 and len(lines) == 1 and "another train run is writing in" in lines[0], err
        assert first.poll() is None                 # still running, its files still there
        assert (out / "resume").is_dir() and (out / "metrics.csv").is_file()
    finally:
        first.send_signal(signal.SIGTERM)           # Ctrl-C: exit 130 after the last save
        _, err = first.communicate(timeout=120)
    assert first.returncode == 130, err
    header, rows = metrics_rows(out)
    steps = [int(r[1]) for r in rows if r[2] == "train"]
    assert steps == list(range(1, len(steps) + 1))   # one writer: each step once, in order


def killed_saving_the_first_resume_state(monkeypatch, moment):
    """Make train's first resume save leave what a ``kill -9`` at ``moment`` leaves, then stop
    the run as that kill would: ``"before"`` it (the epoch's checkpoint in place, no ``resume/``),
    ``"while"`` it is written (``resume/`` holding part of the state's ``.tmp``)."""
    from ocdrive_agents.training import train as train_module

    def dies(out, *args):
        if moment == "while":
            (out / "resume").mkdir(exist_ok=True)
            (out / "resume" / "state.safetensors.tmp").write_bytes(b"the first 15 bytes")
        raise KeyboardInterrupt
    monkeypatch.setattr(train_module, "save_resume", dies)


@pytest.mark.parametrize("moment", ["before", "while"])
def test_a_kill_at_the_first_resume_save_then_resume_gives_the_uninterrupted_run(moment, data, full, tmp_path,
                                                                                  capsys, monkeypatch):
    # --resume refused it: "has no resume/state.safetensors to resume from; start again with --overwrite"
    out = tmp_path / "cut"
    with monkeypatch.context() as patch:
        killed_saving_the_first_resume_state(patch, moment)
        rc, err = cli(capsys, "--data", data, "--out", out, *RUN, "--save-every", "1000")   # first save: epoch 1's end
    assert rc == 130, err
    assert (out / "config.json").is_file() and not (out / STATE).exists()
    assert (out / "resume").is_dir() == (moment == "while")
    rc, err = cli(capsys, "--data", data, "--out", out, *RUN, "--resume")
    assert rc == 0, err
    assert not (out / "resume" / "state.safetensors.tmp").exists()
    assert_same_run(full, out)


def test_a_checkpoint_of_another_config_without_resume_state_is_refused(data, tmp_path, capsys, monkeypatch):
    out = tmp_path / "other"
    with monkeypatch.context() as patch:
        killed_saving_the_first_resume_state(patch, "before")
        assert cli(capsys, "--data", data, "--out", out, *RUN, "--save-every", "1000")[0] == 130
    before = (out / "config.json").read_bytes()
    rc, err = cli(capsys, "--data", data, "--out", out, *RUN, "--lr", "0.01", "--resume")
    assert rc == 1 and len(err) == 1 and "--resume with other settings" in err[0] and "lr" in err[0], err
    assert (out / "config.json").read_bytes() == before


# ------------------------------------------------------------------------------ damaged resume state
def test_damaged_resume_state_is_one_line_and_kept(data, tmp_path, capsys):
    """A truncated resume state, or one with a flipped byte, is refused in one line and kept."""
    out = tmp_path / "run"
    rc, err = cli(capsys, "--data", data, "--out", out, *RUN, "--epochs", "1")
    assert rc == 0, err
    blob = (out / STATE).read_bytes()
    for damaged in (blob[: len(blob) // 2], blob[:-1], blob[:-40] + bytes([blob[-40] ^ 1]) + blob[-39:]):
        (out / STATE).write_bytes(damaged)
        rc, err = cli(capsys, "--data", data, "--out", out, *RUN, "--epochs", "1", "--resume")
        assert rc == 1 and len(err) == 1 and "cannot resume from" in err[0] and "--overwrite" in err[0], err
        assert (out / STATE).read_bytes() == damaged          # nothing lost, nothing rewritten
    (out / STATE).write_bytes(blob)
    rc, err = cli(capsys, "--data", data, "--out", out, *RUN, "--epochs", "1", "--resume")
    assert rc == 0, err


def test_resume_state_of_the_previous_version(data, full, tmp_path, capsys):
    """A resume/ of four files (model, config, optimizer, state.json) as the previous version
    wrote them resumes to the same weights; one whose files are of two saves is refused."""
    out = tmp_path / "old"
    rc, err = cli(capsys, "--data", data, "--out", out, *RUN, "--epochs", "1")
    assert rc == 0, err
    resume = out / "resume"
    _write_previous_version(resume)
    assert sorted(p.name for p in resume.iterdir()) == ["config.json", "model.safetensors",
                                                        "optimizer.safetensors", "state.json"]
    doc = json.loads((resume / "state.json").read_text())
    doc["settings"]["config"]["epochs"] = 3                  # as if started with --epochs 3
    (resume / "state.json").write_text(json.dumps(doc))
    os.remove(out / "train.json")
    # the optimizer of another save (a kill between its renames): refused, one line
    (resume / "optimizer.safetensors").touch()
    good = (resume / "optimizer.safetensors").read_bytes()
    flat = load_file(str(resume / "optimizer.safetensors"))
    later = {k: (v + 1 if k.endswith(".step") else v) for k, v in flat.items()}
    save_file(later, str(resume / "optimizer.safetensors"))
    os.utime(resume / "state.json")
    rc, err = cli(capsys, "--data", data, "--out", out, *RUN, "--resume")
    assert rc == 1 and len(err) == 1 and "different saves" in err[0], err
    (resume / "optimizer.safetensors").write_bytes(good[: len(good) // 3])     # truncated
    os.utime(resume / "state.json")
    rc, err = cli(capsys, "--data", data, "--out", out, *RUN, "--resume")
    assert rc == 1 and len(err) == 1 and "cannot resume from" in err[0] and "--overwrite" in err[0], err
    (resume / "optimizer.safetensors").write_bytes(good)
    os.utime(resume / "state.json")
    rc, err = cli(capsys, "--data", data, "--out", out, *RUN, "--resume")
    assert rc == 0, err
    assert sorted(p.name for p in resume.iterdir()) == ["state.safetensors"]   # replaced by the new format
    wa, wb = load_file(str(full / "model.safetensors")), load_file(str(out / "model.safetensors"))
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def _write_previous_version(resume):
    """Rewrite ``resume/state.safetensors`` as the previous version's four files, in its order."""
    from safetensors import safe_open

    with safe_open(str(resume / "state.safetensors"), framework="pt") as fh:
        doc = json.loads(fh.metadata()["state"])
        tensors = {k: fh.get_tensor(k) for k in fh.keys()}
    model = build_model("baseline", image_size=(48, 80))
    model.load_state_dict({k[len("model."):]: v for k, v in tensors.items() if k.startswith("model.")})
    save_checkpoint(resume, model, extra={"resume": True})
    cfg = json.loads((resume / "config.json").read_text())
    del cfg["weights_sha256"]                               # it had no checksum
    (resume / "config.json").write_text(json.dumps(cfg, indent=2))
    flat = {"state." + k[len("optim."):]: v for k, v in tensors.items() if k.startswith("optim.")}
    flat["torch_rng"] = tensors["torch_rng"]
    time.sleep(0.01)
    save_file(flat, str(resume / "optimizer.safetensors"))
    doc.pop("window")
    time.sleep(0.01)
    (resume / "state.json").write_text(json.dumps(doc))
    (resume / "state.safetensors").unlink()


# ------------------------------------------------------------------------------ --out and --overwrite
def test_overwrite_refuses_what_is_not_a_run_touching_nothing(data, tmp_path, capsys):
    dataset = tmp_path / "dataset"
    shutil.copytree(data, dataset)
    before = {p.name: p.read_bytes() for p in dataset.iterdir() if p.is_file()}
    rc, err = cli(capsys, "--data", dataset, "--out", dataset, *RUN, "--overwrite")
    assert rc == 1 and len(err) == 1 and "not a training run" in err[0] and "refusing" in err[0], err
    assert {p.name: p.read_bytes() for p in dataset.iterdir() if p.is_file()} == before
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("my notes")
    for flag in ("--overwrite", "--resume"):
        rc, err = cli(capsys, "--data", data, "--out", mine, *RUN, flag)
        assert rc == 1 and len(err) == 1 and "not a training run" in err[0] and "notes.txt" in err[0], err
    assert sorted(p.name for p in mine.iterdir()) == ["notes.txt"]
    assert (mine / "notes.txt").read_text() == "my notes"


def test_a_run_killed_writing_its_first_file_is_a_run_to_resume_or_overwrite(data, tmp_path, capsys):
    """A kill while a new run writes its first file leaves only ``metrics.csv.tmp`` (seen in the
    study's kill test under load): that is train's own, so ``--resume`` starts that run again from
    its beginning (it never saved) and ``--overwrite`` replaces it, where both used to refuse it as
    "not a training run". A ``.tmp`` that is not of train's files is still refused."""
    for flag in ("--resume", "--overwrite"):
        out = tmp_path / flag.strip("-")
        out.mkdir()
        (out / "metrics.csv.tmp").write_text("epoch,st")
        rc, err = cli(capsys, "--data", data, "--out", out, *RUN, "--epochs", "1", flag)
        assert rc == 0, err
        assert not (out / "metrics.csv.tmp").exists() and (out / "train.json").is_file()
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt.tmp").write_text("mine")
    rc, err = cli(capsys, "--data", data, "--out", tmp_path / "mine", *RUN, "--overwrite")
    assert rc == 1 and len(err) == 1 and "not a training run" in err[0], err
    assert (tmp_path / "mine" / "notes.txt.tmp").read_text() == "mine"


def test_overwrite_of_a_run_deletes_only_what_train_writes(data, tmp_path, capsys):
    out = tmp_path / "run"
    rc, err = cli(capsys, "--data", data, "--out", out, *RUN, "--epochs", "1")
    assert rc == 0, err
    (out / "notes.txt").write_text("my notes")
    (out / "eval").mkdir()
    (out / "eval" / "metrics.json").write_text("{}")
    old = (out / "model.safetensors").read_bytes()
    rc, err = cli(capsys, "--data", data, "--out", out, *RUN, "--epochs", "1", "--seed", "1", "--overwrite")
    assert rc == 0, err
    assert (out / "notes.txt").read_text() == "my notes" and (out / "eval" / "metrics.json").read_text() == "{}"
    assert (out / "model.safetensors").read_bytes() != old
    assert json.loads((out / "train.json").read_text())["settings"]["config"]["seed"] == 1
    assert len(list((out / "tb").iterdir())) == 1         # the old event file went with the old run


def test_unwritable_out_and_bad_seed_are_one_line(data, tmp_path, capsys):
    a_file = tmp_path / "a-file"
    a_file.write_text("x")
    for out in (a_file / "run", a_file, Path("/proc/ocdrive-run")):
        rc, err = cli(capsys, "--data", data, "--out", out, *RUN)
        assert rc == 1 and len(err) == 1 and err[0].startswith("error:") and str(out) in err[0], (out, err)
    assert a_file.read_text() == "x"
    rc, err = cli(capsys, "--data", data, "--out", tmp_path / "s", *RUN, "--seed", "-1")
    assert rc == 2 and len(err) == 1 and "--seed" in err[0], err
    assert not (tmp_path / "s").exists()


# ------------------------------------------------------------------------------ damaged checkpoints
def _one_line(fn, match):
    with pytest.raises(CheckpointError, match=match) as info:
        fn()
    assert "\n" not in str(info.value)
    return str(info.value)


def test_flipped_byte_in_a_checkpoint_is_one_line(tmp_path):
    d = save_checkpoint(tmp_path / "ck", build_model("sparse", image_size=(48, 80)))
    path = d / "model.safetensors"
    blob = bytearray(path.read_bytes())
    for at in (len(blob) - 5, len(blob) // 2):                # inside the weights
        flipped = bytearray(blob)
        flipped[at] ^= 0x10
        path.write_bytes(bytes(flipped))
        msg = _one_line(lambda: load_checkpoint(d), "does not match the weights_sha256")
        assert str(path) in msg
    path.write_bytes(bytes(blob))
    load_checkpoint(d)


def test_nan_weights_are_refused_on_load(tmp_path):
    d = save_checkpoint(tmp_path / "ck", build_model("dense", image_size=(48, 80)))
    state = load_file(str(d / "model.safetensors"))
    key = sorted(k for k, v in state.items() if v.is_floating_point())[0]
    state[key].view(-1)[0] = float("nan")
    save_file(state, str(d / "model.safetensors"), metadata={"format": "pt", "model": "dense"})
    cfg = json.loads((d / "config.json").read_text())
    cfg["weights_sha256"] = hashlib.sha256((d / "model.safetensors").read_bytes()).hexdigest()
    (d / "config.json").write_text(json.dumps(cfg))       # a correctly checksummed file
    msg = _one_line(lambda: load_checkpoint(d), "NaN or infinite weights")
    assert key in msg and str(d / "model.safetensors") in msg
    del cfg["weights_sha256"]                              # saved before checksums: still checked for NaN
    (d / "config.json").write_text(json.dumps(cfg))
    _one_line(lambda: load_checkpoint(d), "NaN or infinite weights")


def test_shipped_checkpoints_are_checksummed(tmp_path):
    """The shipped checkpoints carry the checksum of their weights: a copy with one flipped byte
    is refused."""
    from ocdrive_agents.drivers import SHIPPED

    shipped = sorted(p for p in SHIPPED.iterdir() if p.is_dir())
    assert shipped
    for d in shipped:
        cfg = json.loads((d / "config.json").read_text())
        assert cfg["weights_sha256"] == hashlib.sha256((d / "model.safetensors").read_bytes()).hexdigest(), d
    copy = tmp_path / shipped[0].name
    shutil.copytree(shipped[0], copy)
    blob = bytearray((copy / "model.safetensors").read_bytes())
    blob[-100] ^= 1
    (copy / "model.safetensors").write_bytes(bytes(blob))
    _one_line(lambda: load_checkpoint(copy), "does not match the weights_sha256")

"""Fault injection for closed-loop evaluation, with real processes and real bytes: ``kill -9`` of
``python -m ocdrive_agents.rollout`` at seeded random moments then the same command again (the
uninterrupted ``metrics.json``, but for timings), workers that must die with their parent, two
evaluations into one ``--out``, folders that hold another agent's rollouts, damaged rollout
records, a worker killed under a rollout (driven again, once; a second loss is one line), and
requests that are bad, unbounded or of the wrong place. Every case recovers exactly or stops with
one line, a non-zero exit code, and nothing already written lost."""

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

from ocdrive_agents.drivers import SHIPPED
from ocdrive_agents.evaluation.protocol import Protocol
from ocdrive_agents.evaluation.records import TIMING_KEYS
from ocdrive_agents.evaluation.rollout import main
from ocdrive_env.errors import OCDriveError
from processes import children, wait_for, wait_gone  # tests/faults/processes.py

REPO = Path(__file__).resolve().parents[2]
EVAL = ["--expert-pid", "--locations", "urban/test-4,highway/test-1", "--rollouts", "2", "--minutes", "0.2",
        "--no-report"]
"""Four short rollouts (two scenes) of a driver without a checkpoint: a few seconds in all."""
SHORT = ["--locations", "urban/test-1", "--rollouts", "1", "--minutes", "0.05", "--workers", "1", "--no-report"]


def rollout_cmd(out, *args):
    return [sys.executable, "-m", "ocdrive_agents.rollout", *map(str, args), "--out", str(out)]


def cli(capsys, *args):
    """``python -m ocdrive_agents.rollout`` in this process: (exit code, stderr lines)."""
    rc = main([str(a) for a in args])
    return rc, capsys.readouterr().err.strip().splitlines()


def untimed(doc: dict) -> str:
    """``metrics.json`` without the timing of each rollout, as canonical JSON."""
    doc = json.loads(json.dumps(doc))
    for r in doc["rollouts"]:
        for k in TIMING_KEYS:
            r.pop(k)
    return json.dumps(doc, sort_keys=True)


def metrics(out: Path) -> dict:
    return json.loads((out / "metrics.json").read_text())


def snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def wait_files(folder: Path, n: int, timeout: float) -> None:
    """Wait until ``folder`` holds ``n`` finished rollout records."""
    end = time.monotonic() + timeout
    while len(list(folder.glob("*.json"))) < n and time.monotonic() < end:
        time.sleep(0.01)


def workers_of(pid: int) -> list[int]:
    kids = []
    for k in children(pid):
        try:
            if b"spawn_main" in (Path("/proc") / str(k) / "cmdline").read_bytes():
                kids.append(k)
        except OSError:
            pass
    return kids


@pytest.fixture(scope="module")
def full(tmp_path_factory):
    """The uninterrupted evaluation, in its own process: (folder, seconds from its plan line to its end)."""
    out = tmp_path_factory.mktemp("faults-rollout") / "full"
    proc = subprocess.Popen(rollout_cmd(out, *EVAL, "--workers", "2"), cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    plan = proc.stderr.readline()              # the plan line is the first thing logged
    t0 = time.monotonic()
    _, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 0, stderr
    assert plan.startswith("plan: 2 location(s) x 2 rollout(s) x 0.2 min of expert-pid on gt boxes"), plan
    return out, time.monotonic() - t0


# ------------------------------------------------------------------------------ kill -9, then again
@pytest.mark.parametrize("trial", [0, 1, 4, 11])
def test_kill_9_then_the_same_command_gives_the_uninterrupted_metrics(full, tmp_path, trial, capsys):
    """``kill -9`` of the command after 0 to 3 of its 4 rollouts finished, then the same command
    (here in this process) drives only the others, to the uninterrupted metrics."""
    ref, seconds = full
    out = tmp_path / "ev"
    proc = subprocess.Popen(rollout_cmd(out, *EVAL, "--workers", "2"), cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        assert proc.stderr.readline().startswith("plan: ")          # planned: the rollouts start now
        rng = np.random.default_rng(trial)
        wait_files(out / "rollouts", int(rng.integers(0, 4)), seconds + 30)   # after 0..3 rollouts finished
        time.sleep(float(rng.uniform(0.0, 0.4)))
        kids = children(proc.pid)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        assert wait_gone(kids) == []
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert "Traceback" not in proc.stderr.read()
    kept = {k: v for k, v in snapshot(out).items() if k.startswith("rollouts/") and k.endswith(".json")}
    rc, err = cli(capsys, *EVAL, "--workers", "2", "--out", out)
    assert rc == 0, err
    assert f"{len(kept)} finished, {4 - len(kept)} to drive" in err[0]
    after = snapshot(out)
    assert all(after[k] == v for k, v in kept.items())          # finished rollouts reused, not driven again
    assert untimed(metrics(out)) == untimed(metrics(ref))


# ------------------------------------------------------------------------------ orphans, two writers
def test_workers_die_quietly_with_their_parent_and_a_second_writer_is_refused(tmp_path, capsys):
    out = tmp_path / "ev"
    args = ["--expert-pid", "--locations", "urban/test-4", "--rollouts", "2", "--minutes", "2", "--workers", "2",
            "--no-report"]
    proc = subprocess.Popen(rollout_cmd(out, *args), cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    try:
        end = time.monotonic() + 60
        while len(workers_of(proc.pid)) < 2 and time.monotonic() < end and proc.poll() is None:
            time.sleep(0.1)
        assert len(workers_of(proc.pid)) == 2
        time.sleep(1.0)                                     # the workers are driving
        rc, err = cli(capsys, *args, "--out", out)
        assert rc == 1 and len(err) == 1 and "being written by another evaluation" in err[0], err
        kids = children(proc.pid)                           # the workers and multiprocessing's resource tracker
        os.kill(proc.pid, signal.SIGKILL)
        assert wait_gone(kids) == []
        _, stderr = proc.communicate(timeout=10)            # EOF: nobody holds the pipe any more
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    for word in ("Traceback", "Error", "Warning"):
        assert word not in stderr, stderr


def test_ctrl_c_of_the_terminal_stops_workers_quietly_with_one_line(tmp_path):
    args = ["--expert-pid", "--locations", "urban/test-4", "--rollouts", "2", "--minutes", "2", "--workers", "2",
            "--no-report"]
    proc = subprocess.Popen(rollout_cmd(tmp_path / "ev", *args), cwd=REPO, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        end = time.monotonic() + 60
        while len(workers_of(proc.pid)) < 2 and time.monotonic() < end and proc.poll() is None:
            time.sleep(0.1)
        kids = workers_of(proc.pid)
        time.sleep(0.5)
        os.killpg(proc.pid, signal.SIGINT)                  # what Ctrl-C does: the whole process group
        _, stderr = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130 and len(kids) == 2 and wait_gone(kids) == []
    assert "Traceback" not in stderr and "KeyboardInterrupt" not in stderr, stderr
    assert stderr.strip().splitlines()[-1].startswith("interrupted; 0 rollouts kept in"), stderr


def test_watch_parent_exits_at_once_when_the_parent_is_already_gone():
    code = "from ocdrive_agents.workers import watch_parent; watch_parent(1); import time; time.sleep(30)"
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=20)
    assert done.returncode == 0 and done.stderr == ""


# ------------------------------------------------------------------------------ a worker killed under a rollout
def test_a_worker_killed_under_a_rollout_is_replaced_and_the_rollout_driven_again(full, tmp_path):
    # multiprocessing.Pool lost the killed worker's task: imap_unordered waited for it for ever
    ref, _ = full
    out = tmp_path / "ev"
    proc = subprocess.Popen(rollout_cmd(out, *EVAL, "--workers", "2"), cwd=REPO, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        kids = wait_for(lambda: workers_of(proc.pid) if len(workers_of(proc.pid)) == 2 else [], 60, proc)
        assert len(kids) == 2
        os.kill(kids[0], signal.SIGKILL)                    # each worker holds a rollout from its start
        _, stderr = proc.communicate(timeout=240)           # the hang guard
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 0, stderr
    assert "Traceback" not in stderr, stderr
    warnings = [line for line in stderr.splitlines() if line.startswith("warning:")]
    assert warnings == [f"warning: worker process {kids[0]} died (killed by SIGKILL) running a task; running it "
                        "again in a new worker (tasks are seeded: the same result)"], stderr
    assert untimed(metrics(out)) == untimed(metrics(ref))          # the same rollouts, the killed one driven again


LOSES_ITS_WORKER = """
import os, sys
from ocdrive_agents import cli
from ocdrive_agents.workers import start_pool

if __name__ == "__main__":
    with start_pool(2) as pool:
        assert sorted(pool.map(abs, [-1, -2, 3])) == [1, 2, 3]
        rc = cli.run_main(cli.Parser(), [], lambda args: list(pool.imap_unordered(os._exit, [7])))
        assert sorted(pool.imap_unordered(abs, [-4, 5])) == [4, 5]      # new workers took the dead ones' place
    try:
        start_pool(1, initializer=int, initargs=("x",)).map(abs, [1])
    except ValueError as exc:                        # raised here once, not a worker started again and again
        print("initializer:", exc)
    sys.exit(rc)
"""


def test_a_task_that_loses_its_worker_twice_stops_in_one_line(tmp_path):
    script = tmp_path / "loses.py"
    script.write_text(LOSES_ITS_WORKER)
    done = subprocess.run([sys.executable, str(script)], cwd=REPO, capture_output=True, text=True, timeout=120)
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 1 and len(lines) == 2, done.stderr
    assert lines[0].startswith("warning: worker process ") and "died (exit code 7) running a task; running it " \
        "again" in lines[0], lines
    assert lines[1].startswith("error: worker process ") and "died (exit code 7) running a task that had already " \
        "lost a worker" in lines[1] and "0 of 1 task(s) finished" in lines[1], lines
    assert done.stdout.strip() == "initializer: invalid literal for int() with base 10: 'x'"


# ------------------------------------------------------------------------------ another agent's folder
def test_rollouts_of_another_agent_protocol_or_seed_are_refused_in_one_line(tmp_path, capsys):
    out = tmp_path / "ev"
    assert cli(capsys, "--expert-pid", *SHORT, "--out", out)[0] == 0
    before = snapshot(out)
    for args, needle in [(["--expert"], "model expert-pid, not model expert"),
                         (["--model", "straight-fast"], "model expert-pid, not model straight-fast"),
                         (["--expert-pid", "--boxes", "noisy"], "gt boxes, not noisy boxes"),
                         (["--expert-pid", "--minutes", "0.1"], "minutes=0.05, not 0.1"),
                         (["--expert-pid", "--seed", "1"], "another --seed")]:
        rest = SHORT if "--minutes" not in args else SHORT[:4] + SHORT[6:]
        rc, err = cli(capsys, *args, *rest, "--out", out)
        assert rc == 1 and len(err) == 1 and needle in err[0] and "--overwrite" in err[0], (args, err)
        assert snapshot(out) == before                      # nothing touched
    # --overwrite deletes only what it must and drives the rollout again
    (out / "notes.txt").write_text("mine")
    assert cli(capsys, "--expert", *SHORT, "--overwrite", "--out", out)[0] == 0
    assert metrics(out)["model"] == "expert" and (out / "notes.txt").read_text() == "mine"
    rec = json.loads((out / "rollouts" / "urban_test-1_r0.json").read_text())
    assert rec["agent"]["model"] == "expert" and rec["agent"]["checkpoint_sha256"] is None


def test_a_checkpoint_of_other_weights_or_model_is_not_mistaken_for_the_one_evaluated(tmp_path, capsys):
    from ocdrive_agents.policies import build_model, save_checkpoint

    ck, out = tmp_path / "ck", tmp_path / "ev"
    shutil.copytree(SHIPPED / "urban-sparse-gt", ck)
    assert cli(capsys, "--model", "sparse", "--checkpoint", ck, *SHORT, "--out", out)[0] == 0
    before = snapshot(out)
    rc, err = cli(capsys, "--model", "baseline", *SHORT, "--out", out)          # the shipped baseline
    assert rc == 1 and len(err) == 1 and "model sparse, not model baseline" in err[0], err
    save_checkpoint(ck, build_model("sparse", image_size=(96, 160)))            # same place and name, new weights
    rc, err = cli(capsys, "--model", "sparse", "--checkpoint", ck, *SHORT, "--out", out)
    assert rc == 1 and len(err) == 1 and "a rollout of weights sha256" in err[0], err
    assert snapshot(out) == before


def test_rollouts_written_before_records_named_their_agent_are_refused(tmp_path, capsys):
    out = tmp_path / "ev"
    assert cli(capsys, "--expert-pid", *SHORT, "--out", out)[0] == 0
    path = out / "rollouts" / "urban_test-1_r0.json"
    old = {k: v for k, v in json.loads(path.read_text()).items() if k not in ("agent", "sha256")}
    path.write_text(json.dumps(old))
    rc, err = cli(capsys, "--expert-pid", *SHORT, "--out", out)
    assert rc == 1 and len(err) == 1 and "cannot be verified" in err[0] and "--overwrite" in err[0], err
    assert json.loads(path.read_text()) == old


def test_a_rollout_missing_before_finished_ones_resumes_to_the_same_metrics(full, tmp_path, capsys):
    # what a kill leaves when a later rollout finished before an earlier one (two workers): the
    # metrics aggregate the rollouts in plan order, not in the order they were driven
    ref, _ = full
    out = tmp_path / "ev"
    shutil.copytree(ref, out)
    (out / "rollouts" / "urban_test-4_r0.json").unlink()
    (out / "metrics.json").unlink()
    assert main(EVAL + ["--workers", "1", "--out", str(out)]) == 0
    assert "3 finished, 1 to drive" in capsys.readouterr().err
    assert untimed(metrics(out)) == untimed(metrics(ref))


# ------------------------------------------------------------------------------ damaged records
def test_damaged_rollout_records_are_driven_again_to_the_same_metrics(full, tmp_path, capsys):
    ref, _ = full
    out = tmp_path / "ev"
    shutil.copytree(ref, out)
    r0, r1 = out / "rollouts" / "urban_test-4_r0.json", out / "rollouts" / "highway_test-1_r1.json"
    text = r0.read_text()
    key = '"distance_m": '
    at = text.index(key) + len(key)
    r0.write_text(text[:at] + str((int(text[at]) + 1) % 10) + text[at + 1:])   # valid JSON, one digit off
    r1.write_bytes(r1.read_bytes()[:100])                                       # a torn file
    (out / "metrics.json").unlink()
    rc = main(EVAL + ["--workers", "1", "--out", str(out)])
    printed = capsys.readouterr().err
    assert rc == 0 and "2 finished, 2 to drive" in printed and "2 damaged to drive again" in printed
    assert untimed(metrics(out)) == untimed(metrics(ref))


# ------------------------------------------------------------------------------ bad, unbounded, wrong places
@pytest.mark.parametrize("args,needle", [
    (["--expert", "--seed", "-1"], "seed"),
    (["--expert", "--rollouts", "1000000000"], "rollouts"),
    (["--expert", "--rollouts", "1e9"], "rollouts"),
    (["--expert", "--minutes", "1e-7"], "minutes"),
    (["--expert", "--minutes", "0"], "minutes"),
    (["--expert", "--workers", "100000"], "workers"),
    (["--expert", "--locations", "urban/train-3"], "training location"),
    (["--expert", "--env", "OCDrive-Urban-v0", "--locations", "17"], "training location"),
    (["--expert", "--env", "OCDrive-Urban-v0", "--locations", "highway/test-0"], "highway scene"),
    (["--expert", "--env", "OCDrive-Highway-v0", "--locations", "test,urban/test-1"], "urban scene"),
])
def test_bad_requests_are_usage_errors_before_anything_is_written(args, needle, tmp_path, capsys):
    t0 = time.monotonic()
    rc, err = cli(capsys, *args, "--out", tmp_path / "x")
    assert rc == 2 and len(err) == 1 and needle in err[0], err
    assert time.monotonic() - t0 < 5 and not (tmp_path / "x").exists()


def test_protocol_refuses_unbounded_or_empty_rollouts():
    for kw in ({"rollouts": 10 ** 9}, {"rollouts": 0}, {"rollouts": 2.0}, {"minutes": 1e-7}, {"minutes": 0.0}):
        with pytest.raises(OCDriveError):
            Protocol(**kw)
    assert Protocol(rollouts=1000, minutes=1 / 720).minutes == 1 / 720          # one frame is the least


def test_unwritable_out_is_one_line(tmp_path, capsys):
    (tmp_path / "file").write_text("a regular file")
    rc, err = cli(capsys, "--expert", *SHORT, "--out", tmp_path / "file" / "sub")
    assert rc == 1 and len(err) == 1 and "file" in err[0], err
    assert (tmp_path / "file").read_text() == "a regular file"

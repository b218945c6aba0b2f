"""Fault injection for the study (``python -m experiments.paper``), with real processes and real
files: ``kill -9`` at a seeded random moment of each stage then the same study again (the uninterrupted run's
tables, figures, datasets, weights and rollouts, but for timings), pool workers that must die
with the study, ``--overwrite`` of folders that are not a study's, and bad or unwritable places.
Every case recovers exactly or stops with one line, a non-zero exit code, and nothing lost.

The kill test runs a study smaller than ``tiny`` (defined here, through the Python API: every
task of the study, on fewer frames and shorter rollouts) and only the stages whose results the
report reads (collect, train, evaluate, report), so that two runs and four kills fit a test; the
uninterrupted run goes on beside the killed ones (each is one process on one core).
/proc is read to find the study's children: Linux only."""

import hashlib
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from experiments import paper
from experiments.stages import Study
from experiments.study import SCALES, STATE_FILE, Scale, data_dir, run_dir
from ocdrive_agents.evaluation.records import DIGEST_KEY, TIMING_KEYS
from processes import ORPHAN_S, children, wait_gone  # tests/faults/processes.py
from ocdrive_agents.policies.checkpoint import file_sha256

REPO = Path(__file__).resolve().parents[2]
STAGES = "collect,train,evaluate,report"
MICRO = Scale("micro", frames={"urban": 240, "highway": 120}, episode_s=10.0, test_frames=120, epochs=1,
              rollouts=1, minutes=0.02, fractions=(1.0,), offline_epochs=1, dagger_rounds=1, dagger_frames=120,
              dagger_round_epochs=1, dagger_eval_minutes=0.02, video=(), maps=())
"""A study of 240 + 120 demonstration frames and 1.2 s rollouts without videos or maps."""
RUNNER = f"""
import sys
from pathlib import Path

from experiments.stages import Study
from experiments.study import Scale

MICRO = {MICRO!r}
Study(MICRO, Path(sys.argv[1]), Path(sys.argv[2]), workers=1, device="cpu").run(set(sys.argv[3].split(",")))
"""
"""The :data:`MICRO` study, run in its own process on one core (the pool's own kill is the orphan test's)."""
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


# ------------------------------------------------------------------------------ processes
def kill_group(proc: subprocess.Popen) -> None:
    """SIGKILL what is left of a process group this test started (``start_new_session``)."""
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass


def start(cmd: list[str], log: Path) -> subprocess.Popen:
    with open(log, "ab") as fh:
        return subprocess.Popen(cmd, cwd=REPO, stdout=fh, stderr=subprocess.STDOUT, env=ENV, start_new_session=True)


def run_to_end(cmd: list[str], log: Path) -> None:
    """Run ``cmd`` (output appended to ``log``) until it ends; it must succeed."""
    proc = start(cmd, log)
    try:
        rc = proc.wait(timeout=400)
    finally:
        kill_group(proc)
    assert rc == 0, log.read_text()[-3000:]


def micro_cmd(work: Path, out: Path) -> list[str]:
    return [sys.executable, "-c", RUNNER, str(work), str(out), STAGES]


def paper_cmd(work: Path, out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "experiments.paper", "--scale", "tiny", "--work", str(work), "--out", str(out),
            *extra]


# ------------------------------------------------------------------------------ what is compared
def _untimed_json(path: Path, drop: tuple[str, ...]) -> str:
    doc = json.loads(path.read_text())
    for k in drop:
        doc.pop(k, None)
    return json.dumps(doc, sort_keys=True)


def _safetensors(path: Path) -> tuple[dict, bytes]:
    """A safetensors file as (its header, its tensor bytes): the header's metadata is a map whose
    order on disk varies from process to process."""
    raw = path.read_bytes()
    n = int.from_bytes(raw[:8], "little")
    return json.loads(raw[8:8 + n]), raw[8 + n:]


def _content_sha256(path: Path) -> str:
    """SHA-256 of a safetensors file's header (as a sorted map) and tensors."""
    header, tensors = _safetensors(path)
    return hashlib.sha256(json.dumps(header, sort_keys=True).encode() + tensors).hexdigest()


def results(work: Path, out: Path) -> dict[str, object]:
    """What a finished study must reproduce exactly, by path:

    * every file the report wrote into ``out`` byte for byte (``main_table.csv``, ``table.csv``,
      ``table.md``, every figure), but ``results.json`` without ``commit``, ``date`` and
      ``stage_wall_s`` and ``results.md`` without its commit line and its "Where the time went"
      section, and with the work folder's path written ``<work>`` (``table.csv`` names the
      evaluation folders; the uninterrupted run has a folder of its own);
    * every collected shard (``data/*/shard-*.h5``) byte for byte, and every trained model
      (``runs/*/model.safetensors``): its tensors byte for byte, its header as a map;
    * every rollout record (``eval/*/rollouts/*.json``) without its timing (:data:`TIMING_KEYS`)
      and its own checksum, and with the checkpoint it names (``checkpoint_sha256``, the hash of
      a ``model.safetensors`` of this study) as the hash of that file's sorted header and
      tensors: the order of the header on disk, and so the file's hash, differs from process
      to process;
    * the finished tasks of ``study.json`` (their keys and stages, not their wall times).
    """
    got: dict[str, object] = {}
    for p in sorted(out.iterdir()):
        if p.name == "results.json":
            got[p.name] = _untimed_json(p, ("commit", "date", "stage_wall_s"))
        elif p.name == "results.md":
            md = p.read_text().split("## Where the time went")[0]
            got[p.name] = "\n".join(ln for ln in md.splitlines() if not ln.startswith("Commit "))
        else:
            got[p.name] = p.read_bytes()
        if isinstance(got[p.name], str):
            got[p.name] = got[p.name].replace(str(work), "<work>")
        else:
            got[p.name] = got[p.name].replace(str(work).encode(), b"<work>")
    got.update({str(p.relative_to(work)): p.read_bytes() for p in sorted(work.glob("data/*/shard-*.h5"))})
    got.update({str(p.relative_to(work)): _safetensors(p) for p in sorted(work.glob("runs/*/model.safetensors"))})
    runs = {file_sha256(p): _content_sha256(p) for p in work.glob("runs/*/model.safetensors")}
    for p in sorted(work.glob("eval/*/rollouts/*.json")):
        record = json.loads(p.read_text())
        for k in (*TIMING_KEYS, DIGEST_KEY):
            record.pop(k, None)
        sha = record["agent"]["checkpoint_sha256"]
        record["agent"]["checkpoint_sha256"] = sha and runs.get(sha, f"no run has the weights {sha}")
        got[str(p.relative_to(work))] = json.dumps(record, sort_keys=True)
    state = json.loads((work / STATE_FILE).read_text())
    got[STATE_FILE] = sorted((k, v["stage"], v["done"]) for k, v in state["tasks"].items())
    return got


# ------------------------------------------------------------------------------ kill -9 and resume
KILLS = (("collect", 1.0), ("train", 0.15), ("evaluate", 0.4), ("report", 1.0))
"""Where the kill test kills the micro study, one start each: in a seeded random task of the stage
(any but its last, so that a kill late in the task still falls in the stage), at a seeded random
moment in the first this many seconds of that task (on this 2-core machine a micro collection
takes 1 to 2.5 s, a training run 0.2 s, an evaluation 0.5 s, the report 2 s)."""


def _task_in_progress(work: Path) -> str:
    """The task the study was on: the last ``====`` header of the newest stage log."""
    logs = sorted((work / "logs").glob("*.log"), key=lambda p: p.stat().st_mtime) if (work / "logs").exists() else []
    if not logs:
        return "(starting)"
    heads = [ln for ln in logs[-1].read_text(errors="replace").splitlines() if ln.startswith("==== ")]
    return heads[-1].split()[1] if heads else "(starting)"


def _first_difference(got: dict, want: dict, differ: list[str]) -> str:
    """The fields of the first differing JSON document that differ (or the sizes of bytes)."""
    if not differ:
        return ""
    a, b = got[differ[0]], want[differ[0]]
    if not isinstance(a, str) or not a.startswith("{"):
        return f"{differ[0]}: {len(a)} and {len(b)} long"
    a, b = json.loads(a), json.loads(b)
    return f"{differ[0]}: " + "; ".join(f"{k}: {str(a.get(k))[:200]} != {str(b.get(k))[:200]}"
                                        for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k))


def _task_starts(work: Path, stage: str) -> int:
    """How many tasks of ``stage`` the study has started so far (the ``====`` headers of its log)."""
    log = work / "logs" / f"{stage}.log"
    if not log.exists():
        return 0
    return sum(ln.startswith("==== ") for ln in log.read_text(errors="replace").splitlines())


def _kill_after(proc: subprocess.Popen, wait, work: Path, hit: list[str]) -> None:
    """``wait()``, then ``kill -9`` of the study if it is still running (noting the task it was
    on), and a few seconds for its children to end."""
    wait()
    if proc.poll() is None:
        kids = children(proc.pid)
        hit.append(_task_in_progress(work))
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        wait_gone(kids)


@pytest.mark.slow
def test_kill9_in_every_stage_then_resume_equals_the_uninterrupted_study(tmp_path):
    """Four starts of the micro study, each killed at a seeded random moment of one stage
    (:data:`KILLS`: collect, train, evaluate, the report), then the same study to its end: it
    reproduces the uninterrupted study, which runs meanwhile in a folder of its own."""
    rng = random.Random(14)
    tasks = Study(MICRO, tmp_path / "listed", tmp_path / "listed-out", workers=1, device="cpu").tasks()
    stages = set(STAGES.split(","))
    ref_work, ref_out, ref_log = tmp_path / "uninterrupted" / "work", tmp_path / "uninterrupted" / "out", \
        tmp_path / "uninterrupted.txt"
    work, out, log = tmp_path / "killed" / "work", tmp_path / "killed" / "out", tmp_path / "killed.txt"
    hit: list[str] = []
    ref = start(micro_cmd(ref_work, ref_out), ref_log)
    try:
        for stage, within in KILLS:
            n = sum(t.stage == stage for t in tasks if t.stage in stages)
            seen = _task_starts(work, stage)
            nth, delay = seen + rng.randint(1, max(1, n - 1)), rng.uniform(0.0, within)
            proc = start(micro_cmd(work, out), log)

            def in_stage():
                while _task_starts(work, stage) < nth and proc.poll() is None:
                    time.sleep(0.02)
                time.sleep(delay)

            try:
                _kill_after(proc, in_stage, work, hit)
            finally:
                kill_group(proc)           # whatever another room's pool left behind: not this test's case
        run_to_end(micro_cmd(work, out), log)
        rc = ref.wait(timeout=400)
    finally:
        kill_group(ref)
    assert rc == 0, ref_log.read_text()[-3000:]
    print(f"killed in {hit}")
    assert [h.split("/")[0] for h in hit] == [stage for stage, _ in KILLS], f"killed in {hit}"
    want, got = results(ref_work, ref_out), results(work, out)
    assert sorted(got) == sorted(want), f"killed in {hit}"
    differ = [k for k in want if got[k] != want[k]]
    assert not differ, f"killed in {hit}; {len(differ)} differ: {differ[:5]}; {_first_difference(got, want, differ)}"


def test_a_kill_at_a_run_s_first_resume_save_then_the_study_trains_it_to_the_uninterrupted_weights(
        collect_urban, tmp_path, monkeypatch):
    """The moment that made the kill test flaky, made on purpose: a kill while a training run
    writes its first resume state (after its first epoch's checkpoint) leaves ``config.json``
    and a ``resume/`` holding only part of ``state.safetensors.tmp``; the study's next start
    trains that run again from its beginning (it stopped: "has no resume/state.safetensors to
    resume from"), to the weights of the uninterrupted run."""
    from ocdrive_agents.training import train as train_module

    data = collect_urban("study-train", frames=240, seed=5, episode_s=10.0, workers=1)
    studies = {}
    for name in ("whole", "cut"):
        shutil.copytree(data, data_dir(tmp_path / name, "urban"))
        studies[name] = Study(MICRO, tmp_path / name, tmp_path / f"{name}-out", workers=1, device="cpu")
    studies["whole"]._train("urban", "baseline", "gt")

    def killed_writing_it(out, *args):
        (out / "resume").mkdir(exist_ok=True)
        (out / "resume" / "state.safetensors.tmp").write_bytes(b"the first 15 bytes")
        raise KeyboardInterrupt                                          # as the kill stops the study

    run = run_dir(studies["cut"].work, "urban", "baseline", "gt")
    with monkeypatch.context() as patch:
        patch.setattr(train_module, "save_resume", killed_writing_it)
        with pytest.raises(KeyboardInterrupt):
            studies["cut"]._train("urban", "baseline", "gt")
    assert (run / "config.json").is_file() and sorted(p.name for p in (run / "resume").iterdir()) == [
        "state.safetensors.tmp"]
    studies["cut"]._train("urban", "baseline", "gt")
    whole = run_dir(studies["whole"].work, "urban", "baseline", "gt")
    assert _safetensors(run / "model.safetensors") == _safetensors(whole / "model.safetensors")
    assert sorted(p.name for p in (run / "resume").iterdir()) == ["state.safetensors"]


# ------------------------------------------------------------------------------ orphans
def busy_evaluation(tmp_path: Path) -> tuple[subprocess.Popen, Path, list[int]]:
    """The study's first evaluation (the expert's, in its pool of 2 workers) once it is under way:
    (the study process, its output, its children: the pool workers and multiprocessing's
    resource tracker)."""
    work, log = tmp_path / "work", tmp_path / "log.txt"
    proc = start(paper_cmd(work, tmp_path / "out", "--only", "evaluate", "--workers", "2"), log)
    t0 = time.monotonic()
    while not list(work.glob("eval/expert-gt/rollouts/*.json")):     # the pool is mid-evaluation
        assert proc.poll() is None and time.monotonic() - t0 < 120, log.read_text()[-3000:]
        time.sleep(0.05)
    time.sleep(random.Random(9).uniform(0.0, 0.3))
    kids = children(proc.pid)
    workers = [k for k in kids if "multiprocessing" in Path(f"/proc/{k}/cmdline").read_text(errors="replace")]
    assert len(workers) >= 2, kids
    return proc, log, kids


def assert_quiet(log: Path) -> str:
    time.sleep(0.5)                        # anything a dying child prints has reached the log
    text = log.read_text(errors="replace")
    for bad in ("Traceback", "Error", "leaked"):
        assert bad not in text, text[-3000:]
    return text


def test_killed_study_leaves_no_pool_workers_and_no_traceback(tmp_path):
    """``kill -9`` of the study while its rollout pool is busy: every child is gone within
    seconds, and none of them prints anything."""
    proc, log, kids = busy_evaluation(tmp_path)
    try:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        left = wait_gone(kids)
        assert not left, f"children still running {ORPHAN_S:.0f} s after the study was killed: {left}"
        assert_quiet(log)
    finally:
        kill_group(proc)


def test_ctrl_c_stops_the_study_and_its_workers_in_one_line(tmp_path):
    """Ctrl-C (SIGINT to the whole process group, as a terminal sends it) while the pool is busy:
    the study says in one line how to go on (exit 130), its workers end without a traceback."""
    proc, log, kids = busy_evaluation(tmp_path)
    try:
        os.killpg(proc.pid, signal.SIGINT)
        assert proc.wait(timeout=60) == 130
        assert not wait_gone(kids)
        text = assert_quiet(log)
    finally:
        kill_group(proc)
    assert text.rstrip().splitlines()[-1].startswith("interrupted; finished tasks are kept in"), text[-1000:]


# ------------------------------------------------------------------------------ --overwrite
def _err(capsys) -> list[str]:
    return [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]


def _tree(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() if p.is_file() else b"/"
            for p in sorted(folder.rglob("*"))}


def _study_folder(work: Path) -> Path:
    """A study work folder as the study leaves it after its first tasks (study.json, a dataset, a log)."""
    Study(SCALES["tiny"], work, work.parent / "out", workers=1, device="cpu").prepare()
    (work / "data" / "urban").mkdir(parents=True)
    (work / "data" / "urban" / "manifest.json").write_text("{}")
    (work / "logs" / "collect.log").write_text("==== collect/urban\n")
    return work


@pytest.mark.parametrize("case", ["no study.json", "foreign study.json", "broken study.json", "user file on top",
                                  "user folder among the runs"])
def test_overwrite_refuses_what_is_not_a_study_and_deletes_nothing(case, tmp_path, capsys):
    work = tmp_path / "work"
    if case == "no study.json":
        work.mkdir()
        (work / "thesis.tex").write_text("years of work")
        (work / "runs").mkdir()
    else:
        _study_folder(work)
        if case == "foreign study.json":
            (work / STATE_FILE).write_text('{"study": "of birds", "tasks": []}')
        elif case == "broken study.json":
            (work / STATE_FILE).write_bytes(b'{"settings": {"sca\xff')
        elif case == "user file on top":
            (work / "notes.txt").write_text("mine")
        else:
            (work / "runs" / "my-experiment").mkdir(parents=True)
            (work / "runs" / "my-experiment" / "weights.bin").write_bytes(b"\x00" * 16)
    before = _tree(work)
    rc = paper.main(["--scale", "tiny", "--work", str(work), "--out", str(tmp_path / "out"), "--overwrite"])
    err = _err(capsys)
    assert rc == 2 and len(err) == 1 and err[0].startswith("error: --overwrite refused"), err
    assert "nothing was deleted" in err[0]
    assert _tree(work) == before
    assert not (tmp_path / "out").exists()


def test_overwrite_empties_a_study_folder(tmp_path, capsys):
    """A recognised work folder (with a left-over temporary file of study.json) is emptied and the
    study starts again there; ``--only report`` then stops in one line (nothing to report)."""
    work = _study_folder(tmp_path / "work")
    (work / (STATE_FILE + ".tmp")).write_text("{")
    rc = paper.main(["--scale", "tiny", "--work", str(work), "--out", str(tmp_path / "out"), "--overwrite",
                     "--only", "report"])
    err = _err(capsys)
    assert rc == 1 and err[-1].startswith("error: report failed"), err
    assert not (work / "data").exists() and not (work / (STATE_FILE + ".tmp")).exists()
    state = json.loads((work / STATE_FILE).read_text())
    assert state["settings"]["scale"]["name"] == "tiny" and "report" not in state["tasks"]


# ------------------------------------------------------------------------------ bad places, bad seeds
@pytest.mark.parametrize("flag", ["--work", "--out"])
def test_a_folder_under_a_file_is_one_line_and_creates_nothing(flag, tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    paths = {"--work": tmp_path / "work", "--out": tmp_path / "out"}
    paths[flag] = blocker / "sub"
    rc = paper.main(["--scale", "tiny", "--work", str(paths["--work"]), "--out", str(paths["--out"])])
    err = _err(capsys)
    assert rc == 1 and len(err) == 1 and err[0].startswith(f"error: {flag}") and "not a directory" in err[0], err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file"]


@pytest.mark.parametrize("seed", ["-1", "4294967296", "1.5", "x"])
def test_a_bad_seed_is_a_usage_error_before_anything_is_created(seed, tmp_path, capsys):
    rc = paper.main(["--scale", "tiny", "--work", str(tmp_path / "work"), "--out", str(tmp_path / "out"),
                     "--seed", seed])
    err = _err(capsys)
    assert rc == 2 and len(err) == 1 and err[0].startswith("error: argument --seed"), err
    assert list(tmp_path.iterdir()) == []

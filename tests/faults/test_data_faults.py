"""Fault injection for datasets, with real processes and real bytes: ``kill -9`` of
``python -m ocdrive_agents.collect --workers 2`` at seeded random moments then ``--resume``;
damaged, truncated and foreign shards kept by a resume; forged manifests (collections and DAgger
aggregates); flipped bits in the episodes table; a disk that fills up; a worker killed under a shard
(collected again, once; a second loss is one line), a Ray worker killed under a shard, and a Ray
cluster that does not answer. Every case recovers exactly (the dataset of an
uninterrupted collection, byte for byte) or stops with one line naming the file."""

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from ocdrive_agents.data.collect import Settings, collect, main
from ocdrive_agents.data.dataset import DatasetError, open_dataset, read_manifest, verify_dataset
from ocdrive_agents.data.manifest import write_manifest
from ocdrive_agents.data.shards import shard_name
from ocdrive_agents.data.noise import NoiseConfig
from ocdrive_env.errors import OCDriveError
from processes import children, cmdline, descendants, reaped, wait_for  # tests/faults/processes.py

REPO = Path(__file__).resolve().parents[2]
SIZE = (32, 48)
ARGS = ["--frames", "240", "--episode-s", "2", "--image-size", f"{SIZE[0]}x{SIZE[1]}", "--seed", "5"]
"""10 episodes of 24 frames, one shard each: a collection of a few seconds."""
N_SHARDS = 10
KILLS = 4


def small(tmp_path_factory, name, **kw):
    """A small collection like :data:`ARGS` (same episode length and image size)."""
    out = tmp_path_factory.mktemp("faults-data") / name
    base = dict(env_id="OCDrive-Urban-v0", frames=48, seed=5, episode_s=2.0, image_size=SIZE)
    collect(Settings(**{**base, **kw}), out, n_workers=1, quiet=True)
    return out


def collect_cmd(out, *extra):
    return [sys.executable, "-m", "ocdrive_agents.collect", *ARGS, "--workers", "2", "--quiet", "--out", str(out), *extra]


@pytest.fixture(scope="module")
def baseline(tmp_path_factory):
    """The uninterrupted collection, in its own process."""
    out = tmp_path_factory.mktemp("faults-data") / "baseline"
    done = subprocess.run(collect_cmd(out), cwd=REPO, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert len(read_manifest(out)["shards"]) == N_SHARDS
    return out


# ------------------------------------------------------------------------------ comparing datasets
def manifest_state(directory):
    """The manifest without its timing (``last_run``), its own path written as ``<out>``."""
    m = json.loads((directory / "manifest.json").read_text())
    m.pop("last_run", None)
    m["command_line"] = m["command_line"].replace(str(directory), "<out>")
    return m


def shard_state(path):
    """Every root attribute and every array (``frames/`` and ``episodes/``, with their attributes)."""
    out = {}
    with h5py.File(path, "r") as f:
        out["attrs"] = {k: np.asarray(v).tolist() for k, v in f.attrs.items()}

        def visit(name, obj):
            if isinstance(obj, h5py.Dataset):
                out[name] = (obj[()], {k: np.asarray(v).tolist() for k, v in obj.attrs.items()})
        f.visititems(visit)
    return out


def assert_same_dataset(got, want):
    """``got`` is ``want``: the same files, every column of every shard equal, the shards equal
    byte for byte, and the manifest equal but for its timing."""
    names = sorted(p.name for p in want.iterdir())
    assert sorted(p.name for p in got.iterdir()) == names
    assert manifest_state(got) == manifest_state(want)
    for name in names:
        if name.endswith(".h5"):
            a, b = shard_state(got / name), shard_state(want / name)
            assert a.keys() == b.keys(), name
            for key in a:
                if key == "attrs":
                    assert a[key] == b[key], name
                else:
                    np.testing.assert_array_equal(a[key][0], b[key][0], err_msg=f"{name}:{key}")
                    assert a[key][1] == b[key][1], f"{name}:{key}"
            assert (got / name).read_bytes() == (want / name).read_bytes(), name


# ------------------------------------------------------------------------------ damaging bytes
def flip_image_chunk(path, frame=5):
    """Invert one byte in the middle of the compressed chunk of ``frame``'s image (its own chunk)."""
    with h5py.File(path, "r") as f:
        ds = f["frames/image"]
        assert ds.chunks[0] == 1
        info = ds.id.get_chunk_info_by_coord((frame, 0, 0, 0))
    flip_byte(path, info.byte_offset + info.size // 2)


def flip_byte(path, offset, mask=0xFF):
    with open(path, "r+b") as fh:
        fh.seek(offset)
        byte = fh.read(1)[0]
        fh.seek(offset)
        fh.write(bytes([byte ^ mask]))


def flip_episodes_column(path, column):
    """Flip one bit of the stored value of the first episode's ``column`` (a number's lowest bit,
    a location's first digit): still a plausible value."""
    if column == "location":
        data = path.read_bytes()
        at = data.index(b"urban/train-") + len(b"urban/train-")
        flip_byte(path, at, 0x01)
        return
    with h5py.File(path, "r") as f:
        offset = f[f"episodes/{column}"].id.get_offset()
    flip_byte(path, offset, 0x01)


def truncate(path):
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


# ------------------------------------------------------------------------------ kill -9 and resume
def live_group_members(pgid):
    """Processes of group ``pgid`` that still run (zombies left out)."""
    alive = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()
        if int(fields[2]) == pgid and fields[0] != "Z":
            alive.append(int(entry.name))
    return alive


def kill_at(out, shards_done, delay):
    """Start the collection, wait for ``shards_done`` complete shards, then ``delay`` seconds,
    and ``kill -9`` the main process; wait until its workers are gone too (they go with it).
    Returns whether the collection was cut off."""
    proc = subprocess.Popen(collect_cmd(out), cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while len(list(out.glob("shard-*.h5"))) < shards_done and proc.poll() is None:
            assert time.monotonic() < deadline
            time.sleep(0.01)
        time.sleep(delay)
        cut = proc.poll() is None
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        deadline = time.monotonic() + 10
        while live_group_members(proc.pid):
            assert time.monotonic() < deadline, "collection workers outlived their killed parent"
            time.sleep(0.05)
        return cut
    finally:
        if live_group_members(proc.pid):
            os.killpg(proc.pid, signal.SIGKILL)


def test_kill_9_at_random_moments_then_resume_gives_the_uninterrupted_dataset(baseline, tmp_path):
    rng = np.random.default_rng(2)
    moments = [(int(rng.integers(0, N_SHARDS)), float(rng.uniform(0.0, 0.4))) for _ in range(KILLS)]
    cut = 0
    for trial, (shards_done, delay) in enumerate(moments):
        out = tmp_path / f"kill-{trial}"
        cut += kill_at(out, shards_done, delay)
        done = subprocess.run(collect_cmd(out, "--resume"), cwd=REPO, capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, (trial, shards_done, delay, done.stderr)
        assert_same_dataset(out, baseline)
        open_dataset(out)
    assert cut >= KILLS - 1, f"only {cut} of {KILLS} kills cut the collection off: {moments}"


# ------------------------------------------------------------------------------ a full disk
@pytest.fixture
def small_disk(tmp_path):
    """A 1 MB tmpfs (the baseline needs about 1.6 MB), grown by calling it; unmounted at the end."""
    disk = tmp_path / "disk"
    disk.mkdir()
    try:
        mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(disk)], capture_output=True,
                                 text=True, timeout=30)
    except OSError as exc:
        pytest.skip(f"cannot mount a small tmpfs to fill (no mount command: {exc})")
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs to fill (needs root): {mounted.stderr.strip()}")

    def grow():
        subprocess.run(["mount", "-o", "remount,size=16m", str(disk)], check=True, capture_output=True, timeout=30)

    try:
        yield disk, grow
    finally:
        subprocess.run(["umount", "-l", str(disk)], capture_output=True, timeout=30)


def test_a_full_disk_is_one_line_and_resume_after_freeing_space_gives_the_uninterrupted_dataset(baseline,
                                                                                                small_disk):
    disk, grow = small_disk
    out = disk / "data"
    full = subprocess.run(collect_cmd(out), cwd=REPO, capture_output=True, text=True, timeout=300)
    lines = full.stderr.strip().splitlines()
    assert full.returncode == 1 and len(lines) == 1, full.stderr[-3000:]    # h5py's dozens of tracebacks before
    assert lines[0].startswith("error: collecting shard ") and "No space left on device" in lines[0], lines
    assert "free some space" in lines[0] and lines[0].endswith("rerun with --resume"), lines
    with pytest.raises(DatasetError, match="is an unfinished collection"):
        open_dataset(out)                                   # the partial dataset is not taken for a whole one
    grow()                                                  # space freed
    done = subprocess.run(collect_cmd(out, "--resume"), cwd=REPO, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert_same_dataset(out, baseline)


# ------------------------------------------------------------------------------ a worker killed under a shard
def collect_workers(pid):
    """The pool workers of the collection ``pid``: its children that run ``spawn_main``. Not
    multiprocessing's resource tracker, and not a child between its fork and its exec, which
    still shows the collection's own command line (under load, the resource tracker being started
    was once taken for a worker and killed in its place)."""
    return [k for k in children(pid) if b"spawn_main" in cmdline(k)]


RETRYING = "running a task; running it again in a new worker (tasks are seeded: the same result)"


def test_a_killed_worker_s_shard_is_collected_again_to_the_uninterrupted_dataset(baseline, tmp_path):
    # the collection's own workers stopped the command (one line, exit 1): the shard was not run again
    out = tmp_path / "killed-worker"
    proc = subprocess.Popen(collect_cmd(out), cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    with reaped(proc):
        assert wait_for(lambda: list(out.glob("shard-*.tmp")), 120, proc), "no shard was being written"
        kids = wait_for(lambda: k if len(k := collect_workers(proc.pid)) == 2 else [], 60, proc)
        assert len(kids) == 2, kids                          # each holds a shard from its start
        os.kill(kids[0], signal.SIGKILL)
        _, stderr = proc.communicate(timeout=300)            # the hang guard
    assert proc.returncode == 0, stderr[-3000:]
    assert "Traceback" not in stderr, stderr[-3000:]
    warnings = [line for line in stderr.splitlines() if line.startswith("warning:")]
    assert warnings == [f"warning: worker process {kids[0]} died (killed by SIGKILL) {RETRYING}"], stderr[-3000:]
    assert_same_dataset(out, baseline)
    open_dataset(out)


def test_a_shard_that_loses_its_worker_twice_stops_in_one_line_and_resume_finishes(baseline, tmp_path):
    out = tmp_path / "killed-twice"
    proc = subprocess.Popen(collect_cmd(out, "--workers", "1"), cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    killed = []
    with reaped(proc):
        for _ in range(2):                                   # the one worker, then the one that runs its shard again
            kids = wait_for(lambda: [k for k in collect_workers(proc.pid) if k not in killed], 120, proc)
            assert len(kids) == 1, (kids, killed, proc.poll())
            os.kill(kids[0], signal.SIGKILL)
            killed.append(kids[0])
        _, stderr = proc.communicate(timeout=120)
    lines = stderr.strip().splitlines()
    assert proc.returncode == 1 and len(lines) == 2, stderr[-3000:]
    assert lines[0] == f"warning: worker process {killed[0]} died (killed by SIGKILL) {RETRYING}", lines
    assert lines[1].startswith(f"error: worker process {killed[1]} died (killed by SIGKILL) running a task that had "
                               "already lost a worker"), lines
    assert "0 of 10 task(s) finished" in lines[1] and "rerun with --resume" in lines[1], lines
    with pytest.raises(DatasetError, match="is an unfinished collection"):
        open_dataset(out)                                    # nothing half-written taken for a whole dataset
    done = subprocess.run(collect_cmd(out, "--resume"), cwd=REPO, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert_same_dataset(out, baseline)


# ------------------------------------------------------------------------------ Ray
def ray_tasks(pid):
    """The Ray worker processes running a task below process ``pid`` (the Ray instance it started)."""
    return [k for k in descendants(pid) if cmdline(k).startswith(b"ray::_remote_call")]


def test_a_killed_ray_worker_s_shard_is_collected_again(baseline, tmp_path):
    pytest.importorskip("ray", reason="Ray is not installed (pip install 'ocdrive[ray]')")
    out = tmp_path / "ray"
    proc = subprocess.Popen(collect_cmd(out, "--backend", "ray"), cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    with reaped(proc):
        tasks = wait_for(lambda: ray_tasks(proc.pid), 120, proc)
        assert tasks, "no Ray task started"
        os.kill(tasks[0], signal.SIGKILL)
        _, stderr = proc.communicate(timeout=300)           # the hang guard
    assert proc.returncode == 0, stderr[-3000:]
    assert "Traceback" not in stderr and "WorkerCrashedError:" not in stderr, stderr[-3000:]
    warnings = [line for line in stderr.splitlines() if line.startswith("warning:")]
    assert warnings == ["warning: a Ray worker died (WorkerCrashedError) running a task; running it again in a "
                        "new worker (tasks are seeded: the same result)"], stderr[-3000:]
    assert_same_dataset(out, baseline)


def test_a_ray_cluster_that_does_not_answer_writes_nothing(tmp_path, capsys):
    out = tmp_path / "never"
    assert main([*ARGS, "--backend", "ray", "--ray-address", "127.0.0.1:1", "--quiet", "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and "Ray" in err[0], err
    assert not out.exists()                                 # no manifest.json left to refuse the next run
    assert main([*ARGS, "--workers", "2", "--quiet", "--out", str(out)]) == 0


# ------------------------------------------------------------------------------ resume keeps only good shards
@pytest.fixture(scope="module")
def other_seed(tmp_path_factory):
    return small(tmp_path_factory, "seed6", seed=6)


@pytest.fixture(scope="module")
def other_noise(tmp_path_factory):
    return small(tmp_path_factory, "noise0", noise=NoiseConfig(every_s=0.0))


@pytest.fixture(scope="module")
def highway(tmp_path_factory):
    return small(tmp_path_factory, "highway", env_id="OCDrive-Highway-v0")


def test_resume_recollects_exactly_the_damaged_and_foreign_shards(baseline, other_seed, other_noise, tmp_path, capsys):
    out = tmp_path / "damaged"
    shutil.copytree(baseline, out)
    shutil.copyfile(other_noise / shard_name(0), out / shard_name(0))    # same seed and episode, other noise
    shutil.copyfile(other_seed / shard_name(1), out / shard_name(1))     # episode 1 of another seed
    flip_image_chunk(out / shard_name(3))
    truncate(out / shard_name(5))
    flip_episodes_column(out / shard_name(7), "seed")
    damaged = {0: "settings", 1: "seed", 3: "frames/image rows", 5: "truncated or corrupt", 7: "episodes/seed"}
    kept = {k: (out / shard_name(k)).stat().st_mtime_ns for k in range(N_SHARDS) if k not in damaged}
    code = main([*ARGS, "--workers", "2", "--out", str(out), "--resume"])
    err = capsys.readouterr().err
    assert code == 0, err
    for k, why in damaged.items():
        line = next((x for x in err.splitlines() if shard_name(k) in x), "")
        assert why in line and line.endswith("collecting it again"), (k, err)
    assert f"{N_SHARDS - len(damaged)} of {N_SHARDS} shards complete, {len(damaged)} to collect" in err
    assert {k: (out / shard_name(k)).stat().st_mtime_ns for k in kept} == kept
    assert_same_dataset(out, baseline)


def test_resume_deletes_a_shard_the_plan_does_not_name(baseline, tmp_path, capsys):
    out = tmp_path / "extra"
    shutil.copytree(baseline, out)
    shutil.copyfile(out / shard_name(2), out / shard_name(N_SHARDS))
    assert main([*ARGS, "--workers", "2", "--out", str(out), "--resume"]) == 0
    assert "no shard of this collection's plan" in capsys.readouterr().err
    assert_same_dataset(out, baseline)


def test_verify_reads_every_chunk_that_opening_leaves_alone(baseline, tmp_path):
    out = tmp_path / "verify"
    shutil.copytree(baseline, out)
    assert len(verify_dataset(out)) == 240
    flip_image_chunk(out / shard_name(4), frame=17)
    assert len(open_dataset(out)) == 240                  # opening reads headers only
    with pytest.raises(DatasetError, match=r"shard-00004\.h5 is corrupt: frames/image rows .*checksum.*--resume"):
        verify_dataset(out)


# ------------------------------------------------------------------------------ unchecked bytes
@pytest.mark.parametrize("column", ["seed", "index", "length", "location"])
def test_a_flipped_bit_in_the_episodes_table_is_refused_at_open(column, baseline, tmp_path):
    out = tmp_path / "bits"
    shutil.copytree(baseline, out)
    flip_episodes_column(out / shard_name(6), column)
    with pytest.raises(DatasetError, match=rf"shard-00006\.h5 is corrupt: its episodes/{column} column fails its "
                                           "checksum; recollect it with: .*--resume") as err:
        open_dataset(out)
    assert "\n" not in str(err.value)


def test_datasets_written_before_the_episodes_checksums_still_open(baseline, tmp_path):
    out = tmp_path / "old"
    shutil.copytree(baseline, out)
    for path in out.glob("shard-*.h5"):
        with h5py.File(path, "a") as f:
            for ds in f["episodes"].values():
                del ds.attrs["sha256"]
            del f.attrs["settings_sha256"]
    m = json.loads((out / "manifest.json").read_text())
    for key in ("kind", "settings_sha256"):
        del m[key]
    (out / "manifest.json").write_text(json.dumps(m))
    old, new = open_dataset(out), open_dataset(baseline)
    np.testing.assert_array_equal(old.episodes, new.episodes)
    np.testing.assert_array_equal(old.get(np.arange(240))["image"], new.get(np.arange(240))["image"])
    assert main([*ARGS, "--workers", "2", "--out", str(out), "--resume"]) == 0    # kept: nothing to collect
    assert all((out / shard_name(k)).is_file() for k in range(N_SHARDS))


# ------------------------------------------------------------------------------ forged manifests
def counts(m, frames=0, episodes=0, shards=0, requested=True):
    """``m`` with its counts moved by these amounts (``frames_requested`` too with ``requested``)."""
    m = {**m, "n_frames": m["n_frames"] + frames, "n_episodes": m["n_episodes"] + episodes,
         "n_shards": m["n_shards"] + shards}
    if requested and "frames_requested" in m:
        m["frames_requested"] += frames
    return m


def _listed_twice(d, m):
    return counts({**m, "shards": m["shards"] + [m["shards"][3]]}, 24, 1, 1)


def _copied_under_the_next_name(d, m):
    shutil.copyfile(d / shard_name(3), d / shard_name(N_SHARDS))
    entry = {**m["shards"][3], "file": shard_name(N_SHARDS), "first_episode": N_SHARDS}
    return counts({**m, "shards": m["shards"] + [entry]}, 24, 1, 1)


def _removed(k, requested=True):
    def forge(d, m):
        return counts({**m, "shards": m["shards"][:k] + m["shards"][k + 1:]}, -24, -1, -1, requested)
    return forge


def _removed_with_its_file(d, m):
    (d / shard_name(N_SHARDS - 1)).unlink()
    return _removed(N_SHARDS - 1, requested=False)(d, m)


def _set(key, value):
    def forge(d, m):
        return {**m, key: value}
    return forge


def _without(key):
    def forge(d, m):
        return {k: v for k, v in m.items() if k != key}
    return forge


def _entry(k, key, value):
    def forge(d, m):
        shards = [dict(e) for e in m["shards"]]
        shards[k][key] = value
        return {**m, "shards": shards}
    return forge


def _swapped_entries(d, m):
    shards = list(m["shards"])
    shards[2], shards[3] = shards[3], shards[2]
    return {**m, "shards": shards}


def _swapped_files(d, m):
    a, b, tmp = d / m["shards"][2]["file"], d / m["shards"][3]["file"], d / "swap"
    a.rename(tmp)
    b.rename(a)
    tmp.rename(b)
    return m


def _outside(absolute):
    def forge(d, m):
        other = d.parent / "other"
        other.mkdir()
        shutil.copyfile(d / m["shards"][1]["file"], other / "x.h5")
        return _entry(1, "file", str(other / "x.h5") if absolute else "../other/x.h5")(d, m)
    return forge


def _shard_of(source_fixture, k):
    def forge(d, m, request):
        src = request.getfixturevalue(source_fixture)
        shutil.copyfile(src / shard_name(k), d / m["shards"][k]["file"])
        return m
    forge.needs_request = True
    return forge


COLLECTION_FORGERIES = {
    "a shard listed twice": (_listed_twice, "lists shard-00003.h5 twice"),
    "a shard copied in under the next name": (_copied_under_the_next_name, "holds episodes 3, the manifest lists episodes from 10"),
    "an entry removed, counts adjusted": (_removed(4), "lists shard-00005.h5 as shard 4"),
    "the last entry removed, counts adjusted": (_removed(N_SHARDS - 1, requested=False), "the collection asked for 240"),
    "the last entry removed, all counts adjusted": (_removed(N_SHARDS - 1), "holds shard-00009.h5, which its manifest.json does not list"),
    "the last shard removed, counts adjusted": (_removed_with_its_file, "lists 216 frames, the collection asked for 240"),
    "n_episodes wrong": (lambda d, m: counts(m, episodes=1), "says n_episodes=11, its shard list adds up to 10"),
    "n_shards wrong": (lambda d, m: counts(m, shards=-1), "says n_shards=9, its shard list adds up to 10"),
    "n_frames missing": (_without("n_frames"), "has n_frames=None, not a whole number"),
    "n_frames wrong": (lambda d, m: counts(m, frames=5, requested=False), "says n_frames=245"),
    "frames_requested missing": (_without("frames_requested"), "has frames_requested=None"),
    "a highway shard in an urban dataset": (_shard_of("highway", 1),
                                            "belongs to another dataset: it was collected in 'OCDrive-Highway-v0'"),
    "a shard of another seed": (_shard_of("other_seed", 1), "belongs to another dataset: its settings differ"),
    "a shard of other noise settings": (_shard_of("other_noise", 0), "belongs to another dataset: its settings differ"),
    "two entries swapped": (_swapped_entries, "lists shard-00003.h5 as shard 2"),
    "two shard files swapped": (_swapped_files, r"shard-00002\.h5 belongs to another dataset: it holds episodes 3"),
    "a file entry ../other/x.h5": (_outside(False), "file '../other/x.h5', not a shard name inside the dataset"),
    "a file entry with an absolute path": (_outside(True), "not a shard name inside the dataset"),
    "shards a string": (_set("shards", "abc"), "has 'shards' of type str, not a list"),
    "a shard entry a number": (_entry(0, "file", 7), r"shards\[0\] file 7, not a shard name"),
    "an entry not an object": (lambda d, m: {**m, "shards": [5] + m["shards"][1:]}, r"shards\[0\] = 5, not an object"),
    "frames a string": (_entry(2, "frames", "24"), r"shards\[2\] \(shard-00002.h5\) frames='24', not a whole number"),
    "episodes a bool": (_entry(2, "episodes", True), "episodes=True, not a whole number"),
    "first_episode negative": (_entry(0, "first_episode", -1), "first_episode=-1"),
    "complete a string": (_set("complete", "yes"), "has complete='yes', not true or false"),
    "n_frames a string": (_set("n_frames", "240"), "has n_frames='240', not a whole number"),
    "env_id unknown": (_set("env_id", "CarRacing-v3"), "has env_id='CarRacing-v3'"),
    "image_size a string": (_set("image_size", "32x48"), "has image_size='32x48', not"),
    "kind unknown": (_set("kind", "mystery"), "has kind='mystery', not one of collection, dagger"),
}


def forged_copy(source, tmp_path, forge, request):
    d = tmp_path / "forged"
    shutil.copytree(source, d)
    m = json.loads((d / "manifest.json").read_text())
    m = forge(d, m, request) if getattr(forge, "needs_request", False) else forge(d, m)
    (d / "manifest.json").write_text(json.dumps(m))
    return d


def assert_one_line_refusal(d, match):
    with pytest.raises(DatasetError) as err:
        open_dataset(d)
    msg = str(err.value)
    assert isinstance(err.value, OCDriveError) and "\n" not in msg and "Traceback" not in msg
    assert re.search(match, msg), msg


@pytest.mark.parametrize("case", list(COLLECTION_FORGERIES))
def test_a_forged_collection_manifest_is_refused_in_one_line(case, baseline, tmp_path, request):
    forge, match = COLLECTION_FORGERIES[case]
    d = forged_copy(baseline, tmp_path, forge, request)
    assert_one_line_refusal(d, match)


# ------------------------------------------------------------------------------ DAgger aggregates
@pytest.fixture(scope="module")
def aggregate(baseline, tmp_path_factory):
    """A DAgger aggregate as a run writes it: round 0 imported from the baseline, then cut to
    200 frames (one shard dropped, one rewritten under the next free name)."""
    from ocdrive_agents.dagger import DaggerConfig
    from ocdrive_agents.dagger.aggregate import Aggregate, clean, import_round0

    cfg = DaggerConfig(model="baseline", image_size=SIZE, frames_per_round=24, max_frames=200, episode_s=2.0,
                       workers=1, seed=1)
    out = tmp_path_factory.mktemp("faults-dagger")
    data_dir = out / "data"
    data_dir.mkdir()
    entries, source, stats = import_round0(cfg, out, data_dir, [baseline], [read_manifest(baseline)], progress=False)
    agg = Aggregate(source=source, next_shard=len(entries),
                    next_episode=max(e["first_episode"] + e["episodes"] for e in entries))
    agg.add_round(0, entries, stats, data_dir, cfg.max_frames, cfg.seed, started=time.perf_counter())
    write_manifest(data_dir, agg.manifest(cfg, cfg.command_line(out, baseline)))
    clean(data_dir)
    return data_dir


def test_a_dagger_aggregate_with_dropped_and_rewritten_shards_opens(aggregate, tmp_path):
    ds = open_dataset(aggregate)
    files = [e["file"] for e in ds.manifest["shards"]]
    assert len(ds) == 200 and ds.manifest["kind"] == "dagger"
    assert shard_name(N_SHARDS) in files and len(files) == N_SHARDS - 1       # cut and renamed, one dropped
    legacy = tmp_path / "legacy"                                              # written before "kind" existed
    shutil.copytree(aggregate, legacy)
    m = json.loads((legacy / "manifest.json").read_text())
    del m["kind"]
    (legacy / "manifest.json").write_text(json.dumps(m))
    assert len(open_dataset(legacy)) == 200


def _round_frames(m, frames):
    rounds = {**m["rounds"], "0": {**m["rounds"]["0"], "frames": m["rounds"]["0"]["frames"] + frames}}
    return {**m, "rounds": rounds}


DAGGER_FORGERIES = {
    "a shard listed twice": (lambda d, m: _round_frames(counts({**m, "shards": m["shards"] + [m["shards"][0]]},
                                                               m["shards"][0]["frames"], 1, 1), m["shards"][0]["frames"]),
                             "lists shard-00000.h5 twice"),
    "an entry removed, counts adjusted": (lambda d, m: counts({**m, "shards": m["shards"][1:]}, -m["shards"][0]["frames"], -1, -1),
                                          "lists 176 frames of round 0, its record says 240 collected and 40 dropped"),
    "two entries swapped": (_swapped_entries, "start at episode .*, before the end of the shards listed before it"),
    "two shard files swapped": (_swapped_files, "belongs to another aggregate: it holds episodes"),
    "a file entry ../other/x.h5": (_outside(False), "not a shard name inside the dataset"),
    "a shard of another env": (_shard_of("highway", 1), "collected in 'OCDrive-Highway-v0'"),
    "a round not recorded": (_entry(0, "round", 3), "in round 3: not a recorded round"),
    "next_shard below a shard's number": (_set("next_shard", 5), "has next_shard=5, expected a whole number >= 11"),
    "rounds missing": (_without("rounds"), "has rounds=None, not an object"),
}


@pytest.mark.parametrize("case", list(DAGGER_FORGERIES))
def test_a_forged_dagger_manifest_is_refused_in_one_line(case, aggregate, tmp_path, request):
    forge, match = DAGGER_FORGERIES[case]
    d = forged_copy(aggregate, tmp_path, forge, request)
    assert_one_line_refusal(d, match)

"""Issue 30 (items 3, 6, 7, 8, 9 and the replacement of a dataset): the Minari export, with real
processes, real disks and Minari's own loader. Every export holds exactly what its source holds
(an episode of one frame included), a full disk ends in one line with nothing left behind, two
exports into one root do not collide, a corrupt shard of a copy names the copy, a malformed id is
a usage error, and a dataset replaced with ``--overwrite`` is never deleted before the new one is
in place."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from ocdrive_agents.data.dataset import open_dataset
from ocdrive_agents.data.shards import shard_name
from ocdrive_agents.data.export import main as export_main

minari = pytest.importorskip("minari")

REPO = Path(__file__).resolve().parents[2]
FRAMES, EPISODE_S, SIZE = 121, 1.0, (96, 160)
"""10 episodes of 12 frames and one of 1 (the collector's last episode holds what is left), at the
env's image size: about 5.6 MB in Minari's uncompressed arrays."""
TMP_ROOT = ".ocdrive-export-tmp"


@pytest.fixture(scope="module")
def data(collect_urban) -> Path:
    out = collect_urban("minari-faults", FRAMES, 11, EPISODE_S, workers=1, image_size=SIZE)
    lengths = open_dataset(out).episodes["length"]
    assert len(lengths) == 11 and lengths[-1] == 1 and lengths.sum() == FRAMES
    return out


def _export(*args: str) -> list[str]:
    return [sys.executable, "-m", "ocdrive_agents.export", "--to", "minari", "--quiet", *args]


def _one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in err, err
    return lines[0]


def _load(root: Path, dataset_id: str, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return minari.load_dataset(dataset_id)


def _assert_holds(md, data: Path) -> None:
    """The Minari dataset ``md`` holds every episode and frame of ``data``, as recorded."""
    ds = open_dataset(data)
    assert md.total_episodes == len(ds.episodes) and md.total_steps == len(ds) - len(ds.episodes)
    for ep, row in zip(md.iterate_episodes(), ds.episodes):
        rows = ds.get(np.arange(row["start"], row["start"] + row["length"]))
        assert np.array_equal(ep.observations["image"], rows["image"])
        assert np.array_equal(ep.observations["boxes"], rows["gt_boxes"])
        assert np.array_equal(ep.actions, rows["label"][:-1]) and len(ep.rewards) == row["length"] - 1
        assert np.array_equal(ep.infos["executed_command"], rows["executed_command"])


def _left_behind(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if TMP_ROOT in str(p))


# ------------------------------------------------------------------------------ 6: an episode of one frame
def test_an_episode_of_one_frame_is_exported_as_an_episode_without_a_step(data, tmp_path, monkeypatch, capsys):
    root = tmp_path / "minari"
    assert export_main(["--to", "minari", "--data", str(data), "--dataset-id", "ocdrive/one-v0", "--root", str(root),
                        "-v"]) == 0
    md = _load(root, "ocdrive/one-v0", monkeypatch)
    _assert_holds(md, data)
    last = list(md.iterate_episodes())[-1]
    assert last.observations["image"].shape == (1, *SIZE, 3) and len(last.actions) == 0 and len(last) == 0
    assert f"({FRAMES} frames, 11 episodes, {FRAMES - 11} steps)" in capsys.readouterr().out
    assert _left_behind(root) == []


# ------------------------------------------------------------------------------ 3: a full disk
@pytest.fixture
def tiny_disk(tmp_path):
    """A 3 MB tmpfs (the issue's), unmounted afterwards; skipped where mounting is not allowed."""
    where = tmp_path / "tiny-disk"
    where.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(where)], capture_output=True,
                          text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a 3 MB tmpfs here (needs root and CAP_SYS_ADMIN): {done.stderr.strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", str(where)], check=True)


def test_an_export_onto_a_full_disk_is_one_line_and_leaves_nothing(data, tiny_disk):
    done = subprocess.run(_export("--data", str(data), "--dataset-id", "ocdrive/full-v0", "--root", str(tiny_disk)),
                          cwd=REPO, capture_output=True, text=True, timeout=120)
    assert done.returncode == 1, (done.returncode, done.stderr[-2000:])
    line = _one_line(done.stderr)
    assert "MB free" in line and "choose another --root" in line and "nothing was written" in line
    assert list(tiny_disk.iterdir()) == []


CRASH = textwrap.dedent("""
    import sys
    from pathlib import Path
    from ocdrive_agents.data import export
    from ocdrive_agents.data.dataset import open_dataset
    data, work = sys.argv[1], Path(sys.argv[2])
    ds = open_dataset(data)
    env = export._env(ds, "gt")
    try:
        export._in_child(lambda say: export._build(ds, env, "ocdrive/full-v0", "gt", work, say), work.parent)
    except export.ExportError as exc:
        print("error:", exc)
        raise SystemExit(1)
    print("written")
""")


def test_hdf5_crashing_on_a_full_disk_ends_the_export_with_one_error(data, tiny_disk):
    """Past the room check (a disk that fills while the export writes): HDF5 raises, or crashes
    with SIGSEGV (where the disk fills decides which), in the process that writes; the export
    itself stays alive and says so in one line."""
    work = tiny_disk / "work"
    work.mkdir()
    done = subprocess.run([sys.executable, "-c", CRASH, str(data), str(work)], cwd=REPO, capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 1, (done.returncode, done.stdout, done.stderr[-2000:])
    said = done.stdout.strip().splitlines()
    assert len(said) == 1 and said[0].startswith("error: ") and said[0].endswith("nothing was written"), said
    assert "was killed by SIGSEGV" in said[0] or "writing the Minari dataset failed" in said[0]
    assert "Traceback" not in done.stderr and "No space left" not in done.stderr    # HDF5's noise stays in the child


# ------------------------------------------------------------------------------ 7: two exports into one root
def _stop_while_writing(proc: subprocess.Popen, root: Path) -> None:
    """SIGSTOP ``proc``'s process group as soon as it writes its HDF5 file."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < 60:
        tmp = root / TMP_ROOT
        if tmp.exists() and any(tmp.rglob("main_data.hdf5")):
            os.killpg(proc.pid, signal.SIGSTOP)
            return
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.002)
    raise AssertionError("the export never started writing")


def test_two_exports_into_one_root_at_once_both_succeed_and_one_id_has_one_writer(data, tmp_path, monkeypatch,
                                                                                   capsys):
    root = tmp_path / "minari"
    first = subprocess.Popen(_export("--data", str(data), "--dataset-id", "ocdrive/first-v0", "--root", str(root)),
                             cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             start_new_session=True)
    try:
        _stop_while_writing(first, root)              # the first export is half-way through its file
        assert not (root / "ocdrive" / "first-v0").exists()
        other_id = export_main(["--to", "minari", "--data", str(data), "--dataset-id", "ocdrive/second-v0",
                                "--root", str(root), "--quiet"])
        capsys.readouterr()
        same_id = export_main(["--to", "minari", "--data", str(data), "--dataset-id", "ocdrive/first-v0",
                               "--root", str(root), "--quiet", "--overwrite"])
        same_err = capsys.readouterr().err
    finally:
        os.killpg(first.pid, signal.SIGCONT)
        out, err = first.communicate(timeout=120)
    assert first.returncode == 0, err                # the other id's export did not take its folder
    assert other_id == 0
    assert same_id == 1                              # one id has one writer
    line = _one_line(same_err)
    assert "another export of ocdrive/first-v0" in line and "is running" in line
    for dataset_id in ("ocdrive/first-v0", "ocdrive/second-v0"):
        _assert_holds(_load(root, dataset_id, monkeypatch), data)
    assert sorted(p.name for p in root.iterdir()) == ["ocdrive"] and _left_behind(root) == []


# ------------------------------------------------------------------------------ 8: the hint of a copy
def test_a_corrupt_shard_of_a_copied_dataset_names_the_copy_in_its_hint(data, tmp_path, capsys):
    copy = tmp_path / "copied"
    shutil.copytree(data, copy)
    shard = copy / shard_name(3)
    shard.write_bytes(shard.read_bytes()[: shard.stat().st_size // 2])
    assert export_main(["--to", "minari", "--data", str(copy), "--dataset-id", "ocdrive/copy-v0",
                        "--root", str(tmp_path / "minari"), "--quiet"]) == 1
    line = _one_line(capsys.readouterr().err)
    assert str(shard) in line and f"--out {copy} --resume" in line and str(data) not in line
    assert not (tmp_path / "minari" / "ocdrive").exists()


# ------------------------------------------------------------------------------ 9: malformed ids
@pytest.mark.parametrize("dataset_id", ["ocdrive/u.e-v0", "foo", "a/x-v0", "ocdrive/x", "ocdrive//x-v0", "ocdrive/-v0"])
def test_a_malformed_dataset_id_is_a_usage_error_in_one_line(dataset_id, data, tmp_path, capsys):
    assert export_main(["--to", "minari", "--data", str(data), "--dataset-id", dataset_id,
                        "--root", str(tmp_path), "--quiet"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert repr(dataset_id) in line and "ocdrive/urban-expert-v0" in line
    assert list(tmp_path.iterdir()) == []


def test_a_relative_root_is_the_folder_it_names(data, tmp_path, monkeypatch):
    """Minari joined a relative ``MINARI_DATASETS_PATH`` to itself (``rel/.../rel/...``: no such file)."""
    monkeypatch.chdir(tmp_path)
    assert export_main(["--to", "minari", "--data", str(data), "--dataset-id", "ocdrive/rel-v0", "--root", "rel",
                        "--quiet"]) == 0
    _assert_holds(_load(tmp_path / "rel", "ocdrive/rel-v0", monkeypatch), data)


# ------------------------------------------------------------------------------ replacing a dataset
def test_a_replacement_cut_between_its_two_renames_puts_the_old_dataset_back(data, tmp_path, monkeypatch, capsys):
    """``--overwrite`` renames the old dataset aside into the export's temporary folder, moves the
    new one in, then deletes the old one. A kill between the two renames leaves this state (made
    here by hand: the window is two system calls wide); the next export of the id puts the old
    dataset back before anything else."""
    root = tmp_path / "minari"
    args = ["--to", "minari", "--data", str(data), "--dataset-id", "ocdrive/old-v0", "--root", str(root), "--quiet"]
    assert export_main(args) == 0
    final = root / "ocdrive" / "old-v0"
    aside = root / TMP_ROOT / "ocdrive+old-v0" / ".replaced"
    aside.parent.mkdir(parents=True)
    os.replace(final, aside)                        # killed here
    assert export_main(args) == 1                    # the old dataset is back, so it exists already
    assert "exists already; pass --overwrite" in _one_line(capsys.readouterr().err)
    _assert_holds(_load(root, "ocdrive/old-v0", monkeypatch), data)
    assert _left_behind(root) == []
    assert export_main(args + ["--overwrite"]) == 0
    _assert_holds(_load(root, "ocdrive/old-v0", monkeypatch), data)
    assert _left_behind(root) == []


def test_replace_directory_never_deletes_the_old_directory_first(tmp_path):
    from ocdrive_agents.files import recover_directory, replace_directory

    final, aside = tmp_path / "final", tmp_path / "work" / "aside"
    final.mkdir()
    (final / "old.txt").write_text("old")
    with pytest.raises(FileNotFoundError):
        replace_directory(tmp_path / "missing", final, aside)       # the new one cannot go in
    assert (final / "old.txt").read_text() == "old" and not aside.exists()
    new = tmp_path / "new"
    new.mkdir()
    (new / "new.txt").write_text("new")
    replace_directory(new, final, aside)
    assert [p.name for p in final.iterdir()] == ["new.txt"] and not new.exists() and not aside.exists()
    aside.mkdir(parents=True)                       # a kill while deleting the old one
    assert recover_directory(final, aside) == "removed" and not aside.exists() and (final / "new.txt").exists()

"""The run directory ``--out`` of a training run: what train writes there, when a directory is
one of its runs, what ``--overwrite`` deletes, and the lock that keeps a second writer out.

Train writes only these (:data:`RUN_FILES`), and their temporary ``<name>.tmp`` files:

* ``train.json`` (the summary of a finished run), ``config.json`` and ``model.safetensors``
  (the checkpoint of the last finished epoch);
* ``metrics.csv`` and ``tb/`` (the logs), ``resume/`` (the resume state);
* ``train.lock`` (held while a run writes there).

A directory is a *training run* when it holds at least one of ``train.json``, a ``config.json``
of an OCDrive checkpoint (format ``ocdrive-policy``), ``resume/``, or a ``metrics.csv`` that is
empty or starts with train's header, or when all it holds are train's ``.tmp`` files (a run
killed while it wrote its first file, before any of those existed). A new run needs an empty
(or missing) ``--out``; ``--resume`` and ``--overwrite`` need a training run. ``--overwrite``
deletes the files above (``tb/`` and ``resume/`` whole) and nothing else: any other file (yours,
a dataset, an evaluation) is kept and named. A directory that is not a training run is refused
in one line, touching nothing.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any, Callable

from ocdrive_agents.files import TMP_SUFFIX, lock_directory, unlock_directory
from ocdrive_agents.policies import CHECKPOINT_FORMAT, CONFIG_FILE, WEIGHTS_FILE
from ocdrive_agents.training.config import TrainError
from ocdrive_agents.training.log import HEADER, METRICS_FILE, TENSORBOARD_DIR
from ocdrive_agents.training.resume import RESUME_DIR

SUMMARY_FILE = "train.json"
LOCK_FILE = "train.lock"
RUN_FILES = (SUMMARY_FILE, CONFIG_FILE, WEIGHTS_FILE, METRICS_FILE, TENSORBOARD_DIR, RESUME_DIR, LOCK_FILE)
"""Everything train writes in ``--out`` (besides the ``.tmp`` files of its atomic writes)."""
MARKERS = (SUMMARY_FILE, CONFIG_FILE, RESUME_DIR, METRICS_FILE)
"""What makes a directory a training run (each checked as :func:`is_training_run` says)."""


def is_run_file(name: str) -> bool:
    """Whether ``name`` (an entry of ``--out``) is one train writes."""
    return name in RUN_FILES or (name.endswith(TMP_SUFFIX) and name[: -len(TMP_SUFFIX)] in RUN_FILES)


def _is_checkpoint_config(path: Path) -> bool:
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError):
        return False
    return isinstance(doc, dict) and doc.get("format") == CHECKPOINT_FORMAT


def _is_metrics(path: Path) -> bool:
    try:
        with open(path, newline="") as fh:
            first = fh.readline()
    except (OSError, UnicodeDecodeError):
        return False
    return first.rstrip("\r\n") in ("", HEADER)


def _only_run_tmp_files(out: Path) -> bool:
    """Whether ``out`` holds train's ``<name>.tmp`` files and nothing else (but a lock): a run
    killed while it wrote its first file (``metrics.csv.tmp``, before its rename)."""
    contents = _contents(out)
    return bool(contents) and all(p.is_file() and p.name.endswith(TMP_SUFFIX) and is_run_file(p.name)
                                  for p in contents)


def is_training_run(out: Path) -> bool:
    """Whether the directory ``out`` is a training run (see the module docstring)."""
    return ((out / SUMMARY_FILE).is_file() or (out / RESUME_DIR).is_dir()
            or ((out / CONFIG_FILE).is_file() and _is_checkpoint_config(out / CONFIG_FILE))
            or ((out / METRICS_FILE).is_file() and _is_metrics(out / METRICS_FILE))
            or _only_run_tmp_files(out))


def _contents(out: Path) -> list[Path]:
    """What ``out`` holds, less a lock file (a run killed with ``kill -9`` leaves one)."""
    return sorted(p for p in out.iterdir() if p.name != LOCK_FILE) if out.is_dir() else []


def _examples(paths: list[Path]) -> str:
    names = [p.name + ("/" if p.is_dir() else "") for p in paths[:3]]
    return ", ".join(names) + (f" and {len(paths) - 3} more" if len(paths) > 3 else "")


def check_out(out: Path, resume: bool, overwrite: bool) -> list[Path]:
    """Refuse (one :class:`TrainError` line, nothing touched) an ``out`` this run may not write
    in; returns what ``out`` holds (less a lock file)."""
    if resume and overwrite:
        raise TrainError("--resume and --overwrite exclude each other; choose one")
    if out.exists() and not out.is_dir():
        raise TrainError(f"--out {out} exists and is not a directory; choose a directory path")
    existing = _contents(out)
    if not existing:
        if resume:
            raise TrainError(f"nothing to resume in {out}; run without --resume to start")
        return existing
    run = is_training_run(out)
    if not run:
        what = ("--overwrite: refusing to delete anything in" if overwrite else
                "cannot --resume" if resume else "--out")
        raise TrainError(f"{what} {out}: it holds files that are not a training run ({_examples(existing)}); a run "
                         f"holds {SUMMARY_FILE}, {CONFIG_FILE}, {RESUME_DIR}/ or {METRICS_FILE}; choose another --out")
    if not (resume or overwrite):
        raise TrainError(f"--out {out} already holds a run; pass --resume to continue it, --overwrite to "
                         "replace it, or choose another --out")
    return existing


def make_out(out: Path) -> None:
    """Create ``out`` (and its parents), or :class:`TrainError` in one line."""
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise TrainError(f"cannot create --out {out}: {exc.strerror or exc}; check the path and its "
                         "permissions") from None


def lock_run(out: Path) -> Any:
    """Hold ``out``'s lock (:func:`ocdrive_agents.files.lock_directory`) for :func:`unlock_run`;
    a second run into the same ``out`` gets one :class:`TrainError` line."""
    return lock_directory(out / LOCK_FILE, f"another train run is writing in {out} (it holds {out / LOCK_FILE}); "
                          "wait for it to finish or choose another --out", TrainError)


def unlock_run(out: Path, fd: Any) -> None:
    unlock_directory(out / LOCK_FILE, fd)


def remove_run(out: Path, existing: list[Path], echo: Callable[[str], Any]) -> None:
    """``--overwrite``: delete train's files in ``out`` (:data:`RUN_FILES`, not the lock held
    now), keep everything else and say so. The :data:`MARKERS` go last, so a run cut off while
    being deleted is still one (and ``--overwrite`` can finish the job)."""
    kept = []
    for p in sorted(existing, key=lambda p: (p.name in MARKERS, p.name)):
        if not is_run_file(p.name):
            kept.append(p)
        elif p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()
    note = f" (kept what train does not write: {_examples(kept)})" if kept else ""
    echo(f"--overwrite: removed the old run in {out}{note}")


__all__ = ["SUMMARY_FILE", "LOCK_FILE", "RUN_FILES", "MARKERS", "is_run_file", "is_training_run", "check_out", "make_out",
           "lock_run", "unlock_run", "remove_run"]

"""What two runs of the same seeded command must share, whatever backend ran their tasks.

:func:`differences` walks two output folders (a study's work folder, a DAgger run, an evaluation)
and lists every way they differ that is not a timing, a path or the command line:

* the same files (but for logs and TensorBoard event files, whose names hold a time and a pid);
* every JSON file the same once the fields of :data:`UNEQUAL_KEYS` are left out and the root
  folder's path is written ``<root>`` (a study's ``study.json`` is its settings and tasks);
* every dataset (a folder with a ``manifest.json`` and shards) the same arrays, byte for byte;
* every model's weights (``model.safetensors``) the same bytes; a resume state the same tensors;
* every CSV file the same but for its timing columns; any other file the same text (paths
  written ``<root>``), a Markdown report but for its timing sections (:data:`TIMED_SECTIONS`)
  and the commit it names.

Figures, videos and HTML pages are only required to exist in both. ``python -m experiments.ray_cluster``
and the Ray tests use it to hold the Ray backend to the local one.
"""

from __future__ import annotations

import csv
import io
import json
import re
from pathlib import Path

UNEQUAL_KEYS = frozenset({
    "wall_s", "frames_per_s",              # a rollout's timing (ocdrive_agents.evaluation.records.TIMING_KEYS)
    "seconds_source", "collect_s", "train_s", "eval_s",   # DAgger's and collection's timings
    "stage_wall_s", "estimate_s", "time_s", "elapsed_s", "started", "finished", "last_run",
    "command_line", "command",             # names the backend flags and the output folder (command: its old name)
    "workers",                             # how many processes or tasks in flight (the results do not depend on it)
    "commit",                              # the checkout's commit a report names (others may commit meanwhile)
})
"""JSON fields that say when, how long, or by which command line: left out of the comparison, as
every field whose name ends in ``seconds`` or ``frames_per_s``."""


def _unequal(key: str) -> bool:
    return key in UNEQUAL_KEYS or key.endswith(("seconds", "frames_per_s"))

TIMING_COLUMNS = frozenset({"wall_s", "seconds", "time_s", "frames_per_s", "elapsed_s", "s"})
"""CSV columns left out (how long an epoch or a round took)."""

TIMED_SECTIONS = ("## Where the time went",)
"""Sections of a Markdown report that are timings (from their heading to the next one of its level)."""

SKIPPED_SUFFIXES = (".log", ".png", ".mp4", ".gif", ".html", ".jpg", ".webp", ".lock")
"""Files only required to exist in both folders."""


def _listing(root: Path) -> set[str]:
    names = set()
    for p in root.rglob("*"):
        if not p.is_file() or p.name.startswith("events.out.tfevents") or p.suffix == ".log":
            continue
        names.add(str(p.relative_to(root)))
    return names


def _normalised(value, roots: tuple[str, ...]):
    if isinstance(value, dict):
        return {k: _normalised(v, roots) for k, v in value.items() if not _unequal(k)}
    if isinstance(value, list):
        return [_normalised(v, roots) for v in value]
    if isinstance(value, str):
        for root in roots:
            value = value.replace(root, "<root>")
        return value
    return value


def _roots(root: Path) -> tuple[str, ...]:
    """The ways a folder's path is written in its files (absolute, resolved), longest first."""
    return tuple(sorted({str(root.absolute()), str(root.resolve())}, key=len, reverse=True))


def _json_diff(a, b, where: str, out: list[str]) -> None:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                out.append(f"{where}/{k}: only in {'the second' if k in b else 'the first'}")
            else:
                _json_diff(a[k], b[k], f"{where}/{k}", out)
    elif isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for i, (x, y) in enumerate(zip(a, b)):
            _json_diff(x, y, f"{where}[{i}]", out)
    elif a != b or type(a) is not type(b):
        out.append(f"{where}: {a!r:.80} != {b!r:.80}")


def _csv_rows(path: Path, roots: tuple[str, ...]) -> list[dict]:
    rows = list(csv.DictReader(io.StringIO(path.read_text())))
    return [{k: _normalised(v, roots) for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows]


_COMMIT = re.compile(r"\bCommit [0-9a-f]{7,40}(\+changes)?")


def _untimed_markdown(text: str) -> str:
    """``text`` without its :data:`TIMED_SECTIONS` and the commit it names."""
    out, skipping = [], None
    for line in _COMMIT.sub("Commit <commit>", text).splitlines():
        if skipping is not None and line.startswith("#") and len(line) - len(line.lstrip("#")) <= skipping:
            skipping = None
        if skipping is None and line.strip() in TIMED_SECTIONS:
            skipping = len(line) - len(line.lstrip("#"))
        if skipping is None:
            out.append(line)
    return "\n".join(out)


def dataset_arrays(folder: Path) -> dict[str, bytes]:
    """Every field of the dataset in ``folder``, all frames, as bytes (compare two byte for byte)."""
    import numpy as np

    from ocdrive_agents.data.dataset import open_dataset

    ds = open_dataset(folder)
    try:
        return {k: np.ascontiguousarray(v).tobytes() for k, v in ds.get(np.arange(len(ds))).items()}
    finally:
        ds.close()


def _tensors(path: Path) -> dict[str, bytes]:
    from safetensors.numpy import load_file

    return {k: v.tobytes() for k, v in load_file(str(path)).items()}


def differences(first: Path, second: Path, limit: int = 20, also: tuple[tuple[Path, Path], ...] = ()) -> list[str]:
    """How the folders ``first`` and ``second`` differ beyond timings, paths and command lines
    (empty: the same results). At most ``limit`` lines. ``also``: further pairs of folders whose
    paths their files may name (a study's work folders when comparing its ``--out`` folders)."""
    first, second = Path(first), Path(second)
    out: list[str] = []
    a_files, b_files = _listing(first), _listing(second)
    out += [f"{n}: only in {first}" for n in sorted(a_files - b_files)]
    out += [f"{n}: only in {second}" for n in sorted(b_files - a_files)]
    ra, rb = _roots(first), _roots(second)
    for x, y in also:
        ra, rb = ra + _roots(Path(x)), rb + _roots(Path(y))
    ra, rb = (tuple(sorted(r, key=len, reverse=True)) for r in (ra, rb))     # the longest path first
    for name in sorted(a_files & b_files):
        pa, pb = first / name, second / name
        if name.endswith(SKIPPED_SUFFIXES) or name.endswith(".h5"):
            continue
        if name.endswith(".json"):
            _json_diff(_normalised(json.loads(pa.read_text()), ra), _normalised(json.loads(pb.read_text()), rb),
                       name, out)
            if pa.name == "manifest.json" and any(pa.parent.glob("*.h5")):
                got, want = dataset_arrays(pa.parent), dataset_arrays(pb.parent)
                out += [f"{pa.parent.relative_to(first)}: column {k} differs" for k in sorted(want)
                        if got.get(k) != want[k]]
        elif name.endswith(".safetensors"):
            if pa.parent.name == "resume":          # its metadata names the data's folder
                if _tensors(pa) != _tensors(pb):
                    out.append(f"{name}: other tensors")
            elif pa.read_bytes() != pb.read_bytes():
                out.append(f"{name}: other bytes")
        elif name.endswith(".csv"):
            if _csv_rows(pa, ra) != _csv_rows(pb, rb):
                out.append(f"{name}: other rows")
        elif pa.read_bytes() != pb.read_bytes():
            ta, tb = (_normalised(p.read_text(errors="replace"), r) for p, r in ((pa, ra), (pb, rb)))
            if name.endswith(".md"):
                ta, tb = _untimed_markdown(ta), _untimed_markdown(tb)
            if ta != tb:
                out.append(f"{name}: other text")
        if len(out) >= limit:
            break
    return out[:limit]


__all__ = ["UNEQUAL_KEYS", "differences", "dataset_arrays"]

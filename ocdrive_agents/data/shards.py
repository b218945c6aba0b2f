"""HDF5 shards of a dataset: writing them, checking their headers, and rewriting them.

A shard holds, under ``frames/``, one resizable chunked dataset per frame field (the fields of
:data:`ocdrive_agents.data.episodes.FRAME_FIELDS`, plus the per-frame columns of
:data:`EXTRA_FIELDS`, plus any columns added later with :func:`add_columns`), under
``episodes/`` one column per episode attribute (:data:`EPISODE_COLUMNS`; ``start`` is the
episode's first row in the shard), and the root attributes ``schema_version``, ``n_frames``,
``n_episodes`` and, written last, ``complete=True``. A shard is written to ``<name>.tmp`` and
renamed to ``<name>`` only once complete, so a file with the final name is never a partial one.

Images are chunked one frame per chunk with gzip level 1 (see :data:`IMAGE_COMPRESSION`); the
small fields are chunked by up to 1024 frames with shuffle + gzip level 4.

Every stored array is checksummed, so damage is an error, never silently wrong data: each chunk
of a ``frames/`` field carries a Fletcher-32 checksum (HDF5 checks it on every read), and each
``episodes/`` column a SHA-256 of its values in its :data:`CHECKSUM_ATTR` attribute (checked by
:func:`check_shard`, whenever a shard is opened; shards written before it existed have none and
still open). :func:`check_shard` reads the header and the episodes table (cheap: what opening a
dataset does); :func:`verify_shard` also reads every chunk of every field (what a resumed
collection does with the shards it keeps).

Every HDF5 write of the package is here: :class:`ShardWriter` (new shards), :func:`add_columns`
(per-frame columns added in place), :func:`copy_shard` (a copy with added columns) and
:func:`rewrite_shard` (a shard cut down to some episodes, or their first frames). The manifest
and the reader are in :mod:`ocdrive_agents.data.dataset`.
"""

from __future__ import annotations

import contextlib
import errno
import gc
import hashlib
import json
import os
import re
import shutil
import sys
from pathlib import Path
from typing import Iterator, Mapping

import h5py
import numpy as np

from ocdrive_env.errors import OCDriveError

from ocdrive_agents import files
from ocdrive_agents.files import TMP_SUFFIX

SCHEMA_VERSION = 1
"""Version of the on-disk layout of shards and manifests (both carry it)."""

SHARD_PATTERN = re.compile(r"^shard-\d{5}\.h5$")

#: per-frame columns the writer adds to the episode's own fields
EXTRA_FIELDS: dict[str, str] = {
    "episode": "int32",            # global episode index
    "frame_in_episode": "int32",
    "location_seed": "int64",
    "time_of_day_h": "float32",
}

#: per-episode columns of a shard's ``episodes/`` group (``start``: first row in the shard)
EPISODE_COLUMNS: dict[str, object] = {
    "index": np.int64, "start": np.int64, "length": np.int64, "seed": np.int64,
    "location": str, "location_seed": np.int64, "time_of_day_h": np.float64, "driver": str,
}

#: compression of image-like fields (>= 4 KiB per frame), chunked one frame per chunk. Measured on
#: 900 rendered 96x160 frames (urban + highway, median of 5): gzip-1 writes 0.23 ms/frame, reads
#: a random frame in 0.11 ms and stores 5.3 kB/frame; LZF writes 0.24 ms/frame, reads in 0.17 ms
#: and stores 6.7 kB/frame (raw: 46.1 kB). The flat-shaded frames suit deflate; gzip is also
#: readable by any HDF5 tool, LZF only through h5py.
IMAGE_COMPRESSION: tuple[str, object] = ("gzip", 1)
SMALL_COMPRESSION: tuple[str, object] = ("gzip", 4)
LARGE_FIELD_BYTES = 4096
SMALL_CHUNK_FRAMES = 1024
SMALL_CHUNK_MAX_BYTES = 1 << 20

#: root attributes that every shard writer sets itself (not copied when a shard is rewritten)
_OWN_ATTRS = ("schema_version", "complete", "n_frames", "n_episodes")

CHECKSUM_ATTR = "sha256"
"""Attribute of each ``episodes/`` column: the SHA-256 (hex) of its values (:func:`column_digest`)."""

VERIFY_BLOCK_BYTES = 8 << 20
""":func:`verify_shard` reads a field this many bytes at a time (whole chunks)."""


class DatasetError(OCDriveError):
    """A dataset on disk (or a request for one) is unusable: one line saying what and what to do."""


def shard_name(k: int) -> str:
    """File name of shard ``k``."""
    return f"shard-{k:05d}.h5"


def _storage(dtype: np.dtype, shape: tuple, image_compression: tuple[str, object]) -> dict:
    """How a field of per-frame ``shape`` and ``dtype`` is stored: ``chunks`` (frames first),
    ``compression``, ``compression_opts`` and ``shuffle`` for ``h5py.Group.create_dataset``.
    Image-like fields (>= :data:`LARGE_FIELD_BYTES` a frame) get one frame per chunk and
    ``image_compression``; small ones up to :data:`SMALL_CHUNK_FRAMES` frames a chunk, shuffled
    and :data:`SMALL_COMPRESSION`."""
    row_bytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    if row_bytes >= LARGE_FIELD_BYTES:
        compression, opts = image_compression
        return {"chunks": (1,) + tuple(shape), "compression": compression, "compression_opts": opts, "shuffle": False}
    rows = max(1, min(SMALL_CHUNK_FRAMES, SMALL_CHUNK_MAX_BYTES // max(row_bytes, 1)))
    compression, opts = SMALL_COMPRESSION
    return {"chunks": (rows,) + tuple(shape), "compression": compression, "compression_opts": opts,
            "shuffle": dtype.itemsize > 1}


def _text(value) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


def _plain(value):
    """A root attribute as plain Python (str, int, float, bool or a list of them)."""
    if isinstance(value, bytes):
        return value.decode()
    if isinstance(value, np.ndarray):
        return [_plain(v) for v in value.tolist()]
    if isinstance(value, np.generic):
        return value.item()
    return value


def _reason(exc: Exception) -> str:
    return str(exc).splitlines()[0] if str(exc) else type(exc).__name__


_HDF5_OS_ERROR = re.compile(r"errno = (\d+), error message = '([^']*)'")


def _write_failure(path: Path, exc: BaseException, doing: str = "write",
                   fix: str = "check the disk and the folder") -> DatasetError:
    """One line for an HDF5 write that failed (a full disk, an I/O error): what the system said,
    and what to do (HDF5's own message spans lines and names its buffers)."""
    code = exc.errno if isinstance(exc, OSError) and exc.errno else None
    found = _HDF5_OS_ERROR.search(str(exc))
    if found:
        code, why = int(found.group(1)), found.group(2)
    else:
        why = os.strerror(code) if code else _reason(exc)
    if code == errno.ENOSPC:
        fix = "free some space or choose another folder"
    return DatasetError(f"cannot {doing} shard {path}: {why}; {fix}")


@contextlib.contextmanager
def _hdf5_teardown_errors(failures: list) -> Iterator[None]:
    """Collect into ``failures``, instead of printing them, the errors h5py reports while it
    frees an object: a dataset handle that is let go flushes its chunks, and when that write
    fails (a full disk) h5py cannot raise it; it prints it twice (a traceback through
    ``sys.excepthook``, then ``Exception ignored`` through ``sys.unraisablehook``), dozens of
    times for one full disk. Other reports pass through."""
    hook, unraisable_hook = sys.excepthook, sys.unraisablehook

    def excepthook(kind, value, tb):
        if tb is not None and "h5py" in tb.tb_frame.f_code.co_filename:
            failures.append(value)
        else:
            hook(kind, value, tb)

    def unraisablehook(unraisable):
        if str(getattr(unraisable, "object", "")).startswith("h5py."):
            failures.append(unraisable.exc_value)
        else:
            unraisable_hook(unraisable)

    sys.excepthook, sys.unraisablehook = excepthook, unraisablehook
    try:
        yield
    finally:
        sys.excepthook, sys.unraisablehook = hook, unraisable_hook


def column_digest(name: str, values, kind) -> str:
    """SHA-256 (hex) of the ``episodes/`` column ``name``: its values as ``kind`` (a numpy scalar
    type, stored little-endian, or ``str``, stored as a JSON list), prefixed by its name."""
    h = hashlib.sha256(f"{name}\n".encode())
    if kind is str:
        h.update(json.dumps([_text(v) for v in values]).encode("utf-8"))
    else:
        h.update(np.asarray(values, dtype=np.dtype(kind).newbyteorder("<")).tobytes())
    return h.hexdigest()


# ---------------------------------------------------------------------------------------- writing
class ShardWriter:
    """Write episodes into one HDF5 shard.

    The file is written at ``path + ".tmp"`` and renamed to ``path`` by :meth:`close` (or on
    leaving a ``with`` block normally). Leaving the block by an exception closes the ``.tmp``
    file without marking it complete and leaves it there; :meth:`abort` does the same
    explicitly (and removes it with ``remove=True``). A write that fails (a full disk, an I/O
    error) deletes the ``.tmp`` file and raises :class:`DatasetError`, in one line and once
    (:func:`_hdf5_teardown_errors`).

    Args:
        path: final file name of the shard.
        attrs: extra root attributes (JSON-able scalars or strings), e.g. the env id.
        image_compression: ``("gzip", level)`` (default level 1) or ``("lzf", None)`` for image-like fields.
    """

    def __init__(self, path: str | os.PathLike, attrs: Mapping | None = None,
                 image_compression: tuple[str, object] = IMAGE_COMPRESSION) -> None:
        self.path = Path(path)
        self.tmp_path = Path(str(self.path) + TMP_SUFFIX)
        self.image_compression = image_compression
        self.n_frames = 0
        self.n_episodes = 0
        self._episodes: dict[str, list] = {name: [] for name in EPISODE_COLUMNS}
        self._layout: dict[str, tuple[np.dtype, tuple]] | None = None
        self._buffers: dict[str, list[np.ndarray]] = {}
        self._closed = False
        try:
            self.tmp_path.parent.mkdir(parents=True, exist_ok=True)
            self._file = h5py.File(self.tmp_path, "w", rdcc_nbytes=4 << 20, locking=False)
        except OSError as exc:
            self.tmp_path.unlink(missing_ok=True)
            raise _write_failure(self.tmp_path, exc, "create", "check the directory exists and is writable") from None
        self._writing(self._start, attrs or {})

    def _start(self, attrs: Mapping) -> None:
        self._file.attrs["schema_version"] = SCHEMA_VERSION
        self._file.attrs["complete"] = False
        for key, value in attrs.items():
            self._file.attrs[key] = value
        self._frames = self._file.create_group("frames")

    def _writing(self, write, *args) -> None:
        """``write(*args)``, HDF5 writes: if one fails, raised or reported by h5py as it let a
        handle go (:func:`_hdf5_teardown_errors`), the ``.tmp`` file is deleted and the failure
        raised in one line. (The handles a call opens are let go inside it, as it returns.)"""
        failures: list = []
        try:
            with _hdf5_teardown_errors(failures):
                write(*args)
        except (OSError, RuntimeError) as exc:
            failures.insert(0, exc)
        if failures:
            error = _write_failure(self.path, failures[0])
            self._discard(failures)
            raise error

    def _discard(self, failures: list) -> None:
        """Close and delete the ``.tmp`` file of a failed write (what closing reports is dropped).
        Every HDF5 handle goes first (``failures``' frames hold some): freed after a failed close
        of the file, one can crash h5py."""
        self._closed = True
        with _hdf5_teardown_errors([]):
            for failure in failures:
                failure.__traceback__ = None
            del failures[:]
            self._frames = None
            gc.collect()
            with contextlib.suppress(Exception):
                self._file.close()
        self.tmp_path.unlink(missing_ok=True)

    # -- layout
    def _create(self, frames: Mapping[str, np.ndarray]) -> None:
        layout = {}
        for name, arr in frames.items():
            arr = np.asarray(arr)
            layout[name] = (arr.dtype, arr.shape[1:])
        for name, dtype in EXTRA_FIELDS.items():
            if name in layout:
                raise DatasetError(f"episode field {name!r} clashes with a column the writer adds; rename it")
            layout[name] = (np.dtype(dtype), ())
        for name, (dtype, shape) in layout.items():
            storage = _storage(dtype, shape, self.image_compression)
            self._frames.create_dataset(name, shape=(0,) + shape, maxshape=(None,) + shape, dtype=dtype,
                                        fletcher32=True, **storage)
            if storage["chunks"][0] > 1:
                self._buffers[name] = []
        self._layout = layout

    def _flush(self, name: str, final: bool) -> None:
        """Write the buffered rows of a small field in whole chunks (all of them when ``final``):
        a compressed chunk written once is never rewritten, so the file has no dead space."""
        parts = self._buffers[name]
        if not parts:
            return
        ds = self._frames[name]
        rows = ds.chunks[0]
        buffered = sum(len(p) for p in parts)
        n = buffered if final else (buffered // rows) * rows
        if n == 0:
            return
        data = np.concatenate(parts) if len(parts) > 1 else parts[0]
        at = ds.shape[0]
        ds.resize(at + n, axis=0)
        ds[at:at + n] = data[:n]
        self._buffers[name] = [data[n:]] if n < buffered else []

    def _append(self, columns: Mapping[str, np.ndarray], start: int, T: int) -> None:
        for name, arr in columns.items():
            if name in self._buffers:
                self._buffers[name].append(arr)
                self._flush(name, final=False)
            else:
                ds = self._frames[name]
                ds.resize(start + T, axis=0)
                if T:
                    ds[start:start + T] = arr

    def write(self, episode) -> None:
        """Append one episode: an :class:`ocdrive_agents.episodes.Episode` (or anything with
        ``frames``, a dict of equal-length arrays, and ``attrs`` with ``index``, ``seed``,
        ``location``, ``location_seed``, ``time_of_day_h`` and ``driver``)."""
        if self._closed:
            raise DatasetError(f"shard {self.path} is already closed; open a new ShardWriter")
        frames, attrs = episode.frames, episode.attrs
        lengths = {name: len(arr) for name, arr in frames.items()}
        if len(set(lengths.values())) != 1:
            raise DatasetError(f"episode {attrs.get('index')} has fields of different lengths {lengths}; "
                               "every field needs one row per frame")
        T = next(iter(lengths.values()))
        if self._layout is None:
            self._writing(self._create, frames)
        own = {k for k in self._layout if k not in EXTRA_FIELDS}
        if set(frames) != own:
            raise DatasetError(f"episode {attrs.get('index')} has fields {sorted(frames)}, the shard has "
                               f"{sorted(own)}; all episodes of a shard need the same fields")
        columns = dict(frames)
        columns["episode"] = np.full(T, int(attrs["index"]), np.int32)
        columns["frame_in_episode"] = np.arange(T, dtype=np.int32)
        columns["location_seed"] = np.full(T, int(attrs["location_seed"]), np.int64)
        columns["time_of_day_h"] = np.full(T, float(attrs["time_of_day_h"]), np.float32)
        for name, arr in columns.items():
            dtype, shape = self._layout[name]
            arr = np.asarray(arr)
            if arr.shape[1:] != shape or arr.dtype != dtype:
                raise DatasetError(f"episode {attrs.get('index')} field {name!r} is {arr.dtype}{list(arr.shape[1:])}, "
                                   f"the shard has {dtype}{list(shape)}; all episodes need the same image size and fields")
        self._writing(self._append, columns, self.n_frames, T)
        start = self.n_frames
        row = {"index": int(attrs["index"]), "start": start, "length": T, "seed": int(attrs["seed"]),
               "location": str(attrs["location"]), "location_seed": int(attrs["location_seed"]),
               "time_of_day_h": float(attrs["time_of_day_h"]), "driver": str(attrs["driver"])}
        for name in EPISODE_COLUMNS:
            self._episodes[name].append(row[name])
        self.n_frames += T
        self.n_episodes += 1

    def close(self) -> Path:
        """Finish the shard: write the episodes table and counts, ``complete=True`` last, then
        rename ``.tmp`` to the final name. Returns the final path."""
        if self._closed:
            return self.path
        if self._layout is None:
            raise DatasetError(f"shard {self.path} has no episodes; write at least one before closing")
        self._writing(self._finish)
        os.replace(self.tmp_path, self.path)
        files.fsync_dir(self.path.parent)
        return self.path

    def _finish(self) -> None:
        f = self._file
        for name in self._buffers:
            self._flush(name, final=True)
        group = f.create_group("episodes")
        for name, kind in EPISODE_COLUMNS.items():
            values = self._episodes[name]
            if kind is str:
                ds = group.create_dataset(name, data=np.array(values, dtype=object), dtype=h5py.string_dtype())
            else:
                ds = group.create_dataset(name, data=np.asarray(values, dtype=kind))
            ds.attrs[CHECKSUM_ATTR] = column_digest(name, values, kind)
        f.attrs["n_frames"] = self.n_frames
        f.attrs["n_episodes"] = self.n_episodes
        f.flush()
        f.attrs["complete"] = True
        f.close()
        self._closed = True
        files.fsync_path(self.tmp_path)

    def abort(self, remove: bool = False) -> None:
        """Close the ``.tmp`` file without marking it complete (deleting it with ``remove``)."""
        if not self._closed:
            self._closed = True
            try:
                self._file.close()
            except Exception:  # noqa: BLE001 - closing a half-written file must not mask the cause
                pass
        if remove:
            self.tmp_path.unlink(missing_ok=True)

    def __enter__(self) -> "ShardWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


# ---------------------------------------------------------------------------------------- checking
def check_shard(path: Path, expected_frames: int | None = None, expected_episodes: int | None = None) -> dict:
    """Open a shard's header and episodes table and check them (cheap: no frame is read).

    Returns ``{"n_frames", "n_episodes", "episodes": {column: array[n_episodes]}, "layout":
    {field: (dtype, per-frame shape)}, "attrs": {root attribute: plain value}}``. Raises
    :class:`DatasetError` when the file is missing, cannot be opened (truncated, not HDF5), is
    not marked complete, has a field without checksums or an episodes column that fails its
    checksum, does not add up (fields of other lengths than its header says, an episodes table
    that does not tile its frames in increasing episode order), or its counts differ from the
    expected ones.
    """
    if not path.is_file():
        raise DatasetError(f"shard {path} is missing")
    try:
        with h5py.File(path, "r", locking=False) as f:
            info = _read_header(path, f)
    except DatasetError:
        raise
    except (OSError, KeyError, ValueError, TypeError) as exc:
        raise DatasetError(f"shard {path} is truncated or corrupt ({_reason(exc)})") from None
    _check_counts(path, info, expected_frames, expected_episodes)
    return info


def _read_header(path: Path, f: h5py.File) -> dict:
    attrs = {key: _plain(value) for key, value in f.attrs.items()}
    if attrs.get("schema_version") != SCHEMA_VERSION:
        raise DatasetError(f"shard {path} has schema version {attrs.get('schema_version')!r}, expected {SCHEMA_VERSION}")
    if attrs.get("complete") is not True:
        raise DatasetError(f"shard {path} is not marked complete")
    episodes = {name: _read_column(path, f["episodes"], name, kind) for name, kind in EPISODE_COLUMNS.items()}
    frames = f["frames"]
    unchecked = sorted(name for name, ds in frames.items() if not ds.fletcher32)
    if unchecked:
        raise DatasetError(f"shard {path} has fields without checksums ({', '.join(unchecked)}), so it was not "
                           "written by ocdrive")
    return {"n_frames": int(attrs["n_frames"]), "n_episodes": int(attrs["n_episodes"]), "episodes": episodes,
            "layout": {name: (ds.dtype, ds.shape[1:]) for name, ds in frames.items()},
            "lengths": {name: ds.shape[0] for name, ds in frames.items()}, "attrs": attrs}


def _read_column(path: Path, group: h5py.Group, name: str, kind) -> np.ndarray:
    """The ``episodes/`` column ``name`` (``str`` columns as an object array of ``str``), checked
    against its stored checksum when it has one."""
    ds = group[name]
    values = ds[()]
    if kind is str:
        values = np.array([_text(v) for v in values], dtype=object)
    stored = ds.attrs.get(CHECKSUM_ATTR)
    if stored is not None and _text(stored) != column_digest(name, values, kind):
        raise DatasetError(f"shard {path} is corrupt: its episodes/{name} column fails its checksum")
    return values


def _check_counts(path: Path, info: dict, expected_frames: int | None, expected_episodes: int | None) -> None:
    n_frames, n_episodes, rows = info["n_frames"], info["n_episodes"], info.pop("lengths")
    if set(rows.values()) != {n_frames}:
        raise DatasetError(f"shard {path} is corrupt: its fields have {sorted(set(rows.values()))} rows, "
                           f"its header says {n_frames}")
    table = info["episodes"]
    lengths, starts, index = (np.asarray(table[k], np.int64) for k in ("length", "start", "index"))
    if len(index) != n_episodes or int(np.sum(lengths)) != n_frames:
        raise DatasetError(f"shard {path} is corrupt: its episodes table does not add up to {n_frames} frames")
    if np.any(lengths < 0) or np.any(starts != np.cumsum(lengths) - lengths) or np.any(np.diff(index) <= 0):
        raise DatasetError(f"shard {path} is corrupt: its episodes table does not tile its frames in episode order")
    if expected_frames is not None and n_frames != expected_frames:
        raise DatasetError(f"shard {path} has {n_frames} frames, the manifest says {expected_frames}")
    if expected_episodes is not None and n_episodes != expected_episodes:
        raise DatasetError(f"shard {path} has {n_episodes} episodes, the manifest says {expected_episodes}")


def verify_shard(path: Path, expected_frames: int | None = None, expected_episodes: int | None = None) -> dict:
    """:func:`check_shard`, then every chunk of every field read through its checksum: the full
    check (it reads, and decompresses, the whole file). Returns what :func:`check_shard` returns;
    raises :class:`DatasetError` naming the first damaged field and rows."""
    info = check_shard(path, expected_frames, expected_episodes)
    try:
        with h5py.File(path, "r", locking=False) as f:
            for name, ds in f["frames"].items():
                _read_through(path, name, ds)
    except DatasetError:
        raise
    except (OSError, KeyError, ValueError) as exc:
        raise DatasetError(f"shard {path} is truncated or corrupt ({_reason(exc)})") from None
    return info


def _read_through(path: Path, name: str, ds: h5py.Dataset) -> None:
    """Read all of ``ds``, whole chunks at a time (about :data:`VERIFY_BLOCK_BYTES`), so HDF5
    checks every chunk's checksum."""
    n = ds.shape[0]
    if n == 0:
        return
    rows = ds.chunks[0] if ds.chunks else n
    row_bytes = max(1, ds.dtype.itemsize * int(np.prod(ds.shape[1:], dtype=np.int64)))
    step = rows * max(1, VERIFY_BLOCK_BYTES // (row_bytes * rows))
    buf = np.empty((min(step, n),) + ds.shape[1:], ds.dtype)
    for a in range(0, n, step):
        b = min(n, a + step)
        try:
            ds.read_direct(buf, np.s_[a:b], np.s_[0:b - a])
        except OSError:
            _find_damage(path, name, ds, a, b, rows)


def _find_damage(path: Path, name: str, ds: h5py.Dataset, a: int, b: int, rows: int) -> None:
    """Raise :class:`DatasetError` naming the first chunk of rows ``a .. b - 1`` of ``ds`` that
    does not read."""
    for c in range(a, b, rows):
        d = min(b, c + rows)
        try:
            ds[c:d]
        except OSError as exc:
            raise DatasetError(f"shard {path} is corrupt: frames/{name} rows {c}..{d - 1} fail their checksum "
                               f"({_reason(exc)})") from None
    raise DatasetError(f"shard {path} is corrupt: frames/{name} rows {a}..{b - 1} cannot be read")


# ---------------------------------------------------------------------------------------- rewriting
def add_columns(path: str | os.PathLike, columns: Mapping[str, np.ndarray], attrs: Mapping | None = None) -> None:
    """Add per-frame columns to the complete shard ``path``, in place (a column of the same name
    is replaced), and set the root attributes ``attrs``.

    Each value of ``columns`` is an array of ``n_frames`` rows (``[n_frames, ...]``) or a scalar
    (a 0-d array or numpy scalar: every frame gets it); its dtype is kept. The columns are stored
    as the writer stores fields of their size (chunked, compressed, Fletcher-32). Not atomic:
    add to a copy (:func:`copy_shard`) to keep the shard whole on a kill.
    """
    path = Path(path)
    try:
        with h5py.File(path, "a", locking=False) as f:
            n = int(f.attrs["n_frames"])
            for name, value in columns.items():
                arr = np.asarray(value)
                if arr.ndim == 0:
                    arr = np.full(n, arr, arr.dtype)
                if len(arr) != n:
                    raise DatasetError(f"column {name!r} has {len(arr)} rows, shard {path} has {n} frames; "
                                       "give one row per frame")
                _replace_column(f["frames"], name, arr)
            for key, value in (attrs or {}).items():
                f.attrs[key] = value
    except (OSError, KeyError) as exc:
        raise DatasetError(f"cannot add columns to shard {path} ({_reason(exc)}); "
                           "is it a complete shard?") from None


def _replace_column(frames: h5py.Group, name: str, arr: np.ndarray) -> None:
    if name in frames:
        del frames[name]
    storage = _storage(arr.dtype, arr.shape[1:], IMAGE_COMPRESSION)
    rows, *shape = storage["chunks"]
    storage["chunks"] = (max(1, min(rows, len(arr))), *shape)
    frames.create_dataset(name, data=arr, maxshape=(None,) + arr.shape[1:], fletcher32=True, **storage)


def copy_shard(src: str | os.PathLike, dst: str | os.PathLike, columns: Mapping[str, np.ndarray] | None = None,
               attrs: Mapping | None = None, episode_offset: int = 0) -> Path:
    """Copy the shard ``src`` to ``dst`` with ``columns`` and root ``attrs`` added (see
    :func:`add_columns`) and ``episode_offset`` added to its episode indices (datasets of
    several directories, whose episodes all count from 0, combined in one aggregate); ``src`` is
    never modified. Written to ``dst.tmp`` and renamed once done, so ``dst`` is never a partial
    file. Returns ``dst``."""
    def write(tmp: Path) -> None:
        shutil.copyfile(src, tmp)
        if columns or attrs:
            add_columns(tmp, columns or {}, attrs)
        if episode_offset:
            _shift_episodes(tmp, int(episode_offset))

    return files.atomic_write(dst, write)


def _shift_episodes(path: Path, offset: int) -> None:
    """Add ``offset`` to the episode indices of the shard ``path`` (in place), checksum renewed."""
    with h5py.File(path, "a", locking=False) as f:
        ds = f["episodes"]["index"]
        values = ds[()] + offset
        ds[...] = values
        ds.attrs[CHECKSUM_ATTR] = column_digest("index", values, EPISODE_COLUMNS["index"])


def rewrite_shard(src: str | os.PathLike, dst: str | os.PathLike, keep_frames: Mapping[int, int]) -> Path | None:
    """Write the episodes of shard ``src`` named in ``keep_frames`` (episode index -> how many of
    its frames to keep, from its start) to a new shard ``dst``, in ``src``'s order, with all its
    fields and root attributes. Episodes not named, or with 0 frames, are left out. Returns
    ``dst``, or None (nothing written) when nothing is kept."""
    if not any(keep_frames.values()):
        return None
    with h5py.File(src, "r", locking=False) as f:
        eps = {name: f["episodes"][name][()] for name in f["episodes"]}
        names = [k for k in f["frames"] if k not in EXTRA_FIELDS]
        attrs = {k: v for k, v in f.attrs.items() if k not in _OWN_ATTRS}
        with ShardWriter(dst, attrs=attrs) as writer:
            for j, index in enumerate(eps["index"]):
                n = keep_frames.get(int(index))
                if not n:
                    continue
                a = int(eps["start"][j])
                frames = {name: f["frames"][name][a:a + n] for name in names}
                writer.write(_Episode(frames, {"index": int(index), "seed": int(eps["seed"][j]),
                                               "location": _text(eps["location"][j]),
                                               "location_seed": int(eps["location_seed"][j]),
                                               "time_of_day_h": float(eps["time_of_day_h"][j]),
                                               "driver": _text(eps["driver"][j])}))
    return Path(dst)


class _Episode:
    """What :meth:`ShardWriter.write` reads of an episode: ``frames`` and ``attrs``."""

    def __init__(self, frames: dict, attrs: dict) -> None:
        self.frames, self.attrs = frames, attrs


__all__ = ["SCHEMA_VERSION", "SHARD_PATTERN", "EXTRA_FIELDS", "EPISODE_COLUMNS", "IMAGE_COMPRESSION",
           "SMALL_COMPRESSION", "LARGE_FIELD_BYTES", "SMALL_CHUNK_FRAMES", "SMALL_CHUNK_MAX_BYTES", "CHECKSUM_ATTR",
           "DatasetError", "shard_name", "column_digest", "ShardWriter", "check_shard", "verify_shard", "add_columns",
           "copy_shard", "rewrite_shard"]

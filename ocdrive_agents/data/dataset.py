"""Demonstration datasets on disk: HDF5 shards plus ``manifest.json``, and a lazy reader.

A dataset is a directory::

    manifest.json          what was collected and how (schema version, env, expert and noise
                           config, seeds, package version, counts, shard list, ``complete``)
    shard-00000.h5         episodes 0..E-1, one row per frame
    shard-00001.h5         episodes E..2E-1
    ...

Each shard holds, under ``frames/``, one resizable chunked dataset per frame field (the fields
of :data:`ocdrive_agents.episodes.FRAME_FIELDS`, plus the per-frame columns of
:data:`EXTRA_FIELDS`), under ``episodes/`` one column per episode attribute (:data:`EPISODE_COLUMNS`;
``start`` is the episode's first row in the shard), and the root attributes ``schema_version``,
``n_frames``, ``n_episodes`` and, written last, ``complete=True``. A shard is written to
``<name>.tmp`` and renamed to ``<name>`` only once complete, so a file with the final name is
never a partial one.

Images are chunked one frame per chunk with gzip level 1 (see :data:`IMAGE_COMPRESSION`); the
small fields are chunked by up to 1024 frames with shuffle + gzip level 4. Every chunk carries a Fletcher-32 checksum, so a damaged chunk is
an error, never silently wrong data.

The reader (:func:`open_dataset`) validates the manifest and every shard's header, then reads
lazily: shards are opened on first access in each process (never inherited across ``fork`` or
pickling, so a :class:`Dataset` can be handed to ``torch.utils.data.DataLoader`` workers), the
small fields of a shard are read whole once and cached, images are read per frame.
"""

from __future__ import annotations

import json
import os
import re
from collections import OrderedDict
from pathlib import Path
from typing import Iterable, Mapping

import h5py
import numpy as np

import ocdrive_env
from ocdrive_env.errors import OCDriveError

from ocdrive_agents import files
from ocdrive_agents.files import TMP_SUFFIX, unlock_directory  # noqa: F401 (re-exported for the writers)

SCHEMA_VERSION = 1
MANIFEST_NAME = "manifest.json"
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


class DatasetError(OCDriveError):
    """A dataset on disk (or a request for one) is unusable: one line saying what and what to do."""


def shard_name(k: int) -> str:
    """File name of shard ``k``."""
    return f"shard-{k:05d}.h5"


# ---------------------------------------------------------------------------------------- writing
class ShardWriter:
    """Write episodes into one HDF5 shard.

    The file is written at ``path + ".tmp"`` and renamed to ``path`` by :meth:`close` (or on
    leaving a ``with`` block normally). Leaving the block by an exception closes the ``.tmp``
    file without marking it complete and leaves it there; :meth:`abort` does the same
    explicitly (and removes it with ``remove=True``).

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
            raise DatasetError(f"cannot create shard {self.tmp_path}: {exc}; check the directory "
                               "exists and is writable") from None
        self._file.attrs["schema_version"] = SCHEMA_VERSION
        self._file.attrs["complete"] = False
        for key, value in (attrs or {}).items():
            self._file.attrs[key] = value
        self._frames = self._file.create_group("frames")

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
            row_bytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
            if row_bytes >= LARGE_FIELD_BYTES:
                chunks = (1,) + shape
                compression, opts = self.image_compression
                shuffle = False
            else:
                rows = max(1, min(SMALL_CHUNK_FRAMES, SMALL_CHUNK_MAX_BYTES // max(row_bytes, 1)))
                chunks = (rows,) + shape
                compression, opts = SMALL_COMPRESSION
                shuffle = dtype.itemsize > 1
            self._frames.create_dataset(name, shape=(0,) + shape, maxshape=(None,) + shape, dtype=dtype,
                                        chunks=chunks, compression=compression, compression_opts=opts,
                                        shuffle=shuffle, fletcher32=True)
            if chunks[0] > 1:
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
            self._create(frames)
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
        start = self.n_frames
        for name, arr in columns.items():
            if name in self._buffers:
                self._buffers[name].append(arr)
                self._flush(name, final=False)
            else:
                ds = self._frames[name]
                ds.resize(start + T, axis=0)
                if T:
                    ds[start:start + T] = arr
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
        f = self._file
        if self._layout is None:
            raise DatasetError(f"shard {self.path} has no episodes; write at least one before closing")
        for name in self._buffers:
            self._flush(name, final=True)
        group = f.create_group("episodes")
        for name, kind in EPISODE_COLUMNS.items():
            values = self._episodes[name]
            if kind is str:
                group.create_dataset(name, data=np.array(values, dtype=object), dtype=h5py.string_dtype())
            else:
                group.create_dataset(name, data=np.asarray(values, dtype=kind))
        f.attrs["n_frames"] = self.n_frames
        f.attrs["n_episodes"] = self.n_episodes
        f.flush()
        f.attrs["complete"] = True
        f.close()
        self._closed = True
        files.fsync_path(self.tmp_path)
        os.replace(self.tmp_path, self.path)
        files.fsync_dir(self.path.parent)
        return self.path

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


# --------------------------------------------------------------------------------------- manifest
def lock_directory(lock_path: Path, busy: str, error: type[Exception] | None = None):
    """:func:`ocdrive_agents.files.lock_directory` raising :class:`DatasetError` by default."""
    return files.lock_directory(lock_path, busy, error or DatasetError)


def write_manifest(directory: str | os.PathLike, manifest: Mapping) -> Path:
    """Write ``manifest.json`` into ``directory`` atomically (temporary file, then rename).

    ``schema_version`` and ``package_version`` are filled in when missing. The collection
    writes, besides, ``env_id``, ``scene``, ``driver``, ``expert``, ``noise``, ``image_size``,
    ``seed``, ``n_workers``, ``n_frames``, ``n_episodes``, ``shards`` (a list of ``{"file",
    "frames", "episodes", "first_episode"}``) and ``complete``.
    """
    directory = Path(directory)
    data = {"schema_version": SCHEMA_VERSION, "package_version": ocdrive_env.__version__}
    data.update(manifest)
    path = directory / MANIFEST_NAME
    tmp = directory / (MANIFEST_NAME + TMP_SUFFIX)
    try:
        with open(tmp, "w", encoding="utf-8") as fh:
            json.dump(data, fh, indent=2, sort_keys=False)
            fh.write("\n")
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        raise DatasetError(f"cannot write {path}: {exc}; check the directory is writable") from None
    files.fsync_dir(directory)
    return path


def read_manifest(directory: str | os.PathLike) -> dict:
    """Read and check ``directory/manifest.json`` (exists, parses, this schema version)."""
    directory = Path(directory)
    if not directory.is_dir():
        raise DatasetError(f"dataset directory {directory} does not exist; collect one with "
                           f"python -m ocdrive_agents.collect --out {directory}")
    path = directory / MANIFEST_NAME
    if not path.is_file():
        raise DatasetError(f"{directory} has no {MANIFEST_NAME}, so it is not an OCDrive dataset; "
                           f"collect one with python -m ocdrive_agents.collect --out {directory}")
    try:
        with open(path, encoding="utf-8") as fh:
            data = json.load(fh)
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{path} cannot be read ({exc}); the dataset is damaged, collect it again "
                           "with --overwrite") from None
    if not isinstance(data, dict):
        raise DatasetError(f"{path} is not a manifest (a JSON object expected); collect the dataset again with --overwrite")
    version = data.get("schema_version")
    if version != SCHEMA_VERSION:
        raise DatasetError(f"{directory} has dataset schema version {version!r} but this ocdrive "
                           f"({ocdrive_env.__version__}) reads version {SCHEMA_VERSION}; use the ocdrive "
                           f"version that wrote it ({data.get('package_version', 'unknown')}) or collect it again")
    for key in ("shards", "complete"):
        if key not in data:
            raise DatasetError(f"{path} lacks {key!r}; the dataset is damaged, collect it again with --overwrite")
    return data


def resume_hint(manifest: Mapping, directory) -> str:
    """The command that finishes or repairs the collection of ``directory``."""
    command = manifest.get("command")
    if command:
        return f"{command} --resume"
    return f"python -m ocdrive_agents.collect --out {directory} --resume (with the original settings)"


def check_shard(path: Path, expected_frames: int | None = None, expected_episodes: int | None = None) -> dict:
    """Open a shard's header and check it; returns ``{"n_frames", "n_episodes", "episodes": {col: array}}``.

    Raises :class:`DatasetError` when the file is missing, cannot be opened (truncated, not
    HDF5), is not marked complete, or its counts differ from the expected ones.
    """
    if not path.is_file():
        raise DatasetError(f"shard {path} is missing")
    try:
        with h5py.File(path, "r", locking=False) as f:
            attrs = dict(f.attrs)
            if attrs.get("schema_version") != SCHEMA_VERSION:
                raise DatasetError(f"shard {path} has schema version {attrs.get('schema_version')!r}, "
                                   f"expected {SCHEMA_VERSION}")
            if not attrs.get("complete", False):
                raise DatasetError(f"shard {path} is not marked complete")
            n_frames, n_episodes = int(attrs["n_frames"]), int(attrs["n_episodes"])
            episodes = {}
            for name, kind in EPISODE_COLUMNS.items():
                values = f["episodes"][name][()]
                if kind is str:
                    values = np.array([v.decode() if isinstance(v, bytes) else str(v) for v in values], dtype=object)
                episodes[name] = values
            lengths = {name: ds.shape[0] for name, ds in f["frames"].items()}
            layout = {name: (ds.dtype, ds.shape[1:]) for name, ds in f["frames"].items()}
    except DatasetError:
        raise
    except (OSError, KeyError, ValueError) as exc:
        raise DatasetError(f"shard {path} is truncated or corrupt ({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})") from None
    if set(lengths.values()) != {n_frames}:
        raise DatasetError(f"shard {path} is corrupt: its fields have {sorted(set(lengths.values()))} rows, "
                           f"its header says {n_frames}")
    if len(episodes["index"]) != n_episodes or int(np.sum(episodes["length"])) != n_frames:
        raise DatasetError(f"shard {path} is corrupt: its episodes table does not add up to {n_frames} frames")
    if expected_frames is not None and n_frames != expected_frames:
        raise DatasetError(f"shard {path} has {n_frames} frames, the manifest says {expected_frames}")
    if expected_episodes is not None and n_episodes != expected_episodes:
        raise DatasetError(f"shard {path} has {n_episodes} episodes, the manifest says {expected_episodes}")
    return {"n_frames": n_frames, "n_episodes": n_episodes, "episodes": episodes, "layout": layout}


# ---------------------------------------------------------------------------------------- reading
def open_dataset(directory: str | os.PathLike, fields: Iterable[str] | None = None,
                 cache_bytes: int = 256 << 20) -> "Dataset":
    """Open and validate a dataset directory.

    Checks the manifest (present, this schema version, ``complete``) and every shard (present,
    opens, marked complete, frame and episode counts as the manifest says); each failure is a
    :class:`DatasetError` naming the file and what to do.

    Args:
        directory: the dataset directory (``--out`` of the collection).
        fields: the fields ``dataset[i]`` returns (default: all), e.g. leave out ``"image"`` or
            the ``noisy_*`` boxes to train faster.
        cache_bytes: per-process budget for the cached small fields of recently used shards.
    """
    directory = Path(directory)
    manifest = read_manifest(directory)
    shards = manifest["shards"]
    if not manifest["complete"]:
        done = sum((directory / s["file"]).is_file() for s in shards)
        raise DatasetError(f"{directory} is an unfinished collection ({done} of {len(shards)} shards); finish it "
                           f"with: {resume_hint(manifest, directory)}")
    if not shards:
        raise DatasetError(f"{directory} has no shards; collect it again with --overwrite")
    infos, layout = [], None
    for entry in shards:
        path = directory / entry["file"]
        try:
            info = check_shard(path, int(entry["frames"]), int(entry["episodes"]))
        except DatasetError as exc:
            raise DatasetError(f"{exc}; recollect it with: {resume_hint(manifest, directory)}") from None
        if layout is None:
            layout = info["layout"]
        elif info["layout"] != layout:
            raise DatasetError(f"shard {path} has other fields or shapes than {directory / shards[0]['file']}; "
                               "the dataset is mixed up, collect it again with --overwrite")
        infos.append(info)
    total = sum(i["n_frames"] for i in infos)
    if "n_frames" in manifest and int(manifest["n_frames"]) != total:
        raise DatasetError(f"{directory} shards hold {total} frames, the manifest says {manifest['n_frames']}; "
                           f"recollect with: {resume_hint(manifest, directory)}")
    return Dataset(directory, manifest, infos, layout, fields=fields, cache_bytes=cache_bytes)


class Dataset:
    """A validated dataset, read lazily. Made by :func:`open_dataset`.

    Rows are numbered globally, shard after shard in manifest order (so episode by episode in
    index order). ``dataset[i]`` is a dict of that frame's fields (numpy arrays, numpy scalars
    for scalar fields); :meth:`get` reads many rows at once.

    Attributes:
        directory, manifest: where it is and what ``manifest.json`` says.
        fields: the fields ``dataset[i]`` returns.
        field_info: ``{name: (dtype, per-frame shape)}`` of every stored field.
        episodes: structured array, one row per episode: ``index``, ``shard``, ``start`` (global
            row), ``length``, ``seed``, ``location``, ``location_seed``, ``time_of_day_h``, ``driver``.
    """

    def __init__(self, directory: Path, manifest: dict, infos: list[dict], layout: dict,
                 fields: Iterable[str] | None = None, cache_bytes: int = 256 << 20) -> None:
        self.directory = Path(directory)
        self.manifest = manifest
        self.field_info: dict[str, tuple[np.dtype, tuple]] = {k: (np.dtype(d), tuple(s)) for k, (d, s) in layout.items()}
        self._files = [self.directory / s["file"] for s in manifest["shards"]]
        counts = np.array([i["n_frames"] for i in infos], dtype=np.int64)
        self._offsets = np.concatenate([[0], np.cumsum(counts)])
        self._large = {name for name, (dt, shape) in self.field_info.items()
                       if int(np.prod(shape, dtype=np.int64)) * dt.itemsize >= LARGE_FIELD_BYTES}
        self.cache_bytes = int(cache_bytes)
        rows = []
        for k, info in enumerate(infos):
            e = info["episodes"]
            for j in range(len(e["index"])):
                rows.append((int(e["index"][j]), k, int(self._offsets[k] + e["start"][j]), int(e["length"][j]),
                             int(e["seed"][j]), str(e["location"][j]), int(e["location_seed"][j]),
                             float(e["time_of_day_h"][j]), str(e["driver"][j])))
        width = max([len(r[5]) for r in rows] + [1])
        dwidth = max([len(r[8]) for r in rows] + [1])
        self.episodes = np.array(rows, dtype=[("index", np.int64), ("shard", np.int32), ("start", np.int64),
                                              ("length", np.int64), ("seed", np.int64), ("location", f"U{width}"),
                                              ("location_seed", np.int64), ("time_of_day_h", np.float64),
                                              ("driver", f"U{dwidth}")])
        self.fields = self._check_fields(fields)
        self._reset_handles()

    # -- per-process state (never pickled, dropped after fork)
    def _reset_handles(self) -> None:
        self._pid = os.getpid()
        self._handles: dict[int, h5py.File] = {}
        self._cache: OrderedDict[tuple[int, str], np.ndarray] = OrderedDict()
        self._cached = 0

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        for key in ("_handles", "_cache", "_cached", "_pid"):
            state.pop(key, None)
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._reset_handles()

    def _file(self, k: int) -> h5py.File:
        if self._pid != os.getpid():
            # inherited through fork: the parent's handles are not ours to use (or close)
            self._reset_handles()
        f = self._handles.get(k)
        if f is None:
            try:
                f = h5py.File(self._files[k], "r", locking=False, rdcc_nbytes=1 << 20)
            except OSError as exc:
                raise DatasetError(f"shard {self._files[k]} cannot be opened ({str(exc).splitlines()[0]}); "
                                   f"recollect it with: {resume_hint(self.manifest, self.directory)}") from None
            self._handles[k] = f
        return f

    def close(self) -> None:
        """Close the open shard files of this process (they reopen on the next access)."""
        if self._pid == os.getpid():
            for f in self._handles.values():
                try:
                    f.close()
                except Exception:  # noqa: BLE001
                    pass
        self._reset_handles()

    def __enter__(self) -> "Dataset":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- fields
    def _check_fields(self, fields: Iterable[str] | None) -> tuple[str, ...]:
        if fields is None:
            return tuple(self.field_info)
        if isinstance(fields, str):
            fields = (fields,)
        fields = tuple(fields)
        unknown = [f for f in fields if f not in self.field_info]
        if unknown:
            raise DatasetError(f"fields {unknown} are not in the dataset; choose from {sorted(self.field_info)}")
        if not fields:
            raise DatasetError("fields is empty; name at least one field")
        return fields

    def with_fields(self, fields: Iterable[str]) -> "Dataset":
        """The same dataset whose ``dataset[i]`` returns only ``fields``."""
        clone = object.__new__(Dataset)
        clone.__setstate__(self.__getstate__())
        clone.fields = self._check_fields(fields)
        return clone

    # -- reading
    def __len__(self) -> int:
        return int(self._offsets[-1])

    def _locate(self, index: int) -> tuple[int, int]:
        n = len(self)
        i = int(index)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"frame index {index} is out of range for a dataset of {n} frames")
        k = int(np.searchsorted(self._offsets, i, side="right") - 1)
        return k, i - int(self._offsets[k])

    def _read_error(self, k: int, exc: Exception) -> DatasetError:
        return DatasetError(f"shard {self._files[k]} is corrupt ({str(exc).splitlines()[0] if str(exc) else type(exc).__name__}); "
                            f"delete it and recollect with: {resume_hint(self.manifest, self.directory)}")

    def _column(self, k: int, name: str) -> np.ndarray:
        """A small field of shard ``k``, read whole and cached (LRU within ``cache_bytes``)."""
        key = (k, name)
        arr = self._cache.get(key)
        if arr is not None:
            self._cache.move_to_end(key)
            return arr
        try:
            arr = self._file(k)["frames"][name][()]
        except OSError as exc:
            raise self._read_error(k, exc) from None
        self._cache[key] = arr
        self._cached += arr.nbytes
        while self._cached > self.cache_bytes and len(self._cache) > 1:
            _, old = self._cache.popitem(last=False)
            self._cached -= old.nbytes
        return arr

    def __getitem__(self, index) -> dict[str, np.ndarray]:
        if self._pid != os.getpid():
            self._reset_handles()
        k, j = self._locate(index)
        out = {}
        for name in self.fields:
            if name in self._large:
                try:
                    out[name] = self._file(k)["frames"][name][j]
                except OSError as exc:
                    raise self._read_error(k, exc) from None
            else:
                out[name] = self._column(k, name)[j].copy() if self.field_info[name][1] else self._column(k, name)[j]
        return out

    def get(self, indices, fields: Iterable[str] | None = None) -> dict[str, np.ndarray]:
        """Read many frames: ``{field: array[len(indices), ...]}`` in the order of ``indices``.

        Indices are sorted and grouped by shard internally; runs of consecutive frames of an
        image field are read as one slice.
        """
        if self._pid != os.getpid():
            self._reset_handles()
        fields = self.fields if fields is None else self._check_fields(fields)
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        n = len(self)
        if idx.size and (idx.min() < -n or idx.max() >= n):
            raise IndexError(f"frame indices must be in [-{n}, {n}) for a dataset of {n} frames")
        idx = np.where(idx < 0, idx + n, idx)
        order = np.argsort(idx, kind="stable")
        sorted_idx = idx[order]
        out = {name: np.empty((len(idx),) + self.field_info[name][1], self.field_info[name][0]) for name in fields}
        shard_of = np.searchsorted(self._offsets, sorted_idx, side="right") - 1
        bounds = np.flatnonzero(np.diff(shard_of)) + 1
        for group in np.split(np.arange(len(sorted_idx)), bounds):
            if not group.size:
                continue
            k = int(shard_of[group[0]])
            local = sorted_idx[group] - self._offsets[k]
            dest = order[group]
            for name in fields:
                if name in self._large:
                    try:
                        ds = self._file(k)["frames"][name]
                        uniq, inverse = np.unique(local, return_inverse=True)
                        buf = np.empty((len(uniq),) + ds.shape[1:], ds.dtype)
                        breaks = np.flatnonzero(np.diff(uniq) != 1) + 1
                        pos = 0
                        for run in np.split(uniq, breaks):
                            ds.read_direct(buf, np.s_[int(run[0]):int(run[-1]) + 1], np.s_[pos:pos + len(run)])
                            pos += len(run)
                    except OSError as exc:
                        raise self._read_error(k, exc) from None
                    out[name][dest] = buf[inverse]
                else:
                    out[name][dest] = self._column(k, name)[local]
        return out

    def column(self, name: str) -> np.ndarray:
        """A whole small field over the dataset (e.g. ``"label"``), without images."""
        self._check_fields([name])
        return np.concatenate([self._column(k, name) if name not in self._large else self._file(k)["frames"][name][()]
                               for k in range(len(self._files))])

    # -- selections
    def flagged(self) -> np.ndarray:
        """``bool[len(self)]``: frames under injected noise or within the frames after it."""
        return self.column("noise").astype(bool) | self.column("after_noise").astype(bool)

    def indices(self, drop_flagged: bool = False) -> np.ndarray:
        """All row indices, without the flagged frames when ``drop_flagged``."""
        if drop_flagged:
            return np.flatnonzero(~self.flagged()).astype(np.int64)
        return np.arange(len(self), dtype=np.int64)

    def split(self, val_fraction: float = 0.1, seed: int = 0,
              drop_flagged: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Split into training and validation row indices by whole episodes.

        ``round(val_fraction * n_episodes)`` episodes (at least one when ``val_fraction > 0`` and
        there are two or more episodes), drawn with ``seed``, go to validation; no episode has
        frames on both sides. ``drop_flagged`` (the default, as training wants) removes the
        frames under noise and the ones after it from both. Both arrays are sorted.
        """
        if not (isinstance(val_fraction, (int, float)) and 0.0 <= val_fraction < 1.0):
            raise DatasetError(f"val_fraction={val_fraction!r} is out of range; expected a number in [0, 1)")
        n_ep = len(self.episodes)
        n_val = int(round(val_fraction * n_ep))
        if val_fraction > 0 and n_ep >= 2:
            n_val = min(max(n_val, 1), n_ep - 1)
        rng = np.random.default_rng(seed)
        val_eps = np.zeros(n_ep, bool)
        val_eps[rng.permutation(n_ep)[:n_val]] = True
        row_episode = np.repeat(np.arange(n_ep), self.episodes["length"])
        # rows follow the episodes table order (shard by shard, start ascending)
        starts = self.episodes["start"]
        if not np.all(np.diff(starts) >= 0) or (n_ep and (starts[0] != 0 or starts[-1] + self.episodes["length"][-1] != len(self))):
            raise DatasetError(f"{self.directory} episodes table does not tile the frames; collect it again with --overwrite")
        keep = ~self.flagged() if drop_flagged else np.ones(len(self), bool)
        is_val = val_eps[row_episode]
        return (np.flatnonzero(keep & ~is_val).astype(np.int64), np.flatnonzero(keep & is_val).astype(np.int64))

    def __repr__(self) -> str:
        return (f"Dataset({str(self.directory)!r}, {len(self)} frames, {len(self.episodes)} episodes, "
                f"{len(self._files)} shards, env={self.manifest.get('env_id')!r})")


def dataset_files(directory: Path) -> list[Path]:
    """The files of ``directory`` that belong to a dataset (manifest, shards, their ``.tmp``)."""
    out = []
    if not directory.is_dir():
        return out
    for p in directory.iterdir():
        name = p.name[:-len(TMP_SUFFIX)] if p.name.endswith(TMP_SUFFIX) else p.name
        if name == MANIFEST_NAME or SHARD_PATTERN.match(name):
            out.append(p)
    return out


__all__ = ["SCHEMA_VERSION", "DatasetError", "ShardWriter", "write_manifest", "read_manifest", "open_dataset",
           "Dataset", "check_shard", "shard_name", "EXTRA_FIELDS", "EPISODE_COLUMNS", "dataset_files"]

"""Demonstration datasets on disk: HDF5 shards plus ``manifest.json``, and a lazy reader.

A dataset is a directory::

    manifest.json          what was collected and how (schema version, kind, env, expert and
                           noise config, seeds, package version, counts, shard list, ``complete``)
    shard-00000.h5         episodes 0..E-1, one row per frame
    shard-00001.h5         episodes E..2E-1
    ...

The shards' layout, their checksums and every HDF5 write (:class:`ShardWriter`,
:func:`check_shard`, :func:`verify_shard`, :func:`add_columns`, :func:`copy_shard`,
:func:`rewrite_shard`) are in :mod:`ocdrive_agents.data.shards`; the manifest and its checks
against the shards (:func:`write_manifest`, :func:`read_manifest`) in
:mod:`ocdrive_agents.data.manifest`; import them from there (their names once re-exported here
still resolve, with a :class:`DeprecationWarning`). This module holds the reader.

The reader (:func:`open_dataset`) checks the whole manifest against every shard's header and
episodes table (each shard listed once, in plan order, inside the directory, of the same env,
with consistent counts; see :mod:`ocdrive_agents.data.manifest`), then reads lazily: shards are
opened on first access in each process (never inherited across ``fork`` or pickling, so a
:class:`Dataset` can be handed to ``torch.utils.data.DataLoader`` workers), the small fields of
a shard are read whole once and cached, images are read per frame. Opening reads no frame;
every frame read is checked against its chunk's checksum, and :func:`verify_dataset` reads them
all.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from pathlib import Path
from typing import Iterable, NamedTuple, Sequence

import h5py
import numpy as np

from ocdrive_agents.cli import relocated
from ocdrive_agents.data.manifest import (KIND_COLLECTION, MANIFEST_NAME, SETTINGS_DIGEST, check_belongs, check_manifest,
                                          dataset_files, read_manifest, resume_hint)
from ocdrive_agents.data.shards import (LARGE_FIELD_BYTES, SHARD_PATTERN, DatasetError, check_shard, verify_shard)

__getattr__ = relocated(__name__, {           # the writers' names once re-exported here
    **dict.fromkeys(("TMP_SUFFIX", "unlock_directory"), "ocdrive_agents.files"),
    **dict.fromkeys(("KIND_DAGGER", "lock_directory", "manifest_kind", "write_manifest"), "ocdrive_agents.data.manifest"),
    **dict.fromkeys(("EPISODE_COLUMNS", "EXTRA_FIELDS", "IMAGE_COMPRESSION", "SCHEMA_VERSION", "SMALL_CHUNK_FRAMES",
                     "SMALL_CHUNK_MAX_BYTES", "SMALL_COMPRESSION", "ShardWriter", "add_columns", "copy_shard",
                     "rewrite_shard", "shard_name"), "ocdrive_agents.data.shards")})



# ---------------------------------------------------------------------------------------- reading
def _detector_only(a: dict, b: dict) -> bool:
    """Whether two shard layouts differ only by the learned detector's fields, which one of them
    lacks (what ``perception.label`` adds, shard by shard)."""
    extra = set(a) ^ set(b)
    return bool(extra) and all(k.startswith("detector_") for k in extra) and all(a[k] == b[k] for k in set(a) & set(b))


def open_dataset(directory: str | os.PathLike | Sequence[str | os.PathLike], fields: Iterable[str] | None = None,
                 cache_bytes: int = 256 << 20) -> "Dataset":
    """Open and validate a dataset directory, or several read as one (:func:`combine_sources`).

    Checks the manifest (present, this schema version, ``complete``, its plan and counts) and
    every shard against it (present, opens, marked complete, the entry's frame and episode
    counts and episodes, the manifest's env and image size, the same fields as the others);
    each failure is a :class:`DatasetError` naming the file and what to do. Reads headers and
    episodes tables only, no frame.

    Args:
        directory: the dataset directory (``--out`` of the collection), or a list of them
            (collections of the same settings but another seed, made on other machines).
        fields: the fields ``dataset[i]`` returns (default: all), e.g. leave out ``"image"`` or
            the ``noisy_*`` boxes to train faster.
        cache_bytes: per-process budget for the cached small fields of recently used shards.
    """
    if not isinstance(directory, (str, os.PathLike)):
        dirs = [Path(d) for d in directory]
        if len(dirs) != 1:
            return combine_sources([_open_source(d) for d in _distinct(dirs)], fields, cache_bytes)
        directory = dirs[0]
    return Dataset.from_sources([_open_source(Path(directory))], fields=fields, cache_bytes=cache_bytes)


def _open_source(directory: Path) -> "Source":
    """One dataset directory, checked whole (manifest, plan, every shard's header)."""
    manifest = read_manifest(directory)
    shards = manifest["shards"]
    if not manifest["complete"]:
        done = sum((directory / s["file"]).is_file() for s in shards)
        raise DatasetError(f"{directory} is an unfinished collection ({done} of {len(shards)} shards); finish it "
                           f"with: {resume_hint(manifest, directory)}")
    kind = check_manifest(directory, manifest)
    if kind == KIND_COLLECTION:
        _check_unlisted(directory, manifest)
    infos = _check_shards(directory, manifest, kind, check_shard)
    return Source(directory, manifest, infos)


class Source(NamedTuple):
    """One dataset directory of a :class:`Dataset`: where, its manifest, its shards' infos."""

    directory: Path
    manifest: dict
    infos: list[dict]


RELEVANCE_FIELDS: tuple[str, ...] = ("relevant_id", "gt_relevant", "noisy_relevant")
"""The frame fields of the expert's relevant object (:meth:`Dataset.relevance`)."""

SHARED_SETTINGS: tuple[str, ...] = ("kind", "env_id", "scene", "episode_s", "episode_frames", "image_size",
                                    "driver", "noise", "expert")
"""What datasets read as one must share (their seeds, sizes and locations may differ)."""


def _distinct(dirs: list[Path]) -> list[Path]:
    if not dirs:
        raise DatasetError("no dataset directory given; name at least one")
    seen: dict[Path, Path] = {}
    for d in dirs:
        r = d.resolve()
        if r in seen:
            raise DatasetError(f"dataset {d} is given twice (also as {seen[r]}); name each directory once")
        seen[r] = d
    return dirs


def combine_sources(sources: list[Source], fields: Iterable[str] | None = None,
                    cache_bytes: int = 256 << 20) -> "Dataset":
    """Several dataset directories as one :class:`Dataset`, rows source after source.

    They must share :data:`SHARED_SETTINGS` and the shards' fields and shapes, and not be the
    same collection twice (same settings digest: the same episodes); each failure is one
    :class:`DatasetError` line naming both directories and what differs.
    """
    first = sources[0]
    digests: dict[str, Path] = {}
    for src in sources:
        for key in SHARED_SETTINGS:
            a, b = first.manifest.get(key), src.manifest.get(key)
            if a != b:
                raise DatasetError(f"datasets {first.directory} and {src.directory} differ in {key} ({a!r} there, "
                                   f"{b!r} here); only collections of the same settings (another --seed) combine")
        if src.infos[0]["layout"] != first.infos[0]["layout"]:
            raise DatasetError(f"datasets {first.directory} and {src.directory} store other fields or shapes; "
                               "collect them with the same version and options")
        digest = src.manifest.get(SETTINGS_DIGEST)
        if digest is not None and digest in digests:
            raise DatasetError(f"datasets {digests[digest]} and {src.directory} are the same collection (same settings "
                               "and seed: the same episodes); collect the second with another --seed")
        if digest is not None:
            digests[digest] = src.directory
    return Dataset.from_sources(sources, fields=fields, cache_bytes=cache_bytes)


def _merged_manifest(sources: list[Source]) -> dict:
    """The manifest of several sources read as one: the first's settings, the counts summed, and
    ``sources`` (each directory with its seed, locations and counts)."""
    if len(sources) == 1:
        return sources[0].manifest
    m = dict(sources[0].manifest)
    for key in ("n_frames", "n_episodes", "n_shards"):
        m[key] = sum(int(s.manifest.get(key, 0)) for s in sources)
    m["shards"] = [e for s in sources for e in s.manifest["shards"]]
    m["sources"] = [{"directory": str(s.directory), "seed": s.manifest.get("seed"),
                     "locations": s.manifest.get("locations"), "n_frames": s.manifest.get("n_frames"),
                     "n_episodes": s.manifest.get("n_episodes")} for s in sources]
    return m


def _check_unlisted(directory: Path, manifest: dict) -> None:
    """A collection's directory holds no shard that its manifest does not list (one would be
    a shard dropped from the list)."""
    listed = {entry["file"] for entry in manifest["shards"]}
    unlisted = sorted(p.name for p in dataset_files(directory)
                      if SHARD_PATTERN.fullmatch(p.name) and p.name not in listed)
    if unlisted:
        raise DatasetError(f"{directory} holds {unlisted[0]}, which its {MANIFEST_NAME} does not list (a shard "
                           f"dropped from the list?); recollect with: {resume_hint(manifest, directory)}")


def _check_shards(directory: Path, manifest: dict, kind: str, check) -> list[dict]:
    """Each shard of ``manifest`` checked with ``check`` (:func:`check_shard` or
    :func:`verify_shard`) and against its entry; returns their infos, in manifest order."""
    shards = manifest["shards"]
    infos, last = [], -1
    for entry in shards:
        path = directory / entry["file"]
        try:
            info = check(path, entry["frames"], entry["episodes"])
            check_belongs(path, manifest, kind, entry, info)
            index = info["episodes"]["index"]
            if index[0] <= last:
                raise DatasetError(f"shard {path} holds episode {index[0]}, listed already in a shard before it")
        except DatasetError as exc:
            raise DatasetError(f"{exc}; recollect it with: {resume_hint(manifest, directory)}") from None
        if infos and info["layout"] != infos[0]["layout"]:
            if _detector_only(info["layout"], infos[0]["layout"]):      # a labelling that stopped half way
                raise DatasetError(f"{directory} is labelled with the learned detector's boxes in some shards only "
                                   f"({path} differs from {directory / shards[0]['file']}); finish it with: "
                                   f"python -m ocdrive_agents.perception.label --data {directory}")
            raise DatasetError(f"shard {path} has other fields or shapes than {directory / shards[0]['file']}; "
                               "the dataset is mixed up, collect it again with --overwrite")
        last = int(index[-1])
        infos.append(info)
    return infos


def verify_dataset(directory: str | os.PathLike | Sequence[str | os.PathLike], fields: Iterable[str] | None = None) -> "Dataset":
    """:func:`open_dataset`, reading besides every frame of every shard through its checksums
    (:func:`verify_shard`): the full check, as long as reading the whole dataset once."""
    dataset = open_dataset(directory, fields)
    for src in dataset.sources:
        _check_shards(src.directory, src.manifest, check_manifest(src.directory, src.manifest), verify_shard)
    return dataset


class Dataset:
    """A validated dataset, read lazily. Made by :func:`open_dataset`.

    Rows are numbered globally, shard after shard in manifest order (so episode by episode in
    index order). ``dataset[i]`` is a dict of that frame's fields (numpy arrays, numpy scalars
    for scalar fields); :meth:`get` reads many rows at once.

    Attributes:
        directory, manifest: where it is and what ``manifest.json`` says (of several directories
            read as one: the first, and their merged manifest with a ``sources`` list).
        sources: each directory's :class:`Source`.
        fields: the fields ``dataset[i]`` returns.
        field_info: ``{name: (dtype, per-frame shape)}`` of every stored field.
        episodes: structured array, one row per episode: ``index``, ``shard``, ``start`` (global
            row), ``length``, ``seed``, ``location``, ``location_seed``, ``time_of_day_h``, ``driver``,
            ``source`` (index into ``sources``).
    """

    def __init__(self, directory: Path, manifest: dict, infos: list[dict], layout: dict,
                 fields: Iterable[str] | None = None, cache_bytes: int = 256 << 20,
                 sources: list[Source] | None = None) -> None:
        self.sources = list(sources) if sources else [Source(Path(directory), manifest, infos)]
        self.directory = Path(directory)
        self.manifest = manifest
        self.field_info: dict[str, tuple[np.dtype, tuple]] = {k: (np.dtype(d), tuple(s)) for k, (d, s) in layout.items()}
        self._files = [src.directory / e["file"] for src in self.sources for e in src.manifest["shards"]]
        self._source_of = np.array([j for j, src in enumerate(self.sources) for _ in src.manifest["shards"]], np.int64)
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
                             float(e["time_of_day_h"][j]), str(e["driver"][j]), int(self._source_of[k])))
        width = max([len(r[5]) for r in rows] + [1])
        dwidth = max([len(r[8]) for r in rows] + [1])
        self.episodes = np.array(rows, dtype=[("index", np.int64), ("shard", np.int32), ("start", np.int64),
                                              ("length", np.int64), ("seed", np.int64), ("location", f"U{width}"),
                                              ("location_seed", np.int64), ("time_of_day_h", np.float64),
                                              ("driver", f"U{dwidth}"), ("source", np.int32)])
        self.fields = self._check_fields(fields)
        self._reset_handles()

    @classmethod
    def from_sources(cls, sources: list[Source], fields: Iterable[str] | None = None,
                     cache_bytes: int = 256 << 20) -> "Dataset":
        """The dataset of one or more checked :class:`Source` directories."""
        infos = [i for src in sources for i in src.infos]
        return cls(sources[0].directory, _merged_manifest(sources), infos, infos[0]["layout"], fields=fields,
                   cache_bytes=cache_bytes, sources=sources)

    def _hint(self, k: int) -> str:
        """How to recollect the directory of shard ``k``."""
        src = self.sources[int(self._source_of[k])]
        return resume_hint(src.manifest, src.directory)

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
                                   f"recollect it with: {self._hint(k)}") from None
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
            hint = ""
            if any(f.startswith("detector_") for f in unknown):
                hint = (f"; the learned detector's boxes are added by python -m ocdrive_agents.perception.label "
                        f"--data {self.directory}")
            raise DatasetError(f"fields {unknown} are not in the dataset; choose from {sorted(self.field_info)}{hint}")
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
                            f"delete it and recollect with: {self._hint(k)}")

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

    @property
    def has_commands(self) -> bool:
        """Whether the frames carry the route ``command`` (an index of
        :data:`~ocdrive_env.spec.COMMANDS`). Datasets collected before route commands existed do
        not: the field is absent, never invented."""
        return "command" in self.field_info

    @property
    def has_relevance(self) -> bool:
        """Whether the frames carry the expert's relevant object (:data:`RELEVANCE_FIELDS`).
        Datasets collected before it was recorded do not: the fields are absent, never invented."""
        return all(name in self.field_info for name in RELEVANCE_FIELDS)

    def relevance(self, indices) -> dict[str, np.ndarray]:
        """The expert's relevant object at frames ``indices [n]``: ``relevant_id`` ``int64[n]`` (its
        first agent id, -1 none), ``gt_relevant`` and ``noisy_relevant`` ``uint8[n, K]`` (1 on the box
        rows of that stream showing it; :func:`ocdrive_agents.data.episodes.relevance_columns`)."""
        if not self.has_relevance:
            raise DatasetError(f"{self.directory} was collected before relevant objects were recorded; collect it "
                               "again with python -m ocdrive_agents.collect")
        return self.get(indices, RELEVANCE_FIELDS)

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
        where = str(self.directory) if len(self.sources) == 1 else [str(src.directory) for src in self.sources]
        return (f"Dataset({where!r}, {len(self)} frames, {len(self.episodes)} episodes, "
                f"{len(self._files)} shards, env={self.manifest.get('env_id')!r})")


__all__ = ["MANIFEST_NAME", "DatasetError", "read_manifest", "open_dataset", "combine_sources", "Source",
           "SHARED_SETTINGS", "verify_dataset", "Dataset", "check_shard", "verify_shard", "dataset_files", "resume_hint",
           "KIND_COLLECTION", "RELEVANCE_FIELDS"]

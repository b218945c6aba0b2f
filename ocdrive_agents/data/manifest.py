"""A dataset directory's ``manifest.json``: writing it, reading it, and checking it against its shards.

Two kinds of dataset share the layout (``kind`` in the manifest; manifests written before it
existed are a collection, or a DAgger aggregate when they say ``"dagger": true``):

``collection`` (:mod:`ocdrive_agents.data.collect`)
    ``shards`` is the whole plan: ``shard-00000.h5``, ``shard-00001.h5``, ... in that order, shard
    ``k`` starting at episode ``first_episode`` = the episodes of the shards before it, and
    ``n_frames`` equal to the ``frames_requested``.
``dagger`` (:mod:`ocdrive_agents.dagger.aggregate`)
    rounds append shards and the ``--max-frames`` bound drops the oldest ones, or rewrites one
    under a new name: the shards' names need not be consecutive, but each is listed once, in
    round order, their episodes in increasing order and never twice; each round's frames in the
    shards equal what its ``rounds`` record says it collected minus what it dropped, and
    ``next_shard`` / ``next_episode`` lie beyond every shard and episode.

For both, the counts add up (``n_shards``, ``n_frames``, ``n_episodes`` are the sums of the
entries, each entry's ``frames`` and ``episodes`` those of its shard) and each shard belongs
(same env id and image size as the manifest, its episodes the ones its entry names). Every
``file`` is a plain shard name inside the directory, never a path.

:func:`read_manifest` checks the manifest's own shape (types, shard names, no shard twice);
:func:`check_manifest` its plan and counts (a finished dataset); :func:`check_belongs` one
shard's header against its entry. Each failure is one :class:`DatasetError` line.
"""

from __future__ import annotations

import json
import os
import shlex
from pathlib import Path
from typing import Mapping

import numpy as np

import ocdrive_env
from ocdrive_env.spec import ENV_SCENES

from ocdrive_agents import files
from ocdrive_agents.cli import recorded_command_line
from ocdrive_agents.data.shards import SCHEMA_VERSION, SHARD_PATTERN, DatasetError, shard_name
from ocdrive_agents.files import TMP_SUFFIX

MANIFEST_NAME = "manifest.json"

KIND_COLLECTION = "collection"
KIND_DAGGER = "dagger"
KINDS: tuple[str, ...] = (KIND_COLLECTION, KIND_DAGGER)

SETTINGS_DIGEST = "settings_sha256"
"""The key (in a collection's manifest and as a root attribute of its shards) of the SHA-256 of
the collection's settings: a shard of another collection never passes for one of this one."""

_AGAIN = "the dataset is damaged, collect it again with --overwrite"


# --------------------------------------------------------------------------------------- writing
def write_manifest(directory: str | os.PathLike, manifest: Mapping) -> Path:
    """Write ``manifest.json`` into ``directory`` atomically (temporary file, then rename).

    ``schema_version`` and ``package_version`` are filled in when missing. The collection
    writes, besides, ``kind``, ``env_id``, ``scene``, ``driver``, ``expert``, ``noise``,
    ``image_size``, ``seed``, ``n_workers``, ``n_frames``, ``n_episodes``, ``n_shards``,
    ``shards`` (a list of ``{"file", "frames", "episodes", "first_episode"}``) and ``complete``.
    """
    directory = Path(directory)
    data = {"schema_version": SCHEMA_VERSION, "package_version": ocdrive_env.__version__}
    data.update(manifest)
    path = directory / MANIFEST_NAME
    try:
        files.write_json(path, data)
    except OSError as exc:
        raise DatasetError(f"cannot write {path}: {exc}; check the directory is writable") from None
    return path


# --------------------------------------------------------------------------------------- reading
def read_manifest(directory: str | os.PathLike) -> dict:
    """Read ``directory/manifest.json`` and check its shape: it exists and parses, has this schema
    version, a ``complete`` flag and a ``shards`` list whose entries are ``{"file": a shard name,
    "frames", "episodes", "first_episode": whole numbers}``, no shard twice."""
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
            raise DatasetError(f"{path} lacks {key!r}; {_AGAIN}")
    if not isinstance(data["complete"], bool):
        raise DatasetError(f"{path} has complete={data['complete']!r}, not true or false; {_AGAIN}")
    _check_entries(path, data["shards"])
    manifest_kind(data, path)
    return data


def _whole(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _check_entries(path: Path, shards) -> None:
    if not isinstance(shards, list):
        raise DatasetError(f"{path} has 'shards' of type {type(shards).__name__}, not a list; {_AGAIN}")
    seen: set[str] = set()
    for k, entry in enumerate(shards):
        if not isinstance(entry, dict):
            raise DatasetError(f"{path} has shards[{k}] = {entry!r}, not an object; {_AGAIN}")
        name = entry.get("file")
        if not isinstance(name, str) or not SHARD_PATTERN.fullmatch(name):
            raise DatasetError(f"{path} has shards[{k}] file {name!r}, not a shard name inside the dataset "
                               f"(like {shard_name(k)}); {_AGAIN}")
        if name in seen:
            raise DatasetError(f"{path} lists {name} twice; {_AGAIN}")
        seen.add(name)
        for key, low in (("frames", 1), ("episodes", 1), ("first_episode", 0)):
            if not _whole(entry.get(key)) or entry[key] < low:
                raise DatasetError(f"{path} has shards[{k}] ({name}) {key}={entry.get(key)!r}, not a whole number "
                                   f">= {low}; {_AGAIN}")


def manifest_kind(manifest: Mapping, path: Path | str = MANIFEST_NAME) -> str:
    """The dataset's kind (:data:`KINDS`): its ``kind``, or for manifests written before it
    existed, ``dagger`` when they say ``"dagger": true``, else ``collection``."""
    kind = manifest.get("kind")
    if kind is None:
        return KIND_DAGGER if manifest.get("dagger") is True else KIND_COLLECTION
    if kind not in KINDS:
        raise DatasetError(f"{path} has kind={kind!r}, not one of {', '.join(KINDS)}; {_AGAIN}")
    return kind


def resume_hint(manifest: Mapping, directory) -> str:
    """The command that finishes or repairs the collection of ``directory``.

    The manifest records the command line that collected the dataset (``command_line``;
    ``command`` in manifests written before that name), with the ``--out`` it was
    collected into; a copied or moved dataset is repaired where it is now, so a collection's
    hint names ``directory`` (a copy's hint used to name the original folder, which that command
    would have "repaired" instead). A DAgger aggregate lives inside its run (``<out>/data``) and
    is remade by the run: the hint of a copy says where that run is."""
    command = recorded_command_line(manifest)
    if not command:
        return (f"python -m ocdrive_agents.collect --out {shlex.quote(str(directory))} --resume "
                "(with the original settings)")
    try:
        words = shlex.split(command)
        at = words.index("--out") + 1
        out = Path(words[at])
    except (ValueError, IndexError):
        return f"{command} --resume"
    here = Path(directory)
    dagger = manifest.get("kind") == KIND_DAGGER or manifest.get("dagger") is True
    if _same_place(out / "data" if dagger else out, here):
        return f"{command} --resume"
    if dagger:
        return (f"{command} --resume (it remakes the aggregate of the run in {out}; {here} is a copy of it, "
                "copy it again from there)")
    words[at] = str(here)
    return f"{shlex.join(words)} --resume"


def _same_place(a: Path, b: Path) -> bool:
    try:
        return a.resolve() == b.resolve()
    except OSError:
        return os.path.abspath(a) == os.path.abspath(b)


# --------------------------------------------------------------------------- the plan and counts
def check_manifest(directory: Path, manifest: Mapping) -> str:
    """Check a finished dataset's manifest (read by :func:`read_manifest`): its env, its counts
    and its plan, by kind (see the module docstring). Returns the kind."""
    path = Path(directory) / MANIFEST_NAME
    kind = manifest_kind(manifest, path)
    env_id = manifest.get("env_id")
    if env_id not in ENV_SCENES:
        raise DatasetError(f"{path} has env_id={env_id!r}, not one of {', '.join(sorted(ENV_SCENES))}; {_AGAIN}")
    if "scene" in manifest and manifest["scene"] != ENV_SCENES[env_id]:
        raise DatasetError(f"{path} has scene={manifest['scene']!r} but env_id {env_id}; {_AGAIN}")
    size = manifest.get("image_size")
    if not (isinstance(size, list) and len(size) == 2 and all(_whole(v) and v > 0 for v in size)):
        raise DatasetError(f"{path} has image_size={size!r}, not [height, width]; {_AGAIN}")
    shards = manifest["shards"]
    if not shards:
        raise DatasetError(f"{directory} has no shards; collect it again with --overwrite")
    totals = {"n_shards": len(shards), "n_frames": sum(e["frames"] for e in shards),
              "n_episodes": sum(e["episodes"] for e in shards)}
    for key, total in totals.items():
        if not _whole(manifest.get(key)):
            raise DatasetError(f"{path} has {key}={manifest.get(key)!r}, not a whole number; {_AGAIN}")
        if manifest[key] != total:
            raise DatasetError(f"{path} says {key}={manifest[key]}, its shard list adds up to {total}; {_AGAIN}")
    if kind == KIND_COLLECTION:
        _check_collection_plan(path, manifest)
    else:
        _check_dagger_plan(path, manifest)
    return kind


def _check_collection_plan(path: Path, manifest: Mapping) -> None:
    """Every planned shard once, in plan order, the episodes numbered on from shard to shard, and
    all the frames asked for."""
    first = 0
    for k, entry in enumerate(manifest["shards"]):
        if entry["file"] != shard_name(k):
            raise DatasetError(f"{path} lists {entry['file']} as shard {k}, the plan has {shard_name(k)} there "
                               f"(shards missing, repeated or out of order); {_AGAIN}")
        if entry["first_episode"] != first:
            raise DatasetError(f"{path} has {entry['file']} start at episode {entry['first_episode']}, the shards "
                               f"before it end at episode {first - 1}; {_AGAIN}")
        first += entry["episodes"]
    requested = manifest.get("frames_requested")
    if not _whole(requested):
        raise DatasetError(f"{path} has frames_requested={requested!r}, not a whole number; {_AGAIN}")
    if manifest["n_frames"] != requested:
        raise DatasetError(f"{path} lists {manifest['n_frames']} frames, the collection asked for {requested} "
                           f"(shards missing); {_AGAIN}")


def _check_dagger_plan(path: Path, manifest: Mapping) -> None:
    """Shards in round order, episodes increasing and never twice, each round's frames as its
    record says, ``next_shard`` and ``next_episode`` beyond them all."""
    shards, rounds = manifest["shards"], manifest.get("rounds")
    if not isinstance(rounds, dict):
        raise DatasetError(f"{path} has rounds={rounds!r}, not an object; {_AGAIN}")
    last_round, next_first, by_round = 0, 0, {}
    for entry in shards:
        r = entry.get("round")
        if not _whole(r) or r < last_round or str(r) not in rounds:
            raise DatasetError(f"{path} has {entry['file']} in round {r!r}: not a recorded round, or listed after "
                               f"round {last_round}; {_AGAIN}")
        if entry["first_episode"] < next_first:
            raise DatasetError(f"{path} has {entry['file']} start at episode {entry['first_episode']}, before the "
                               f"end of the shards listed before it ({next_first}); {_AGAIN}")
        last_round, next_first = r, entry["first_episode"] + entry["episodes"]
        by_round[str(r)] = by_round.get(str(r), 0) + entry["frames"]
    for r, row in rounds.items():
        if not (isinstance(row, dict) and _whole(row.get("frames")) and _whole(row.get("dropped", 0))):
            raise DatasetError(f"{path} has rounds[{r!r}] = {row!r}, without whole frames and dropped; {_AGAIN}")
        if row["frames"] - row.get("dropped", 0) != by_round.get(r, 0):
            raise DatasetError(f"{path} lists {by_round.get(r, 0)} frames of round {r}, its record says "
                               f"{row['frames']} collected and {row.get('dropped', 0)} dropped; {_AGAIN}")
    numbers = [int(e["file"][len("shard-"):-len(".h5")]) for e in shards]
    for key, low in (("next_shard", max(numbers) + 1), ("next_episode", next_first)):
        if not _whole(manifest.get(key)) or manifest[key] < low:
            raise DatasetError(f"{path} has {key}={manifest.get(key)!r}, expected a whole number >= {low}; {_AGAIN}")


# ------------------------------------------------------------------------------------- a shard
def check_belongs(path: Path, manifest: Mapping, kind: str, entry: Mapping, info: Mapping) -> None:
    """Check that the shard ``path`` (``info``: what :func:`~ocdrive_agents.data.shards.check_shard`
    returned) is the one ``entry`` of ``manifest`` names: the manifest's env, image size, driver
    and settings, the episodes of the entry (a collection's exactly ``first_episode ..
    first_episode + episodes - 1``, an aggregate's starting at ``first_episode``), and for an
    aggregate the entry's round."""
    attrs = info["attrs"]
    what = (f"shard {path} belongs to another dataset" if kind == KIND_COLLECTION
            else f"shard {path} belongs to another aggregate")
    if attrs.get("env_id") != manifest["env_id"]:
        raise DatasetError(f"{what}: it was collected in {attrs.get('env_id')!r}, this one in {manifest['env_id']}")
    image = info["layout"].get("image")
    if image is not None and list(image[1][:2]) != list(manifest["image_size"]):
        raise DatasetError(f"{what}: its images are {list(image[1][:2])}, this dataset's {manifest['image_size']}")
    for key, label in (("driver", "driver"), (SETTINGS_DIGEST, "settings")):
        if key in attrs and key in manifest and attrs[key] != manifest[key]:
            raise DatasetError(f"{what}: its {label} differ ({attrs[key]!r} there, {manifest[key]!r} here)")
    index = np.asarray(info["episodes"]["index"], np.int64)
    first = entry["first_episode"]
    if kind == KIND_COLLECTION:
        wrong = not np.array_equal(index, np.arange(first, first + entry["episodes"]))
    else:
        wrong = index[0] != first or attrs.get("round") != entry.get("round")
    if wrong:
        raise DatasetError(f"{what}: it holds episodes {_span(index)}"
                           + (f" of round {attrs.get('round')!r}" if kind == KIND_DAGGER else "")
                           + f", the manifest lists episodes from {first}"
                           + (f" of round {entry.get('round')}" if kind == KIND_DAGGER else ""))


def _span(index: np.ndarray) -> str:
    return f"{index[0]}..{index[-1]}" if len(index) > 1 else str(index[0])


# ---------------------------------------------------------------------------------- the directory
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


def lock_directory(lock_path: Path, busy: str, error: type[Exception] | None = None):
    """:func:`ocdrive_agents.files.lock_directory` raising :class:`DatasetError` by default."""
    return files.lock_directory(lock_path, busy, error or DatasetError)


__all__ = ["MANIFEST_NAME", "KIND_COLLECTION", "KIND_DAGGER", "KINDS", "SETTINGS_DIGEST", "write_manifest",
           "read_manifest", "manifest_kind", "resume_hint", "check_manifest", "check_belongs", "dataset_files",
           "lock_directory"]

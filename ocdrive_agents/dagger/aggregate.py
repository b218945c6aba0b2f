"""The aggregate dataset of a DAgger run (``<out>/data``): round 0's import, the rounds appended,
the ``--max-frames`` bound, and its manifest.

The aggregate is a dataset as :func:`ocdrive_agents.data.dataset.open_dataset` reads it: the
fields of :data:`ocdrive_agents.data.episodes.FRAME_FIELDS` plus, per frame,
:data:`~ocdrive_agents.dagger.mixture.DAGGER_FIELDS` (``round``, ``expert_acted``,
``learner_action``). Round-0 shards are copies of the expert dataset with those columns added
(round 0, expert acted, no learner action). ``manifest.json`` lists per shard its round, and per
round what was collected and dropped (``rounds``), where the next shard and episode numbers
start, and where round 0 came from (``round0_source``); its ``kind`` is ``dagger``, the rule
:func:`~ocdrive_agents.data.dataset.open_dataset` checks it by (its shards in round order, each
round's frames as recorded: see :mod:`ocdrive_agents.data.manifest`).
"""

from __future__ import annotations

import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

import ocdrive_env
from ocdrive_env.expert import ExpertConfig
from ocdrive_env.spec import ENV_SCENES

from ocdrive_agents.cli import COMMAND_LINE_KEY, recorded_command_line, with_command_line_key
from ocdrive_agents.dagger.config import DaggerConfig
from ocdrive_agents.dagger.mixture import DAGGER_FIELDS, DaggerError
from ocdrive_agents.data.collect import Settings, collect
from ocdrive_agents.data.dataset import MANIFEST_NAME, DatasetError, check_shard, read_manifest
from ocdrive_agents.data.manifest import KIND_DAGGER
from ocdrive_agents.data.shards import copy_shard, rewrite_shard, shard_name
from ocdrive_agents.files import TMP_SUFFIX
from ocdrive_agents.perception.label import label

EXPERT_DIR = "expert-data"
"""Round 0's expert collection inside the run directory while it runs (removed once imported)."""

ROUND0_VALUES = {"round": 0, "expert_acted": True, "learner_action": -1}
"""The DAgger columns of an expert frame."""


def shard_entry(path: Path, round_index: int) -> dict:
    """The manifest entry of the shard ``path`` (checked) of round ``round_index``."""
    info = check_shard(path)
    return {"file": path.name, "frames": info["n_frames"], "episodes": info["n_episodes"],
            "first_episode": int(info["episodes"]["index"][0]), "round": int(round_index)}


# ------------------------------------------------------------------------------ round 0
def import_round0(cfg: DaggerConfig, out: Path, data_dir: Path, data: list[Path] | None,
                  src_manifests: list[dict] | None, progress: bool,
                  label_detector: bool = False) -> tuple[list[dict], dict, dict]:
    """Round 0's expert shards copied into ``data_dir`` with the DAgger columns: those of the
    datasets ``data`` (with manifests ``src_manifests``; never modified; the episodes of each
    directory after the last one's), or, without ``data``, of ``cfg.round0_frames`` frames
    collected here (into ``out/expert-data``, resumable; with ``label_detector`` then labelled
    with the learned detector's boxes by :func:`~ocdrive_agents.perception.label.label`, resumable
    too). Returns ``(entries, source record, stats)``."""
    t0 = time.perf_counter()
    if data is None:
        settings = Settings(env_id=cfg.env_id, frames=cfg.round0_frames, seed=cfg.seed, episode_s=cfg.episode_s,
                            image_size=tuple(cfg.image_size))
        staging = out / EXPERT_DIR
        again = staging.is_dir() and any(staging.iterdir())
        src_manifests = [collect(settings, staging, cfg.workers, resume=again, quiet=not progress)]
        data = [staging]
        source = {"collected": True, "settings": settings.record(), COMMAND_LINE_KEY: settings.command_line(staging)}
        if label_detector:
            label(str(staging), None)
            source["labelled"] = f"python -m ocdrive_agents.perception.label --data {staging}"
    else:
        source = {"collected": False, COMMAND_LINE_KEY: recorded_command_line(src_manifests[0]),
                  "n_frames": sum(m.get("n_frames", 0) for m in src_manifests)}
        source["path"] = str(data[0].resolve()) if len(data) == 1 else [str(d.resolve()) for d in data]
    columns = {name: np.array(ROUND0_VALUES[name], dtype) for name, dtype in DAGGER_FIELDS.items()}
    entries, offset = [], 0
    for src, manifest in zip(data, src_manifests):
        for e in manifest["shards"]:
            dst = copy_shard(src / e["file"], data_dir / shard_name(len(entries)), columns, attrs={"round": 0},
                             episode_offset=offset)
            entries.append(shard_entry(dst, 0))
        offset = max(int(x["first_episode"]) + int(x["episodes"]) for x in entries)
    frames = sum(e["frames"] for e in entries)
    stats = {"frames": frames, "episodes": sum(e["episodes"] for e in entries), "learner_frames": 0,
             "collisions": None, "beta": 1.0, "seconds_source": round(time.perf_counter() - t0, 2)}
    return entries, source, stats


# ------------------------------------------------------------------------------ the bound
def _pick_shards(mine: list[dict], excess: int, rng: np.random.Generator) -> tuple[set[str], dict | None, int]:
    """Shards of one round, in a seeded random order, dropped whole while they fit in ``excess``;
    returns ``(files dropped, the shard to cut or None, frames still to drop from it)``."""
    gone, left, cut = set(), excess, None
    for k in rng.permutation(len(mine)):
        e = mine[k]
        if e["frames"] <= left:
            gone.add(e["file"])
            left -= e["frames"]
        else:
            cut = e
            break
        if left == 0:
            break
    return gone, cut, left


def _cut_shard(data: Path, e: dict, left: int, rng: np.random.Generator, dst: Path) -> dict:
    """Drop ``left`` frames of the shard ``e``: a seeded random subset of its episodes and the end
    of one more (the frames kept stay a prefix); written to ``dst``, returns its entry."""
    info = check_shard(data / e["file"], e["frames"], e["episodes"])
    eps = [(int(i), int(n)) for i, n in zip(info["episodes"]["index"], info["episodes"]["length"])]
    keep = dict(eps)
    for j in rng.permutation(len(eps)):
        i, n = eps[j]
        if n <= left:
            del keep[i]
            left -= n
        else:
            keep[i] = n - left       # trim its end: the frames kept stay a prefix
            left = 0
        if left == 0:
            break
    rewrite_shard(data / e["file"], dst, keep)
    return shard_entry(dst, e["round"])


def bound(entries: list[dict], data: Path, max_frames: int, newest: int, seed: int,
          next_shard: int) -> tuple[list[dict], int, dict[int, int]]:
    """Drop frames of the oldest rounds first until the aggregate holds at most ``max_frames``.

    Within a round, shards are taken in a seeded random order (each shard is consecutive
    episodes, each at its own random training location) and dropped whole while they fit in
    the excess; the rest comes from one more shard: a seeded random subset of its episodes and
    the end of one more episode, so at most one shard per call is rewritten (under a new name).
    Returns ``(entries, next_shard, {round: frames dropped})``.
    """
    total = sum(e["frames"] for e in entries)
    dropped: dict[int, int] = {}
    while total > max_frames:
        excess = total - max_frames
        oldest = min(e["round"] for e in entries)
        mine = [e for e in entries if e["round"] == oldest]
        have = sum(e["frames"] for e in mine)
        if have <= excess:
            if oldest == newest:        # DaggerConfig keeps max_frames >= frames_per_round
                raise DaggerError(f"max_frames={max_frames} cannot hold round {newest}; raise --max-frames")
            entries = [e for e in entries if e["round"] != oldest]
            dropped[oldest] = dropped.get(oldest, 0) + have
            total -= have
            continue
        rng = np.random.default_rng([int(seed), 0xB0D, int(newest), int(oldest)])
        gone, cut, left = _pick_shards(mine, excess, rng)
        kept = []
        for e in entries:
            if e["file"] in gone:
                continue
            if cut is not None and e["file"] == cut["file"] and left > 0:
                e = _cut_shard(data, e, left, rng, data / shard_name(next_shard))
                next_shard += 1
            kept.append(e)
        entries = kept
        dropped[oldest] = dropped.get(oldest, 0) + excess
        total -= excess
    return entries, next_shard, dropped


# ------------------------------------------------------------------------------ the aggregate
@dataclass
class Aggregate:
    """What the aggregate's manifest records of its rounds (see the module docstring)."""

    shards: list[dict] = field(default_factory=list)
    """manifest entries: ``file``, ``frames``, ``episodes``, ``first_episode``, ``round``"""
    rounds: dict[str, dict] = field(default_factory=dict)
    """per round (its number as a string): what was collected and dropped"""
    next_shard: int = 0
    next_episode: int = 0
    source: dict | None = None
    """where round 0 came from"""

    @classmethod
    def read(cls, data_dir: Path) -> "Aggregate":
        """The aggregate in ``data_dir`` as its manifest says (empty without a manifest)."""
        if not (data_dir / MANIFEST_NAME).is_file():
            return cls()
        m = read_manifest(data_dir)
        return cls(shards=list(m["shards"]), rounds=dict(m["rounds"]), next_shard=int(m["next_shard"]),
                   next_episode=int(m["next_episode"]),
                   source=None if m["round0_source"] is None else with_command_line_key(m["round0_source"]))

    @property
    def n_frames(self) -> int:
        return int(sum(e["frames"] for e in self.shards))

    def by_round(self) -> dict[str, int]:
        """Frames of each round in the aggregate."""
        out: dict[str, int] = {}
        for e in self.shards:
            out[str(e["round"])] = out.get(str(e["round"]), 0) + int(e["frames"])
        return out

    def add_round(self, round_index: int, entries: list[dict], stats: dict, data_dir: Path,
                  max_frames: int | None, seed: int, started: float) -> None:
        """Append round ``round_index``'s shards, apply the ``max_frames`` bound (recording what each
        round lost under ``dropped``) and record ``stats`` with ``collect_s``, the seconds since
        ``started`` (a ``time.perf_counter()``)."""
        self.shards = self.shards + entries
        dropped: dict[int, int] = {}
        if max_frames is not None:
            self.shards, self.next_shard, dropped = bound(self.shards, data_dir, max_frames, round_index, seed,
                                                          self.next_shard)
        self.rounds[str(round_index)] = {**stats, "collect_s": round(time.perf_counter() - started, 2), "dropped": 0}
        for k, n in dropped.items():
            row = self.rounds[str(k)]
            self.rounds[str(k)] = {**row, "dropped": row.get("dropped", 0) + n}

    def manifest(self, cfg: DaggerConfig, command_line: str) -> dict:
        """The aggregate's ``manifest.json`` (for :func:`~ocdrive_agents.data.manifest.write_manifest`)."""
        return {"package_version": ocdrive_env.__version__, "kind": KIND_DAGGER, "dagger": True, "env_id": cfg.env_id,
                "scene": ENV_SCENES[cfg.env_id], "image_size": list(cfg.image_size), "seed": cfg.seed,
                "expert": asdict(ExpertConfig()), "round0_source": self.source,
                "n_frames": self.n_frames, "n_episodes": int(sum(e["episodes"] for e in self.shards)),
                "n_shards": len(self.shards), "shards": self.shards, "rounds": self.rounds,
                "next_shard": int(self.next_shard), "next_episode": int(self.next_episode), "complete": True,
                COMMAND_LINE_KEY: command_line}


def _listed(data: Path) -> set[str]:
    try:
        return {e["file"] for e in read_manifest(data)["shards"]}
    except DatasetError:
        return set()


def clean(data: Path) -> int:
    """Delete the shards (and temporary files) of ``data`` that its manifest does not list; returns
    how many files went."""
    keep = _listed(data)
    n = 0
    if data.is_dir():
        for p in data.iterdir():
            if p.name == MANIFEST_NAME:
                continue
            if p.name.endswith(TMP_SUFFIX) or (p.suffix == ".h5" and p.name not in keep):
                p.unlink()
                n += 1
    return n


def remove_staging(out: Path) -> None:
    """Remove round 0's expert collection once it is in the aggregate."""
    if (out / EXPERT_DIR).exists():
        shutil.rmtree(out / EXPERT_DIR)


__all__ = ["Aggregate", "EXPERT_DIR", "ROUND0_VALUES", "bound", "clean", "import_round0", "remove_staging",
           "shard_entry"]

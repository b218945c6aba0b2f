"""Collect a demonstration dataset: ``python -m ocdrive_agents.collect --frames N --out DIR``.

The job is a deterministic list of episodes: ``--frames`` is cut into episodes of
``--episode-s`` seconds (12 frames a second; the last one shorter), episode ``i`` is driven from
the seed ``SeedSequence([--seed, i])`` at a random training location, and consecutive episodes
are grouped into shards of a fixed size (:func:`plan_shards`, by the rule of
:mod:`ocdrive_agents.data.plan`). Worker processes (:func:`ocdrive_agents.workers.start_pool`)
take the shards one at a time, each reusing one environment, and write them through
:class:`ShardWriter` (a ``.tmp`` file renamed when complete), reporting every frame to the
progress bar. What is collected depends only on the settings, never on ``--workers``. A shard
whose worker dies (``kill -9``, the out-of-memory killer) is collected again, once, in a new
worker, with one warning line (a shard is seeded: the same bytes); a second loss stops the
collection with one line.

``manifest.json`` is written at the start with ``complete: false`` and rewritten at the end with
the counts and ``complete: true``. An interrupted run (Ctrl-C, a kill, a crash) keeps its
complete shards; the same command with ``--resume`` checks the settings match, deletes the
stray ``.tmp`` files, verifies every shard it finds in full (every chunk of every field and the
episodes table read through their checksums, and the shard's env, image size, driver, settings
and episodes, by index, seed and length, those of the plan; :func:`verify_kept`) and collects
again what is missing, damaged or another collection's. The result is the uninterrupted
collection, byte for byte.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
import traceback
from dataclasses import asdict, dataclass, field, is_dataclass
from pathlib import Path

import numpy as np

import ocdrive_env
from ocdrive_env.errors import OCDriveError
from ocdrive_env.expert import ExpertConfig
from ocdrive_env.locations import N_TEST
from ocdrive_env.spec import ENV_SCENES, FRAME_HZ, IMAGE_SIDE_PX, IMAGE_SIZE, frames_for

from ocdrive_agents import backends, cli, console, workers
from ocdrive_agents.cli import flag, no_flag
from ocdrive_agents.data.dataset import (KIND_COLLECTION, MANIFEST_NAME, SETTINGS_DIGEST, DatasetError, dataset_files,
                                         read_manifest, verify_shard)
from ocdrive_agents.data.manifest import lock_directory, write_manifest
from ocdrive_agents.data.shards import ShardWriter, shard_name
from ocdrive_agents.files import TMP_SUFFIX, unlock_directory
from ocdrive_agents.data.episodes import DRIVERS, EpisodeSpec, drive_episode, fits, make_env
from ocdrive_agents.data.noise import NoiseConfig
from ocdrive_agents.data.plan import MIN_SHARDS, SHARD_TARGET_FRAMES, episode_lengths, group_shards  # noqa: F401

LOCK_NAME = ".collect.lock"
LOCATIONS = ("train", "test")
MAX_FRAMES = 100_000_000      # 1e8 frames (about 3.2 simulated months; 530 GB of shards): the largest job accepted
PROG = "ocdrive_agents.collect"


# ------------------------------------------------------------------------------------ the plan
@dataclass(frozen=True)
class Settings:
    """What determines the dataset's contents (``--workers`` does not).

    Each field is a setting defined once: its metadata (:func:`~ocdrive_agents.cli.flag`) holds
    its doc, which is the help of its flag, and the flag, from which ``python -m
    ocdrive_agents.collect`` makes its argument (:func:`build_parser`) and the command line is
    rebuilt (:data:`FLAGS`). ``noise`` is set by :class:`~ocdrive_agents.data.noise.NoiseConfig`'s
    own flags (``--noise-*``), ``expert`` by none. ``env_id`` and ``frames`` have no default
    here (the command's ``--env`` has one). The fields are in the order ``--help`` lists their
    flags (the noise's after ``--seed``)."""

    env_id: str = field(metadata=flag(
        "--env", dest="env", choices=sorted(ENV_SCENES), default="OCDrive-Urban-v0",
        help="environment to drive in: the urban town or the highway circuit"))
    frames: int = field(metadata=flag(
        "--frames", type=cli.bounded_int(1, MAX_FRAMES), required=True, metavar="N",
        help=f"total frames to collect, 1..{MAX_FRAMES:.0e} ({FRAME_HZ:g} frames per simulated second; required)"))
    seed: int = field(default=0, metadata=flag(
        "--seed", type=cli.seed, metavar="N",
        help="job seed, 0..2**32-1; episode i is seeded by numpy SeedSequence([seed, i])"))
    episode_s: float = field(default=60.0, metadata=flag(
        "--episode-s", type=cli.seconds(1.0, 3600.0), metavar="S", shown_default="60 s",
        help="seconds per episode, 1..3600; each episode has a new training location, traffic and "
             "route, and the last one is shorter when --frames does not divide evenly"))
    image_size: tuple[int, int] = field(default=IMAGE_SIZE, metadata=flag(
        "--image-size", type=cli.image_size, metavar="HxW",
        help=f"camera image height x width in pixels, each {IMAGE_SIDE_PX[0]}..{IMAGE_SIDE_PX[1]}"))
    driver: str = field(default="expert", metadata=flag(
        "--driver", choices=DRIVERS,
        help="expert: its continuous command is executed; expert-pid: its discretised label is "
             "executed by the shared PID controller"))
    noise: NoiseConfig = field(default_factory=NoiseConfig, metadata=no_flag(
        "the noise injection; its own fields' flags set it (--noise-every, --noise-throttle, --noise-share)"))
    expert: ExpertConfig = field(default_factory=ExpertConfig, metadata=no_flag("the expert's settings"))
    locations: str = field(default="train", metadata=flag(
        "--locations", choices=LOCATIONS, shown_default="",
        help="train: a random training location per episode (default); test: the held-out locations in "
             "turn, for evaluation data (the offline study's test set; never train on it)"))

    def __post_init__(self) -> None:
        if self.env_id not in ENV_SCENES:
            raise OCDriveError(f"env_id={self.env_id!r} is not valid; choose one of {', '.join(sorted(ENV_SCENES))}")
        cli.check_whole("frames", self.frames, 1, MAX_FRAMES)
        cli.check_whole("seed", self.seed, 0, cli.SEED_MAX)
        cli.check_number("episode_s", self.episode_s, 1.0, 3600.0)
        object.__setattr__(self, "image_size", cli.check_image_size("image_size", self.image_size))
        if self.driver not in DRIVERS:
            raise OCDriveError(f"driver={self.driver!r} is not valid; choose one of {', '.join(DRIVERS)}")
        if self.locations not in LOCATIONS:
            raise OCDriveError(f"locations={self.locations!r} is not valid; choose one of {', '.join(LOCATIONS)}")

    @property
    def episode_frames(self) -> int:
        return max(1, frames_for(self.episode_s))

    def record(self) -> dict:
        """The settings as stored in (and compared against) the manifest."""
        return _jsonable({"env_id": self.env_id, "scene": ENV_SCENES[self.env_id], "frames_requested": self.frames,
                          "seed": self.seed, "episode_s": self.episode_s, "episode_frames": self.episode_frames,
                          "locations": self.locations,
                          "image_size": list(self.image_size), "driver": self.driver,
                          "noise": self.noise.record(), "expert": _config_dict(self.expert)})

    def digest(self) -> str:
        """SHA-256 (hex) of :meth:`record` without ``frames_requested``: of everything that decides
        what an episode of a given index and length holds (``--frames`` decides only how many
        there are). Its shards and manifest carry it as
        :data:`~ocdrive_agents.data.manifest.SETTINGS_DIGEST`."""
        record = {k: v for k, v in self.record().items() if k != "frames_requested"}
        return hashlib.sha256(json.dumps(record, sort_keys=True).encode()).hexdigest()

    def command_line(self, out: Path) -> str:
        """The command line that collects exactly this dataset into ``out`` (the manifest's
        ``command_line``): the flag of each setting, then the noise flags of what the manifest
        records (:meth:`NoiseConfig.record`: ``--noise-share`` only off its default)."""
        noise = self.noise.record()
        return cli.command_line(PROG, self, FLAGS, extra={**{spec.option: noise.get(name) for name, spec
                                                             in cli.flags_of(NoiseConfig).items()},
                                                          "--out": str(out)})

    def command(self, out: Path) -> str:
        """Deprecated: the old name of :meth:`command_line`."""
        import warnings

        warnings.warn("Settings.command() is deprecated: it is Settings.command_line() now", DeprecationWarning,
                      stacklevel=2)
        return self.command_line(out)


FLAGS: dict[str, str] = cli.flag_names(Settings)
"""Settings field -> its command-line flag (the command line is rebuilt from these), from the
fields (:func:`~ocdrive_agents.cli.flag_names`); the noise flags are
:class:`~ocdrive_agents.data.noise.NoiseConfig`'s."""


@dataclass(frozen=True)
class ShardPlan:
    index: int
    file: str
    episodes: tuple[EpisodeSpec, ...]

    @property
    def frames(self) -> int:
        return sum(e.frames for e in self.episodes)

    def entry(self) -> dict:
        return {"file": self.file, "frames": self.frames, "episodes": len(self.episodes),
                "first_episode": self.episodes[0].index}


def _config_dict(cfg) -> dict:
    return asdict(cfg) if is_dataclass(cfg) else dict(vars(cfg))


def _jsonable(obj):
    return json.loads(json.dumps(obj))


def episode_seed(seed: int, index: int) -> int:
    """The seed of episode ``index`` of a job with ``seed``."""
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1, np.uint32)[0])


def plan_episodes(settings: Settings) -> list[EpisodeSpec]:
    """The job's episodes, in order: ``frames`` cut into ``episode_frames`` pieces, last one shorter."""
    n_test = N_TEST[ENV_SCENES[settings.env_id]]
    specs = []
    for i, frames in enumerate(episode_lengths(settings.frames, settings.episode_frames)):
        specs.append(EpisodeSpec(env_id=settings.env_id, index=i, seed=episode_seed(settings.seed, i), frames=frames,
                                 image_size=tuple(settings.image_size), driver=settings.driver,
                                 noise=settings.noise, expert=settings.expert,
                                 location="train" if settings.locations == "train" else f"test-{i % n_test}"))
    return specs


def plan_shards(settings: Settings) -> list[ShardPlan]:
    """Group the episodes into shards of ``E`` consecutive episodes, ``E`` = the number that makes
    about :data:`SHARD_TARGET_FRAMES` frames, lowered so a job has at least :data:`MIN_SHARDS`
    shards when it has that many episodes (:func:`ocdrive_agents.data.plan.group_shards`)."""
    groups = group_shards(plan_episodes(settings), settings.episode_frames)
    return [ShardPlan(k, shard_name(k), tuple(group)) for k, group in enumerate(groups)]


def shard_attrs(settings: Settings, plan: ShardPlan) -> dict:
    """The root attributes of the shard ``plan`` of the collection ``settings``."""
    return {"env_id": settings.env_id, "image_size": list(settings.image_size), "driver": settings.driver,
            "shard": plan.index, "first_episode": plan.episodes[0].index, SETTINGS_DIGEST: settings.digest()}


def verify_kept(path: Path, plan: ShardPlan, settings: Settings) -> None:
    """Check the shard ``path`` in full: every checksum (:func:`~ocdrive_agents.data.shards.verify_shard`)
    and that it is ``plan``'s shard of the collection ``settings`` (its attributes as
    :func:`shard_attrs`, minus the settings digest that shards written before it lack, and its
    episodes' indices, seeds and lengths those of the plan). Raises :class:`DatasetError`."""
    info = verify_shard(path, plan.frames, len(plan.episodes))
    attrs, table = info["attrs"], info["episodes"]
    want = shard_attrs(settings, plan)
    digest = want.pop(SETTINGS_DIGEST)
    diffs = [f"{key} {attrs.get(key)!r}, the plan's {value!r}" for key, value in want.items() if attrs.get(key) != value]
    if attrs.get(SETTINGS_DIGEST, digest) != digest:
        diffs.append("collected with other settings (seed, episode length, locations, noise or expert)")
    planned = {"index": [e.index for e in plan.episodes], "seed": [e.seed for e in plan.episodes],
               "length": [e.frames for e in plan.episodes], "driver": [settings.driver] * len(plan.episodes)}
    for key, value in planned.items():
        wrong = [j for j, (got, planned_value) in enumerate(zip(table[key], value)) if got != planned_value]
        if wrong:
            j = wrong[0]
            diffs.append(f"episode {plan.episodes[j].index} has {key} {table[key][j]!r}, the plan's {value[j]!r}")
    if diffs:
        raise DatasetError(f"shard {path} is not this collection's ({'; '.join(diffs[:2])})")


# ------------------------------------------------------------------------------------ workers
_TASK_ENV: list = [None]


def _shard_task(task: tuple) -> tuple:
    """One shard as a task of a worker (:class:`ocdrive_agents.workers.WorkerPool`, or Ray's,
    :func:`ocdrive_agents.backends.map_unordered`): drive and write it, reusing the worker's
    environment, telling the parent the frames recorded as it goes (:func:`ocdrive_agents.workers.report`:
    the pool's workers only). Returns ``("done", index, frames, episodes)`` or, for an exception,
    ``("error", index, line, traceback, is an OCDriveError)``."""
    plan, path, attrs = task
    try:
        with ShardWriter(path, attrs=attrs) as writer:
            for spec in plan.episodes:
                env = _TASK_ENV[0]
                if env is None or not fits(env, spec.env_id, spec.image_size):
                    env = _TASK_ENV[0] = make_env(spec)
                writer.write(drive_episode(spec, progress=workers.report, env=env))
        return ("done", plan.index, writer.n_frames, writer.n_episodes)
    except Exception as exc:  # noqa: BLE001 - raised in the main process as one line (_handle)
        return ("error", plan.index, f"{type(exc).__name__}: {exc}", traceback.format_exc(),
                isinstance(exc, OCDriveError))


def _relocate_shard(task: tuple, folder: Path) -> tuple:
    plan, _, attrs = task
    return plan, str(folder / plan.file), attrs


def _handle(msg: tuple, bar, remaining: set[int], n_todo: int) -> None:
    """Act on a worker's message: progress, a finished shard, or an error (raised as one line)."""
    kind = msg[0]
    if kind == "progress":
        bar.update(msg[1])
    elif kind == "done":
        remaining.discard(msg[1])
        console.get_logger("collect").debug(f"shard {msg[1]} complete ({n_todo - len(remaining)} of {n_todo})")
        bar.set_postfix_str(f"{n_todo - len(remaining)}/{n_todo} shards", refresh=False)
    elif kind == "error":
        _, k, line, tb, user_error = msg
        if not user_error:
            sys.stderr.write(tb)
        raise DatasetError(f"collecting shard {k} failed: {line}; complete shards are kept, "
                           "fix the cause and rerun with --resume")


def _run_ray(todo: list[ShardPlan], out: Path, settings: Settings, n_workers: int, bar,
             backend: backends.Backend) -> None:
    """The shards of ``todo`` as Ray tasks (progress by shard; files as the local workers write them)."""
    frames = {plan.index: plan.frames for plan in todo}
    remaining, out = set(frames), out.absolute()         # Ray workers have their own cwd
    tasks = [(plan, str(out / plan.file), shard_attrs(settings, plan)) for plan in todo]
    for msg in backends.map_unordered(_shard_task, tasks, backend, n_workers, relocate=_relocate_shard, out=out):
        if msg[0] == "done":
            bar.update(frames[msg[1]])
        _handle(msg, bar, remaining, len(todo))


def _run_pool(todo: list[ShardPlan], out: Path, settings: Settings, n_workers: int, bar) -> None:
    """The shards of ``todo`` in this machine's worker processes (:func:`ocdrive_agents.workers.start_pool`),
    the bar moved by every frame they report; a shard whose worker dies is collected again, once,
    in a new worker (:class:`~ocdrive_agents.workers.WorkerPool`)."""
    tasks = [(plan, str(out / plan.file), shard_attrs(settings, plan)) for plan in todo]
    remaining = {plan.index for plan in todo}
    shown = [0] * len(todo)                 # the frames of each shard's attempt now on the bar

    def progress(k: int, frames: int | None) -> None:
        if frames is None:                  # its worker died: the shard starts again from its first frame
            frames = -shown[k]
        shown[k] += frames
        bar.update(frames)

    with workers.start_pool(max(1, min(n_workers, len(todo)))) as pool:
        for msg in pool.imap_unordered(_shard_task, tasks, progress=progress):
            _handle(msg, bar, remaining, len(todo))


def _run_workers(todo: list[ShardPlan], out: Path, settings: Settings, n_workers: int, total_frames: int,
                 done_frames: int, quiet: bool = False, backend: backends.Backend | None = None) -> None:
    """Collect the shards of ``todo`` on ``backend`` with one progress bar (by frame) of the whole
    collection. A shard that loses its worker twice stops the collection with one line
    (:class:`~ocdrive_agents.workers.WorkerError`, saying to rerun with ``--resume``)."""
    from tqdm import tqdm

    backend = backend or backends.current()
    try:
        with tqdm(total=total_frames, initial=done_frames, unit="frame", desc=f"collect {ENV_SCENES[settings.env_id]}",
                  dynamic_ncols=True, smoothing=0.05, mininterval=0.5, file=sys.stderr, disable=quiet) as bar:
            if backend.is_ray:
                _run_ray(todo, out, settings, n_workers, bar, backend)
            else:
                _run_pool(todo, out, settings, n_workers, bar)
    except workers.WorkerError as exc:      # the same command again would be refused: it needs --resume
        raise workers.lost_again(exc.what, exc.n_done, exc.n_jobs, rerun="rerun with --resume") from None


# ------------------------------------------------------------------------------ the directory
def _contents(out: Path) -> list[Path]:
    return [p for p in out.iterdir() if p.name != LOCK_NAME] if out.is_dir() else []


def _lock(out: Path):
    """Hold ``out/.collect.lock`` so two collections never write one directory. Returns the fd."""
    return lock_directory(out / LOCK_NAME, f"another collection is writing to {out} right now; wait for it or stop it")


def _manifest(settings: Settings, plans: list[ShardPlan], out: Path, n_workers: int, complete: bool,
              done: set[int], extra: dict | None = None) -> dict:
    data = {"package_version": ocdrive_env.__version__, "kind": KIND_COLLECTION, **settings.record(),
            SETTINGS_DIGEST: settings.digest(), "n_workers": n_workers,
            "n_frames": sum(p.frames for p in plans if p.index in done),
            "n_episodes": sum(len(p.episodes) for p in plans if p.index in done),
            "n_shards": len(plans), "shards": [p.entry() for p in plans], "complete": complete,
            cli.COMMAND_LINE_KEY: settings.command_line(out)}
    data.update(extra or {})
    return data


def _compare(old: dict, settings: Settings, plans: list[ShardPlan], out: Path) -> None:
    new = settings.record()
    flags = {**FLAGS, "frames_requested": "--frames", "noise": "--noise-every / noise config",
             "expert": "expert config", "episode_frames": "--episode-s", "scene": "--env"}
    diffs = []
    for k, v in new.items():
        was = old.get(k)
        if was == v:
            continue
        if isinstance(v, dict) and isinstance(was, dict):
            label = "noise config" if k == "noise" else flags.get(k, k)
            diffs += [f"{label} {key} {was.get(key)!r} there, {v.get(key)!r} here"
                      for key in sorted(set(v) | set(was)) if was.get(key) != v.get(key)]
        else:
            diffs.append(f"{flags.get(k, k)} {was!r} there, {v!r} here")
    if diffs:
        raise DatasetError(f"cannot --resume {out}: it was collected with other settings ({'; '.join(diffs[:3])}); "
                           f"rerun with its settings ({cli.recorded_command_line(old) or 'see its manifest.json'}) or pass --overwrite")
    if _jsonable([p.entry() for p in plans]) != old.get("shards"):
        raise DatasetError(f"cannot --resume {out}: its shard layout differs from what this ocdrive plans "
                           f"(written by ocdrive {old.get('package_version')}); pass --overwrite to collect it again")


def collect(settings: Settings, out: str | os.PathLike, n_workers: int, resume: bool = False,
            overwrite: bool = False, quiet: bool = False, backend: backends.Backend | None = None) -> dict:
    """Collect (or finish) the dataset ``settings`` describes into ``out``; returns its manifest.

    With ``resume``, the shards already in ``out`` are kept only when they pass
    :func:`verify_kept`; the others are collected again.

    Raises :class:`DatasetError` for a directory that is in the way (existing data without
    ``resume``/``overwrite``, other settings on resume, a collection already running there) and
    :class:`KeyboardInterrupt` when interrupted (complete shards are kept). ``backend``
    (default :func:`ocdrive_agents.backends.current`) says where the shards are driven.
    """
    out = Path(out)
    say = console.get_logger("collect").info
    plans = plan_shards(settings)
    existing, old = _check_out(out, settings, plans, resume, overwrite)
    backend = backend or backends.current()
    if backend.is_ray:                    # a cluster that does not answer is refused before anything is written
        backends.connect(backend, n_workers)
    out.mkdir(parents=True, exist_ok=True)
    lock_fd = _lock(out)
    try:
        _clear(out, overwrite and bool(existing), say)
        done = _kept_shards(out, plans, settings, say) if old is not None else set()
        todo = [p for p in plans if p.index not in done]
        if old is not None:
            say(f"--resume: {len(done)} of {len(plans)} shards complete, {len(todo)} to collect")
        if todo:
            say(f"collect: {sum(p.frames for p in todo)} frames of {settings.env_id} in "
                f"{sum(len(p.episodes) for p in todo)} episodes, {len(todo)} shards, "
                f"{max(1, min(n_workers, len(todo)))} worker(s){_on(backend)} -> {out}")
        write_manifest(out, _manifest(settings, plans, out, n_workers, False, done))
        t0 = time.perf_counter()
        total = sum(p.frames for p in plans)
        done_frames = sum(p.frames for p in plans if p.index in done)
        if todo:
            _run_workers(todo, out, settings, n_workers, total, done_frames, quiet, backend)
        elapsed = time.perf_counter() - t0
        collected = total - done_frames
        stats = {"last_run": {"n_workers": min(n_workers, max(len(todo), 1)), "frames": collected,
                              "elapsed_s": round(elapsed, 3),
                              "frames_per_s": round(collected / elapsed, 2) if collected and elapsed > 0 else None}}
        manifest = _manifest(settings, plans, out, n_workers, True, {p.index for p in plans}, stats)
        write_manifest(out, manifest)
        return manifest
    finally:
        unlock_directory(out / LOCK_NAME, lock_fd)


def _on(backend: backends.Backend | None) -> str:
    backend = backend or backends.current()
    return f" on {backend.describe()}" if backend.is_ray else ""


def _check_out(out: Path, settings: Settings, plans: list[ShardPlan], resume: bool,
               overwrite: bool) -> tuple[list[Path], dict | None]:
    """What ``out`` holds (its files, and with ``resume`` its manifest, checked to be this
    collection's), after checking that this collection may write there; touches nothing."""
    if out.exists() and not out.is_dir():
        raise DatasetError(f"--out {out} exists and is not a directory; choose a directory path")
    existing = _contents(out)
    has_manifest = (out / MANIFEST_NAME).is_file()
    if existing and not (resume or overwrite):
        what = "a dataset" if has_manifest else f"{len(existing)} files"
        raise DatasetError(f"--out {out} already holds {what}; pass --resume to continue it, --overwrite to "
                           "replace it, or choose another --out")
    foreign = [p for p in existing if p not in set(dataset_files(out))]
    if existing and overwrite and not has_manifest and foreign:
        raise DatasetError(f"--overwrite: {out} holds files that are not an OCDrive dataset (e.g. {foreign[0].name}); "
                           "refusing to delete them, choose another --out")
    if resume and not has_manifest and all(p.name.endswith(TMP_SUFFIX) for p in existing):
        existing = []       # killed before its first manifest was in place: only cut-off writes, start afresh
    if existing and resume and not has_manifest:
        raise DatasetError(f"cannot --resume {out}: it has no {MANIFEST_NAME}; pass --overwrite to start again "
                           "or choose another --out")
    old = read_manifest(out) if (existing and resume) else None
    if old is not None:
        _compare(old, settings, plans, out)
    return existing, old


def _clear(out: Path, overwrite: bool, say) -> None:
    """Delete the old dataset (``overwrite``) and the ``.tmp`` files of writes cut off midway."""
    if overwrite:
        for p in dataset_files(out):
            p.unlink()
        say(f"--overwrite: removed the old dataset in {out}")
    for p in out.iterdir():
        if p.name.endswith(TMP_SUFFIX):
            p.unlink()                                  # a shard (or manifest) cut off mid-write


def _kept_shards(out: Path, plans: list[ShardPlan], settings: Settings, say) -> set[int]:
    """The indices of the planned shards in ``out`` that pass :func:`verify_kept`; the others,
    and shard files the plan does not name, are deleted."""
    done: set[int] = set()
    for plan in plans:
        path = out / plan.file
        if not path.exists():
            continue
        try:
            verify_kept(path, plan, settings)
            done.add(plan.index)
        except DatasetError as exc:
            say(f"--resume: {exc}; collecting it again")
            path.unlink()
    planned = {plan.file for plan in plans}
    for path in dataset_files(out):
        if path.name != MANIFEST_NAME and path.name not in planned:
            say(f"--resume: {path} is no shard of this collection's plan; deleting it")
            path.unlink()
    return done


# ------------------------------------------------------------------------------------ the CLI
def build_parser() -> argparse.ArgumentParser:
    """The command's flags: each setting's (:class:`Settings`' fields, and after ``--seed`` the
    noise's, :class:`~ocdrive_agents.data.noise.NoiseConfig`'s), made from its field, with the
    run's own (where it writes, how many workers, the backend, --resume/--overwrite) among them."""
    p = cli.Parser(prog="python -m ocdrive_agents.collect",
                description="Collect a demonstration dataset: the privileged expert drives random routes through "
                            "training locations, with periodic noise injection, and every frame is written to "
                            "HDF5 shards in --out (plus manifest.json). The result depends only on the settings, "
                            "not on --workers.",
                epilog="Exit codes: 0 done, 1 error (message on stderr), 2 bad arguments (nothing written), "
                       "130 interrupted (complete shards kept; rerun the same command with --resume).")
    after = {"frames": _add_out, "seed": _add_noise}      # the run's own flags and the noise's, after these
    for name, spec in cli.flags_of(Settings).items():
        cli.add_flag(p, spec)
        if name in after:
            after[name](p)
    console.add_verbosity(p, "print only the final line: no plan, no progress bar")
    backends.add_arguments(p)
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--resume", action="store_true",
                      help="continue an interrupted collection in --out (same settings required): keep its complete "
                           "shards, delete stray .tmp files, collect the missing or damaged shards")
    mode.add_argument("--overwrite", action="store_true",
                      help="delete the dataset already in --out (its manifest and shards) and collect from scratch")
    return p


def _add_out(p: argparse.ArgumentParser) -> None:
    cores = os.cpu_count() or 1
    p.add_argument("--out", type=Path, required=True, metavar="DIR",
                   help="dataset directory to write, created if missing; must be empty unless --resume or "
                        "--overwrite (required)")
    p.add_argument("--workers", type=cli.positive_int, default=cores, metavar="N",
                   help=f"worker processes; does not change the data (default: the number of CPU cores, {cores} here)")


def _add_noise(p: argparse.ArgumentParser) -> None:
    for spec in cli.flags_of(NoiseConfig).values():
        cli.add_flag(p, spec)


def settings_of(args: argparse.Namespace) -> Settings:
    """The :class:`Settings` of parsed arguments (:func:`build_parser`): each setting's flag and
    the noise's; :class:`~ocdrive_agents.cli.UsageError` for a bad value."""
    try:
        return Settings(**cli.settings_of(args, Settings), noise=NoiseConfig(**cli.settings_of(args, NoiseConfig)))
    except OCDriveError as exc:
        raise cli.UsageError(str(exc)) from None


def _interrupted(args: argparse.Namespace) -> str:
    kept = sum(1 for _ in Path(args.out).glob("shard-*.h5")) if Path(args.out).is_dir() else 0
    return (f"interrupted: {kept} complete shards kept in {args.out}; run the same command with --resume "
            "to finish")


def _run(args: argparse.Namespace) -> int:
    settings = settings_of(args)
    t0 = time.perf_counter()
    manifest = collect(settings, args.out, args.workers, resume=args.resume, overwrite=args.overwrite,
                       quiet=args.quiet, backend=backends.from_args(args))
    elapsed = time.perf_counter() - t0
    run = manifest.get("last_run", {})
    rate = ""
    if run.get("frames_per_s"):
        rate = f", {run['frames_per_s']:.0f} frames/s with {run['n_workers']} worker{'s' if run['n_workers'] != 1 else ''}"
    print(f"wrote {manifest['n_frames']} frames ({manifest['n_episodes']} episodes, {manifest['n_shards']} shards) "
          f"to {args.out} in {elapsed:.1f} s{rate}")
    return cli.EXIT_OK


def main(argv: list[str] | None = None) -> int:
    """``python -m ocdrive_agents.collect``; returns the exit code."""
    return cli.run_main(build_parser(), argv, _run, interrupted=_interrupted)


# the argument types dagger still imports from here (until it moves to ocdrive_agents.cli)
_Parser, _positive_int, _nonneg_int, _seed, _seconds, _image_size = (cli.Parser, cli.positive_int, cli.nonneg_int,
                                                                     cli.seed, cli.seconds, cli.image_size)
FPS = FRAME_HZ

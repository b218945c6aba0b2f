"""Export demonstrations to Minari, Farama's dataset format for Gymnasium envs:
``python -m ocdrive_agents.export --to minari --data data/urban --dataset-id ocdrive/urban-expert-v0``.

Our HDF5 shards stay the primary store; the export writes a Minari dataset that
``minari.load_dataset`` and its tooling read, with the env spec recorded so that
``dataset.recover_environment()`` makes the same env (same box stream and image size).

One Minari episode per recorded episode of ``T`` frames:

* ``observations``: the ``T`` frames under the env's own observation keys and dtypes (``image``,
  ``boxes``, ``box_mask``, ``box_class``, ``box_score``, ``speed`` and, when recorded,
  ``command``), the box stream chosen with ``--boxes``;
* ``actions``: the expert's clean discrete label (what behavioural cloning learns) of the first
  ``T - 1`` frames; what was really executed (the continuous command, with the injected noise)
  is in ``infos["executed_command"]``;
* ``rewards``: the env's reward of each of those steps (progress minus the collision and
  off-road penalties; datasets collected before rewards were recorded cannot be exported);
* ``terminations`` all false, ``truncations`` true on the last step (episodes end on time);
  an episode of one frame (a collection's last, when ``--frames`` is not a multiple of the
  episode length) is an episode of no step: one observation, no action;
* ``infos`` (``T`` rows): ``executed_command``, ``expert_command``, ``noise``, ``after_noise``,
  ``pose``, ``time_s``, ``collision`` and, when recorded, the expert's relevant object:
  ``relevant_id`` (its first agent id, -1 none) and ``relevant`` (``uint8[K]``, 1 on the rows of
  the exported box stream that show it).

Images are stored losslessly (no JPEG encoding). Every export holds exactly what its source
holds: every episode, every frame (checked in the written file before it is moved into place).

What survives a failure: the dataset is built in a temporary folder of its own inside the Minari
root (``.ocdrive-export-tmp/<id>``, one per dataset id, held by a lock: two exports into one root
never share one, and a second export of the same id at once is refused) and moved into place when
complete and checked, so an interrupted export leaves no dataset that looks whole. A dataset it
replaces (``--overwrite``) is renamed aside first and deleted only once the new one is in place
(:func:`~ocdrive_agents.files.replace_directory`; a kill between the two renames leaves it in the
temporary folder, from which the next export of that id puts it back). The export refuses to
start when the root's disk has not the room the dataset needs, and the HDF5 file is written by a
child process, so that a disk that fills up anyway (HDF5 crashes on a full disk) ends in one line
and no temporary folder either.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import re
import shutil
import signal
import warnings
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ocdrive_env.errors import OCDriveError
from ocdrive_env.spec import BOX_STREAMS

from ocdrive_agents import console
from ocdrive_agents.data.dataset import Dataset, open_dataset
from ocdrive_agents.files import lock_directory, recover_directory, replace_directory, unlock_directory

FORMATS = ("minari",)
INFO_FIELDS = ("executed_command", "expert_command", "noise", "after_noise", "pose", "time_s", "collision",
               "relevant_id")
BOX_KEYS = ("boxes", "box_mask", "box_class", "box_score")
TMP_ROOT = ".ocdrive-export-tmp"
"""The folder of the Minari root that holds the exports being built, one folder (and lock) per id."""
ID_PATTERN = re.compile(r"(?:[-\w][-\w/]*[-\w]/)?[-\w]+-v\d+")
"""A Minari dataset id with a version: ``(namespace/)name-vN``, what ``minari``'s own parser
accepts (its namespace has two characters or more; names and namespaces are letters, digits,
``_`` and ``-``, no dots), with the version it leaves optional required."""
ID_EXAMPLE = "ocdrive/urban-expert-v0"
SPACE_MARGIN = 1.1
"""The room an export needs is the raw size of what it stores times this, plus :data:`SPACE_SLACK_BYTES`
(Minari stores the arrays uncompressed; HDF5 adds its metadata)."""
SPACE_SLACK_BYTES = 1 << 20
STEP_DTYPES = {"actions": np.int64, "rewards": np.float64, "terminations": np.bool_, "truncations": np.bool_}
"""Minari's per-step arrays of an episode as the export stores them (an episode of no step holds them empty)."""


class ExportError(OCDriveError):
    """An export cannot be made: one line saying why and what to do."""


def _env(ds: Dataset, boxes: str):
    """The env the dataset was collected in, with ``boxes`` and its image size."""
    import gymnasium

    import ocdrive_env  # noqa: F401  (registers the envs)

    size = tuple(ds.manifest.get("image_size") or ())
    return gymnasium.make(ds.manifest["env_id"], boxes=boxes, image_size=size)


def _observations(rows: dict[str, np.ndarray], space, boxes: str) -> dict[str, np.ndarray]:
    """The env's observation dict for the rows of one episode, cast to its spaces."""
    out = {}
    for key, sub in space.spaces.items():
        name = f"{boxes}_{key}" if key in BOX_KEYS else key
        if name not in rows:
            raise ExportError(f"the dataset has no {name!r} field, which the env's observation {key!r} needs; "
                              "recollect it with this version of python -m ocdrive_agents.collect")
        out[key] = np.asarray(rows[name]).astype(sub.dtype).reshape((len(rows[name]),) + sub.shape)
    return out


def episode_buffers(ds: Dataset, space, boxes: str):
    """One ``minari`` ``EpisodeBuffer`` per episode of ``ds``, in order (read one episode at a
    time), episodes of one frame included (no step: one observation, empty actions)."""
    from minari.data_collector.episode_buffer import EpisodeBuffer

    wanted = set(space.spaces) - set(BOX_KEYS) | {f"{boxes}_{k}" for k in BOX_KEYS}
    relevant = f"{boxes}_relevant"
    fields = sorted((wanted | {"label", "reward", relevant} | set(INFO_FIELDS)) & set(ds.field_info))
    for j, ep in enumerate(ds.episodes):
        n = int(ep["length"])
        rows = ds.get(np.arange(ep["start"], ep["start"] + n), fields)
        trunc = np.zeros(n - 1, bool)
        trunc[-1:] = True                       # no step (one frame): nothing to mark
        infos = {k: rows[k] for k in INFO_FIELDS if k in rows}
        if relevant in rows:
            infos["relevant"] = rows[relevant]
        yield EpisodeBuffer(
            id=None, seed=int(ep["seed"]), options={"location": str(ep["location"])},
            observations=_observations(rows, space, boxes), actions=rows["label"][:-1].astype(np.int64),
            rewards=rows["reward"][1:].astype(np.float64).tolist(), terminations=np.zeros(n - 1, bool).tolist(),
            truncations=trunc.tolist(), infos=infos)


def check_dataset_id(dataset_id: str, error: type[Exception], prefix: str = "--dataset-id ") -> str:
    """``dataset_id`` if it is an id Minari takes, with a version (:data:`ID_PATTERN`), else
    ``error`` saying what one looks like."""
    if not isinstance(dataset_id, str) or not ID_PATTERN.fullmatch(dataset_id):
        raise error(f"{prefix}{dataset_id!r} is not a Minari id with a version (namespace/name-vN, letters, "
                    f"digits, _ and - only; a namespace of two characters or more); use e.g. {ID_EXAMPLE}")
    return dataset_id


def _dataset_id_arg(text: str) -> str:
    return check_dataset_id(text, argparse.ArgumentTypeError, prefix="")


def export_minari(data: str | os.PathLike | Sequence[str | os.PathLike], dataset_id: str, boxes: str = "gt",
                  root: str | os.PathLike | None = None, overwrite: bool = False, progress: bool = False) -> Path:
    """Write the dataset(s) ``data`` as the Minari dataset ``dataset_id`` under ``root`` (default:
    Minari's own, ``$MINARI_DATASETS_PATH`` or ``~/.minari/datasets``); returns its directory.
    See the module docstring for what a failure leaves (nothing that looks like a dataset)."""
    if boxes not in BOX_STREAMS:
        raise ExportError(f"--boxes {boxes!r} is not a box stream; choose one of {', '.join(BOX_STREAMS)}")
    check_dataset_id(dataset_id, ExportError)
    ds = open_dataset(data)
    if "reward" not in ds.field_info:
        raise ExportError(f"{ds.directory} was collected before rewards were recorded; recollect it with "
                          "python -m ocdrive_agents.collect to export it")
    root = Path(root if root is not None else os.environ.get("MINARI_DATASETS_PATH",
                                                             Path.home() / ".minari" / "datasets"))
    root = Path(os.path.abspath(root.expanduser()))     # Minari resolves a relative root against itself twice
    final = root / dataset_id
    work = root / TMP_ROOT / dataset_id.replace("/", "+")
    lock = work.with_name(work.name + ".lock")
    fd = _lock(lock, f"another export of {dataset_id} into {root} is running (it holds {lock}); wait for it "
                     "or choose another --dataset-id")
    try:
        recover_directory(final, work / REPLACED)   # an --overwrite cut between its two renames
        shutil.rmtree(work, ignore_errors=True)      # what an export of this id killed before left
        if final.exists() and not overwrite:
            raise ExportError(f"{final} exists already; pass --overwrite to replace it or choose another --dataset-id")
        env = _env(ds, boxes)
        try:
            _check_room(ds, env.observation_space, root)
            work.mkdir(parents=True)
            _in_child(lambda say: _build(ds, env, dataset_id, boxes, work, say if progress else None), root)
            built = work / dataset_id
            _check_holds(ds, built, env.observation_space)
            _place(built, final, root, dataset_id, work)
        finally:
            env.close()
    finally:
        shutil.rmtree(work, ignore_errors=True)
        unlock_directory(lock, fd)
        try:
            lock.parent.rmdir()                      # empty unless another export is running
        except OSError:
            pass
    return final


REPLACED = ".replaced"
"""Where, in an export's temporary folder, the dataset it replaces waits until the new one is in place."""


def _lock(lock: Path, busy: str):
    """:func:`~ocdrive_agents.files.lock_directory` on ``lock``, making its folder; another export
    that removes the (empty) folder at that moment is retried."""
    for _ in range(20):
        lock.parent.mkdir(parents=True, exist_ok=True)
        try:
            return lock_directory(lock, busy, ExportError)
        except FileNotFoundError:
            continue
    raise ExportError(f"cannot create {lock}; check the Minari root and its permissions")


def export_bytes(ds: Dataset, space) -> int:
    """The raw size of the Minari dataset of ``ds``: every observation (the env's spaces), every
    step's action, reward and flags and the infos' fields, uncompressed as Minari stores them."""
    per_frame = sum(int(np.prod(sub.shape, dtype=np.int64)) * np.dtype(sub.dtype).itemsize
                    for sub in space.spaces.values())
    per_frame += sum(int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize
                     for name, (dtype, shape) in ds.field_info.items()
                     if name in INFO_FIELDS or name.endswith("_relevant"))
    per_step = sum(np.dtype(d).itemsize for d in STEP_DTYPES.values())
    frames, episodes = len(ds), len(ds.episodes)
    return frames * per_frame + (frames - episodes) * per_step


def _check_room(ds: Dataset, space, root: Path) -> None:
    """:class:`ExportError` unless ``root``'s disk has the room the export needs (HDF5 crashes
    the process that fills a disk, leaving a torn file)."""
    need = int(export_bytes(ds, space) * SPACE_MARGIN) + SPACE_SLACK_BYTES
    probe = root
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    free = shutil.disk_usage(probe).free
    if free < need:
        raise ExportError(f"{root} has {free / 1e6:.1f} MB free and the export of {len(ds)} frames needs about "
                          f"{need / 1e6:.1f} MB; free some space or choose another --root; nothing was written")


def _build(ds: Dataset, env, dataset_id: str, boxes: str, work: Path, say: Callable[[str], None] | None) -> None:
    """Write the Minari dataset into ``work`` (its ``MINARI_DATASETS_PATH``), one episode at a
    time; ``say(line)`` reports progress."""
    import minari

    os.environ["MINARI_DATASETS_PATH"] = str(work)        # the child's own environment
    with warnings.catch_warnings():    # Minari asks for an author e-mail and a code link
        warnings.filterwarnings("ignore", message=r"`(author_email|code_permalink)` is set to None")
        dataset = minari.create_dataset_from_buffers(
            dataset_id, [], env=env.spec, eval_env=env.spec, author="OCDrive",
            algorithm_name="OCDrive privileged expert (noise injection)", description=_description(ds, boxes),
            jpeg_encoding=False, requirements=["ocdrive"], data_format="hdf5")
    parent = os.getppid()
    for k, buf in enumerate(episode_buffers(ds, env.observation_space, boxes)):
        if os.getppid() != parent:                          # the export was killed: stop
            raise SystemExit(1)
        if len(buf) == 0:
            _empty_steps(work / dataset_id / "data" / "main_data.hdf5", k)
            buf = dataclasses.replace(buf, id=k, rewards=np.zeros(0, STEP_DTYPES["rewards"]),
                                      terminations=np.zeros(0, STEP_DTYPES["terminations"]),
                                      truncations=np.zeros(0, STEP_DTYPES["truncations"]))
        dataset.storage.update_episodes([buf])
        if say is not None and (k + 1) % 20 == 0:
            say(f"exported {k + 1} of {len(ds.episodes)} episodes")


def _empty_steps(path: Path, k: int) -> None:
    """Make episode ``k``'s empty per-step arrays (:data:`STEP_DTYPES`) before Minari writes an
    episode of no step: Minari's writer makes an array from its first element, which an episode
    of one frame does not have; it appends to arrays that exist."""
    import h5py

    with h5py.File(path, "a", track_order=True) as f:
        group = f.create_group(f"episode_{k}")
        for key, dtype in STEP_DTYPES.items():
            group.create_dataset(key, shape=(0,), dtype=dtype, chunks=(1024,), maxshape=(None,))


def _in_child(build: Callable[[Callable[[str], None]], None], root: Path) -> None:
    """Run ``build(say)`` in a forked child process and wait for it: HDF5 crashes (SIGSEGV) on a
    full disk, which must end this command with one line, not kill it. The child's stderr goes
    to ``/dev/null`` (HDF5 prints a traceback per failed write); what it has to say (``say(line)``,
    logged here) and its error come back through a pipe, the error as one :class:`ExportError`.
    Ctrl-C (or SIGTERM here) stops the child."""
    import multiprocessing

    log = console.get_logger("export")
    ctx = multiprocessing.get_context("fork")
    reader, writer = ctx.Pipe(duplex=False)
    child = ctx.Process(target=_child_main, args=(build, writer), name="ocdrive-minari-writer")
    child.start()
    writer.close()
    error = None
    try:
        while True:
            if not reader.poll(0.2):
                if child.is_alive() or reader.poll(0):
                    continue
                break
            try:
                kind, text = reader.recv()
            except EOFError:           # it ended
                break
            if kind == "error":
                error = text
            else:
                log.info(text)
        child.join()
    except BaseException:
        if child.is_alive():
            child.terminate()
            child.join(10)
            if child.is_alive():
                child.kill()
                child.join()
        raise
    finally:
        reader.close()
    code = child.exitcode
    if code == 0:
        return
    if code == 130:
        raise KeyboardInterrupt
    if error:
        raise ExportError(error)
    what = f"was killed by {signal.Signals(-code).name}" if code < 0 else f"exited with code {code}"
    free = shutil.disk_usage(root).free if root.exists() else 0
    raise ExportError(f"the process writing the Minari dataset {what} ({free / 1e6:.1f} MB left on the disk of "
                      f"{root}; HDF5 crashes on a full disk); nothing was written")


def _child_main(build: Callable[[Callable[[str], None]], None], writer) -> None:
    """The writer process: ``build`` with its stderr silenced, its messages sent on ``writer``."""
    code, message = 0, None
    try:
        null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(null, 2)
        os.close(null)
        build(lambda line: writer.send(("log", line)))
    except KeyboardInterrupt:
        code = 130
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    except ExportError as exc:
        code, message = 1, str(exc)
    except OSError as exc:
        where = f" ({exc.filename})" if getattr(exc, "filename", None) else ""
        code, message = 1, (f"{(exc.strerror or str(exc)).splitlines()[0]}{where} while writing the Minari dataset; "
                            "nothing was written")
    except Exception as exc:  # noqa: BLE001 - Minari and h5py raise anything on a bad write
        first = str(exc).splitlines()[0] if str(exc) else ""
        code, message = 1, (f"writing the Minari dataset failed ({type(exc).__name__}: {first[:200]}); "
                            "nothing was written")
    try:
        if message is not None:
            writer.send(("error", message))
        writer.close()
    finally:
        os._exit(code)


def _check_holds(ds: Dataset, built: Path, space) -> None:
    """:class:`ExportError` unless the written file holds every episode of ``ds`` with every frame
    (observations) and step (actions), in order."""
    import h5py

    path = built / "data" / "main_data.hdf5"
    key = next(iter(space.spaces))
    with h5py.File(path, "r") as f:
        n = len([g for g in f if g.startswith("episode_")])
        if n != len(ds.episodes):
            raise ExportError(f"the written Minari dataset holds {n} episodes, its source {len(ds.episodes)}; "
                              "nothing was written")
        for k, ep in enumerate(ds.episodes):
            group = f[f"episode_{k}"]
            frames, steps = group["observations"][key].shape[0], group["actions"].shape[0]
            if frames != int(ep["length"]) or steps != int(ep["length"]) - 1:
                raise ExportError(f"the written Minari episode {k} holds {frames} frames and {steps} steps, its "
                                  f"source {int(ep['length'])} frames; nothing was written")


def _place(built: Path, final: Path, root: Path, dataset_id: str, work: Path) -> None:
    """Move the checked dataset ``built`` to ``final`` (replacing one there, old one aside until
    the new one is in; :func:`~ocdrive_agents.files.replace_directory`), creating the namespace's
    metadata in ``root`` when the namespace is new."""
    from minari.dataset.minari_dataset import parse_dataset_id

    namespace = parse_dataset_id(dataset_id)[0]
    if namespace is not None:
        ns_meta = root / namespace / "namespace_metadata.json"
        src = work / namespace / "namespace_metadata.json"
        if not ns_meta.exists() and src.exists():
            ns_meta.parent.mkdir(parents=True, exist_ok=True)
            os.replace(src, ns_meta)        # a rename: whole, also when two exports make the namespace
    replace_directory(built, final, work / REPLACED)


def _description(ds: Dataset, boxes: str) -> str:
    where = " + ".join(str(s.directory) for s in ds.sources)
    return (f"OCDrive demonstrations from {where} ({len(ds)} frames, {len(ds.episodes)} episodes, "
            f"{ds.manifest.get('env_id')}, {boxes} boxes): actions are the expert's clean labels, "
            "infos['executed_command'] what was executed")


PROG = "ocdrive_agents.export"


def build_parser():
    from ocdrive_agents.cli import Parser

    p = Parser(prog=f"python -m {PROG}", description="Export demonstrations to a standard dataset format "
               "(Minari; our HDF5 shards stay the primary store).")
    p.add_argument("--to", choices=FORMATS, required=True, help="the format (minari)")
    p.add_argument("--data", type=Path, nargs="+", required=True, metavar="DIR",
                   help="dataset directory written by ocdrive_agents.collect (several of the same settings: read as one)")
    p.add_argument("--dataset-id", required=True, metavar="ID", type=_dataset_id_arg,
                   help=f"the Minari dataset id, namespace/name-vN (e.g. {ID_EXAMPLE})")
    p.add_argument("--boxes", choices=BOX_STREAMS, default="gt", help="box stream of the observations (default gt)")
    p.add_argument("--root", type=Path, default=None, metavar="DIR",
                   help="Minari datasets folder (default: $MINARI_DATASETS_PATH or ~/.minari/datasets)")
    p.add_argument("--overwrite", action="store_true", help="replace a dataset of that id")
    console.add_verbosity(p, "print only the final line")
    return p


def main(argv: list[str] | None = None) -> int:
    from ocdrive_agents.cli import run_main

    def run(args) -> int:
        path = export_minari(args.data, args.dataset_id, boxes=args.boxes, root=args.root, overwrite=args.overwrite,
                             progress=not args.quiet)
        ds = open_dataset(args.data)           # what the export was checked to hold
        print(f"wrote Minari dataset {args.dataset_id} to {path} ({len(ds)} frames, {len(ds.episodes)} episodes, "
              f"{len(ds) - len(ds.episodes)} steps)")
        return 0

    return run_main(build_parser(), argv, run,
                    interrupted=lambda a: "interrupted; no dataset was written (run the command again)")


__all__ = ["export_minari", "episode_buffers", "export_bytes", "check_dataset_id", "ExportError", "FORMATS",
           "INFO_FIELDS", "ID_PATTERN", "TMP_ROOT", "main"]

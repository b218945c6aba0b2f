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
* ``infos`` (``T`` rows): ``executed_command``, ``expert_command``, ``noise``, ``after_noise``,
  ``pose``, ``time_s``, ``collision`` and, when recorded, the expert's relevant object:
  ``relevant_id`` (its first agent id, -1 none) and ``relevant`` (``uint8[K]``, 1 on the rows of
  the exported box stream that show it).

Images are stored losslessly (no JPEG encoding). The dataset is built in a temporary folder of
the Minari root and moved into place when complete, so an interrupted export leaves no dataset
that looks whole.
"""

from __future__ import annotations

import os
import re
import shutil
import warnings
from pathlib import Path
from typing import Sequence

import numpy as np

from ocdrive_env.errors import OCDriveError
from ocdrive_env.spec import BOX_STREAMS

from ocdrive_agents import console
from ocdrive_agents.data.dataset import Dataset, open_dataset

FORMATS = ("minari",)
INFO_FIELDS = ("executed_command", "expert_command", "noise", "after_noise", "pose", "time_s", "collision",
               "relevant_id")
BOX_KEYS = ("boxes", "box_mask", "box_class", "box_score")
TMP_ROOT = ".ocdrive-export-tmp"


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
    """One ``minari`` ``EpisodeBuffer`` per episode of ``ds`` (read one episode at a time)."""
    from minari.data_collector.episode_buffer import EpisodeBuffer

    wanted = set(space.spaces) - set(BOX_KEYS) | {f"{boxes}_{k}" for k in BOX_KEYS}
    relevant = f"{boxes}_relevant"
    fields = sorted((wanted | {"label", "reward", relevant} | set(INFO_FIELDS)) & set(ds.field_info))
    for j, ep in enumerate(ds.episodes):
        n = int(ep["length"])
        if n < 2:
            continue
        rows = ds.get(np.arange(ep["start"], ep["start"] + n), fields)
        trunc = np.zeros(n - 1, bool)
        trunc[-1] = True
        infos = {k: rows[k] for k in INFO_FIELDS if k in rows}
        if relevant in rows:
            infos["relevant"] = rows[relevant]
        yield EpisodeBuffer(
            id=None, seed=int(ep["seed"]), options={"location": str(ep["location"])},
            observations=_observations(rows, space, boxes), actions=rows["label"][:-1].astype(np.int64),
            rewards=rows["reward"][1:].astype(np.float64).tolist(), terminations=np.zeros(n - 1, bool).tolist(),
            truncations=trunc.tolist(), infos=infos)


def export_minari(data: str | os.PathLike | Sequence[str | os.PathLike], dataset_id: str, boxes: str = "gt",
                  root: str | os.PathLike | None = None, overwrite: bool = False, progress: bool = False) -> Path:
    """Write the dataset(s) ``data`` as the Minari dataset ``dataset_id`` under ``root`` (default:
    Minari's own, ``$MINARI_DATASETS_PATH`` or ``~/.minari/datasets``); returns its directory."""
    import minari
    from minari.dataset.minari_dataset import parse_dataset_id

    log = console.get_logger("export")

    if boxes not in BOX_STREAMS:
        raise ExportError(f"--boxes {boxes!r} is not a box stream; choose one of {', '.join(BOX_STREAMS)}")
    if not re.fullmatch(r"([\w.-]+/)*[\w.-]+-v\d+", dataset_id):
        raise ExportError(f"--dataset-id {dataset_id!r} is not a Minari id with a version "
                          "(namespace/name-vN); use e.g. ocdrive/urban-expert-v0")
    namespace = parse_dataset_id(dataset_id)[0]
    ds = open_dataset(data)
    if "reward" not in ds.field_info:
        raise ExportError(f"{ds.directory} was collected before rewards were recorded; recollect it with "
                          "python -m ocdrive_agents.collect to export it")
    root = Path(root if root is not None else os.environ.get("MINARI_DATASETS_PATH",
                                                             Path.home() / ".minari" / "datasets"))
    final = root / dataset_id
    if final.exists() and not overwrite:
        raise ExportError(f"{final} exists already; pass --overwrite to replace it or choose another --dataset-id")
    env = _env(ds, boxes)
    tmp_root = root / TMP_ROOT
    shutil.rmtree(tmp_root, ignore_errors=True)
    before = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(tmp_root)
    try:
        buffers = episode_buffers(ds, env.observation_space, boxes)
        first = next(buffers, None)
        if first is None:
            raise ExportError(f"{ds.directory} has no episode of two frames or more to export")
        with warnings.catch_warnings():    # Minari asks for an author e-mail and a code link
            warnings.filterwarnings("ignore", message=r"`(author_email|code_permalink)` is set to None")
            dataset = minari.create_dataset_from_buffers(
                dataset_id, [first], env=env.spec, eval_env=env.spec, author="OCDrive",
                algorithm_name="OCDrive privileged expert (noise injection)", description=_description(ds, boxes),
                jpeg_encoding=False, requirements=["ocdrive"], data_format="hdf5")
        for k, buf in enumerate(buffers, start=1):
            dataset.storage.update_episodes([buf])
            if progress and k % 20 == 0:
                log.info(f"exported {k + 1} of {len(ds.episodes)} episodes")
        _move_into_place(tmp_root / dataset_id, final, root, namespace)
    finally:
        if before is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = before
        shutil.rmtree(tmp_root, ignore_errors=True)
        env.close()
    return final


def _description(ds: Dataset, boxes: str) -> str:
    where = " + ".join(str(s.directory) for s in ds.sources)
    return (f"OCDrive demonstrations from {where} ({len(ds)} frames, {len(ds.episodes)} episodes, "
            f"{ds.manifest.get('env_id')}, {boxes} boxes): actions are the expert's clean labels, "
            "infos['executed_command'] what was executed")


def _move_into_place(built: Path, final: Path, root: Path, namespace: str | None) -> None:
    """Move the finished dataset ``built`` to ``final`` (replacing one there), creating the
    namespace in ``root`` when it is new."""
    if namespace is not None:
        ns_meta = root / namespace / "namespace_metadata.json"
        if not ns_meta.exists():
            ns_meta.parent.mkdir(parents=True, exist_ok=True)
            src = built.parent / "namespace_metadata.json"
            if src.exists():
                shutil.copyfile(src, ns_meta)
    final.parent.mkdir(parents=True, exist_ok=True)
    if final.exists():
        shutil.rmtree(final)
    os.replace(built, final)


PROG = "ocdrive_agents.export"


def build_parser():
    from ocdrive_agents.cli import Parser

    p = Parser(prog=f"python -m {PROG}", description="Export demonstrations to a standard dataset format "
               "(Minari; our HDF5 shards stay the primary store).")
    p.add_argument("--to", choices=FORMATS, required=True, help="the format (minari)")
    p.add_argument("--data", type=Path, nargs="+", required=True, metavar="DIR",
                   help="dataset directory written by ocdrive_agents.collect (several of the same settings: read as one)")
    p.add_argument("--dataset-id", required=True, metavar="ID",
                   help="the Minari dataset id, namespace/name-vN (e.g. ocdrive/urban-expert-v0)")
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
        print(f"wrote Minari dataset {args.dataset_id} to {path}")
        return 0

    return run_main(build_parser(), argv, run,
                    interrupted=lambda a: "interrupted; no dataset was written (run the command again)")


__all__ = ["export_minari", "episode_buffers", "ExportError", "FORMATS", "INFO_FIELDS", "main"]

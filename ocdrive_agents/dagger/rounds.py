"""DAgger (Ross et al. 2011): ``python -m ocdrive_agents.dagger --model sparse --env OCDrive-Urban-v0 --out runs/dagger``.

Round 0 is behavioural cloning on expert data: an existing dataset (``--data``; with
``--round0-checkpoint`` also its already-trained BC run) or ``--round0-frames`` collected here
by :func:`ocdrive_agents.data.collect.collect`. Each round ``i = 1 .. --rounds`` then

1. **rolls out the mixture** on training locations (:mod:`ocdrive_agents.dagger.collection`):
   every frame, with probability ``beta_i`` the expert's continuous command is executed,
   otherwise the learner's (round ``i - 1``'s model) discrete action through the env's shared
   PID controller (reset at every hand-over from the expert to the learner); no noise injection;
2. **labels** every visited frame with the privileged expert's discretised action for that
   state (the env's ``expert_labels=True``: ``info["expert_action"]`` is computed for the state
   the observation shows, whoever drives);
3. **aggregates** (:mod:`ocdrive_agents.dagger.aggregate`): appends the ``--frames-per-round``
   frames to ``<out>/data`` and, with ``--max-frames``, drops frames of the oldest round first
   (a seeded random subset of its episodes, the last one trimmed at its end) until the
   aggregate fits;
4. **retrains**: ``--retrain continue`` (default) starts from round ``i - 1``'s weights and
   trains ``--round-epochs`` epochs on the aggregate; ``--retrain scratch`` trains a fresh model
   for ``--epochs``;
5. **evaluates** closed loop on the env's held-out locations (``--eval-rollouts`` x
   ``--eval-minutes`` per location, the protocol of :mod:`ocdrive_agents.evaluation.protocol`).

The beta schedules are in :mod:`ocdrive_agents.dagger.schedule` (``beta_0 = 1``; linear
``max(0, 1 - i / N)``, exponential ``p ** i``). Episodes are ``--episode-s`` long; episode ``j``
of round ``i`` is seeded by ``SeedSequence([--seed, i, j])``, so a run is reproducible and does
not depend on ``--workers``.

Output layout of ``--out``::

    data/                the aggregate dataset (open_dataset / train read it unchanged): the
                         fields of ocdrive_agents.data.episodes.FRAME_FIELDS plus, per frame, `round`
                         (int16), `expert_acted` (bool) and `learner_action` (int8, -1 when the
                         expert acted); round-0 shards are copies of --data with those columns
                         added (round 0, expert_acted true). With --boxes detector (or a
                         labelled --data) every shard also has the learned detector's columns
                         of a labelled dataset (ocdrive_agents.perception.label.DETECTOR_FIELDS,
                         stamped with the weights' SHA-256): --data must be labelled first, a
                         round 0 collected here is labelled here, and the rounds record the
                         detector's boxes the learner drove on, exactly what labelling gives.
                         manifest.json lists per shard its round and per round what was
                         collected and dropped.
    round-<i>/           the training run of round i (a checkpoint for models.load_checkpoint,
                         train.json, metrics.csv); round-0/ may be a copy of --round0-checkpoint
    round-<i>/eval/      its closed-loop evaluation (metrics.json as python -m ocdrive_agents.rollout)
    dagger.json          settings + under "rounds" one row per finished round (beta, frames collected, share of
                         frames the learner drove, aggregate size, validation loss/accuracy,
                         interventions/collisions per 100 m and distance between interventions
                         with 95% intervals, the paired difference to round 0 over the same
                         evaluation starts, and, with take-overs, the incidents of the round's
                         own collection per 100 m: the on-policy learning curve on training towns)
    dagger.csv, dagger.png  the rows as a table, interventions per 100 m against round

Resume: a round is finished when its row is in ``dagger.json``'s ``rounds``. ``--resume`` checks that the
settings match (naming the ones that differ; with ``--boxes detector`` they include the detector
weights' SHA-256, and an aggregate whose detector columns came from other weights is refused) and
continues at the first unfinished round: a round cut off while collecting is collected again (its
partial shards are discarded), one cut off while training resumes from the training run's own
resume checkpoint, one cut off while evaluating reuses its finished rollouts. An existing ``--out`` is refused without ``--resume`` or
``--overwrite``; a lock file keeps a second writer out.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import ocdrive_env
from ocdrive_env.spec import IMAGE_SIZE

from ocdrive_agents.dagger.aggregate import Aggregate, clean, import_round0, remove_staging
from ocdrive_agents.cli import COMMAND_LINE_KEY, recorded_command_line, relocated, with_command_line_key
from ocdrive_agents.dagger.collection import collect_round
from ocdrive_agents.dagger.config import FLAGS, LEGACY, DaggerConfig
from ocdrive_agents.dagger.mixture import DAGGER_FIELDS, DaggerError
from ocdrive_agents.dagger.report import evaluation_columns, summary_line, training_columns, write_table
from ocdrive_agents.data.dataset import check_shard, open_dataset
from ocdrive_agents.data.manifest import write_manifest
from ocdrive_agents.files import TMP_SUFFIX
from ocdrive_agents.data.episodes import FRAME_FIELDS
from ocdrive_agents.evaluation.paired import paired_difference, start_table
from ocdrive_agents.evaluation.protocol import Protocol
from ocdrive_agents.evaluation.rollout import resolve_locations, run_evaluation
from ocdrive_agents.perception.label import DETECTOR_FIELDS, shard_stamp, weights_digest
from ocdrive_agents.files import lock_directory, unlock_directory, write_json
from ocdrive_agents.policies import read_checkpoint_config
from ocdrive_agents.training.config import recipe
from ocdrive_agents.training.train import (RESUME_DIR, STATE_FILE, SUMMARY_FILE, TrainConfig, data_paths, data_record,
                                          train)

__getattr__ = relocated(__name__, dict.fromkeys(("episode_seed", "plan_round"), "ocdrive_agents.dagger.collection"))

SCHEMA_VERSION = 1
SUMMARY_NAME = "dagger.json"
LOCK_NAME = ".dagger.lock"
DATA_DIR = "data"
EVAL_DIR = "eval"                   # round-<i>/eval: the round's closed-loop evaluation
EVAL_IMAGE_SIZE = IMAGE_SIZE
"""The images of the closed-loop evaluation: :func:`~ocdrive_agents.evaluation.rollout.run_evaluation`
renders at the env's default size."""


# ------------------------------------------------------------------------------ the inputs
def detector_digest() -> str:
    """The SHA-256 of the learned detector's weights that the env loads (the shipped ones), which
    stamps every detector column of a run (:data:`~ocdrive_agents.perception.label.STAMP`)."""
    from ocdrive_env.sensors.learned_detector import LearnedDetector

    return weights_digest(LearnedDetector())


def _short(digest: str | None) -> str:
    return "none" if digest is None else str(digest)[:12]


def _check_data(cfg: DaggerConfig, dirs: list[Path]) -> tuple[list[dict], bool]:
    """Check that ``dirs`` are expert datasets for ``cfg`` (read as one); returns their manifests
    and whether they carry the learned detector's columns (then labelled with the env's weights)."""
    with open_dataset(dirs) as src:
        manifest, stored = src.manifest, set(src.field_info)
        manifests = [s.manifest for s in src.sources]
    data = " ".join(map(str, dirs))
    if manifest.get("env_id") != cfg.env_id:
        raise DaggerError(f"--data {data} was collected in {manifest.get('env_id')}, not {cfg.env_id}; "
                          "pass the matching --env or another --data")
    size = tuple(manifest.get("image_size") or ())
    if size != tuple(cfg.image_size):
        raise DaggerError(f"--data {data} has images of {size}, the run is set to {tuple(cfg.image_size)}; pass "
                          f"--image-size {size[0]}x{size[1]}" if len(size) == 2 else f"--data {data} has no image size")
    missing = sorted(set(FRAME_FIELDS) - stored)
    if missing:
        raise DaggerError(f"--data {data} was collected by an older version (no {', '.join(missing)}), so its "
                          "frames cannot share an aggregate with this version's rounds; collect it again with "
                          "python -m ocdrive_agents.collect")
    if stored & set(DAGGER_FIELDS):
        raise DaggerError(f"--data {data} already has DAgger columns (is it another run's data/?); give an "
                          "expert dataset written by python -m ocdrive_agents.collect")
    unlabelled = sorted(set(DETECTOR_FIELDS) - stored)
    if cfg.boxes == "detector" and unlabelled:
        raise DaggerError(f"--data {data} has no learned-detector boxes (no {', '.join(unlabelled)}), which --boxes "
                          f"detector trains round 0 on; label it first with python -m ocdrive_agents.perception.label "
                          f"--data {data}")
    if not unlabelled:
        _check_stamps(data, [d / e["file"] for d, m in zip(dirs, manifests) for e in m["shards"]], detector_digest())
    return manifests, not unlabelled


def _check_stamps(data: str, shards: list[Path], digest: str) -> None:
    """Check that the detector columns of ``shards`` come from the weights of SHA-256 ``digest``."""
    other = sorted({str(stamp) for stamp in map(shard_stamp, shards) if stamp != digest}, key=str)
    if other:
        raise DaggerError(f"--data {data} was labelled with other detector weights (SHA-256 "
                          f"{', '.join(map(_short, other))}) than the env's detector (SHA-256 {_short(digest)}), so its "
                          f"boxes are not the ones the rounds record; label it again with python -m "
                          f"ocdrive_agents.perception.label --data {data}")


def _check_round0_checkpoint(cfg: DaggerConfig, checkpoint: Path) -> None:
    """Check that the BC run ``checkpoint`` holds ``cfg``'s model, trained on ``cfg``'s boxes."""
    mcfg, extra = read_checkpoint_config(checkpoint)
    if mcfg.name != cfg.model:
        raise DaggerError(f"--round0-checkpoint {checkpoint} holds a {mcfg.name!r} model, not "
                          f"{cfg.model!r}; pass --model {mcfg.name} or another checkpoint")
    boxes = (extra.get("train") or {}).get("boxes")
    if boxes is not None and boxes != cfg.boxes:
        raise DaggerError(f"--round0-checkpoint {checkpoint} was trained on {boxes} boxes, the run uses "
                          f"{cfg.boxes}; pass --boxes {boxes}")


def _settings_doc(cfg: DaggerConfig, data: list[Path] | None, round0_checkpoint: Path | None,
                  digest: str | None) -> dict:
    """``dagger.json``'s settings; ``digest``: the learned detector's weights of a ``--boxes detector`` run."""
    return {**cfg.record(), "data": None if data is None else data_record(data, resolve=True),
            "round0_checkpoint": None if round0_checkpoint is None else str(Path(round0_checkpoint).resolve()),
            "detector_weights_sha256": digest if cfg.boxes == "detector" else None}


def _differences(old: dict, new: dict) -> list[str]:
    return [f"{FLAGS.get(k, k)} {old.get(k)!r} there, {new.get(k)!r} here"
            for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)]


def _check_out(out: Path, settings: dict, resume: bool, overwrite: bool) -> tuple[list[Path], dict | None]:
    """What is in ``out`` already (its files, and with ``resume`` its ``dagger.json``), after
    checking that this run may write there."""
    if out.exists() and not out.is_dir():
        raise DaggerError(f"--out {out} exists and is not a directory; choose a directory path")
    existing = [p for p in out.iterdir() if p.name != LOCK_NAME] if out.is_dir() else []
    summary_path = out / SUMMARY_NAME
    if not existing:
        if resume and not summary_path.is_file():
            raise DaggerError(f"nothing to resume in {out}; run without --resume to start")
        return existing, None
    if not (resume or overwrite):
        raise DaggerError(f"--out {out} already holds a DAgger run (or other files); pass --resume to continue it, "
                          "--overwrite to replace it, or choose another --out")
    if not summary_path.is_file():
        raise DaggerError(f"{'cannot --resume' if resume else '--overwrite: refusing to empty'} {out}: it has no "
                          f"{SUMMARY_NAME}, so it is not a DAgger run; choose another --out")
    if not resume:
        return existing, None
    try:
        old = json.loads(summary_path.read_text())
    except (OSError, ValueError) as exc:
        raise DaggerError(f"{summary_path} cannot be read ({exc}); start again with --overwrite") from None
    diff = _differences({**LEGACY, **old.get("settings", {})}, settings)
    if diff:
        raise DaggerError(f"cannot --resume {out}: it was started with other settings ({'; '.join(diff)}); "
                          f"rerun with its settings ({recorded_command_line(old) or 'see ' + SUMMARY_NAME}) or pass --overwrite")
    return existing, old


# ------------------------------------------------------------------------------ one round
@dataclass
class _Run:
    """A run in progress: its settings, inputs and ``dagger.json`` (``doc``)."""

    cfg: DaggerConfig
    out: Path
    data: list[Path] | None
    src_manifests: list[dict] | None
    round0_checkpoint: Path | None
    progress: bool
    echo: Callable[[str], None]
    device: str
    doc: dict
    command_line: str
    record_detector: bool = False
    """the aggregate carries the learned detector's columns (``--boxes detector``, or a labelled ``--data``)"""

    @property
    def data_dir(self) -> Path:
        return self.out / DATA_DIR


def _collect(run: _Run, r: int) -> Aggregate:
    """The aggregate once round ``r``'s frames are in it (collected now unless they already are)."""
    t0 = time.perf_counter()
    agg = Aggregate.read(run.data_dir)
    if str(r) in agg.rounds:
        return agg
    run_dir = run.out / f"round-{r}"
    if run_dir.exists():
        shutil.rmtree(run_dir)          # anything there belongs to an attempt before the data
    cfg = run.cfg
    if r == 0:
        new, agg.source, stats = import_round0(cfg, run.out, run.data_dir, run.data, run.src_manifests, run.progress,
                                               label_detector=run.record_detector)
        agg.next_shard = len(new)
        agg.next_episode = max(int(e["first_episode"]) + int(e["episodes"]) for e in new)
    else:
        new, stats, agg.next_shard, agg.next_episode = collect_round(
            cfg, r, run.data_dir, agg.next_shard, agg.next_episode, run.out / f"round-{r - 1}", run.progress,
            record_detector=run.record_detector)
    agg.add_round(r, new, stats, run.data_dir, cfg.max_frames, cfg.seed, started=t0)
    write_manifest(run.data_dir, agg.manifest(cfg, run.command_line))
    clean(run.data_dir)                # shards replaced by rewritten ones
    if r == 0:
        remove_staging(run.out)
    return agg


def _copy_checkpoint(src: Path, dst: Path) -> dict:
    """Copy a BC run's checkpoint (and its logs, not its resume state) into ``dst``; returns its
    train.json (or a stub)."""
    if dst.exists():
        shutil.rmtree(dst)
    dst.mkdir(parents=True)
    for p in src.iterdir():
        if p.is_file() and not p.name.endswith(TMP_SUFFIX):
            shutil.copy2(p, dst / p.name)
    path = dst / SUMMARY_FILE
    return json.loads(path.read_text()) if path.is_file() else {}


def _train(run: _Run, r: int, aggregate_frames: int) -> tuple[dict, str, Path | None]:
    """Round ``r``'s model: copied (round 0 with ``--round0-checkpoint``), already trained on this
    aggregate, or trained now (resuming a cut-off training). Returns ``(train.json, how, the
    run it started from or None)``."""
    cfg, run_dir = run.cfg, run.out / f"round-{r}"
    if r == 0 and run.round0_checkpoint is not None:
        return _copy_checkpoint(run.round0_checkpoint, run_dir), "copied", None
    scratch = r == 0 or cfg.retrain == "scratch"
    tcfg = TrainConfig(model=cfg.model, boxes=cfg.boxes, epochs=cfg.epochs if scratch else cfg.round_epochs,
                       seed=cfg.seed, **recipe(cfg.recipe))
    init_from = None if scratch else run.out / f"round-{r - 1}"
    summary, again = None, (run_dir / RESUME_DIR / STATE_FILE).is_file()
    if (run_dir / SUMMARY_FILE).is_file():      # trained before it was cut off evaluating
        summary = json.loads((run_dir / SUMMARY_FILE).read_text())
        s = summary.get("settings", {})
        if s.get("dataset_frames") != aggregate_frames or s.get("config", {}).get("epochs") != tcfg.epochs:
            summary, again = None, False
            shutil.rmtree(run_dir / EVAL_DIR, ignore_errors=True)   # it evaluated the out-of-date model
    if summary is None:
        summary = train(tcfg, run.data_dir, run_dir, resume=again, overwrite=not again, progress=run.progress,
                        echo=run.echo, init_from=init_from, device=run.device)
    return summary, "trained", init_from


def _evaluate(run: _Run, r: int, locations: list, protocol: Protocol) -> dict | None:
    """Round ``r``'s closed-loop evaluation (None with ``--eval-rollouts 0``)."""
    cfg, run_dir = run.cfg, run.out / f"round-{r}"
    if cfg.eval_rollouts <= 0:
        return None
    return run_evaluation(cfg.model, locations, cfg.boxes, protocol, run_dir / EVAL_DIR, checkpoint=run_dir,
                          seed=cfg.seed, workers=cfg.workers, progress=run.progress)


def _round(run: _Run, r: int, locations: list, protocol: Protocol) -> dict:
    """Collect, aggregate, train and evaluate round ``r``; returns its row of ``dagger.json``."""
    agg = _collect(run, r)
    stats = agg.rounds[str(r)]
    t1 = time.perf_counter()
    summary, how, init_from = _train(run, r, agg.n_frames)
    t2 = time.perf_counter()
    metrics = _evaluate(run, r, locations, protocol)
    t3 = time.perf_counter()
    frames = int(stats["frames"])
    row = {"round": r, "beta": float(stats.get("beta", 1.0)), "frames_collected": frames,
           "episodes_collected": int(stats.get("episodes", 0)),
           "learner_share": float(stats.get("learner_frames", 0)) / max(frames, 1),
           "collection_collisions": stats.get("collisions"),
           **_collection_takeovers(stats),
           "aggregate_frames": agg.n_frames, "aggregate_by_round": agg.by_round(), **training_columns(summary),
           "checkpoint": f"round-{r}", "weights": how, "init_from": None if init_from is None else init_from.name}
    row.update(evaluation_columns(metrics))
    row["vs_round0"] = _vs_round0(run, r, metrics)
    row["seconds"] = {"collect": stats.get("collect_s"), "train": round(t2 - t1, 2), "eval": round(t3 - t2, 2)}
    if r == 0:
        run.doc["round0"] = {"data": "given" if run.data is not None else "collected", "source": agg.source,
                             "checkpoint": None if run.round0_checkpoint is None else
                             {"source": str(run.round0_checkpoint.resolve()), "mode": "copied"}}
    return row


def _vs_round0(run: _Run, r: int, metrics: dict | None) -> dict | None:
    """Round ``r``'s interventions per 100 m minus round 0's over the evaluation starts both drove
    (the same locations and seeds every round; :func:`~ocdrive_agents.evaluation.paired.paired_difference`);
    None for round 0 or without an evaluation."""
    first = run.out / "round-0" / EVAL_DIR / "metrics.json"
    if r == 0 or metrics is None or not first.is_file():
        return None
    return paired_difference(start_table(metrics["rollouts"]), start_table(json.loads(first.read_text())["rollouts"]))


def _collection_takeovers(stats: dict) -> dict:
    """The on-policy interventions of a round's collection (with take-overs): by cause, the
    distance driven outside them, and their rate per 100 m (None without distance)."""
    if "takeovers" not in stats:
        return {}
    n, dist = sum(stats["takeovers"].values()), float(stats.get("driven_m", 0.0))
    return {"collection_takeovers": stats["takeovers"], "collection_driven_m": dist,
            "collection_interventions_per_100m": round(100.0 * n / dist, 4) if dist > 0 else None}


def _record(run: _Run, row: dict) -> None:
    """Put a finished round's row into ``dagger.json`` (replacing an older one) and the table."""
    doc = run.doc
    doc["rounds"] = sorted([x for x in doc["rounds"] if x["round"] != row["round"]] + [row], key=lambda x: x["round"])
    doc["complete"] = len(doc["rounds"]) == run.cfg.rounds + 1
    write_json(run.out / SUMMARY_NAME, doc)
    write_table(run.out, doc)
    run.echo(summary_line(row))


def _records_detector(run: _Run, wanted: bool) -> bool:
    """Whether the rounds record the learned detector's columns: as the aggregate's shards do once
    round 0 is in (its layout is the rule: every shard has the same fields), else ``wanted``
    (``--boxes detector`` or a labelled ``--data``). An aggregate whose detector columns came from
    other weights than the env's cannot take more rounds: refused in one line."""
    agg = Aggregate.read(run.data_dir)
    if not agg.shards:
        return wanted
    paths = [run.data_dir / e["file"] for e in agg.shards]
    if "detector_boxes" not in check_shard(paths[0])["layout"]:
        return False
    digest = detector_digest()
    other = sorted({str(stamp) for stamp in map(shard_stamp, paths) if stamp != digest})
    if other:
        raise DaggerError(f"cannot --resume {run.out}: its aggregate's learned-detector boxes come from other weights "
                          f"(SHA-256 {', '.join(map(_short, other))}) than the env's detector now (SHA-256 "
                          f"{_short(digest)}), so new rounds would mix two detectors; start again with --overwrite")
    return True


# ------------------------------------------------------------------------------ the run
def _start(run: _Run, settings: dict, existing: list[Path], old: dict | None, resume: bool, overwrite: bool) -> None:
    """Empty ``out`` for ``--overwrite``, write the first ``dagger.json`` (or take over the old
    one) and discard what an unfinished round left in the aggregate."""
    cfg, echo = run.cfg, run.echo
    if overwrite and existing:
        for p in existing:
            shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
        echo(f"--overwrite: removed the old run in {run.out}")
    # a run started before the key was command_line says command: taken over under the new name
    run.doc = with_command_line_key(old) if old else {
        "schema_version": SCHEMA_VERSION, "package_version": ocdrive_env.__version__,
        "settings": settings, "betas": cfg.betas(), COMMAND_LINE_KEY: run.command_line,
        "round0": None, "rounds": [], "complete": False}
    run.doc["workers"] = cfg.workers
    run.doc["eval_image_size"] = list(EVAL_IMAGE_SIZE)
    if tuple(cfg.image_size) != EVAL_IMAGE_SIZE and cfg.eval_rollouts > 0 and not run.doc["rounds"]:
        echo(f"note: the closed-loop evaluation renders {EVAL_IMAGE_SIZE[0]}x{EVAL_IMAGE_SIZE[1]} images; the "
             f"models are trained on {cfg.image_size[0]}x{cfg.image_size[1]} (they are fully convolutional)")
    write_json(run.out / SUMMARY_NAME, run.doc)
    run.data_dir.mkdir(exist_ok=True)
    removed = clean(run.data_dir)
    if removed and resume:
        echo(f"--resume: discarded {removed} partial files of an unfinished round in {run.data_dir}")
    if resume:
        finished = {r["round"] for r in run.doc["rounds"]}
        todo = [r for r in range(cfg.rounds + 1) if r not in finished]
        echo(f"--resume: {len(finished)} of {cfg.rounds + 1} rounds finished" +
             (f", continuing at round {todo[0]}" if todo else ", nothing to do"))


def run_dagger(cfg: DaggerConfig, out: Path, data: Path | Sequence[Path] | None = None, round0_checkpoint: Path | None = None,
               resume: bool = False, overwrite: bool = False, progress: bool = True, echo=print,
               device: str = "cpu") -> dict:
    """Run (or finish, with ``resume``) the DAgger study ``cfg`` into ``out``; returns ``dagger.json``.

    Args:
        cfg: the settings.
        out: the run directory (layout in the module docstring).
        data: an expert dataset for round 0, or several of the same settings read as one (else
            ``cfg.round0_frames`` are collected); it is copied into ``out/data`` (with the DAgger
            columns added), never modified.
        round0_checkpoint: a BC run directory trained on ``data`` (needs ``data``), used as
            round 0 instead of training it again; its files are copied into ``out/round-0``.
        resume, overwrite: continue the run in ``out`` / delete it and start again.
        progress: progress bars.
        echo: where the per-round summary lines go.
        device: the torch device for training, e.g. ``"cuda"``.

    Raises :class:`DaggerError` (and the :class:`~ocdrive_env.errors.OCDriveError`\\ s of the
    dataset, training and models) with one line saying what to do, and ``KeyboardInterrupt``
    when interrupted (everything finished is kept; resume with ``resume=True``).
    """
    out = Path(out)
    if resume and overwrite:
        raise DaggerError("resume and overwrite exclude each other; choose one")
    # ---- check the inputs before touching anything
    if round0_checkpoint is not None and data is None:
        raise DaggerError("--round0-checkpoint needs --data, the dataset it was trained on (round 0's share of the "
                          "aggregate)")
    data = None if data is None else data_paths(data)
    src_manifests, labelled = (None, False) if data is None else _check_data(cfg, data)
    round0_checkpoint = None if round0_checkpoint is None else Path(round0_checkpoint)
    if round0_checkpoint is not None:
        _check_round0_checkpoint(cfg, round0_checkpoint)
    digest = detector_digest() if cfg.boxes == "detector" else None
    settings = _settings_doc(cfg, data, round0_checkpoint, digest)
    existing, old = _check_out(out, settings, resume, overwrite)
    out.mkdir(parents=True, exist_ok=True)
    lock = lock_directory(out / LOCK_NAME, f"another DAgger run is writing to {out} right now; wait for it or "
                          "stop it", DaggerError)
    try:
        run = _Run(cfg=cfg, out=out, data=data, src_manifests=src_manifests, round0_checkpoint=round0_checkpoint,
                   progress=progress, echo=echo, device=device, doc={},
                   command_line=cfg.command_line(out, None if data is None else data_record(data), round0_checkpoint))
        _start(run, settings, existing, old, resume, overwrite)
        run.record_detector = _records_detector(run, cfg.boxes == "detector" or labelled)
        locations = resolve_locations(cfg.eval_locations, cfg.env_id)
        protocol = Protocol(rollouts=max(cfg.eval_rollouts, 1), minutes=float(cfg.eval_minutes))
        finished = {r["round"] for r in run.doc["rounds"]}
        for r in range(cfg.rounds + 1):
            if r not in finished:
                _record(run, _round(run, r, locations, protocol))
        if not run.doc["complete"]:
            run.doc["complete"] = True
            write_json(out / SUMMARY_NAME, run.doc)
        return run.doc
    finally:
        unlock_directory(out / LOCK_NAME, lock)


__all__ = ["DaggerConfig", "DaggerError", "run_dagger", "SUMMARY_NAME", "DATA_DIR",
           "LOCK_NAME", "SCHEMA_VERSION", "EVAL_IMAGE_SIZE"]

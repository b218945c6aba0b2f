"""Closed-loop evaluation: ``python -m ocdrive_agents.rollout --model sparse --env OCDrive-Urban-v0``.

Runs ``--rollouts`` rollouts of ``--minutes`` on every chosen held-out location with the
intervention protocol of :mod:`ocdrive_agents.evaluation.protocol`, in parallel worker processes,
and writes to ``--out`` (default ``runs/eval/<model>-<boxes>``):

* ``rollouts/<location>_r<k>.json``: each rollout as soon as it finishes, naming the agent that
  drove it (:mod:`ocdrive_agents.evaluation.records`). A crash loses nothing finished: running the
  same command again reuses the rollouts already there, and the final ``metrics.json`` is the one
  an uninterrupted run writes (but for timings). A folder holding another evaluation's rollouts
  (another model, checkpoint, box stream, protocol or seed) is refused in one line, unless
  ``--overwrite`` (which deletes only those rollout records and the metrics made from them);
* ``metrics.json`` (schema in :mod:`ocdrive_agents.evaluation.protocol`) and ``metrics.csv``;
* with ``--video``: the first rollout of each location as ``videos/<location>.mp4`` and a few
  ``frames/*.npz`` (boxes coloured by the selector weight, or the attention map, and the action);
* ``incidents/``: for every incident a strip of the frames of the 3 s before it (camera, boxes by
  selector weight, the action, the expert's label) and its context class
  (:mod:`ocdrive_agents.evaluation.incidents`);
* ``report/``: the figures and tables (:mod:`ocdrive_agents.evaluation.report`) and
  ``report/index.html``, the incident report to open in a browser (the metrics, the figures, each
  location's map and every incident's strip, filtered by cause and location); ``--no-report``
  writes neither, nor the incident strips.

The agent is a learned model (``--model NAME``, weights from ``--checkpoint`` or the standard
run directory ``runs/<scene>-<model>-<boxes>``, else the model shipped with the package), the
expert (``--expert``) or the expert's discretised action through the PID (``--expert-pid``); all
go through the same protocol. A checkpoint trained on one box stream is not evaluated on the
other unless ``--any-boxes`` says so. Only held-out locations of ``--env``'s scene(s) are
accepted. The plan (locations x rollouts x minutes, workers) is printed before the first rollout;
at most :data:`~ocdrive_agents.evaluation.protocol.MAX_ROLLOUTS` rollouts per location, each
at least one frame long. The workers exit with the command, even after ``kill -9``
(:mod:`ocdrive_agents.workers`).
"""

from __future__ import annotations

import argparse
import csv
import os
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np

from ocdrive_env.errors import OCDriveError
from ocdrive_env.locations import held_out_locations, location_arg, parse_location
from ocdrive_env.spec import FRAME_HZ, frames_for

from ocdrive_agents import backends, console, workers as worker_pool
from ocdrive_agents.cli import Parser, UsageError, bounded_int, number, relocated, run_main, seed as seed_arg
from ocdrive_agents.drivers import PolicyDriver, camera_size, checkpoint_path, execution, load_agent, weights_sha256
from ocdrive_agents.evaluation.protocol import (MAX_MINUTES, MAX_ROLLOUTS, MIN_MINUTES, PAPER, STANDARD, Protocol,
                                                aggregate, format_stat, protocol_dict, rollout_protocol, run_rollouts)
from ocdrive_agents.evaluation.records import agent_record, rollout_file, seal, survey
from ocdrive_agents.evaluation.video import H264Writer
from ocdrive_agents.files import atomic_write, lock_directory, unlock_directory, write_json
from ocdrive_env.spec import BOX_STREAMS, ENV_SCENES, SCENE_ENV_IDS, SCENES
from ocdrive_agents.names import MODEL_NAMES, REFERENCE_DRIVERS

__getattr__ = relocated(__name__, dict.fromkeys(("DEFAULT_IMAGE_SIZE", "SHIPPED", "default_checkpoint", "shipped_checkpoint"),
                                               "ocdrive_agents.drivers"))      # once re-exported here

MAX_WORKERS = 256
"""The most worker processes an evaluation starts (never more than it has rollouts to drive)."""
DEFAULT_BATCH = 8
"""Rollouts a worker drives together by default (``--batch``): one policy forward pass per frame
of :data:`~ocdrive_agents.drivers.FORWARD_ROWS` rows, which this fills (docs/speed.md)."""
MAX_BATCH = 256
"""The most rollouts a worker drives together."""
LOCK_FILE = ".rollout.lock"
"""Held while an evaluation writes its folder: two evaluations never write one folder at once."""
STAT_KEYS = ("distance_m", "collisions", "interventions", "collisions_per_100m", "interventions_per_100m",
             "distance_between_interventions_m", "red_lights", "red_lights_per_100m", "driving_score",
             "route_completion", "infraction_penalty")
"""The metrics of ``metrics.csv`` (each as mean, ci_low, ci_high)."""


# ------------------------------------------------------------------------------ locations
def _held_out(scene: str, item: str | int, what: str) -> tuple[str, str]:
    """``(scene, name)`` of a location that is not a training one (refused in one line)."""
    loc = parse_location(scene, item)
    if loc.kind == "train":
        raise OCDriveError(f"{what} is a training location; evaluate on held-out ones: test, names like "
                           f"{scene}/test-0, or seeds >= 10000")
    return scene, loc.name


def _named_location(item: str, scenes: list[str]) -> tuple[str, str]:
    sc = item.split("/")[0]
    if sc not in SCENES:
        raise OCDriveError(f"unknown location {item!r}; held-out ones are {', '.join(held_out_locations())}")
    if sc not in scenes:
        raise OCDriveError(f"location {item} is in the {sc} scene, not in {SCENE_ENV_IDS[scenes[0]]}'s "
                           f"({scenes[0]}); pass --env {SCENE_ENV_IDS[sc]} or --env all")
    return _held_out(sc, item, item)


def _seed_location(item: str, scenes: list[str]) -> tuple[str, str]:
    if len(scenes) != 1:
        raise OCDriveError(f"a location seed ({item}) needs one --env (OCDrive-Urban-v0 or OCDrive-Highway-v0)")
    return _held_out(scenes[0], int(item), f"seed {item}")


def resolve_locations(spec: str, env: str) -> list[tuple[str, str]]:
    """``[(scene, location name)]`` for ``--locations`` (``test``, names, or integer seeds) of
    ``env``'s scene (``all``: both); a training location, or one of another scene, is refused."""
    scenes = list(SCENES) if env == "all" else [ENV_SCENES[env]]
    out = []
    for item in [s.strip() for s in spec.split(",") if s.strip()]:
        if item == "test":
            out += [(n.split("/")[0], n) for sc in scenes for n in held_out_locations(sc)]
        elif "/" in item:
            out.append(_named_location(item, scenes))
        elif item.isdigit():
            out.append(_seed_location(item, scenes))
        else:
            raise OCDriveError(f"unknown location {item!r}; give test, names like urban/test-2, or integer seeds >= 10000")
    if not out:
        raise OCDriveError("no locations given; use --locations test")
    return list(dict.fromkeys(out))


# ------------------------------------------------------------------------------ one rollout (a worker)
class _Video:
    """``on_frame`` of a rollout that writes ``videos/<location>.mp4`` and a few ``frames/*.npz``
    (boxes coloured by the selector weight, or the attention map, and the action)."""

    FRAME_EVERY = frames_for(10.0)        # one saved frame every 10 s, from 5 s on, at most 6
    MAX_FRAMES = 6

    def __init__(self, agent, out: Path, loc: str) -> None:
        from ocdrive_agents.evaluation.report.frames import draw_attention_frame, model_view

        self.draw, self.model_view = draw_attention_frame, model_view
        self.agent, self.out, self.stem = agent, out, loc.replace("/", "_")
        (out / "videos").mkdir(parents=True, exist_ok=True)
        (out / "frames").mkdir(parents=True, exist_ok=True)
        self.writer, self.n, self.saved = None, 0, []

    def __call__(self, env, obs, action, intervened) -> None:
        w, kept, a = self.model_view(self.agent, obs, intervened)
        act = int(action) if isinstance(action, (int, np.integer)) else None
        img = self.draw(obs["image"], obs["boxes"], obs["box_mask"], weights=w, kept=kept, attention=a,
                        action=act, intervened=intervened, speed=float(obs["speed"][0]))
        if self.writer is None:
            self.writer = H264Writer(self.out / "videos" / f"{self.stem}.mp4", FRAME_HZ)
        self.writer.write(img)
        n, self.n = self.n, self.n + 1
        if n % self.FRAME_EVERY == self.FRAME_EVERY // 2 and len(self.saved) < self.MAX_FRAMES:
            d = {"image": obs["image"], "boxes": obs["boxes"], "box_mask": obs["box_mask"],
                 "action": -1 if act is None else act, "speed": float(obs["speed"][0]), "intervened": intervened}
            d.update({k: v for k, v in (("weights", w), ("kept", kept), ("attention", a)) if v is not None})
            p = self.out / "frames" / f"{self.stem}_{n:05d}.npz"
            np.savez_compressed(p, **d)
            self.saved.append(p)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


@dataclass(frozen=True)
class RolloutJob:
    """One rollout for a worker: rollout ``k`` of ``location`` (a ``scene`` location name) with
    ``seed``, by ``model`` from ``checkpoint`` (the resolved directory, ``None`` for a reference
    driver), which is the ``agent`` (:func:`~ocdrive_agents.evaluation.records.agent_record`);
    ``incidents``: write the strips of its incidents (:mod:`ocdrive_agents.evaluation.incidents`)."""

    model: str
    checkpoint: str | None
    scene: str
    location: str
    k: int
    seed: int
    boxes: str
    protocol: Protocol
    out: Path
    video: bool
    any_boxes: bool
    agent: dict
    incidents: bool = True

    @property
    def file(self) -> Path:
        return rollout_file(self.out, self.location, self.k)


def _same_agent(job: RolloutJob, driver) -> None:
    """Refuse a checkpoint that changed since the evaluation was planned (one still being trained)."""
    now = None if job.checkpoint is None else weights_sha256(job.checkpoint)
    if now != job.agent["checkpoint_sha256"] or list(camera_size(driver)) != job.agent["image_size"]:
        raise OCDriveError(f"checkpoint {job.checkpoint} changed during the evaluation (is it still being trained?); "
                           "run the evaluation again when it is final")


def _job(job: RolloutJob) -> tuple[str, dict]:
    """Drive one rollout and write its record; returns ``(file name, record)``."""
    return _batch((job,))[0]


def _batch(jobs: tuple[RolloutJob, ...]) -> list[tuple[str, dict]]:
    """Drive rollouts of one scene and agent together (:func:`~ocdrive_agents.evaluation.protocol.run_rollouts`,
    one batched forward pass of a policy per frame) and write their records; returns ``[(file
    name, record)]``. Each record is the one :func:`_job` writes for its job alone, but for its
    timings: ``wall_s`` is the whole batch's and ``frames_per_s`` the batch's frames per second
    (of this worker)."""
    first = jobs[0]
    agent = load_agent(first.model, first.checkpoint, first.scene, first.boxes, allow_other_boxes=first.any_boxes)
    if isinstance(agent, PolicyDriver):
        agent.torch.set_num_threads(1)
    _same_agent(first, agent)
    agents = [agent] + [agent.twin() if isinstance(agent, PolicyDriver)
                        else load_agent(j.model, j.checkpoint, j.scene, j.boxes, allow_other_boxes=j.any_boxes)
                        for j in jobs[1:]]
    recorders = [_Video(a, j.out, j.location) if j.video and j.k == 0 else None for a, j in zip(agents, jobs)]
    strips: list[list] = [[] for _ in jobs]

    def incident_strips(job, a, mine):
        def make(env, log):
            from ocdrive_agents.evaluation.incidents import IncidentRecorder

            mine.append(IncidentRecorder(env, a, log, job.seed, job.out, job.location, job.k))
            return mine
        return make if job.incidents else None

    t0 = time.perf_counter()
    try:
        recs = run_rollouts(agents, first.scene, [(location_arg(j.location), j.seed) for j in jobs], first.boxes,
                            first.protocol, on_frames=recorders, image_size=camera_size(agent),
                            hooks=[incident_strips(j, a, m) for j, a, m in zip(jobs, agents, strips)])
    finally:
        for r in recorders:
            if r is not None:
                r.close()
    wall = round(time.perf_counter() - t0, 2)
    out = []
    for job, rec, mine in zip(jobs, recs, strips):
        for s in mine:
            s.finish(rec)                # before the record: a record of this version has its incidents' files
        rec["rollout"] = job.k
        rec["agent"] = job.agent
        rec["wall_s"] = wall
        rec["frames_per_s"] = round(sum(r["frames"] for r in recs) / max(wall, 1e-9), 1)
        rec = seal(rec)
        write_json(job.file, rec, indent=None)
        out.append((job.file.name, rec))
    return out


def batches(jobs: list[RolloutJob], batch: int, workers: int) -> list[tuple[RolloutJob, ...]]:
    """``jobs`` in batches of at most ``batch`` rollouts of one scene (in plan order), as even as
    the workers allow: the number of batches of a scene is rounded up to a multiple of
    ``workers``, so that no worker drives a whole batch after the others have finished."""
    out: list[tuple[RolloutJob, ...]] = []
    for scene in dict.fromkeys(j.scene for j in jobs):
        mine = [j for j in jobs if j.scene == scene]
        n = -(-len(mine) // max(int(batch), 1))
        n = min(len(mine), -(-n // max(int(workers), 1)) * max(int(workers), 1))
        size = -(-len(mine) // n)
        out += [tuple(mine[i:i + size]) for i in range(0, len(mine), size)]
    return out


# ------------------------------------------------------------------------------ an evaluation
def _per_scene(checkpoint, scenes: list[str]) -> dict[str, str | None]:
    if isinstance(checkpoint, dict):
        missing = [s for s in scenes if s not in checkpoint]
        if missing:
            raise OCDriveError(f"no checkpoint given for scene(s) {', '.join(missing)}")
        return {s: str(checkpoint[s]) for s in scenes}
    return {s: None if checkpoint is None else str(checkpoint) for s in scenes}


@dataclass
class _Agents:
    """The agent of each scene: the checkpoint directory it drives from, the one ``metrics.json``
    names, and its record."""

    paths: dict[str, str | None]
    used: dict[str, str]
    records: dict[str, dict]


def _agents(model: str, scenes: list[str], checkpoint, boxes: str, any_boxes: bool, protocol: Protocol) -> _Agents:
    """Loads each scene's agent once, so that a bad checkpoint fails now, with one line, not in a
    worker, and names it by its weights' content."""
    given = _per_scene(checkpoint, scenes)
    agents = _Agents({}, {}, {})
    for scene in scenes:
        driver = load_agent(model, given[scene], scene, boxes, allow_other_boxes=any_boxes)
        path = checkpoint_path(model, given[scene], scene, boxes)
        if path is not None:
            agents.used[scene] = given[scene] or str(path)
        agents.paths[scene] = None if path is None else str(path)
        agents.records[scene] = agent_record(model, None if path is None else weights_sha256(path), boxes,
                                             camera_size(driver), rollout_protocol(protocol), execution(driver))
    return agents


def _plan(model: str, locations: list[tuple[str, str]], boxes: str, protocol: Protocol, out: Path, agents: _Agents,
          seed: int, video: bool, any_boxes: bool, incidents: bool = True) -> list[RolloutJob]:
    """Every rollout of the evaluation, in plan order (location by location, ``k`` ascending)."""
    return [RolloutJob(model=model, checkpoint=agents.paths[scene], scene=scene, location=loc, k=k,
                       seed=int(np.random.SeedSequence([seed, li, k]).generate_state(1)[0]), boxes=boxes,
                       protocol=protocol, out=out, video=video, any_boxes=any_boxes, agent=agents.records[scene],
                       incidents=incidents)
            for li, (scene, loc) in enumerate(locations) for k in range(protocol.rollouts)]


def _collect(results, done: dict, bar) -> None:
    log = console.get_logger("rollout")
    for batch in results:
        for name, rec in batch:
            done[name] = rec
            bar.update(1)
            log.debug(f"{name}: {rec.get('distance_m', 0.0):.0f} m, {len(rec.get('incidents', []))} incident(s)")


def _relocate(jobs: tuple[RolloutJob, ...], folder: Path) -> tuple[RolloutJob, ...]:
    """``jobs`` writing into ``folder`` instead (a Ray task whose files the driver writes)."""
    (folder / "rollouts").mkdir(parents=True, exist_ok=True)
    return tuple(replace(job, out=folder) for job in jobs)


def _n_workers(workers: int, n_jobs: int, pool) -> int:
    """How many processes drive the rollouts (1: this one)."""
    if pool is not None and n_jobs:
        return getattr(pool, "processes", workers)
    return min(workers, n_jobs) if workers > 1 and n_jobs > 1 else 1


def _run_jobs(jobs: list[RolloutJob], done: dict, model: str, workers: int, progress: bool, pool,
              batch: int = 1) -> None:
    """Run the rollouts of ``jobs`` (in ``pool``, in a pool of ``workers`` of our own, or here),
    up to ``batch`` of them driven together by a worker (:func:`batches`), putting each record in
    ``done`` (by file name) as it finishes."""
    from tqdm import tqdm

    bar = tqdm(total=len(jobs) + len(done), initial=len(done), desc=f"rollouts {model}", unit="rollout",
               dynamic_ncols=True, disable=not progress)
    own_workers = _n_workers(workers, len(jobs), None)
    backend = backends.current()
    try:
        if backend.is_ray and jobs:
            # Ray's workers have their own folder (on a cluster, where each node's `ray start` ran)
            jobs = [replace(j, out=j.out.absolute(),
                            checkpoint=None if j.checkpoint is None else str(Path(j.checkpoint).absolute()))
                    for j in jobs]
            _collect(backends.map_unordered(_batch, batches(jobs, batch, workers), backend, workers,
                                            relocate=_relocate, out=jobs[0].out), done, bar)
        elif pool is not None and jobs:
            _collect(pool.imap_unordered(_batch, batches(jobs, batch, _n_workers(workers, len(jobs), pool))), done, bar)
        elif own_workers > 1:
            with worker_pool.start_pool(own_workers) as own:
                _collect(own.imap_unordered(_batch, batches(jobs, batch, own_workers)), done, bar)
        else:
            _collect(map(_batch, batches(jobs, batch, 1)), done, bar)
    finally:
        bar.close()


def _plan_line(model: str, boxes: str, locations: list, protocol: Protocol, out: Path, found, n_jobs: int,
               n_workers: int) -> str:
    fixes = [f"{len(found.damaged)} damaged to drive again"] if found.damaged else []
    fixes += [f"{len(found.removed)} of another evaluation deleted (--overwrite)"] if found.removed else []
    return (f"plan: {len(locations)} location(s) x {protocol.rollouts} rollout(s) x {protocol.minutes:g} min of "
            f"{model} on {boxes} boxes = {len(locations) * protocol.rollouts * protocol.minutes:g} simulated min; "
            f"{len(found.finished)} finished, {n_jobs} to drive on {n_workers} worker(s)"
            + "".join(f"; {f}" for f in fixes)
            + (f" ({backends.current().describe()})" if backends.current().is_ray else "") + f" -> {out}")


def run_evaluation(model: str, locations: list[tuple[str, str]], boxes: str, protocol: Protocol, out: Path,
                   checkpoint: str | os.PathLike | dict | None = None, seed: int = 0, workers: int = 1, video: bool = False,
                   progress: bool = True, pool=None, allow_other_boxes: bool = False, overwrite: bool = False,
                   echo: Callable[[str], None] | None = None, incident_frames: bool = True,
                   batch: int = DEFAULT_BATCH) -> dict:
    """Evaluate one agent on ``locations`` (from :func:`resolve_locations`) and write ``out``.

    ``checkpoint`` is one run directory, or ``{scene: run directory}`` for locations of both
    scenes; ``None`` uses :func:`~ocdrive_agents.drivers.default_checkpoint`. ``pool``: a
    ``multiprocessing`` pool (:func:`ocdrive_agents.workers.start_pool`) to run the rollouts in,
    kept by a caller that evaluates many agents. ``allow_other_boxes``: evaluate a checkpoint
    trained on the other box stream (refused otherwise). Each rollout is written to
    ``out/rollouts`` as it finishes; rollouts already there of the same agent (model, checkpoint
    content, boxes, camera, protocol) and seed are reused, so an interrupted evaluation resumes
    to the same ``metrics.json``. Rollouts of another evaluation are refused
    (:class:`~ocdrive_env.errors.OCDriveError`, one line), or deleted with ``overwrite``
    (:func:`~ocdrive_agents.evaluation.records.survey`). ``echo`` is given the plan before the
    first rollout. ``incident_frames``: each rollout driven also writes the frames before each of
    its incidents, with their context, into ``out/incidents``
    (:mod:`~ocdrive_agents.evaluation.incidents`; they change no metric and cost about 6% of a
    learned model's rollout, nearly all for the expert's label). ``batch``: rollouts a worker
    drives together, one batched forward pass of the policy per frame (:func:`batches`; the
    same records, bit for bit, for any ``batch``). Returns the ``metrics.json`` document (also
    written, with ``metrics.csv``).
    """
    out = Path(out)
    scenes = sorted({s for s, _ in locations})
    agents = _agents(model, scenes, checkpoint, boxes, allow_other_boxes, protocol)
    header = {"model": model, "label": f"{model} ({boxes})", "boxes": boxes,
              "checkpoint": None if isinstance(checkpoint, dict) or checkpoint is None else str(checkpoint),
              "checkpoints": agents.used, "agents": agents.records, "protocol": protocol_dict(protocol), "seed": seed}
    plan = _plan(model, locations, boxes, protocol, out, agents, seed, video, allow_other_boxes, incident_frames)
    (out / "rollouts").mkdir(parents=True, exist_ok=True)
    lock = lock_directory(out / LOCK_FILE, f"{out} is being written by another evaluation; wait for it to finish "
                          "or choose another --out", OCDriveError)
    try:
        found = survey(out, {j.file.name: (j.seed, j.agent) for j in plan}, agents.records, overwrite)
        jobs = [j for j in plan if j.file.name not in found.finished]
        if echo is not None:
            n_workers = _n_workers(workers, len(jobs), pool)
            echo(_plan_line(model, boxes, locations, protocol, out, found, len(jobs), n_workers))
        done = dict(found.finished)
        _run_jobs(jobs, done, model, workers, progress, pool, batch)
        return write_metrics(out, [done[j.file.name] for j in plan], header)
    finally:
        unlock_directory(out / LOCK_FILE, lock)


def _csv_rows(doc: dict) -> list[list]:
    stats = ("mean", "ci_low", "ci_high")
    rows = [["group", "name", "n_rollouts"] + [f"{k}_{s}" for k in STAT_KEYS for s in stats]]
    groups = [("overall", "all", doc["overall"])] + [("scene", k, v) for k, v in doc["per_scene"].items()] + \
             [("location", k, v) for k, v in doc["per_location"].items()]
    for g, name, m in groups:
        rows.append([g, name, m["n_rollouts"]] + [f"{m[k][s]:.4f}" if k in m and m[k][s] is not None else ""
                                                  for k in STAT_KEYS for s in stats])
    return rows


def write_metrics(out: Path, rollouts: list[dict], header: dict) -> dict:
    """Aggregate ``rollouts`` and write ``metrics.json`` and ``metrics.csv`` under ``out``."""
    doc = aggregate(rollouts, header)
    write_json(out / "metrics.json", doc, indent=1)

    def write_csv(tmp: Path) -> None:
        with open(tmp, "w", newline="") as fh:
            csv.writer(fh).writerows(_csv_rows(doc))

    atomic_write(out / "metrics.csv", write_csv)
    return doc


def format_table(doc: dict) -> str:
    def f(s, p=2):
        return format_stat(s, p)

    lines = [f"{'':16s} {'n':>3s} {'km':>6s}  {'collisions/100m':>22s}  {'red lights/100m':>22s}  "
             f"{'interventions/100m':>22s}  {'m between interventions':>26s}  {'driving score':>20s}  "
             "by cause (collision/stuck/offroad)"]
    rows = [("overall", doc["overall"])] + list(doc["per_scene"].items()) + list(doc["per_location"].items())
    for name, m in rows:
        c = m["interventions_by_cause"]
        lines.append(f"{name:16s} {m['n_rollouts']:3d} {m['distance_m']['mean'] * m['n_rollouts'] / 1000:6.2f}  "
                     f"{f(m['collisions_per_100m'], 3):>22s}  {f(m['red_lights_per_100m'], 3):>22s}  "
                     f"{f(m['interventions_per_100m'], 3):>22s}  "
                     f"{f(m['distance_between_interventions_m'], 0):>26s}  "
                     f"{f(m['driving_score'], 2) if 'driving_score' in m else 'n/a':>20s}  "
                     f"{c['collision']}/{c['stuck']}/{c['offroad']}")
    return "\n".join(lines)


# ------------------------------------------------------------------------------ the command
def _parser() -> Parser:
    ap = Parser(prog="python -m ocdrive_agents.rollout", description=__doc__.split("\n\n")[0].replace("``", ""),
                formatter_class=argparse.RawDescriptionHelpFormatter,
                epilog="Exit codes: 0 done, 1 error (one line), 2 bad arguments, 130 interrupted.")
    who = ap.add_mutually_exclusive_group(required=True)
    who.add_argument("--model", help=f"a trained policy: {', '.join(MODEL_NAMES)} (or straight-fast, a constant driver)")
    who.add_argument("--expert", action="store_true", help="evaluate the privileged expert (reference row)")
    who.add_argument("--expert-pid", action="store_true", help="evaluate the expert's discretised action through the PID")
    ap.add_argument("--checkpoint", help="run directory of the model (default: runs/<scene>-<model>-<boxes> if you "
                                         "trained one, else the model shipped in ocdrive_agents/checkpoints)")
    ap.add_argument("--any-boxes", action="store_true",
                    help="evaluate a checkpoint trained on the other box stream than --boxes (refused by default)")
    ap.add_argument("--env", default="all", choices=("all",) + tuple(ENV_SCENES),
                    help="scene(s) to evaluate on (default: all = urban and highway)")
    ap.add_argument("--locations", default="test",
                    help="test (every held-out location of the env), names like urban/test-2, or seeds >= 10000, "
                         "comma-separated (default: test)")
    ap.add_argument("--boxes", default="gt", choices=BOX_STREAMS, help="box stream the agent sees (default: gt)")
    ap.add_argument("--rollouts", type=bounded_int(1, MAX_ROLLOUTS), default=None,
                    help=f"rollouts per location, at most {MAX_ROLLOUTS} (default: {STANDARD.rollouts}; paper protocol 10)")
    ap.add_argument("--minutes", type=number(MIN_MINUTES, MAX_MINUTES, "minutes"), default=None,
                    help=f"simulated minutes per rollout, from one frame ({MIN_MINUTES:.6f}) to {MAX_MINUTES:g} "
                         f"(default: {STANDARD.minutes:g}; paper 10)")
    ap.add_argument("--protocol", choices=("default", "paper"), default="default",
                    help=f"paper: 10 rollouts x 10 minutes per location (default: {STANDARD.rollouts} x {STANDARD.minutes:g})")
    ap.add_argument("--seed", type=seed_arg, default=0, help="seed of the rollouts (default: 0)")
    ap.add_argument("--workers", type=bounded_int(1, MAX_WORKERS), default=min(os.cpu_count() or 1, MAX_WORKERS),
                    help=f"parallel worker processes, at most {MAX_WORKERS} (default: {os.cpu_count() or 1})")
    ap.add_argument("--batch", type=bounded_int(1, MAX_BATCH), default=DEFAULT_BATCH,
                    help=f"rollouts each worker drives together, one batched policy forward pass per frame; "
                         f"the same records for any value (default {DEFAULT_BATCH})")
    ap.add_argument("--out", type=Path, default=None, help="output directory (default: runs/eval/<model>-<boxes>)")
    ap.add_argument("--overwrite", action="store_true",
                    help="delete the rollouts of another evaluation found in --out (another model, checkpoint, box "
                         "stream, protocol or seed) and drive them again; nothing else is deleted")
    ap.add_argument("--video", action="store_true", help="also write a video and frames of each location's first rollout")
    ap.add_argument("--watch", action="store_true",
                    help="instead of an evaluation, watch rollout 0 of the first location live in a window, in this "
                         "process, with the policy's action and selected boxes; writes nothing "
                         "(ocdrive_agents.evaluation.watch)")
    console.add_verbosity(ap)
    backends.add_arguments(ap)
    ap.add_argument("--no-report", dest="report", action="store_false",
                    help="do not draw the figures nor write the incident page and its frame strips (default: "
                         "Figs. 5-7 shapes, the table and index.html in OUT/report, strips in OUT/incidents)")
    return ap


def _agent(args) -> str:
    return "expert" if args.expert else "expert-pid" if args.expert_pid else args.model


def _out(args) -> Path:
    return args.out or Path("runs") / "eval" / f"{_agent(args)}-{args.boxes}"


def _interrupted(args) -> str:
    out = _out(args)
    n = len(list((out / "rollouts").glob("*.json")))
    return f"\ninterrupted; {n} rollouts kept in {out}/rollouts; run the same command again to finish"


def _settings(args) -> tuple[str, Protocol, list[tuple[str, str]]]:
    """The agent, protocol and locations the flags ask for; a bad one is a :class:`UsageError`."""
    model = _agent(args)
    base = PAPER if args.protocol == "paper" else STANDARD
    try:
        protocol = Protocol(rollouts=args.rollouts if args.rollouts is not None else base.rollouts,
                            minutes=args.minutes if args.minutes is not None else base.minutes)
        locations = resolve_locations(args.locations, args.env)
    except OCDriveError as exc:
        raise UsageError(str(exc)) from None
    if model not in MODEL_NAMES + REFERENCE_DRIVERS:
        raise UsageError(f"unknown model {model!r}; choose one of {', '.join(MODEL_NAMES + REFERENCE_DRIVERS)}")
    if args.checkpoint and model in REFERENCE_DRIVERS:
        raise UsageError(f"--checkpoint is for trained models, not {model}")
    return model, protocol, locations


def _run(args) -> int:
    model, protocol, locations = _settings(args)
    if args.watch:
        from ocdrive_agents.evaluation.watch import watch

        if args.video:
            raise UsageError("--watch shows one rollout in a window and writes nothing; drop --video (or --watch)")
        watch(model, *locations[0], args.boxes, protocol.minutes, checkpoint=args.checkpoint, seed=args.seed,
              any_boxes=args.any_boxes)
        return 0
    out = _out(args)
    with backends.using(backends.from_args(args)):
        doc = run_evaluation(model, locations, args.boxes, protocol, out, checkpoint=args.checkpoint, seed=args.seed,
                             workers=args.workers, video=args.video, allow_other_boxes=args.any_boxes,
                             overwrite=args.overwrite, echo=console.get_logger("rollout").info,
                             progress=console.progress_enabled(args), incident_frames=args.report,
                             batch=args.batch)
    print(format_table(doc))
    fps = [r.get("frames_per_s") for r in doc["rollouts"] if r.get("frames_per_s")]
    print(f"metrics in {out / 'metrics.json'}" + (f"; {np.median(fps):.0f} frames/s per worker" if fps else ""))
    if args.report:
        from ocdrive_agents.evaluation.report import write_report

        rep = write_report([out], out / "report")
        print(f"figures in {out / 'report'}: " + ", ".join(f.name for f in rep["figures"]))
        if rep.get("html") is not None:
            print(f"incident report: {rep['html']}")
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main(_parser(), argv, _run, interrupted=_interrupted)

"""Closed-loop evaluation: ``python -m ocdrive_agents.rollout --model sparse --env OCDrive-Urban-v0``.

Runs ``--rollouts`` rollouts of ``--minutes`` on every chosen held-out location with the
intervention protocol of :mod:`ocdrive_agents.evaluation.protocol`, in parallel worker processes,
and writes to ``--out`` (default ``runs/eval/<model>-<boxes>``):

* ``rollouts/<location>_r<k>.json``: each rollout as soon as it finishes (a crash loses nothing
  finished; running the same command again skips the rollouts already there);
* ``metrics.json`` (schema in :mod:`ocdrive_agents.evaluation.protocol`) and ``metrics.csv``;
* with ``--video``: the first rollout of each location as ``videos/<location>.mp4`` and a few
  ``frames/*.npz`` (boxes coloured by the selector weight, or the attention map, and the action).

The agent is a learned model (``--model NAME``, weights from ``--checkpoint`` or the standard
run directory ``runs/<scene>-<model>-<boxes>``, else the model shipped with the package), the
expert (``--expert``) or the expert's discretised action through the PID (``--expert-pid``); all
go through the same protocol. A checkpoint trained on one box stream is not evaluated on the
other unless ``--any-boxes`` says so.
"""

from __future__ import annotations

import argparse
import csv
import json
import multiprocessing as mp
import os
import time
from pathlib import Path

import numpy as np

from ocdrive_env.errors import OCDriveError
from ocdrive_env.locations import held_out_locations, parse_location
from ocdrive_env.spec import FRAME_HZ, frames_for

from ocdrive_agents.cli import Parser, UsageError, number, positive_int, run_main, seed as seed_arg
from ocdrive_agents.drivers import PolicyDriver, SHIPPED, default_checkpoint, load_agent, shipped_checkpoint  # noqa: F401
from ocdrive_agents.evaluation.protocol import PAPER, Protocol, aggregate, protocol_dict, run_rollout
from ocdrive_agents.files import atomic_write, write_json
from ocdrive_agents.names import BOX_STREAMS, ENV_SCENES, MODEL_NAMES, REFERENCE_DRIVERS, SCENES

DEFAULT_IMAGE_SIZE = (96, 160)
"""The camera of a reference driver (a learned model sees the size it was trained on)."""
STAT_KEYS = ("distance_m", "collisions", "interventions", "collisions_per_100m", "interventions_per_100m",
             "distance_between_interventions_m")
"""The metrics of ``metrics.csv`` (each as mean, ci_low, ci_high)."""


# ------------------------------------------------------------------------------ locations
def _named_location(item: str) -> tuple[str, str]:
    sc = item.split("/")[0]
    if sc not in SCENES:
        raise OCDriveError(f"unknown location {item!r}; held-out ones are {', '.join(held_out_locations())}")
    return sc, parse_location(sc, item).name


def _seed_location(item: str, scenes: list[str]) -> tuple[str, str]:
    if len(scenes) != 1:
        raise OCDriveError(f"a location seed ({item}) needs one --env (OCDrive-Urban-v0 or OCDrive-Highway-v0)")
    loc = parse_location(scenes[0], int(item))
    if loc.kind == "train":
        raise OCDriveError(f"seed {item} is a training location; evaluate on held-out ones (test) or a seed >= 10000")
    return scenes[0], loc.name


def resolve_locations(spec: str, env: str) -> list[tuple[str, str]]:
    """``[(scene, location name)]`` for ``--locations`` (``test``, names, or integer seeds)."""
    scenes = list(SCENES) if env == "all" else [ENV_SCENES[env]]
    out = []
    for item in [s.strip() for s in spec.split(",") if s.strip()]:
        if item == "test":
            out += [(n.split("/")[0], n) for sc in scenes for n in held_out_locations(sc)]
        elif "/" in item:
            out.append(_named_location(item))
        elif item.isdigit():
            out.append(_seed_location(item, scenes))
        else:
            raise OCDriveError(f"unknown location {item!r}; give test, names like urban/test-2, or integer seeds >= 10000")
    if not out:
        raise OCDriveError("no locations given; use --locations test")
    return list(dict.fromkeys(out))


def _loc_arg(name: str):
    """The env's ``location=`` for a location name."""
    tail = name.split("/", 1)[1]
    if tail.startswith("seed-"):
        return int(tail[5:])
    return tail


def _file(out: Path, loc: str, k: int) -> Path:
    return out / "rollouts" / f"{loc.replace('/', '_')}_r{k}.json"


# ------------------------------------------------------------------------------ one rollout (a worker)
class _Video:
    """``on_frame`` of a rollout that writes ``videos/<location>.mp4`` and a few ``frames/*.npz``
    (boxes coloured by the selector weight, or the attention map, and the action)."""

    FRAME_EVERY = frames_for(10.0)        # one saved frame every 10 s, from 5 s on, at most 6
    MAX_FRAMES = 6

    def __init__(self, agent, out: Path, loc: str) -> None:
        import cv2
        from ocdrive_agents.evaluation.report import draw_attention_frame

        self.cv2, self.draw = cv2, draw_attention_frame
        self.agent, self.out, self.stem = agent, out, loc.replace("/", "_")
        (out / "videos").mkdir(parents=True, exist_ok=True)
        (out / "frames").mkdir(parents=True, exist_ok=True)
        self.writer, self.n, self.saved = None, 0, []

    def _model_view(self, intervened: bool):
        last = getattr(self.agent, "last", None)
        if last is None or intervened:
            return None, None, None
        return tuple(None if v is None else v[0].numpy() for v in (last.weights, last.kept, last.attention))

    def __call__(self, env, obs, action, intervened) -> None:
        cv2 = self.cv2
        w, kept, a = self._model_view(intervened)
        act = int(action) if isinstance(action, (int, np.integer)) else None
        img = self.draw(obs["image"], obs["boxes"], obs["box_mask"], weights=w, kept=kept, attention=a,
                        action=act, intervened=intervened, speed=float(obs["speed"][0]))
        if self.writer is None:
            h, wd = img.shape[:2]
            self.writer = cv2.VideoWriter(str(self.out / "videos" / f"{self.stem}.mp4"),
                                          cv2.VideoWriter_fourcc(*"mp4v"), FRAME_HZ, (wd, h))
        self.writer.write(cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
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
            self.writer.release()


def _job(args) -> dict:
    (model, checkpoint, scene, loc, k, seed, boxes, protocol, out, video, any_boxes) = args
    import torch

    torch.set_num_threads(1)
    agent = load_agent(model, checkpoint, scene, boxes, allow_other_boxes=any_boxes)
    recorder = _Video(agent, out, loc) if video and k == 0 else None
    # a learned model sees the camera at the size it was trained on
    image_size = tuple(agent.model.config.image_size) if isinstance(agent, PolicyDriver) else DEFAULT_IMAGE_SIZE
    t0 = time.perf_counter()
    try:
        rec = run_rollout(agent, scene, _loc_arg(loc), boxes, seed, protocol, on_frame=recorder, image_size=image_size)
    finally:
        if recorder is not None:
            recorder.close()
    rec["rollout"] = k
    rec["wall_s"] = round(time.perf_counter() - t0, 2)
    rec["frames_per_s"] = round(rec["frames"] / max(rec["wall_s"], 1e-9), 1)
    write_json(_file(out, loc, k), rec, indent=None)
    return rec


# ------------------------------------------------------------------------------ an evaluation
def _checkpoints(model: str, scenes: list[str], checkpoint, boxes: str, any_boxes: bool) -> tuple[dict, dict]:
    """``({scene: checkpoint or None}, {scene: the checkpoint used})``; loads each agent once so
    that a bad checkpoint fails now, with one line, not in a worker."""
    if isinstance(checkpoint, dict):
        missing = [s for s in scenes if s not in checkpoint]
        if missing:
            raise OCDriveError(f"no checkpoint given for scene(s) {', '.join(missing)}")
        per_scene = {s: str(checkpoint[s]) for s in scenes}
    else:
        per_scene = {s: None if checkpoint is None else str(checkpoint) for s in scenes}
    used = {}
    for scene in scenes:
        load_agent(model, per_scene[scene], scene, boxes, allow_other_boxes=any_boxes)
        if model not in REFERENCE_DRIVERS:
            used[scene] = per_scene[scene] or str(default_checkpoint(scene, model, boxes))
    return per_scene, used


def _finished(path: Path, seed: int, minutes: float, boxes: str) -> dict | None:
    """The rollout record at ``path`` if it is one of this evaluation (same seed, length, boxes)."""
    if not path.exists():
        return None
    try:
        rec = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return rec if rec.get("seed") == seed and rec.get("minutes") == minutes and rec.get("boxes") == boxes else None


def _collect(results, done: list, bar) -> None:
    for rec in results:
        done.append(rec)
        bar.update(1)


def _run_jobs(jobs: list, done: list, model: str, workers: int, progress: bool, pool) -> None:
    """Run the rollouts of ``jobs`` (in ``pool``, in a pool of ``workers`` of our own, or here),
    appending each record to ``done`` as it finishes."""
    from tqdm import tqdm

    bar = tqdm(total=len(jobs) + len(done), initial=len(done), desc=f"rollouts {model}", unit="rollout",
               dynamic_ncols=True, disable=not progress)
    try:
        if pool is not None and jobs:
            _collect(pool.imap_unordered(_job, jobs), done, bar)
        elif workers > 1 and len(jobs) > 1:
            with mp.get_context("spawn").Pool(min(workers, len(jobs))) as own:
                _collect(own.imap_unordered(_job, jobs), done, bar)
        else:
            _collect(map(_job, jobs), done, bar)
    finally:
        bar.close()


def run_evaluation(model: str, locations: list[tuple[str, str]], boxes: str, protocol: Protocol, out: Path,
                   checkpoint: str | os.PathLike | dict | None = None, seed: int = 0, workers: int = 1, video: bool = False,
                   progress: bool = True, pool=None, allow_other_boxes: bool = False) -> dict:
    """Evaluate one agent on ``locations`` (from :func:`resolve_locations`) and write ``out``.

    ``checkpoint`` is one run directory, or ``{scene: run directory}`` for locations of both
    scenes; ``None`` uses :func:`~ocdrive_agents.drivers.default_checkpoint`. ``pool``: a
    ``multiprocessing`` pool (spawn context) to run the rollouts in, kept by a caller that
    evaluates many agents. ``allow_other_boxes``: evaluate a checkpoint trained on the other box
    stream (refused otherwise). Each rollout is written to ``out/rollouts`` as it finishes;
    rollouts already there with the same seed, length and boxes are reused, so an interrupted
    evaluation resumes. Returns the ``metrics.json`` document (also written, with ``metrics.csv``).
    """
    out = Path(out)
    scenes = sorted({s for s, _ in locations})
    per_scene, used = _checkpoints(model, scenes, checkpoint, boxes, allow_other_boxes)
    (out / "rollouts").mkdir(parents=True, exist_ok=True)
    header = {"model": model, "label": f"{model} ({boxes})", "boxes": boxes,
              "checkpoint": None if isinstance(checkpoint, dict) or checkpoint is None else str(checkpoint),
              "checkpoints": used, "protocol": protocol_dict(protocol), "seed": seed}
    jobs, done = [], []
    for li, (scene, loc) in enumerate(locations):
        for k in range(protocol.rollouts):
            rseed = int(np.random.SeedSequence([seed, li, k]).generate_state(1)[0])
            rec = _finished(_file(out, loc, k), rseed, protocol.minutes, boxes)
            if rec is not None:
                done.append(rec)
            else:
                jobs.append((model, per_scene[scene], scene, loc, k, rseed, boxes, protocol, out, video,
                             allow_other_boxes))
    _run_jobs(jobs, done, model, workers, progress, pool)
    return write_metrics(out, done, header)


def _csv_rows(doc: dict) -> list[list]:
    stats = ("mean", "ci_low", "ci_high")
    rows = [["group", "name", "n_rollouts"] + [f"{k}_{s}" for k in STAT_KEYS for s in stats]]
    groups = [("overall", "all", doc["overall"])] + [("scene", k, v) for k, v in doc["per_scene"].items()] + \
             [("location", k, v) for k, v in doc["per_location"].items()]
    for g, name, m in groups:
        rows.append([g, name, m["n_rollouts"]] + [f"{m[k][s]:.4f}" for k in STAT_KEYS for s in stats])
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
        return f"{s['mean']:.{p}f} [{s['ci_low']:.{p}f}, {s['ci_high']:.{p}f}]"

    lines = [f"{'':16s} {'n':>3s} {'km':>6s}  {'collisions/100m':>22s}  {'interventions/100m':>22s}  "
             f"{'m between interventions':>26s}  by cause (collision/stuck/offroad)"]
    rows = [("overall", doc["overall"])] + list(doc["per_scene"].items()) + list(doc["per_location"].items())
    for name, m in rows:
        c = m["interventions_by_cause"]
        lines.append(f"{name:16s} {m['n_rollouts']:3d} {m['distance_m']['mean'] * m['n_rollouts'] / 1000:6.2f}  "
                     f"{f(m['collisions_per_100m'], 3):>22s}  {f(m['interventions_per_100m'], 3):>22s}  "
                     f"{f(m['distance_between_interventions_m'], 0):>26s}  "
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
    ap.add_argument("--rollouts", type=positive_int, default=None,
                    help="rollouts per location (default: 3; paper protocol 10)")
    ap.add_argument("--minutes", type=number(0.0, 24 * 60.0, "minutes", low_open=True), default=None,
                    help="simulated minutes per rollout (default: 2; paper 10)")
    ap.add_argument("--protocol", choices=("default", "paper"), default="default",
                    help="paper: 10 rollouts x 10 minutes per location (default: 3 x 2)")
    ap.add_argument("--seed", type=seed_arg, default=0, help="seed of the rollouts (default: 0)")
    ap.add_argument("--workers", type=positive_int, default=os.cpu_count() or 1,
                    help=f"parallel worker processes (default: {os.cpu_count() or 1})")
    ap.add_argument("--out", type=Path, default=None, help="output directory (default: runs/eval/<model>-<boxes>)")
    ap.add_argument("--video", action="store_true", help="also write a video and frames of each location's first rollout")
    ap.add_argument("--no-report", dest="report", action="store_false",
                    help="do not draw the figures (default: Figs. 5-7 shapes and the table in OUT/report)")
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
    base = PAPER if args.protocol == "paper" else Protocol()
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
    out = _out(args)
    doc = run_evaluation(model, locations, args.boxes, protocol, out, checkpoint=args.checkpoint, seed=args.seed,
                         workers=args.workers, video=args.video, allow_other_boxes=args.any_boxes)
    print(format_table(doc))
    fps = [r.get("frames_per_s") for r in doc["rollouts"] if r.get("frames_per_s")]
    print(f"metrics in {out / 'metrics.json'}" + (f"; {np.median(fps):.0f} frames/s per worker" if fps else ""))
    if args.report:
        from ocdrive_agents.evaluation.report import write_report

        rep = write_report([out], out / "report")
        print(f"figures in {out / 'report'}: " + ", ".join(f.name for f in rep["figures"]))
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_main(_parser(), argv, _run, interrupted=_interrupted)

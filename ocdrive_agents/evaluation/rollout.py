"""Closed-loop evaluation: ``python -m ocdrive_agents.rollout --model sparse --env OCDrive-Urban-v0``.

Runs ``--rollouts`` rollouts of ``--minutes`` on every chosen held-out location with the
intervention protocol of :mod:`ocdrive_agents.evaluate`, in parallel worker processes, and
writes to ``--out`` (default ``runs/eval/<model>-<boxes>``):

* ``rollouts/<location>_r<k>.json``: each rollout as soon as it finishes (a crash loses nothing
  finished; running the same command again skips the rollouts already there);
* ``metrics.json`` (schema in :mod:`ocdrive_agents.evaluate`) and ``metrics.csv``;
* with ``--video``: the first rollout of each location as ``videos/<location>.mp4`` and a few
  ``frames/*.npz`` (boxes coloured by the selector weight, or the attention map, and the action).

The agent is a learned model (``--model NAME``, weights from ``--checkpoint`` or the standard
run directory ``runs/<scene>-<model>``), the expert (``--expert``) or the expert's discretised
action through the PID (``--expert-pid``); all go through the same protocol.
"""

from __future__ import annotations

import argparse
import csv
import json
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

import numpy as np

from ocdrive_env.errors import OCDriveError
from ocdrive_env.locations import held_out_locations, parse_location

from ocdrive_agents.evaluation.protocol import PAPER, Protocol, aggregate, protocol_dict, run_rollout
from ocdrive_agents.drivers import PolicyDriver, default_checkpoint, load_agent, shipped_checkpoint, SHIPPED

ENVS = {"OCDrive-Urban-v0": "urban", "OCDrive-Highway-v0": "highway"}
REFERENCE = ("expert", "expert-pid", "straight-fast")


def resolve_locations(spec: str, env: str) -> list[tuple[str, str]]:
    """``[(scene, location name)]`` for ``--locations`` (``test``, names, or integer seeds)."""
    scenes = ["urban", "highway"] if env == "all" else [ENVS[env]]
    out = []
    for item in [s.strip() for s in spec.split(",") if s.strip()]:
        if item == "test":
            out += [(n.split("/")[0], n) for sc in scenes for n in held_out_locations(sc)]
            continue
        if "/" in item:
            sc = item.split("/")[0]
            if sc not in ENVS.values():
                raise OCDriveError(f"unknown location {item!r}; held-out ones are {', '.join(held_out_locations())}")
            loc = parse_location(sc, item)
            out.append((sc, loc.name))
            continue
        if item.isdigit():
            if len(scenes) != 1:
                raise OCDriveError(f"a location seed ({item}) needs one --env (OCDrive-Urban-v0 or OCDrive-Highway-v0)")
            loc = parse_location(scenes[0], int(item))
            if loc.kind == "train":
                raise OCDriveError(f"seed {item} is a training location; evaluate on held-out ones (test) or a "
                                   "seed >= 10000")
            out.append((scenes[0], loc.name))
            continue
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


def _job(args) -> dict:
    (model, checkpoint, scene, loc, k, seed, boxes, protocol, out, video) = args
    import torch

    torch.set_num_threads(1)
    agent = load_agent(model, checkpoint, scene, boxes)
    on_frame, writer, saved = None, None, []
    if video and k == 0:
        from ocdrive_agents.evaluation.report import draw_attention_frame
        import cv2

        (out / "videos").mkdir(parents=True, exist_ok=True)
        (out / "frames").mkdir(parents=True, exist_ok=True)
        state = {"n": 0}

        def on_frame(env, obs, action, intervened):
            nonlocal writer
            last = getattr(agent, "last", None)
            w = a = kept = None
            if last is not None and not intervened:
                w = None if last.weights is None else last.weights[0].numpy()
                kept = None if last.kept is None else last.kept[0].numpy()
                a = None if last.attention is None else last.attention[0].numpy()
            act = int(action) if isinstance(action, (int, np.integer)) else None
            img = draw_attention_frame(obs["image"], obs["boxes"], obs["box_mask"], weights=w, kept=kept,
                                       attention=a, action=act, intervened=intervened,
                                       speed=float(obs["speed"][0]))
            if writer is None:
                h, wd = img.shape[:2]
                writer = cv2.VideoWriter(str(out / "videos" / f"{loc.replace('/', '_')}.mp4"),
                                         cv2.VideoWriter_fourcc(*"mp4v"), 12, (wd, h))
            writer.write(cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            n = state["n"]
            state["n"] += 1
            if n % 120 == 60 and len(saved) < 6:
                d = {"image": obs["image"], "boxes": obs["boxes"], "box_mask": obs["box_mask"],
                     "action": -1 if act is None else act, "speed": float(obs["speed"][0]), "intervened": intervened}
                if w is not None:
                    d["weights"] = w
                if kept is not None:
                    d["kept"] = kept
                if a is not None:
                    d["attention"] = a
                p = out / "frames" / f"{loc.replace('/', '_')}_{n:05d}.npz"
                np.savez_compressed(p, **d)
                saved.append(p)

    # a learned model sees the camera at the size it was trained on
    image_size = tuple(agent.model.config.image_size) if isinstance(agent, PolicyDriver) else (96, 160)
    t0 = time.perf_counter()
    rec = run_rollout(agent, scene, _loc_arg(loc), boxes, seed, protocol, on_frame=on_frame, image_size=image_size)
    if writer is not None:
        writer.release()
    rec["rollout"] = k
    rec["wall_s"] = round(time.perf_counter() - t0, 2)
    rec["frames_per_s"] = round(rec["frames"] / max(rec["wall_s"], 1e-9), 1)
    path = _file(out, loc, k)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(rec))
    os.replace(tmp, path)
    return rec


def run_evaluation(model: str, locations: list[tuple[str, str]], boxes: str, protocol: Protocol, out: Path,
                   checkpoint: str | os.PathLike | dict | None = None, seed: int = 0, workers: int = 1, video: bool = False,
                   progress: bool = True, pool=None) -> dict:
    """Evaluate one agent on ``locations`` (from :func:`resolve_locations`) and write ``out``.

    ``checkpoint`` is one run directory, or ``{scene: run directory}`` for locations of both
    scenes; ``None`` uses :func:`default_checkpoint`. ``pool``: a ``multiprocessing`` pool (spawn
    context) to run the rollouts in, kept by a caller that evaluates many agents. Each rollout is written to ``out/rollouts`` as it finishes; rollouts already there with the
    same seed, length and boxes are reused, so an interrupted evaluation resumes. Returns the
    ``metrics.json`` document (also written, with ``metrics.csv``).
    """
    out = Path(out)
    scenes = sorted({s for s, _ in locations})
    if isinstance(checkpoint, dict):
        missing = [s for s in scenes if s not in checkpoint]
        if missing:
            raise OCDriveError(f"no checkpoint given for scene(s) {', '.join(missing)}")
        per_scene = {s: str(checkpoint[s]) for s in scenes}
    else:
        per_scene = {s: None if checkpoint is None else str(checkpoint) for s in scenes}
    used = {}
    for scene in scenes:
        load_agent(model, per_scene[scene], scene, boxes)   # fail now, with one line, not in a worker
        if model not in REFERENCE:
            used[scene] = per_scene[scene] or str(default_checkpoint(scene, model, boxes))
    (out / "rollouts").mkdir(parents=True, exist_ok=True)
    header = {"model": model, "label": f"{model} ({boxes})", "boxes": boxes,
              "checkpoint": None if isinstance(checkpoint, dict) or checkpoint is None else str(checkpoint),
              "checkpoints": used, "protocol": protocol_dict(protocol), "seed": seed}
    jobs, done = [], []
    for li, (scene, loc) in enumerate(locations):
        for k in range(protocol.rollouts):
            rseed = int(np.random.SeedSequence([seed, li, k]).generate_state(1)[0])
            path = _file(out, loc, k)
            if path.exists():
                try:
                    rec = json.loads(path.read_text())
                    if rec.get("seed") == rseed and rec.get("minutes") == protocol.minutes and rec.get("boxes") == boxes:
                        done.append(rec)
                        continue
                except (OSError, json.JSONDecodeError):
                    pass
            jobs.append((model, per_scene[scene], scene, loc, k, rseed, boxes, protocol, out, video))
    from tqdm import tqdm

    bar = tqdm(total=len(jobs) + len(done), initial=len(done), desc=f"rollouts {model}", unit="rollout",
               dynamic_ncols=True, disable=not progress)
    try:
        if pool is not None and jobs:
            for rec in pool.imap_unordered(_job, jobs):
                done.append(rec)
                bar.update(1)
        elif workers > 1 and len(jobs) > 1:
            with mp.get_context("spawn").Pool(min(workers, len(jobs))) as own:
                for rec in own.imap_unordered(_job, jobs):
                    done.append(rec)
                    bar.update(1)
        else:
            for j in jobs:
                done.append(_job(j))
                bar.update(1)
    finally:
        bar.close()
    return write_metrics(out, done, header)


def write_metrics(out: Path, rollouts: list[dict], header: dict) -> dict:
    doc = aggregate(rollouts, header)
    tmp = out / "metrics.json.tmp"
    tmp.write_text(json.dumps(doc, indent=1))
    os.replace(tmp, out / "metrics.json")
    keys = ("distance_m", "collisions", "interventions", "collisions_per_100m", "interventions_per_100m",
            "distance_between_interventions_m")
    with open(out / "metrics.csv", "w", newline="") as fh:
        wr = csv.writer(fh)
        wr.writerow(["group", "name", "n_rollouts"] + [f"{k}_{s}" for k in keys for s in ("mean", "ci_low", "ci_high")])
        rows = [("overall", "all", doc["overall"])] + [("scene", k, v) for k, v in doc["per_scene"].items()] + \
               [("location", k, v) for k, v in doc["per_location"].items()]
        for g, name, m in rows:
            wr.writerow([g, name, m["n_rollouts"]] + [f"{m[k][s]:.4f}" for k in keys for s in ("mean", "ci_low", "ci_high")])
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


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m ocdrive_agents.rollout", description=__doc__.split("\n\n")[0].replace("``", ""),
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="Exit codes: 0 done, 1 error (one line), 2 bad arguments.")
    who = ap.add_mutually_exclusive_group(required=True)
    who.add_argument("--model", help="a trained policy: baseline, pixel_attention, dense, sparse, sparse_concat, "
                                     "heuristic (or straight-fast, a constant driver)")
    who.add_argument("--expert", action="store_true", help="evaluate the privileged expert (reference row)")
    who.add_argument("--expert-pid", action="store_true", help="evaluate the expert's discretised action through the PID")
    ap.add_argument("--checkpoint", help="run directory of the model (default: runs/<scene>-<model> if you trained "
                                         "one, else the model shipped in ocdrive_agents/checkpoints)")
    ap.add_argument("--env", default="all", choices=("all",) + tuple(ENVS),
                    help="scene(s) to evaluate on (default: all = urban and highway)")
    ap.add_argument("--locations", default="test",
                    help="test (every held-out location of the env), names like urban/test-2, or seeds >= 10000, "
                         "comma-separated (default: test)")
    ap.add_argument("--boxes", default="gt", choices=("gt", "noisy"), help="box stream the agent sees (default: gt)")
    ap.add_argument("--rollouts", type=int, default=None, help="rollouts per location (default: 3; paper protocol 10)")
    ap.add_argument("--minutes", type=float, default=None, help="simulated minutes per rollout (default: 2; paper 10)")
    ap.add_argument("--protocol", choices=("default", "paper"), default="default",
                    help="paper: 10 rollouts x 10 minutes per location (default: 3 x 2)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the rollouts (default: 0)")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                    help=f"parallel worker processes (default: {os.cpu_count() or 1})")
    ap.add_argument("--out", type=Path, default=None, help="output directory (default: runs/eval/<model>-<boxes>)")
    ap.add_argument("--video", action="store_true", help="also write a video and frames of each location's first rollout")
    ap.add_argument("--no-report", dest="report", action="store_false",
                    help="do not draw the figures (default: Figs. 5-7 shapes and the table in OUT/report)")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    model = "expert" if args.expert else "expert-pid" if args.expert_pid else args.model
    base = PAPER if args.protocol == "paper" else Protocol()
    try:
        protocol = Protocol(rollouts=args.rollouts if args.rollouts is not None else base.rollouts,
                            minutes=args.minutes if args.minutes is not None else base.minutes)
        if args.workers < 1:
            raise OCDriveError(f"--workers {args.workers} must be at least 1")
        locs = resolve_locations(args.locations, args.env)
        from ocdrive_agents.policies.models import MODEL_NAMES

        if model not in MODEL_NAMES + REFERENCE:
            raise OCDriveError(f"unknown model {model!r}; choose one of {', '.join(MODEL_NAMES + REFERENCE)}")
        if args.checkpoint and model in REFERENCE:
            raise OCDriveError(f"--checkpoint is for trained models, not {model}")
        for scene in sorted({s for s, _ in locs}):
            load_agent(model, args.checkpoint, scene, args.boxes)   # fail now, with one line, not in a worker
    except OCDriveError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out = args.out or Path("runs") / "eval" / f"{model}-{args.boxes}"
    try:
        doc = run_evaluation(model, locs, args.boxes, protocol, out, checkpoint=args.checkpoint, seed=args.seed,
                             workers=args.workers, video=args.video)
    except KeyboardInterrupt:
        n = len(list((out / "rollouts").glob("*.json")))
        print(f"\ninterrupted; {n} rollouts kept in {out}/rollouts; run the same command again to finish",
              file=sys.stderr)
        return 130
    except OCDriveError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(format_table(doc))
    fps = [r.get("frames_per_s") for r in doc["rollouts"] if r.get("frames_per_s")]
    print(f"metrics in {out / 'metrics.json'}" + (f"; {np.median(fps):.0f} frames/s per worker" if fps else ""))
    if args.report:
        from ocdrive_agents.evaluation.report import write_report

        rep = write_report([out], out / "report")
        print(f"figures in {out / 'report'}: " + ", ".join(f.name for f in rep["figures"]))
    return 0

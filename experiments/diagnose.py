"""Why a model is taken over: ``python -m experiments.diagnose --checkpoint RUN --scene urban``.

Drives the model through the rollout protocol on the held-out locations (or ``--locations``) and,
beside the protocol, records every frame's context: the route
command, the distance to the next stop line, the governing light, the speed, the model's
longitudinal choice and what the privileged expert would have chosen there. Each incident is then
put in a context class (:func:`ocdrive_agents.evaluation.incidents.classify`, which the
evaluation's incident report uses too):

* ``stuck``: ``red light`` (the light that governs the ego was red or yellow), ``expert would go``
  (the expert's own label was fast or slow, on green or without a light: the go cue was there),
  ``expert waits too`` (the expert would stop as well: a queue, crossing traffic);
* ``offroad`` and ``collision``: ``turn`` (a left or right command within 3 s), ``straight
  through`` (a straight command), ``lane`` (follow-the-lane, away from intersections), and with
  ``wrong way`` when the route was left (a route deviation) in the 5 s before.

It also counts how often the model left its planned route (route deviations against the
intersections it entered). It prints the counts and writes ``diagnose.json`` (every incident with its context) and the
camera frame about 1 s before each incident (``frames/<location>-<seed>-<k>-<cause>.png``) in ``--out``.
"""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path
from typing import Sequence

import numpy as np

from ocdrive_env.expert import Expert
from ocdrive_env.spec import COMMANDS

from ocdrive_agents import console
from ocdrive_agents.cli import Parser, run_main
from ocdrive_agents.driving import Hooks
# the context classes have one home, the package's (the evaluation's incident report uses them too)
from ocdrive_agents.evaluation.incidents import TURN_WINDOW_S, WRONG_WAY_WINDOW_S, Frame, classify, frames_of  # noqa: F401
from ocdrive_agents.evaluation.protocol import add_protocol_arguments
from ocdrive_agents.files import write_json
from ocdrive_env.spec import SCENE_ENV_IDS, SCENES

IMAGE_EVERY = 6


class Context(Hooks):
    """Every frame's context (see the module docstring) and every ``IMAGE_EVERY``-th camera image."""

    def __init__(self, env, seed: int) -> None:
        self.env = env
        self.expert = Expert()
        self.expert.reset(env, seed=seed)
        self.rows: list[Frame] = []
        self.images: dict[int, np.ndarray] = {}

    def record(self, t, obs, info, action, command, driver_acted) -> None:
        expert_lon = self.expert.label(self.env) % 3
        lon = int(action) % 3 if driver_acted else -1
        self.rows.append(Frame(t, int(obs["command"][0]), float(info["intersection_m"]), str(info["light_state"]),
                               float(obs["speed"][0]), lon, bool(driver_acted), int(expert_lon),
                               int(info["route_deviations"])))
        if t % IMAGE_EVERY == 0:
            self.images[t] = obs["image"]


def diagnose_one(job: tuple) -> dict:
    """One rollout of ``job = (checkpoint, scene, location, seed, minutes, frames_dir)``; its
    incidents with their context classes."""
    from ocdrive_agents.drivers import load_agent
    from ocdrive_agents.evaluation.protocol import Protocol, drive_rollout
    from ocdrive_env.locations import location_arg
    from ocdrive_env.envs import OCDriveEnv

    import torch

    torch.set_num_threads(1)
    checkpoint, scene, location, seed, minutes, frames_dir = job
    agent = load_agent(load_name(checkpoint), checkpoint, scene)
    p = Protocol(rollouts=1, minutes=minutes)
    env = OCDriveEnv(scene=scene, location=location_arg(location), boxes="gt", action_mode="continuous",
                     image_size=tuple(agent.model.config.image_size), episode_s=minutes * 60.0 + 1.0)
    obs, info = env.reset(seed=int(seed))
    agent.reset(env, seed=int(seed))
    ctx = Context(env, int(seed))
    log = drive_rollout(env, agent, seed, p, obs, info, hooks=[ctx])
    rows = ctx.rows
    out = []
    for k, inc in enumerate(log.incidents):
        t = min(len(rows) - 1, frames_of(inc["time_s"]) - 1)
        entry = {**inc, "location": location, "seed": int(seed), "context": classify(inc, rows[:t + 1]),
                 "command": COMMANDS[rows[t].command], "light": rows[t].light,
                 "intersection_m": round(rows[t].intersection_m, 1)}
        out.append(entry)
        _save_frame(ctx.images, t - frames_of(1.0), Path(frames_dir) / f"{location.replace('/', '_')}-{seed}-{k}-"
                    f"{inc['cause']}.png")
    return {"distance_m": log.distance_m, "incidents": out, **route_following(rows)}


def route_following(rows: Sequence[Frame]) -> dict:
    """How often the route was left: ``intersections`` entered (stop lines crossed) and the
    route ``deviations`` over the rollout (the expert, when it drives, keeps to the route)."""
    entered = sum(1 for a, b in zip(rows, rows[1:]) if a.intersection_m > 0 >= b.intersection_m)
    return {"intersections": entered, "deviations": rows[-1].deviations if rows else 0}


def _save_frame(images: dict[int, np.ndarray], t: int, path: Path) -> None:
    """The kept image nearest before frame ``t``, enlarged 3x, as a PNG."""
    import cv2

    kept = [k for k in images if k <= max(t, 0)]
    if not kept:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    image = images[max(kept)]
    big = cv2.resize(image, (image.shape[1] * 3, image.shape[0] * 3), interpolation=cv2.INTER_NEAREST)
    cv2.imwrite(str(path), cv2.cvtColor(big, cv2.COLOR_RGB2BGR))


def load_name(checkpoint: str) -> str:
    from ocdrive_agents.policies import read_checkpoint_config

    return read_checkpoint_config(Path(checkpoint))[0].name


def run(args: argparse.Namespace) -> int:
    from ocdrive_agents.evaluation.rollout import resolve_locations

    locations = [loc for _, loc in resolve_locations(args.locations, SCENE_ENV_IDS[args.scene])]
    jobs = [(str(args.checkpoint), args.scene, loc, 1000 * i + r, args.minutes, str(Path(args.out) / "frames"))
            for i, loc in enumerate(locations) for r in range(args.rollouts)]
    if args.workers > 1:
        from ocdrive_agents.workers import start_pool

        with start_pool(args.workers) as pool:
            results = pool.map(diagnose_one, jobs, chunksize=1)
    else:
        results = [diagnose_one(j) for j in jobs]
    incidents = [i for r in results for i in r["incidents"]]
    km = sum(r["distance_m"] for r in results) / 1000.0
    counts = Counter((i["cause"], i["context"]) for i in incidents)
    entered, left = sum(r["intersections"] for r in results), sum(r["deviations"] for r in results)
    print(f"{args.checkpoint}: {km:.2f} km, {len(incidents)} incidents; left the route {left} times in "
          f"{entered} intersections")
    for (cause, context), n in sorted(counts.items()):
        print(f"  {cause:<10} {context:<28} {n}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "diagnose.json", {"checkpoint": str(args.checkpoint), "km": km,
                                       "intersections": entered, "route_deviations": left,
                                       "counts": {f"{c}|{x}": n for (c, x), n in counts.items()},
                                       "incidents": incidents}, indent=1)
    return 0


def build_parser() -> Parser:
    ap = Parser(prog="python -m experiments.diagnose", description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", required=True, type=Path, help="a trained run (ocdrive_agents.train --out)")
    ap.add_argument("--scene", choices=SCENES, default="urban")
    ap.add_argument("--locations", default="test",
                    help="test (the scene's held-out locations), names like urban/test-2, or fresh seeds >= 10000, "
                         "comma-separated (default: test)")
    add_protocol_arguments(ap)
    ap.add_argument("--out", type=Path, default=Path("runs/diagnose"))
    console.add_verbosity(ap)
    return ap


def main(argv: list[str] | None = None) -> int:
    return run_main(build_parser(), argv, run)


if __name__ == "__main__":
    raise SystemExit(main())

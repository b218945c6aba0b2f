"""What a shorter protocol counts: every rollout of an evaluation cut at its first ``seconds``.

The study drives rollouts of at least 5 minutes, longer than the protocol's 60 s clock for a car
that waits while something holds it. This module reads those rollouts again as if they had ended
after ``seconds`` (the 1-minute protocol of the earlier studies, by default) and compares the
rates on the same models and the same starts::

    python -m experiments.first_minutes runs/paper-medium/eval/sparse-gt runs/paper-medium/eval/baseline-gt
    python -m experiments.first_minutes --work runs/paper-medium --out first-minute.md

A rollout is deterministic, so its first minute is what a 1-minute rollout of the same start and
seed would have driven (the world does not depend on the rollout's length). From a record
(:mod:`ocdrive_agents.evaluation.protocol`) the cut keeps the incidents before ``seconds``; its
distance is the record's odometer at that time: the incidents and the rollout's end give the
distance at known times, and between them the distance grows as the recorded trajectory's path
length over the agent's own samples (the frames under intervention add none).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from ocdrive_env.errors import OCDriveError
from ocdrive_env.spec import COLLISION_KINDS
from ocdrive_agents.evaluation.protocol import summarize
from ocdrive_agents.names import INCIDENT_CAUSES

#: the earlier studies' rollout length
ONE_MINUTE_S = 60.0


def _path_length(traj: dict) -> tuple[np.ndarray, np.ndarray]:
    """The trajectory's times and its cumulative path length over the agent's own samples."""
    t = np.asarray(traj["t"], float)
    xy = np.stack([np.asarray(traj["x"], float), np.asarray(traj["y"], float)], 1)
    step = np.r_[0.0, np.hypot(*np.diff(xy, axis=0).T)]
    agent = np.asarray(traj["intervened"], int) == 0
    step[~agent] = 0.0                     # under intervention: no distance (and the separations' jumps)
    step[1:][~agent[:-1]] = 0.0            # nor the jump from the last intervened sample back to the agent
    return t, np.cumsum(step)


def odometer(record: dict, seconds: float) -> float:
    """The agent's distance (m) after ``seconds`` of ``record`` (see the module docstring)."""
    end = 60.0 * float(record["minutes"])
    if seconds >= end:
        return float(record["distance_m"])
    anchors = [(0.0, 0.0)] + [(float(i["time_s"]), float(i["distance_m"])) for i in record["incidents"]] \
        + [(end, float(record["distance_m"]))]
    (ta, da), (tb, db) = next((a, b) for a, b in zip(anchors, anchors[1:]) if a[0] <= seconds <= b[0])
    t, length = _path_length(record["trajectory"])
    la, lt, lb = np.interp([ta, seconds, tb], t, length)
    return float(da + (db - da) * (lt - la) / (lb - la)) if lb > la else float(da)


def cut(record: dict, seconds: float = ONE_MINUTE_S) -> dict:
    """``record`` as if it had ended after ``seconds``: a rollout record (the fields
    :func:`~ocdrive_agents.evaluation.protocol.summarize` reads) of what happened before then, and
    how many of its ``stuck`` interventions the 60 s clock fired (``hard_stuck``)."""
    if not record.get("trajectory") or not record["trajectory"].get("t"):
        raise OCDriveError(f"{record.get('location', 'a rollout')}: the record has no trajectory to cut; "
                           "evaluate again with this version (rollout records keep one)")
    kept = [i for i in record["incidents"] if float(i["time_s"]) < seconds]
    stretches = np.diff([0.0] + [float(i["distance_m"]) for i in kept]).round(2).tolist()
    return {"scene": record["scene"], "location": record["location"], "seconds": min(seconds, 60.0 * record["minutes"]),
            "distance_m": odometer(record, seconds), "incidents": kept,
            "interventions": {c: sum(i["cause"] == c for i in kept) for c in INCIDENT_CAUSES},
            "collisions": {k: sum(i["cause"] == "collision" and i.get("kind") == k for i in kept)
                           for k in COLLISION_KINDS},
            "red_lights": [x for x in record.get("red_lights") or () if float(x["time_s"]) < seconds],
            "distance_between_interventions_m": stretches,
            "hard_stuck": sum(i["cause"] == "stuck" and i.get("limit") == "hard_stuck_s" for i in kept)}


def rate(rows: list[dict]) -> dict:
    """Interventions per 100 m pooled over ``rows`` (cut records) with its 95 % bootstrap interval,
    the protocol's own (:func:`~ocdrive_agents.evaluation.protocol.summarize`), and the counts."""
    m = summarize(rows)
    return {**m["interventions_per_100m"], "interventions": int(sum(m["interventions_by_cause"].values())),
            "stuck": m["interventions_by_cause"]["stuck"], "hard_stuck": int(sum(r["hard_stuck"] for r in rows)),
            "distance_m": float(sum(r["distance_m"] for r in rows))}


def compare(eval_dir: Path, seconds: float = ONE_MINUTE_S) -> dict:
    """Per scene of one evaluation folder: the rate of the first ``seconds`` and of the whole rollouts."""
    folder = Path(eval_dir) / "rollouts"
    files = sorted(folder.glob("*.json"))
    if not files:
        raise OCDriveError(f"{eval_dir}: no rollout records in {folder}; give an evaluation's folder "
                           "(the one with metrics.json)")
    records = [json.loads(f.read_text()) for f in files]
    out = {}
    for scene in sorted({r["scene"] for r in records}):
        mine = [r for r in records if r["scene"] == scene]
        whole = [cut(r, float("inf")) for r in mine]
        out[scene] = {"rollouts": len(mine), "minutes": float(mine[0]["minutes"]),
                      "first": rate([cut(r, seconds) for r in mine]), "whole": rate(whole)}
    return out


def table(results: dict, seconds: float = ONE_MINUTE_S) -> str:
    """A markdown table of :func:`compare`'s results, one row per evaluation and scene."""
    lines = [f"| evaluation | scene | rollouts | first {seconds:g} s: per 100 m | stuck (60 s clock) | "
             "whole rollout: per 100 m | stuck (60 s clock) |", "|---|---|---|---|---|---|---|"]
    for name, scenes in results.items():
        for scene, r in scenes.items():
            f, w = r["first"], r["whole"]
            lines.append(f"| {name} | {scene} | {r['rollouts']} x {r['minutes']:g} min | {f['mean']:.2f} "
                         f"[{f['ci_low']:.2f}, {f['ci_high']:.2f}] | {f['stuck']} ({f['hard_stuck']}) of "
                         f"{f['interventions']} | {w['mean']:.2f} [{w['ci_low']:.2f}, {w['ci_high']:.2f}] | "
                         f"{w['stuck']} ({w['hard_stuck']}) of {w['interventions']} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.first_minutes", description=__doc__.split("\n\n")[0])
    ap.add_argument("evals", nargs="*", type=Path, help="evaluation folders (each with rollouts/*.json)")
    ap.add_argument("--work", type=Path, help="a study's work folder: every first-seed evaluation in its eval/")
    ap.add_argument("--seconds", type=float, default=ONE_MINUTE_S, help="where to cut (default 60)")
    ap.add_argument("--out", type=Path, help="also write the table to this markdown file")
    args = ap.parse_args(argv)
    try:
        if args.seconds <= 0:
            raise OCDriveError(f"--seconds {args.seconds:g}: give a positive length")
        evals = list(args.evals)
        if args.work is not None:
            if not (args.work / "eval").is_dir():
                raise OCDriveError(f"--work {args.work}: no eval/ folder there; give a study's work folder")
            evals += sorted(p for p in (args.work / "eval").iterdir()
                            if p.is_dir() and "-seed" not in p.name and "-drop" not in p.name)
        if not evals:
            raise OCDriveError("give evaluation folders or --work")
        results = {p.name: compare(p, args.seconds) for p in evals}
    except OCDriveError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    text = table(results, args.seconds)
    print(text, end="")
    if args.out is not None:
        args.out.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())

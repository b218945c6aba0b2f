"""A leaderboard-style driving score beside the paper's metrics (adapted to our protocol).

The CARLA leaderboard scores a route by ``driving score = route completion x infraction
penalty``: route completion (RC) is the share of the route the agent completed, the penalty
multiplies a coefficient per infraction (collision with a pedestrian 0.50, a vehicle 0.60, a
static object 0.65, a red light run 0.70), and a blocked agent ends its route. Our rollouts are
timed drives with interventions on the world's planned route (every driver follows the same
seeded plan), so per rollout:

* **the route** is the first ``L`` metres of that plan, laid out at a pace a careful driver
  keeps: ``L = ROUTE_PACE[scene] x speed limit x rollout time`` (towns 0.35 of the limit, below
  the privileged expert's own 0.44 with lights and crowds; highway 0.85, below its 0.97);
* **route completion** is the metres the *agent* drove itself (frames under intervention add
  none, as everywhere in the protocol) before its route ended, over ``L``, at most 1. The route
  ends at ``L``, at the end of the time, or at the first ``stuck`` incident (the leaderboard's
  "agent blocked"); leaving the road costs completion through the metres the expert then drove;
* **the infraction penalty** multiplies :data:`PENALTIES` over the collisions (by kind) and
  red lights run within the route (at most ``L`` metres into the drive, before a blocking end);
* **the driving score** is their product, in [0, 1]; groups report the mean over rollouts with
  the protocol's bootstrap interval (:func:`summarize_scores`).

The paper's metrics are unchanged; these three are added beside them in ``metrics.json``.
"""

from __future__ import annotations

import numpy as np

from ocdrive_env.envs import ENV_OPTIONS
from ocdrive_env.spec import seconds_for

PENALTIES: dict[str, float] = {"pedestrian": 0.50, "vehicle": 0.60, "static": 0.65, "red_light": 0.70}
"""The leaderboard's penalty coefficient of each infraction (collisions by what was hit, red lights)."""
ROUTE_PACE: dict[str, float] = {"urban": 0.35, "highway": 0.85}
"""Share of the speed limit at which a rollout's route is laid out (see the module docstring)."""
SCORE_KEYS = ("driving_score", "route_completion", "infraction_penalty")


def route_length_m(scene: str, minutes: float, speed_limit_kmh: float | None = None) -> float:
    """``L``: the length of a rollout's route (metres)."""
    v = (speed_limit_kmh if speed_limit_kmh is not None else ENV_OPTIONS["speed_limit_kmh"]) / 3.6
    return ROUTE_PACE[scene] * v * minutes * 60.0


def rollout_score(record: dict) -> dict[str, float]:
    """``driving_score``, ``route_completion``, ``infraction_penalty`` and ``route_m`` of one
    rollout record (:meth:`~ocdrive_agents.evaluation.protocol.RolloutLog.to_record`)."""
    L = route_length_m(record["scene"], _minutes(record))
    stuck = [i["distance_m"] for i in record.get("incidents", []) if i["cause"] == "stuck"]
    end = min([L] + stuck)
    completion = min(float(record["distance_m"]), end) / L if L > 0 else 1.0
    penalty = 1.0
    for inc in record.get("incidents", []):
        if inc["cause"] == "collision" and inc["distance_m"] <= end and inc.get("kind") in PENALTIES:
            penalty *= PENALTIES[inc["kind"]]
    for red in record.get("red_lights") or ():
        if red["distance_m"] <= end:
            penalty *= PENALTIES["red_light"]
    completion = float(min(max(completion, 0.0), 1.0))
    return {"driving_score": completion * penalty, "route_completion": completion,
            "infraction_penalty": penalty, "route_m": L}


def _minutes(record: dict) -> float:
    """The rollout's length: ``minutes``, or from its ``frames``."""
    if record.get("minutes") is not None:
        return float(record["minutes"])
    return seconds_for(int(record["frames"])) / 60.0


def summarize_scores(rollouts: list[dict], idx: np.ndarray, stat) -> dict:
    """The three scores of a group: each ``stat(mean, bootstrap means)`` over ``rollouts``
    resampled by ``idx`` (``int[n_boot, n]``), as the protocol's other means. Records that say
    neither how long they drove nor how many frames (hand-made ones) give none (``{}``)."""
    if not all(r.get("minutes") is not None or r.get("frames") is not None for r in rollouts):
        return {}
    per = [rollout_score(r) for r in rollouts]
    out = {}
    for key in SCORE_KEYS:
        v = np.array([p[key] for p in per], float)
        out[key] = stat(v.mean(), v[idx].mean(1))
    return out


__all__ = ["PENALTIES", "ROUTE_PACE", "SCORE_KEYS", "route_length_m", "rollout_score", "summarize_scores"]

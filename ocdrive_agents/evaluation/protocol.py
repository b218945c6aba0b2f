"""Closed-loop evaluation with interventions (the paper's section IV-A).

A *rollout* drives an agent for ``minutes`` on one held-out location. The agent's discrete
action goes through the shared PID controller (:mod:`ocdrive_env.control`); a continuous
driver's command is executed as it is. An **incident** is

* ``collision``: the ego comes into contact with a vehicle, a pedestrian or a static object
  (counted by what was hit);
* ``offroad``: the ego's centre leaves the drivable surface;
* ``stuck``: no progress (1 m along the road) for ``stuck_s`` seconds.

Each incident is recorded (cause, kind, time, place, distance so far) and the privileged expert
takes over: the bodies in contact are separated (``World.clear_collision``, which also puts a car
that is off the road or against a wall back on its lane), and the expert drives for at least
``takeover_min_s`` seconds and until it has recovered (on a lane running its way within 1 m of
its centre, nothing in contact, moving). Frames under intervention add no distance, and
incidents during an intervention are the expert's, not counted.

Metrics (:func:`aggregate`): per rollout, then per location, per scene and overall, each as a
mean over rollouts with a 95% percentile-bootstrap interval over rollouts. Rates are pooled
(total events / total distance of the resampled rollouts), so a short rollout does not weigh as
much as a long one. ``distance_between_interventions_m`` is the distance driven per
intervention (total distance / number of interventions, or the whole distance when there were
none); its list holds the completed stretches between consecutive interventions. With a
single rollout the interval is the point itself (there is nothing to resample).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ocdrive_env.envs import OCDriveEnv
from ocdrive_env.errors import OCDriveError, check_range

from ocdrive_env.expert import Expert, world_of

SCHEMA_VERSION = 1
CAUSES = ("collision", "stuck", "offroad")
KINDS = ("vehicle", "pedestrian", "static")


@dataclass(frozen=True)
class Protocol:
    """How rollouts are run. ``PAPER`` is the paper's (10 rollouts of 10 minutes per location)."""

    rollouts: int = 3
    minutes: float = 2.0
    stuck_s: float = 15.0
    takeover_min_s: float = 15.0
    recovered_lateral_m: float = 1.0
    recovered_speed: float = 1.0
    trajectory_every: int = 3

    def __post_init__(self) -> None:
        if not isinstance(self.rollouts, int) or self.rollouts < 1:
            raise OCDriveError(f"rollouts={self.rollouts!r} must be a positive integer")
        check_range("minutes", self.minutes, 0.0, 24 * 60.0, low_open=True)
        check_range("stuck_s", self.stuck_s, 0.0, 3600.0, low_open=True)
        check_range("takeover_min_s", self.takeover_min_s, 0.0, 3600.0)


PAPER = Protocol(rollouts=10, minutes=10.0)


class Intervener:
    """Runs the incident detection and the expert take-over for one environment."""

    def __init__(self, env: OCDriveEnv, protocol: Protocol, seed: int) -> None:
        self.env, self.p = env, protocol
        self.expert = Expert()
        self.seed = seed
        self.active = False
        self.since = 0.0
        self.no_progress_s = 0.0
        self.moved = 0.0

    def start(self) -> None:
        w = world_of(self.env)
        w.clear_collision()
        self.expert.reset(self.env, seed=self.seed)
        self.env.pid.reset()
        self.active, self.since = True, 0.0

    def recovered(self) -> bool:
        w = world_of(self.env)
        lane, _, lateral, lane_h = w.nearest_lane()
        dh = abs((lane_h - w.ego.heading + np.pi) % (2 * np.pi) - np.pi)
        contact = w.contact() != "none"
        return (abs(lateral) < self.p.recovered_lateral_m and dh < np.radians(30) and not contact
                and w.ego.speed > self.p.recovered_speed)


def _command(env: OCDriveEnv, action) -> np.ndarray:
    if isinstance(action, (int, np.integer)):
        e = world_of(env).ego
        return np.asarray(env.pid(int(action), e.speed, e.yaw_rate), dtype=np.float32)
    return np.asarray(action, dtype=np.float32)


def run_rollout(agent, scene: str, location: str, boxes: str, seed: int, protocol: Protocol,
                on_frame=None, image_size: tuple[int, int] = (96, 160)) -> dict:
    """Drive ``agent`` (any :class:`~ocdrive_agents.drivers.Driver`) for one rollout; returns its record.

    ``on_frame(env, obs, action, intervened)`` is called every frame (for videos).
    """
    p = protocol
    env = OCDriveEnv(scene=scene, location=location, boxes=boxes, action_mode="continuous",
                     image_size=image_size, episode_s=p.minutes * 60.0 + 1.0)
    obs, info = env.reset(seed=int(seed))
    w = env.world
    agent.reset(env, seed=int(seed))
    iv = Intervener(env, p, seed=int(seed) ^ 0x1E5)
    dt = w.config.dt
    n_frames = int(round(p.minutes * 60.0 * w.config.frame_hz))
    dist = 0.0
    coll = {k: 0 for k in KINDS}
    causes = {c: 0 for c in CAUSES}
    incidents: list[dict] = []
    stretches: list[float] = []
    last_incident_dist = 0.0
    traj = {"t": [], "x": [], "y": [], "intervened": []}
    frames_iv = 0
    was_off = bool(info["offroad"])
    for t in range(n_frames):
        intervened = iv.active
        if intervened:
            action = iv.expert.act(obs, env)
        else:
            action = agent.act(obs, env)
        if on_frame is not None:
            on_frame(env, obs, action, intervened)
        obs, _, _, _, info = env.step(_command(env, action))
        if t % p.trajectory_every == 0:
            traj["t"].append(round(w.time_s, 3))
            traj["x"].append(round(float(w.ego.x), 2))
            traj["y"].append(round(float(w.ego.y), 2))
            traj["intervened"].append(int(intervened))
        if intervened:
            frames_iv += 1
            iv.since += dt
            if info["new_collision"]:
                w.clear_collision()        # the expert's own bump: separate and drive on, not counted
            if iv.since >= p.takeover_min_s and iv.recovered():
                iv.active = False
                env.pid.reset()
                if hasattr(agent, "resume"):
                    agent.resume(env)
                iv.no_progress_s, iv.moved = 0.0, 0.0
            was_off = bool(info["offroad"])
            continue
        dist += max(float(info["distance_m"]), 0.0)
        iv.moved += max(float(info["distance_m"]), 0.0)
        if iv.moved >= 1.0:
            iv.moved, iv.no_progress_s = 0.0, 0.0
        else:
            iv.no_progress_s += dt
        cause, kind = None, None
        if info["new_collision"]:
            cause, kind = "collision", info["collision"]
        elif info["offroad"] and not was_off:
            cause = "offroad"
        elif iv.no_progress_s >= p.stuck_s:
            cause = "stuck"
        was_off = bool(info["offroad"])
        if cause is not None:
            causes[cause] += 1
            if kind is not None:
                coll[kind] += 1
            incidents.append({"cause": cause, "kind": kind, "time_s": round(float(w.time_s), 3),
                              "x": round(float(w.ego.x), 2), "y": round(float(w.ego.y), 2),
                              "distance_m": round(dist, 2)})
            stretches.append(round(dist - last_incident_dist, 2))
            last_incident_dist = dist
            iv.start()
    return {"location": w.location.name, "scene": scene, "boxes": boxes, "seed": int(seed),
            "minutes": p.minutes, "frames": n_frames, "frames_intervened": frames_iv, "distance_m": round(dist, 3),
            "collisions": coll, "interventions": causes, "incidents": incidents,
            "distance_between_interventions_m": stretches, "trajectory": traj}


# --------------------------------------------------------------------------- metrics
def _stat(values: np.ndarray, boot: np.ndarray) -> dict:
    m = float(values)
    # one rollout has no spread to resample: its interval is the point itself
    lo, hi = (np.percentile(boot, [2.5, 97.5]) if len(boot) else (m, m))
    return {"mean": m, "ci_low": float(min(lo, m)), "ci_high": float(max(hi, m))}


def summarize(rollouts: list[dict], n_boot: int = 2000, seed: int = 0) -> dict:
    """The metrics M of a group of rollouts (see the module docstring)."""
    n = len(rollouts)
    if n == 0:
        raise OCDriveError("no rollouts to summarise")
    dist = np.array([r["distance_m"] for r in rollouts], float)
    ncol = np.array([sum(r["collisions"].values()) for r in rollouts], float)
    niv = np.array([sum(r["interventions"].values()) for r in rollouts], float)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, n, size=(n_boot, n)) if n > 1 else np.zeros((0, 1), int)

    def pooled(num, den, per=100.0):
        return num.sum() / max(den.sum(), 1e-9) * per

    def pooled_boot(num, den, per=100.0):
        return num[idx].sum(1) / np.maximum(den[idx].sum(1), 1e-9) * per

    def dbi(d, k):
        return d.sum() / max(k.sum(), 1.0)

    def dbi_boot(d, k):
        return d[idx].sum(1) / np.maximum(k[idx].sum(1), 1.0)

    out = {
        "n_rollouts": n,
        "distance_m": _stat(dist.mean(), dist[idx].mean(1)),
        "collisions": _stat(ncol.mean(), ncol[idx].mean(1)),
        "interventions": _stat(niv.mean(), niv[idx].mean(1)),
        "collisions_per_100m": _stat(pooled(ncol, dist), pooled_boot(ncol, dist)),
        "interventions_per_100m": _stat(pooled(niv, dist), pooled_boot(niv, dist)),
        "distance_between_interventions_m": _stat(dbi(dist, niv), dbi_boot(dist, niv)),
        "collisions_by_kind": {k: int(sum(r["collisions"][k] for r in rollouts)) for k in KINDS},
        "interventions_by_cause": {c: int(sum(r["interventions"][c] for r in rollouts)) for c in CAUSES},
        "distance_between_interventions_list": [s for r in rollouts for s in r["distance_between_interventions_m"]],
    }
    return out


def aggregate(rollouts: list[dict], header: dict | None = None, n_boot: int = 2000) -> dict:
    """``metrics.json``: ``overall``, ``per_scene``, ``per_location`` and the ``rollouts``."""
    by_scene: dict[str, list] = {}
    by_loc: dict[str, list] = {}
    for r in rollouts:
        by_scene.setdefault(r["scene"], []).append(r)
        by_loc.setdefault(r["location"], []).append(r)
    doc = {"schema_version": SCHEMA_VERSION, **(header or {})}
    doc["overall"] = summarize(rollouts, n_boot)
    doc["per_scene"] = {k: summarize(v, n_boot) for k, v in sorted(by_scene.items())}
    doc["per_location"] = {k: summarize(v, n_boot) for k, v in sorted(by_loc.items())}
    doc["rollouts"] = sorted(rollouts, key=lambda r: (r["location"], r.get("rollout", 0)))
    return doc


def protocol_dict(p: Protocol) -> dict:
    d = asdict(p)
    d.pop("trajectory_every", None)
    return d

"""Closed-loop evaluation with interventions (the paper's section IV-A).

A *rollout* drives an agent for ``minutes`` on one held-out location. The agent's discrete
action goes through the shared PID controller (:mod:`ocdrive_env.control`); a continuous
driver's command is executed as it is. An **incident** is

* ``collision``: the ego comes into contact with a vehicle, a pedestrian or a static object
  (counted by what was hit);
* ``offroad``: the ego's centre leaves the drivable surface;
* ``stuck``: no progress (1 m along the road) for ``stuck_s`` seconds *while nothing legitimately
  holds the ego*, or for ``hard_stuck_s`` seconds whatever holds it.

**Waiting is not being stuck.** Every agent frame without progress, the world is asked what holds
the ego (:func:`ocdrive_env.world.infractions.ego_held`: a red or yellow light governing it
within 40 m of its stop line, a pedestrian in its path or on a crosswalk just ahead, a stopped or
slow vehicle within 12 m bumper to bumper ahead, or traffic it must yield to at the stop line it
waits at; that module documents the distances). The ``stuck_s`` clock *pauses* while the ego is
held (held time does not count, the time before and after a hold does: a car that waits at a red
light and then stands 15 s before the empty green intersection is stuck) and restarts from zero
after each metre of progress. A second clock counts every second without progress, held or not:
at ``hard_stuck_s`` (60 s, longer than a whole light cycle) the ego is stuck anyway (a deadlock,
or a hold that never ends). A ``stuck`` incident records which clock fired (``limit``:
``"stuck_s"`` or ``"hard_stuck_s"``) and what held the ego then (``held``).

**Red lights run** are infractions, not incidents: the frame the ego's front crosses the stop line
of a lane whose light is red (:class:`ocdrive_env.world.infractions.RedLightWatch`) is recorded
(time, place, signal index, distance so far) and the agent drives on; no intervention. Only the
agent's own frames count (as incidents, a red light run by the expert during a take-over is not
the agent's).

Each incident is recorded (cause, kind, time, place, distance so far) and the privileged expert
takes over: the bodies in contact are separated (``env.separate_collision``, which also puts a car
that is off the road or against a wall back on its lane), and the expert drives for at least
``takeover_min_s`` seconds and until it has recovered (on a lane running its way within 1 m of
its centre, nothing in contact, moving). Frames under intervention add no distance, and
incidents during an intervention are the expert's, not counted. A rollout is the one driving loop
(:func:`ocdrive_agents.driving.drive`) with the agent at the wheel, the :class:`Intervener`
taking it over and a :class:`RolloutLog` recording.

Metrics (:func:`aggregate`): per rollout, then per location, per scene and overall, each as a
mean over rollouts with a 95% percentile-bootstrap interval over rollouts. Rates are pooled
(total events / total distance of the resampled rollouts), so a short rollout does not weigh as
much as a long one. ``distance_between_interventions_m`` is the distance driven per
intervention (total distance / number of interventions, or the whole distance when there were
none); its list holds the completed stretches between consecutive interventions.
A rate of rollouts that drove no distance is undefined: its mean and interval are None (JSON
null; the tables print n/a), and bootstrap resamples without distance are left out of the
interval. ``red_lights`` and ``red_lights_per_100m`` count the red lights run like collisions.
``driving_score``, ``route_completion`` and ``infraction_penalty`` are a leaderboard-style score
beside the paper's metrics (:mod:`ocdrive_agents.evaluation.score`). With a
single rollout the interval is the point itself (there is nothing to resample).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Sequence

import numpy as np

from ocdrive_env.envs import OCDriveEnv
from ocdrive_env.errors import OCDriveError, check_range
from ocdrive_env.expert import Expert, world_of
from ocdrive_env.world.infractions import StuckClock
from ocdrive_env.spec import COLLISION_KINDS, IMAGE_SIZE, frames_for, seconds_for

from ocdrive_agents.cli import check_whole
from ocdrive_agents.driving import Hooks, Seat, drive, drive_together
from ocdrive_agents.evaluation.score import summarize_scores
from ocdrive_agents.names import INCIDENT_CAUSES

SCHEMA_VERSION = 1

MAX_ROLLOUTS = 1000
"""The most rollouts per location an evaluation accepts (1000 x 10 minutes is a week of simulated
driving per location); a larger request is refused before anything is planned."""
MIN_MINUTES = seconds_for(1) / 60.0
"""The shortest rollout: one frame (1/12 s). A shorter one would drive no frame at all."""
MAX_MINUTES = 24 * 60.0
"""The longest rollout: a simulated day."""


def add_protocol_arguments(ap, rollouts: int = 3, minutes: float = 2.0, workers: int = 2) -> None:
    """``--rollouts`` (per held-out location), ``--minutes`` (per rollout) and ``--workers`` with
    these defaults, for a tool that drives the rollout protocol (``experiments.ablation``,
    ``experiments.diagnose``)."""
    from ocdrive_agents.cli import bounded_int, number

    ap.add_argument("--rollouts", type=bounded_int(1, MAX_ROLLOUTS), default=rollouts,
                    help=f"rollouts per held-out location, at most {MAX_ROLLOUTS} (default {rollouts})")
    ap.add_argument("--minutes", type=number(MIN_MINUTES, MAX_MINUTES, "minutes"), default=minutes,
                    help=f"simulated minutes per rollout, up to {MAX_MINUTES:g} (default {minutes:g})")
    ap.add_argument("--workers", type=bounded_int(1, 256), default=workers,
                    help=f"parallel worker processes (default {workers})")


@dataclass(frozen=True)
class Protocol:
    """How rollouts are run. ``PAPER`` is the paper's (10 rollouts of 10 minutes per location).

    ``stuck_s``: seconds without progress while nothing holds the ego before it is stuck;
    ``hard_stuck_s``: seconds without progress, held or not, before it is stuck anyway (at least
    ``stuck_s``); see the module docstring.
    """

    rollouts: int = 3
    minutes: float = 2.0
    stuck_s: float = 15.0
    hard_stuck_s: float = 60.0
    takeover_min_s: float = 15.0
    recovered_lateral_m: float = 1.0
    recovered_speed: float = 1.0
    trajectory_every: int = 3

    def __post_init__(self) -> None:
        check_whole("rollouts", self.rollouts, 1, MAX_ROLLOUTS)
        check_range("minutes", self.minutes, MIN_MINUTES, MAX_MINUTES)
        check_range("stuck_s", self.stuck_s, 0.0, 3600.0, low_open=True)
        check_range("hard_stuck_s", self.hard_stuck_s, self.stuck_s, 3600.0)
        check_range("takeover_min_s", self.takeover_min_s, 0.0, 3600.0)


PAPER = Protocol(rollouts=10, minutes=10.0)
STANDARD = Protocol(rollouts=2, minutes=5.0)
"""The main job's protocol (``python -m ocdrive_agents.rollout`` without ``--protocol paper``) and
that of the study's scales that report claims: rollouts of 5 minutes, longer than both stuck
clocks (``stuck_s``, and ``hard_stuck_s`` while something holds the car), so a car that stands for
ever is counted."""


class RolloutLog(Hooks):
    """What a rollout records: the distance the agent drove, its incidents (counted by cause and
    by what was hit), the stretches between them, the red lights it ran, the frames under
    intervention and every ``trajectory_every``-th position (after the step, flagged when the
    expert drove)."""

    def __init__(self, env: OCDriveEnv, protocol: Protocol) -> None:
        self.env, self.every = env, protocol.trajectory_every
        self.distance_m = 0.0
        self.collisions = {k: 0 for k in COLLISION_KINDS}
        self.causes = {c: 0 for c in INCIDENT_CAUSES}
        self.incidents: list[dict] = []
        self.red_lights: list[dict] = []
        self.stretches: list[float] = []
        self.last_incident_m = 0.0
        self.frames_intervened = 0
        self.trajectory: dict[str, list] = {"t": [], "x": [], "y": [], "intervened": []}
        self._intervened = False

    def record(self, t, obs, info, action, command, driver_acted) -> None:
        self._intervened = not driver_acted

    def stepped(self, t, obs, info):
        if t % self.every == 0:
            w = world_of(self.env)
            self.trajectory["t"].append(round(w.time_s, 3))
            self.trajectory["x"].append(round(float(w.ego.x), 2))
            self.trajectory["y"].append(round(float(w.ego.y), 2))
            self.trajectory["intervened"].append(int(self._intervened))
        return obs, info

    def _here(self) -> dict:
        """When and where the ego is now, and the agent's distance so far."""
        w = world_of(self.env)
        return {"time_s": round(float(w.time_s), 3), "x": round(float(w.ego.x), 2), "y": round(float(w.ego.y), 2),
                "distance_m": round(self.distance_m, 2)}

    def incident(self, cause: str, kind: str | None, **detail) -> None:
        """Count an incident of ``cause`` (``kind``: what was hit, for a collision) here and now;
        ``detail`` (a stuck incident's ``limit`` and ``held``) is recorded with it."""
        self.causes[cause] += 1
        if kind is not None:
            self.collisions[kind] += 1
        self.incidents.append({"cause": cause, "kind": kind, **self._here(), **detail})
        self.stretches.append(round(self.distance_m - self.last_incident_m, 2))
        self.last_incident_m = self.distance_m

    def red_light(self, signal: int) -> None:
        """Record the red light of ``signal`` run here and now (an infraction, not an incident)."""
        self.red_lights.append({**self._here(), "signal": int(signal)})

    def to_record(self, scene: str, boxes: str, seed: int, minutes: float, frames: int) -> dict:
        """The rollout's record (the schema of ``rollouts/*.json``)."""
        return {"location": world_of(self.env).location.name, "scene": scene, "boxes": boxes, "seed": int(seed),
                "minutes": minutes, "frames": frames, "frames_intervened": self.frames_intervened,
                "distance_m": round(self.distance_m, 3), "collisions": self.collisions, "interventions": self.causes,
                "incidents": self.incidents, "red_lights": self.red_lights,
                "distance_between_interventions_m": self.stretches,
                "trajectory": self.trajectory}


class Intervener(Hooks):
    """Runs the incident detection and the expert take-over for one environment (see the module
    docstring): while ``active`` the expert drives; the agent's own frames add distance to
    ``log`` and may start an incident."""

    def __init__(self, env: OCDriveEnv, protocol: Protocol, seed: int, agent=None, log: RolloutLog | None = None,
                 offroad: bool = False) -> None:
        self.env, self.p = env, protocol
        self.expert = Expert()
        self.seed = seed
        self.agent, self.log = agent, log if log is not None else RolloutLog(env, protocol)
        self.dt = world_of(env).config.dt
        self.active = False
        self.since = 0.0
        self.clock = StuckClock(protocol.stuck_s, protocol.hard_stuck_s)   # the honest stuck rule
        self.stuck_now = False
        self.was_off = bool(offroad)
        self.intervened = False

    def start(self) -> None:
        """Take over: separate the bodies in contact, the expert drives from here."""
        self.env.separate_collision(observe=False)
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

    def hand_back(self) -> None:
        """The agent drives again, its PID and progress counters afresh."""
        self.active = False
        self.env.pid.reset()
        if hasattr(self.agent, "resume"):
            self.agent.resume(self.env)
        self.clock.reset()

    def choose(self, t, obs, info):
        self.intervened = self.active
        return self.expert.act(obs, self.env) if self.active else None

    def stepped(self, t, obs, info):
        if self.intervened:
            self._expert_frame(info)
        else:
            self._agent_frame(info)
        self.was_off = bool(info["offroad"])
        return obs, info

    def _expert_frame(self, info: dict) -> None:
        self.log.frames_intervened += 1
        self.since += self.dt
        if info["new_collision"]:
            self.env.separate_collision(observe=False)   # the expert's own bump: separate and drive on, not counted
        if self.since >= self.p.takeover_min_s and self.recovered():
            self.hand_back()

    def _agent_frame(self, info: dict) -> None:
        progress = max(float(info["distance_m"]), 0.0)
        self.log.distance_m += progress
        if info.get("red_light", -1) >= 0:
            self.log.red_light(int(info["red_light"]))
        self.stuck_now, _ = self.clock.tick(world_of(self.env), progress, self.dt)
        cause, kind = self._incident(info)
        if cause is not None:
            detail = {"limit": self.clock.limit, "held": self.clock.held} if cause == "stuck" else {}
            self.log.incident(cause, kind, **detail)
            self.start()

    def _incident(self, info: dict) -> tuple[str | None, str | None]:
        if info["new_collision"]:
            return "collision", info["collision"]
        if info["offroad"] and not self.was_off:
            return "offroad", None
        if self.stuck_now:
            return "stuck", None
        return None, None


class FrameCallback(Hooks):
    """Calls ``on_frame(env, obs, action, intervened)`` before every step (for videos)."""

    def __init__(self, env: OCDriveEnv, on_frame) -> None:
        self.env, self.on_frame = env, on_frame

    def record(self, t, obs, info, action, command, driver_acted) -> None:
        self.on_frame(self.env, obs, action, not driver_acted)


def run_rollout(agent, scene: str, location: str, boxes: str, seed: int, protocol: Protocol,
                on_frame=None, image_size: tuple[int, int] = IMAGE_SIZE, hooks=None) -> dict:
    """Drive ``agent`` (any :class:`~ocdrive_agents.drivers.Driver`) for one rollout; returns its record.

    ``on_frame(env, obs, action, intervened)`` is called every frame (for videos). ``hooks(env,
    log)``: more hooks of the driving loop (after the protocol's own), made once the env and the
    rollout's :class:`RolloutLog` exist (the incident strips,
    :class:`~ocdrive_agents.evaluation.incidents.IncidentRecorder`).
    """
    return run_rollouts([agent], scene, [(location, seed)], boxes, protocol, [on_frame], image_size, [hooks])[0]


def run_rollouts(agents: Sequence, scene: str, starts: Sequence[tuple[str, int]], boxes: str, protocol: Protocol,
                 on_frames: Sequence | None = None, image_size: tuple[int, int] = IMAGE_SIZE,
                 hooks: Sequence | None = None) -> list[dict]:
    """:func:`run_rollout` for several ``starts`` (``(location, seed)``) of ``scene`` driven
    together (:func:`~ocdrive_agents.driving.drive_together`): each frame the agents not taken
    over act in one batched forward pass. ``agents``: one driver per start (a policy's
    twins, :meth:`~ocdrive_agents.drivers.PolicyDriver.twin`, so that each has its own ``last``);
    ``on_frames`` and ``hooks``: one per start (or None), as :func:`run_rollout`'s. Returns the
    records in the order of ``starts``: each the record :func:`run_rollout` gives for its start,
    bit for bit (every rollout has its own env, intervener, expert and random streams; a policy's
    batched actions are its one-frame actions, :data:`~ocdrive_agents.drivers.FORWARD_ROWS`)."""
    p, n = protocol, len(starts)
    on_frames = list(on_frames) if on_frames is not None else [None] * n
    hooks = list(hooks) if hooks is not None else [None] * n
    if not len(agents) == len(on_frames) == len(hooks) == n:
        raise OCDriveError(f"run_rollouts takes one agent, on_frame and hooks per start ({n}), got "
                           f"{len(agents)}, {len(on_frames)} and {len(hooks)}")
    seats, logs = [], []
    for agent, (location, seed), on_frame, more in zip(agents, starts, on_frames, hooks):
        env = OCDriveEnv(scene=scene, location=location, boxes=boxes, action_mode="continuous",
                         image_size=image_size, episode_s=p.minutes * 60.0 + 1.0)
        obs, info = env.reset(seed=int(seed))
        agent.reset(env, seed=int(seed))
        log = RolloutLog(env, p)
        extra = list(more(env, log)) if more else []
        seats.append(Seat(env, agent, rollout_frames(env, p), obs, info,
                          rollout_hooks(env, agent, seed, p, info, on_frame, log) + extra))
        logs.append(log)
    drive_together(seats)
    return [log.to_record(scene, boxes, seed, p.minutes, seat.frames)
            for log, seat, (_, seed) in zip(logs, seats, starts)]


def rollout_frames(env, protocol: Protocol) -> int:
    """How many frames a rollout of ``protocol`` drives in ``env``."""
    return frames_for(protocol.minutes * 60.0, world_of(env).config.frame_hz)


def rollout_hooks(env, agent, seed: int, protocol: Protocol, info: dict, on_frame=None,
                  log: RolloutLog | None = None) -> list[Hooks]:
    """The protocol's own hooks of one rollout, in their order: ``log`` (the :class:`RolloutLog`,
    first), the :class:`Intervener` and, with ``on_frame``, its :class:`FrameCallback`."""
    log = log if log is not None else RolloutLog(env, protocol)
    own: list[Hooks] = [log, Intervener(env, protocol, seed=int(seed) ^ 0x1E5, agent=agent, log=log,
                                        offroad=info["offroad"])]
    if on_frame is not None:
        own.append(FrameCallback(env, on_frame))
    return own


def drive_rollout(env, agent, seed: int, protocol: Protocol, obs, info: dict, on_frame=None,
                  step=None, hooks: Sequence[Hooks] = (), log: RolloutLog | None = None) -> RolloutLog:
    """The driving of one rollout, from ``(obs, info)`` of a fresh ``env.reset`` (and
    ``agent.reset``): the agent drives :func:`rollout_frames` frames under the :class:`Intervener`;
    returns the :class:`RolloutLog`. ``step``: as :func:`~ocdrive_agents.driving.drive`'s (a
    camera-less car's own, :class:`~ocdrive_agents.evaluation.quality.BareWorld`); ``hooks``
    run after the protocol's own; ``log``: the (fresh) :class:`RolloutLog` to record into."""
    own = rollout_hooks(env, agent, seed, protocol, info, on_frame, log)
    drive(env, agent, rollout_frames(env, protocol), obs, info, own + list(hooks), step=step)
    return own[0]


# --------------------------------------------------------------------------- metrics
#: a statistic that is undefined (a rate of no distance driven): JSON null, n/a in the tables
UNDEFINED = {"mean": None, "ci_low": None, "ci_high": None}


def _stat(values: np.ndarray, boot: np.ndarray) -> dict:
    m = float(values)
    if not np.isfinite(m):
        return dict(UNDEFINED)
    boot = np.asarray(boot, float)
    boot = boot[np.isfinite(boot)]          # resamples where the statistic is undefined say nothing
    # one rollout has no spread to resample: its interval is the point itself
    lo, hi = (np.percentile(boot, [2.5, 97.5]) if len(boot) else (m, m))
    return {"mean": m, "ci_low": float(min(lo, m)), "ci_high": float(max(hi, m))}


def format_stat(stat: dict | None, digits: int = 2, sign: str = "") -> str:
    """``mean [ci_low, ci_high]`` with ``digits`` decimals (``sign="+"`` for differences), or
    ``n/a`` for an undefined statistic (a rate of no distance driven, a metric not measured)."""
    if not stat or stat.get("mean") is None or not np.isfinite(stat["mean"]):   # NaN: a loaded null
        return "n/a"
    f = f"{{:{sign}.{digits}f}}"
    return f"{f.format(stat['mean'])} [{f.format(stat['ci_low'])}, {f.format(stat['ci_high'])}]"


def summarize(rollouts: list[dict], n_boot: int = 2000, seed: int = 0) -> dict:
    """The metrics M of a group of rollouts (see the module docstring)."""
    n = len(rollouts)
    if n == 0:
        raise OCDriveError("no rollouts to summarise")
    dist = np.array([r["distance_m"] for r in rollouts], float)
    ncol = np.array([sum(r["collisions"].values()) for r in rollouts], float)
    niv = np.array([sum(r["interventions"].values()) for r in rollouts], float)
    nred = np.array([len(r.get("red_lights") or ()) for r in rollouts], float)   # records before lights: none
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, n, size=(n_boot, n)) if n > 1 else np.zeros((0, 1), int)

    def pooled(num, den, per=100.0):         # undefined (NaN, then None) without distance
        return num.sum() / den.sum() * per if den.sum() > 0 else np.nan

    def pooled_boot(num, den, per=100.0):
        n, d = num[idx].sum(1), den[idx].sum(1)
        return np.divide(n, d, out=np.full(len(d), np.nan), where=d > 0) * per

    def dbi(d, k):
        return d.sum() / max(k.sum(), 1.0)

    def dbi_boot(d, k):
        return d[idx].sum(1) / np.maximum(k[idx].sum(1), 1.0)

    out = {
        "n_rollouts": n,
        "distance_m": _stat(dist.mean(), dist[idx].mean(1)),
        "collisions": _stat(ncol.mean(), ncol[idx].mean(1)),
        "interventions": _stat(niv.mean(), niv[idx].mean(1)),
        "red_lights": _stat(nred.mean(), nred[idx].mean(1)),
        "collisions_per_100m": _stat(pooled(ncol, dist), pooled_boot(ncol, dist)),
        "red_lights_per_100m": _stat(pooled(nred, dist), pooled_boot(nred, dist)),
        "interventions_per_100m": _stat(pooled(niv, dist), pooled_boot(niv, dist)),
        "distance_between_interventions_m": _stat(dbi(dist, niv), dbi_boot(dist, niv)),
        "collisions_by_kind": {k: int(sum(r["collisions"][k] for r in rollouts)) for k in COLLISION_KINDS},
        "interventions_by_cause": {c: int(sum(r["interventions"][c] for r in rollouts)) for c in INCIDENT_CAUSES},
        "distance_between_interventions_list": [s for r in rollouts for s in r["distance_between_interventions_m"]],
    }
    out.update(summarize_scores(rollouts, idx, _stat))     # the leaderboard-style driving score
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
    """The protocol as ``metrics.json`` records it (without ``trajectory_every``)."""
    d = asdict(p)
    d.pop("trajectory_every", None)
    return d


def rollout_protocol(p: Protocol) -> dict:
    """What of the protocol shapes one rollout's record: all of it but the number of rollouts."""
    d = asdict(p)
    d.pop("rollouts")
    return d

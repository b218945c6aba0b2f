"""How well a privileged driver drives: the expert's quality benchmark (issue 4).

Drives a driver (the expert, the expert through the shared PID, or a constant action) on training
locations without the camera, for a given number of simulated minutes, in episodes of
``episode_s``, and counts distance along the road, collisions by kind, off-road events, red lights
run (:class:`ocdrive_env.world.infractions.RedLightWatch`), and times stuck by the closed-loop
protocol's honest rule (:class:`ocdrive_env.world.infractions.StuckClock`: no progress for
``stuck_s`` while nothing legitimately holds the ego, a red light or a queue pauses that clock;
or for ``stuck_for_good_s`` whatever holds it), of which ``stuck_for_good`` by that hard limit.
After a collision the bodies are separated (``World.clear_collision``) and driving goes on; after
``offroad_reset_s`` off the road the car is put back on its lane, so one bad moment does not end a
run. The drive is the one driving loop (:func:`ocdrive_agents.driving.drive`) on a camera-less
:class:`BareWorld`. Run it with ``python -m experiments.bench --only expert``.
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import asdict, dataclass, field

import numpy as np

from ocdrive_env.config import WorldConfig
from ocdrive_env.control import PIDController
from ocdrive_env.errors import OCDriveError
from ocdrive_env.locations import parse_location
from ocdrive_env.spec import frames_for
from ocdrive_env.world.infractions import HARD_STUCK_S, STUCK_S, StuckClock
from ocdrive_env.world.sim import World

from ocdrive_agents.drivers import load_agent
from ocdrive_agents.driving import Hooks, drive
from ocdrive_agents.names import REFERENCE_DRIVERS


@dataclass
class Quality:
    """What :func:`measure` counts for one driver on one scene. ``stuck_events``: times stuck by
    the honest rule (either clock of :class:`~ocdrive_env.world.infractions.StuckClock`), of which
    ``stuck_for_good`` reached the hard limit; ``stuck_held``: those events by what held the ego
    when one fired (``"none"``: nothing did, the ``stuck_s`` clock)."""

    scene: str
    driver: str
    minutes: float
    distance_m: float = 0.0
    collisions: dict = field(default_factory=dict)
    offroad_events: int = 0
    red_lights: int = 0
    stuck_events: int = 0
    stuck_for_good: int = 0
    stuck_held: dict = field(default_factory=dict)
    episodes: int = 0
    frames_per_s: float = 0.0
    driver_ms_per_frame: float = 0.0

    @property
    def n_collisions(self) -> int:
        return int(sum(self.collisions.values()))

    @property
    def collisions_per_100m(self) -> float:
        return 100.0 * self.n_collisions / max(self.distance_m, 1e-9)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["collisions_per_100m"] = self.collisions_per_100m
        d["n_collisions"] = self.n_collisions
        return d


class BareWorld:
    """A bare ``World`` (on training locations unless ``location`` says otherwise; ``config``:
    its :class:`~ocdrive_env.config.WorldConfig`, default the scene's), with no camera, as the car
    of :func:`~ocdrive_agents.driving.drive`: it has the shared PID (``pid``), a ``world``, and
    :meth:`step` returns ``(None, info)`` with the env's ``distance_m``, ``collision``,
    ``new_collision``, ``offroad`` and ``red_light``.

    The benchmark drives a bare world rather than a camera-less env because rendering is most of
    a frame's time, and because the env draws each episode's world seed from its own generator
    while the benchmark seeds the world directly (its numbers stay those it always gave).
    Commands are executed in ``float64``, as given (the env's action space is ``float32``).
    """

    def __init__(self, scene: str, config: WorldConfig | None = None, location: str | int = "train") -> None:
        cfg = config if config is not None else WorldConfig(scene=scene)
        self.world = World(cfg, parse_location(scene, location))
        self.pid = PIDController(cfg.speed_limit, cfg.dt)

    def reset(self, seed: int) -> None:
        self.world.reset(seed)
        self.pid.reset()

    def step(self, command: np.ndarray) -> tuple[None, dict]:
        ev = self.world.step(*command)
        return None, {"distance_m": ev.progress_m, "collision": ev.collision, "new_collision": ev.new_collision,
                      "offroad": ev.offroad, "red_light": ev.red_light}

    def separate_collision(self, observe: bool = False) -> None:
        """Separate the bodies in contact with the ego (and put it back on its lane if off it)."""
        self.world.clear_collision()


class _Timed:
    """A driver whose ``act`` time is summed in ``seconds``."""

    def __init__(self, driver) -> None:
        self.driver, self.seconds = driver, 0.0

    def reset(self, env, seed: int | None = None) -> None:
        self.driver.reset(env, seed=seed)

    def act(self, obs, env):
        a = time.perf_counter()
        act = self.driver.act(obs, env)
        self.seconds += time.perf_counter() - a
        return act


class _Counter(Hooks):
    """Counts what :class:`Quality` reports, frame by frame; :meth:`new_episode` resets the
    per-episode state (progress, off-road time)."""

    def __init__(self, q: "Quality", car: BareWorld, stuck_s: float, stuck_for_good_s: float,
                 offroad_reset_s: float, progress) -> None:
        self.q, self.car, self.progress = q, car, progress
        self.clock = StuckClock(stuck_s, stuck_for_good_s)
        self.offroad_reset_s = offroad_reset_s
        self.dt = car.world.config.dt
        self.collisions: Counter = Counter()
        self.stuck_held: Counter = Counter()
        self.new_episode()

    def new_episode(self) -> None:
        self.off_for, self.was_off = 0.0, False
        self.clock.reset()

    def stepped(self, t, obs, info):
        q = self.q
        q.distance_m += max(info["distance_m"], 0.0)
        if info["new_collision"]:
            self.collisions[info["collision"]] += 1
            self.car.separate_collision()
        if info["offroad"] and not self.was_off:
            q.offroad_events += 1
        if info["red_light"] >= 0:
            q.red_lights += 1
        self.was_off = info["offroad"]
        self.off_for = self.off_for + self.dt if info["offroad"] else 0.0
        if self.off_for > self.offroad_reset_s:
            self.car.separate_collision()
            self.off_for = 0.0
        self._progress(max(info["distance_m"], 0.0))
        if self.progress is not None:
            self.progress(1)
        return obs, info

    def _progress(self, metres: float) -> None:
        stuck, hard = self.clock.tick(self.car.world, metres, self.dt)
        if stuck:
            self.q.stuck_events += 1
            self.stuck_held[self.clock.held or "none"] += 1
        if hard:
            self.q.stuck_for_good += 1


def measure(scene: str, driver: str, minutes: float, seed: int = 0, episode_s: float = 120.0,
            stuck_s: float = STUCK_S, stuck_for_good_s: float = HARD_STUCK_S, offroad_reset_s: float = 2.0,
            progress=None) -> Quality:
    """Drive ``driver`` (one of :data:`~ocdrive_agents.names.REFERENCE_DRIVERS`) for ``minutes``
    of simulated time on ``scene`` training locations; ``progress`` (optional) is called with 1
    every frame."""
    if driver not in REFERENCE_DRIVERS:
        raise OCDriveError(f"driver={driver!r} cannot be benchmarked without a camera; choose one of "
                           f"{', '.join(REFERENCE_DRIVERS)}")
    car = BareWorld(scene)
    d = _Timed(load_agent(driver, None, scene))
    q = Quality(scene=scene, driver=driver, minutes=minutes)
    counter = _Counter(q, car, stuck_s, stuck_for_good_s, offroad_reset_s, progress)
    n_total = frames_for(minutes * 60)
    per_ep = frames_for(episode_s)
    done = 0
    t0 = time.perf_counter()
    ep_seeds = np.random.SeedSequence([seed, 0x0A11]).generate_state(1 + n_total // per_ep)
    while done < n_total:
        car.reset(int(ep_seeds[q.episodes]))
        d.reset(car, seed=int(ep_seeds[q.episodes]) ^ 1)
        q.episodes += 1
        counter.new_episode()
        frames = min(per_ep, n_total - done)
        drive(car, d, frames, None, None, [counter], step=car.step)
        done += frames
    el = time.perf_counter() - t0
    q.collisions = dict(counter.collisions)
    q.stuck_held = dict(counter.stuck_held)
    q.frames_per_s = done / el
    q.driver_ms_per_frame = 1e3 * d.seconds / max(done, 1)
    return q


def format_quality(rows: list[Quality]) -> str:
    lines = [f"{'scene':8s} {'driver':14s} {'min':>5s} {'km':>6s} {'coll':>5s} {'/100m':>7s} "
             f"{'by kind':24s} {'offroad':>7s} {'red':>4s} {'stuck':>6s} {'hard60s':>7s}  held when stuck"]
    for q in rows:
        kinds = ", ".join(f"{k} {v}" for k, v in sorted(q.collisions.items())) or "-"
        held = ", ".join(f"{k} {v}" for k, v in sorted(q.stuck_held.items())) or "-"
        lines.append(f"{q.scene:8s} {q.driver:14s} {q.minutes:5g} {q.distance_m / 1000:6.2f} {q.n_collisions:5d} "
                     f"{q.collisions_per_100m:7.3f} {kinds:24s} {q.offroad_events:7d} {q.red_lights:4d} {q.stuck_events:6d} "
                     f"{q.stuck_for_good:7d}  {held}")
    return "\n".join(lines)

"""How well a privileged driver drives: the expert's quality benchmark (issue 4).

Drives a driver (the expert, the expert through the shared PID, or a constant action) on training
locations without the camera, for a given number of simulated minutes, in episodes of
``episode_s``, and counts distance along the road, collisions by kind, off-road events, times
stuck (no progress for ``stuck_s``) and times stuck for good (no progress for ``stuck_for_good_s``).
After a collision the bodies are separated (``World.clear_collision``) and driving goes on; after
``offroad_reset_s`` off the road the car is put back on its lane, so one bad moment does not end a
run. Run it with ``python -m experiments.bench --only expert``.
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import asdict, dataclass, field

import numpy as np

from ocdrive_env.config import WorldConfig
from ocdrive_env.control import PIDController
from ocdrive_env.locations import parse_location
from ocdrive_env.world.sim import World

from ocdrive_agents.drivers import ConstantDriver, ExpertPID
from ocdrive_env.expert import Expert

DRIVERS = {"expert": Expert, "expert-pid": ExpertPID, "straight-fast": ConstantDriver}


@dataclass
class Quality:
    scene: str
    driver: str
    minutes: float
    distance_m: float = 0.0
    collisions: dict = field(default_factory=dict)
    offroad_events: int = 0
    stuck_events: int = 0
    stuck_for_good: int = 0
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


def measure(scene: str, driver: str, minutes: float, seed: int = 0, episode_s: float = 120.0,
            stuck_s: float = 15.0, stuck_for_good_s: float = 60.0, offroad_reset_s: float = 2.0,
            progress=None) -> Quality:
    """Drive ``driver`` for ``minutes`` of simulated time on ``scene`` training locations."""
    cfg = WorldConfig(scene=scene)
    w = World(cfg, parse_location(scene, "train"))
    d = DRIVERS[driver]()
    pid = PIDController(cfg.speed_limit, cfg.dt)
    q = Quality(scene=scene, driver=driver, minutes=minutes)
    coll: Counter = Counter()
    n_total = int(round(minutes * 60 * 12))
    per_ep = int(round(episode_s * 12))
    done = 0
    t_drv = 0.0
    t0 = time.perf_counter()
    ep_seeds = np.random.SeedSequence([seed, 0x0A11]).generate_state(1 + n_total // per_ep)
    while done < n_total:
        w.reset(int(ep_seeds[q.episodes]))
        d.reset(w, seed=int(ep_seeds[q.episodes]) ^ 1)
        pid.reset()
        q.episodes += 1
        since_progress, moved, off_for, was_off, stuck_counted = 0.0, 0.0, 0.0, False, 0
        for _ in range(min(per_ep, n_total - done)):
            a = time.perf_counter()
            act = d.act(None, w)
            t_drv += time.perf_counter() - a
            cmd = pid(act, w.ego.speed, w.ego.yaw_rate) if isinstance(act, (int, np.integer)) else act
            ev = w.step(*cmd)
            done += 1
            q.distance_m += max(ev.progress_m, 0.0)
            if ev.new_collision:
                coll[ev.collision] += 1
                w.clear_collision()
            if ev.offroad and not was_off:
                q.offroad_events += 1
            was_off = ev.offroad
            off_for = off_for + cfg.dt if ev.offroad else 0.0
            if off_for > offroad_reset_s:
                w.clear_collision()
                off_for = 0.0
            moved += max(ev.progress_m, 0.0)
            if moved > 1.0:
                moved, since_progress, stuck_counted = 0.0, 0.0, 0
            else:
                since_progress += cfg.dt
                if since_progress >= stuck_s and stuck_counted == 0:
                    q.stuck_events += 1
                    stuck_counted = 1
                if since_progress >= stuck_for_good_s and stuck_counted == 1:
                    q.stuck_for_good += 1
                    stuck_counted = 2
            if progress is not None:
                progress(1)
    el = time.perf_counter() - t0
    q.collisions = dict(coll)
    q.frames_per_s = done / el
    q.driver_ms_per_frame = 1e3 * t_drv / max(done, 1)
    return q


def format_quality(rows: list[Quality]) -> str:
    lines = [f"{'scene':8s} {'driver':14s} {'min':>5s} {'km':>6s} {'coll':>5s} {'/100m':>7s} "
             f"{'by kind':24s} {'offroad':>7s} {'stuck15s':>8s} {'stuck60s':>8s}"]
    for q in rows:
        kinds = ", ".join(f"{k} {v}" for k, v in sorted(q.collisions.items())) or "-"
        lines.append(f"{q.scene:8s} {q.driver:14s} {q.minutes:5g} {q.distance_m / 1000:6.2f} {q.n_collisions:5d} "
                     f"{q.collisions_per_100m:7.3f} {kinds:24s} {q.offroad_events:7d} {q.stuck_events:8d} "
                     f"{q.stuck_for_good:8d}")
    return "\n".join(lines)

"""The honest ``stuck`` (waiting is not being stuck) and red lights run as infractions (issue 15, item 5).

The car is a camera-less :class:`BareWorld` driven by the real protocol (:func:`drive_rollout`:
the :class:`Intervener` and :class:`RolloutLog`), with an empty town where a scene must be
controlled; the straight-fast driver runs through the real env.
"""

from __future__ import annotations

import numpy as np
import pytest

from ocdrive_env.config import WorldConfig
from ocdrive_env.control import STOP, STRAIGHT, action_index
from ocdrive_env.envs import OCDriveEnv
from ocdrive_env.expert import Expert, world_of
from ocdrive_env.spec import frames_for
from ocdrive_env.world.infractions import ego_lane
from ocdrive_env.world.signals import GREEN, RED, SignalTiming

from ocdrive_agents.drivers import ConstantDriver
from ocdrive_agents.driving import Hooks
from ocdrive_agents.evaluation.protocol import Protocol, drive_rollout, summarize
from ocdrive_agents.evaluation.quality import BareWorld

STAND = ConstantDriver(action_index(STRAIGHT, STOP))
"""A driver that never moves."""
TOWN = 10001
"""A fresh town (an integer location)."""


class Held(Hooks):
    """Records, every frame, what holds the ego and the state of its light."""

    def __init__(self, car) -> None:
        self.car, self.reasons, self.lights = car, [], []

    def stepped(self, t, obs, info):
        w = world_of(self.car)
        self.reasons.append(w.ego_held())
        sig = w.governing_signal()
        self.lights.append(-1 if sig < 0 else int(w.signals.states(w.time_s)[sig]))
        return obs, info


def empty_town(lights: str = "major", timing: SignalTiming = SignalTiming()) -> BareWorld:
    return BareWorld("urban", WorldConfig(scene="urban", n_vehicles=0, n_pedestrians=0, traffic_lights=lights,
                                          signal_timing=timing), location=TOWN)


def first_seed(car: BareWorld, state: int, at_least_s: float) -> int:
    """The first episode seed whose ego starts before a light in ``state`` for ``at_least_s`` more."""
    for seed in range(200):
        car.reset(seed)
        w = car.world
        sig = w.governing_signal()
        if sig >= 0 and w.signals.states(0.0)[sig] == state and w.signals.remaining_s(0.0)[sig] >= at_least_s:
            return seed
    raise AssertionError(f"no start before a light in state {state} for {at_least_s} s")


def drive(car: BareWorld, seed: int, seconds: float, driver=STAND, hooks=()) -> dict:
    """Drive ``driver`` for ``seconds`` under the rollout protocol; returns the record."""
    car.reset(seed)
    driver.reset(car, seed=seed)
    p = Protocol(rollouts=1, minutes=seconds / 60.0)
    log = drive_rollout(car, driver, seed, p, None, {"offroad": False}, step=car.step, hooks=hooks)
    return log.to_record("urban", "gt", seed, p.minutes, 0)


def stuck(rec: dict) -> list[dict]:
    return [i for i in rec["incidents"] if i["cause"] == "stuck"]


def test_waiting_at_a_red_light_is_not_stuck():
    car = empty_town()
    seed = first_seed(car, RED, 16.0)
    red_s = float(car.world.signals.remaining_s(0.0)[car.world.governing_signal()])
    held = Held(car)
    rec = drive(car, seed, red_s + 10.0, hooks=[held])
    assert stuck(rec) == [] and rec["interventions"]["stuck"] == 0
    # it stood still longer than stuck_s, held by the red light all that time
    assert held.reasons.count("red-light") * car.world.config.dt > Protocol().stuck_s
    assert held.lights[0] == RED and held.lights[-1] == GREEN


def test_standing_before_a_green_light_with_nothing_ahead_is_stuck_after_stuck_s():
    car = empty_town(timing=SignalTiming(green_s=40.0))
    seed = first_seed(car, GREEN, 25.0)
    held = Held(car)
    rec = drive(car, seed, 20.0, hooks=[held])
    (inc,) = stuck(rec)
    assert inc["limit"] == "stuck_s" and inc["held"] == ""
    assert inc["time_s"] == pytest.approx(Protocol().stuck_s, abs=0.1)
    assert set(held.reasons[: frames_for(Protocol().stuck_s) - 1]) == {""}


class Queue(Hooks):
    """A vehicle that crawls (0.1 m/s) just ahead of the ego, put there at the first frame."""

    def __init__(self, car, gap_m: float = 2.0) -> None:
        self.car, self.gap_m, self.placed = car, gap_m, False

    def choose(self, t, obs, info):
        if not self.placed:
            w = self.car.world
            lane, s = ego_lane(w)
            tr = w.traffic
            tr.add(10_000, lane, s + w.ego_params.length_m / 2 + self.gap_m + 2.5, v=0.0)
            tr.v0[-1] = 0.0
            tr.length[-1] = 5.0
            self.placed = True
        return None


def test_a_queue_is_not_stuck_but_the_hard_limit_fires_even_when_held():
    car = empty_town(lights="none")
    held = Held(car)
    p = Protocol()
    rec = drive(car, 3, p.hard_stuck_s + 5.0, hooks=[Queue(car), held])
    incidents = stuck(rec)
    assert len(incidents) == 1, incidents
    inc = incidents[0]
    assert inc["limit"] == "hard_stuck_s" and inc["held"] == "queue"
    assert inc["time_s"] == pytest.approx(p.hard_stuck_s, abs=0.1)
    n = frames_for(p.hard_stuck_s) - 1
    assert set(held.reasons[:n]) == {"queue"}


class LightsMet(Hooks):
    """The signals that governed the ego within 30 m of their stop line (the lights it met)."""

    def __init__(self, car) -> None:
        self.car, self.met = car, set()

    def stepped(self, t, obs, info):
        w = world_of(self.car)
        sig = w.governing_signal()
        if sig >= 0 and np.hypot(*(w.signals.signals[sig].stop_xy - w.ego.xy)) < 30.0:
            self.met.add(sig)
        return obs, info


def test_straight_fast_runs_red_lights_and_they_are_counted():
    env = OCDriveEnv(scene="urban", location=10002, action_mode="continuous", image_size=(24, 32), episode_s=91.0)
    seed = 1
    obs, info = env.reset(seed=seed)
    driver = ConstantDriver()
    p = Protocol(rollouts=1, minutes=1.5)
    log = drive_rollout(env, driver, seed, p, obs, info)
    rec = log.to_record("urban", "gt", seed, p.minutes, 0)
    runs = rec["red_lights"]
    assert len(runs) >= 1
    w = world_of(env)
    for r in runs:
        assert set(r) == {"time_s", "x", "y", "distance_m", "signal"}
        # red at the start of the frame its front crossed the line
        assert w.signals.states(r["time_s"] - w.config.dt)[r["signal"]] == RED
        assert np.hypot(r["x"] - w.signals.signals[r["signal"]].stop_xy[0],
                        r["y"] - w.signals.signals[r["signal"]].stop_xy[1]) < 15.0
    assert sum(rec["interventions"].values()) == len(rec["incidents"])   # not interventions
    m = summarize([rec])
    assert m["red_lights"]["mean"] == len(runs)
    assert m["red_lights_per_100m"]["mean"] == pytest.approx(100.0 * len(runs) / rec["distance_m"])


@pytest.mark.parametrize("town, lights", [(10005, "major"), (10006, "all")])
def test_the_expert_runs_no_red_light(town, lights):
    car = BareWorld("urban", WorldConfig(scene="urban", traffic_lights=lights), location=town)
    met = LightsMet(car)
    rec = drive(car, 7, 180.0, driver=Expert(), hooks=[met])
    assert len(met.met) >= 3, met.met
    assert rec["red_lights"] == []


def test_the_tables_show_red_lights_beside_collisions_and_old_metrics_still_load(tmp_path):
    import json

    from ocdrive_agents.evaluation.report import load_evaluation, markdown_table, metrics_rows
    from ocdrive_agents.evaluation.rollout import write_metrics
    from ocdrive_env.spec import COLLISION_KINDS
    from ocdrive_agents.names import INCIDENT_CAUSES

    runs = [{"time_s": 4.0, "x": 1.0, "y": 2.0, "distance_m": 10.0, "signal": 3},
            {"time_s": 40.0, "x": 5.0, "y": 2.0, "distance_m": 150.0, "signal": 7}]
    rec = {"location": "urban/seed-10001", "scene": "urban", "boxes": "gt", "seed": 1, "minutes": 1.0, "frames": 720,
           "frames_intervened": 0, "distance_m": 200.0, "collisions": {k: 0 for k in COLLISION_KINDS},
           "interventions": {c: 0 for c in INCIDENT_CAUSES}, "incidents": [], "red_lights": runs,
           "distance_between_interventions_m": [], "trajectory": {"t": [], "x": [], "y": [], "intervened": []}}
    doc = write_metrics(tmp_path, [rec], {"model": "straight-fast", "boxes": "gt", "label": "straight-fast (gt)"})
    assert doc["overall"]["red_lights"]["mean"] == 2 and doc["overall"]["red_lights_per_100m"]["mean"] == 1.0
    assert doc["overall"]["interventions"]["mean"] == 0
    assert "red_lights_per_100m_mean" in (tmp_path / "metrics.csv").read_text().splitlines()[0]
    row = metrics_rows([load_evaluation(tmp_path)])[0]
    assert row["red_lights_mean"] == 2 and row["red_lights_per_100m_mean"] == 1.0
    md = markdown_table([row])
    head = md.splitlines()[0]
    assert head.index("collisions") < head.index("red lights run") < head.index("interventions")
    # a metrics.json from before the lights: loads, the red lights read n/a
    old = json.loads((tmp_path / "metrics.json").read_text())
    for scope in [old["overall"], *old["per_scene"].values(), *old["per_location"].values()]:
        del scope["red_lights"], scope["red_lights_per_100m"]
    del old["rollouts"][0]["red_lights"]
    (tmp_path / "metrics.json").write_text(json.dumps(old))
    row = metrics_rows([load_evaluation(tmp_path)])[0]
    assert np.isnan(row["red_lights_mean"]) and "n/a" in markdown_table([row])


def _bench_stuck(car: BareWorld, seed: int, seconds: float, hooks=()):
    """The expert benchmark's counts (:mod:`ocdrive_agents.evaluation.quality`) for the
    standing driver in ``car`` from episode ``seed``."""
    from ocdrive_agents.driving import drive as drive_loop
    from ocdrive_agents.evaluation.quality import Quality, _Counter

    car.reset(seed)
    q = Quality(scene="urban", driver="stand", minutes=seconds / 60.0)
    counter = _Counter(q, car, Protocol().stuck_s, Protocol().hard_stuck_s, 2.0, None)
    drive_loop(car, STAND, frames_for(seconds), None, None, list(hooks) + [counter], step=car.step)
    q.stuck_held = dict(counter.stuck_held)
    return q


def test_the_benchmark_counts_stuck_by_the_protocols_honest_rule():
    """``experiments.bench --only expert``'s stuck column means what the protocol's does: a red
    light is no stuck, a green light with nothing ahead is after stuck_s, a queue only at the
    hard limit."""
    car = empty_town()
    seed = first_seed(car, RED, 16.0)
    red_s = float(car.world.signals.remaining_s(0.0)[car.world.governing_signal()])
    q = _bench_stuck(car, seed, red_s + 5.0)
    assert q.stuck_events == 0 and q.stuck_for_good == 0
    car = empty_town(timing=SignalTiming(green_s=40.0))
    q = _bench_stuck(car, first_seed(car, GREEN, 25.0), 20.0)
    assert q.stuck_events == 1 and q.stuck_for_good == 0 and q.stuck_held == {"none": 1}
    car = empty_town(lights="none")
    p = Protocol()
    q = _bench_stuck(car, 3, p.hard_stuck_s - 1.0, hooks=[Queue(car)])
    assert q.stuck_events == 0
    car = empty_town(lights="none")
    q = _bench_stuck(car, 3, p.hard_stuck_s + 1.0, hooks=[Queue(car)])
    assert q.stuck_events == 1 and q.stuck_for_good == 1 and q.stuck_held == {"queue": 1}

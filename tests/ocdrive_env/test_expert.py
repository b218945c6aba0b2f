"""The privileged expert (ocdrive_env.expert): discretisation, driving quality in short real
drives, recovery, yielding."""

import numpy as np
import pytest

from ocdrive_env.config import WorldConfig
from ocdrive_env.control import FAST, LEFT, RIGHT, SLOW, STOP, STRAIGHT, PIDController, split_action
from ocdrive_env.expert import Expert, ExpertConfig, command_curvature, discretise
from ocdrive_env.locations import parse_location
from ocdrive_env.spec import frames_for
from ocdrive_env.world.ego import EgoParams
from ocdrive_env.world.pedestrians import CROSS_MID
from ocdrive_env.world.sim import World

LIMIT = WorldConfig().speed_limit
EGO = EgoParams()


def _world(scene="urban", seed=0, **kw):
    w = World(WorldConfig(scene=scene, **kw), parse_location(scene, "train"))
    w.reset(seed)
    return w


def _drive(w, driver, seconds, on_frame=None):
    """Drive ``w`` for ``seconds`` with ``driver`` (a discrete action goes through the shared PID)."""
    pid = PIDController(w.config.speed_limit, w.config.dt)
    events = []
    for _ in range(frames_for(seconds, w.config.frame_hz)):
        a = driver.act(None, w)
        cmd = pid(a, w.ego.speed, w.ego.yaw_rate) if isinstance(a, (int, np.integer)) else a
        ev = w.step(*cmd)
        events.append(ev)
        if on_frame is not None:
            on_frame(w, ev)
    return events


class _Labels:
    """The expert's discretised action each frame (driven through the shared PID)."""

    def __init__(self):
        self.expert = Expert()

    def reset(self, w, seed=None):
        self.expert.reset(w, seed)

    def act(self, obs, w):
        return self.expert.label(w)


# --------------------------------------------------------------------------- discretisation
def _steer_for(kappa):
    return -np.arctan(EGO.wheelbase_m * kappa) / np.radians(EGO.max_steer_deg)


@pytest.mark.parametrize("kappa,lat", [(0.0, STRAIGHT), (0.039, STRAIGHT), (-0.039, STRAIGHT), (0.041, LEFT),
                                       (0.18, LEFT), (-0.041, RIGHT), (-0.18, RIGHT)])
def test_lateral_label_follows_the_curvature_threshold(kappa, lat):
    cruise = 0.05 * LIMIT / 3.0            # throttle that holds the speed against drag
    a = discretise((cruise, _steer_for(kappa), 0.0), LIMIT, LIMIT)
    assert split_action(a) == (lat, FAST)
    assert command_curvature(_steer_for(kappa)) == pytest.approx(kappa, abs=1e-9)


def test_longitudinal_label_follows_the_reached_speed():
    cruise = 0.05 * LIMIT / 3.0
    assert split_action(discretise((cruise, 0.0, 0.0), LIMIT, LIMIT))[1] == FAST
    # holding 60% of the limit is slow; braking to a halt is stop; pulling away from rest is slow
    assert split_action(discretise((0.05 * 0.6 * LIMIT / 3, 0.0, 0.0), 0.6 * LIMIT, LIMIT))[1] == SLOW
    assert split_action(discretise((0.0, 0.0, 0.5), 3.0, LIMIT))[1] == STOP
    assert split_action(discretise((0.0, 0.0, 0.3), 0.0, LIMIT))[1] == STOP
    assert split_action(discretise((0.67, 0.0, 0.0), 0.0, LIMIT))[1] == SLOW
    # thresholds move with the config
    cfg = ExpertConfig(fast_fraction=0.5)
    assert split_action(discretise((0.05 * 0.6 * LIMIT / 3, 0.0, 0.0), 0.6 * LIMIT, LIMIT, cfg))[1] == FAST


# --------------------------------------------------------------------------- driving
@pytest.mark.parametrize("driver", ["expert", "expert-labels"])
def test_expert_drives_the_town_without_incident(driver):
    w = _world("urban", seed=11)
    d = Expert() if driver == "expert" else _Labels()
    d.reset(w, seed=1)
    lateral = []

    def watch(w, ev):
        lateral.append(abs(w.nearest_lane()[2]))

    ev = _drive(w, d, 150, watch)
    dist = sum(max(e.progress_m, 0) for e in ev)
    assert not any(e.new_collision for e in ev)
    assert not any(e.offroad for e in ev)
    assert dist > 250, f"only {dist:.0f} m in 150 s"
    assert np.median(lateral) < (0.25 if driver == "expert" else 0.6)


def test_expert_keeps_its_lane_on_the_highway():
    w = _world("highway", seed=4)
    ex = Expert()
    ex.reset(w, seed=0)
    ev = _drive(w, ex, 90)
    dist = sum(max(e.progress_m, 0) for e in ev)
    assert not any(e.new_collision for e in ev) and not any(e.offroad for e in ev)
    assert dist > 0.6 * LIMIT * 90


def test_expert_recovers_from_off_the_lane():
    w = _world("urban", seed=5)
    lane, s, _, h = w.nearest_lane()
    # three metres to the side of its lane, heading 35 degrees off, rolling
    xy, hh = w.lanes.pose(np.array([lane]), np.array([max(s - 15, 0)]), 2.6)
    w.ego.x, w.ego.y, w.ego.heading, w.ego.speed = float(xy[0, 0]), float(xy[0, 1]), float(hh[0] + 0.6), 3.0
    ex = Expert()
    ex.reset(w, seed=0)
    ev = _drive(w, ex, 8)
    assert not any(e.new_collision for e in ev)
    assert abs(w.nearest_lane()[2]) < 0.5
    assert sum(e.progress_m for e in ev) > 10


def test_expert_drives_on_after_a_crash():
    # no lights: this episode's first light is red for most of the 30 s (obeying lights:
    # tests/ocdrive_env/test_signals.py)
    w = _world("urban", seed=6, n_pedestrians=0, traffic_lights="none")
    ex = Expert()
    ex.reset(w, seed=0)
    # put a car right on the ego's nose: contact, cleared, then the expert must go on
    lane, s, _, _ = w.nearest_lane()
    w.traffic.add(999, lane, s + 3.0, v=0.0)
    ev = w.step(0.0, 0.0, 1.0)
    assert ev.collision == "vehicle"
    w.clear_collision()
    ev = _drive(w, ex, 30)
    assert not any(e.new_collision for e in ev)
    assert sum(e.progress_m for e in ev) > 40


def test_expert_stops_behind_a_stopped_car_and_for_a_crossing_pedestrian():
    w = _world("urban", seed=7, n_vehicles=0, n_pedestrians=0)
    ex = Expert()
    ex.reset(w, seed=0)
    lane, s, _, _ = w.nearest_lane()
    # a broken-down car 25 m ahead on the ego's lane (v0 ~ 0 keeps it standing)
    w.traffic.add(500, lane, min(s + 25.0, w.lanes.length[lane] - 3.0), v=0.0)
    w.traffic.v0[:] = 0.01
    ev = _drive(w, ex, 15)
    assert not any(e.new_collision for e in ev)
    gap = np.hypot(*(w.traffic.xy[0] - w.ego.xy)) - (w.traffic.length[0] + w.ego_params.length_m) / 2
    assert w.ego.speed < 0.2 and 0.5 < gap < 5.0

    w = _world("urban", seed=7, n_vehicles=0, n_pedestrians=0)
    ex.reset(w, seed=0)
    lane, s, _, _ = w.nearest_lane()
    xy, h = w.lanes.pose(np.array([lane]), np.array([s + 20.0]))
    peds = w.pedestrians
    left = np.array([-np.sin(h[0]), np.cos(h[0])])
    start = xy[0] - 2.5 * left
    peds.add(700, 0, 1, 0.5)
    peds.xy[-1] = start
    peds.speed[-1] = 0.25                                    # a very slow crossing, right to left
    peds.plan[-1] = [(start + 9.0 * left, CROSS_MID, -1, -1)]
    peds.state[-1] = CROSS_MID
    closest = []
    ev = _drive(w, ex, 10, lambda w, e: closest.append(np.hypot(*(w.pedestrians.xy[-1] - w.ego.xy))))
    assert not any(e.collision == "pedestrian" for e in ev)
    assert min(closest) > 3.0
    assert ex.last.reason.startswith("pedestrian") or w.ego.speed < 0.5

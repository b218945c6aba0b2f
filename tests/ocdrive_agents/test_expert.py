"""The expert: discretisation, driving quality in short real drives, recovery, yielding; the noise
schedule; labels and future-speed targets of recorded episodes."""

import numpy as np
import pytest

from ocdrive_agents.data.episodes import EpisodeSpec, drive_episode, future_speeds
from ocdrive_agents.drivers import ConstantDriver, Driver, ExpertPID
from ocdrive_env.expert import (Expert, ExpertConfig, command_curvature,
                                   discretise)
from ocdrive_agents.data.noise import NoiseConfig, NoiseInjector
from ocdrive_env.config import WorldConfig
from ocdrive_env.control import (FAST, LEFT, RIGHT, SLOW, STOP, STRAIGHT, PIDController, action_index,
                                 split_action)
from ocdrive_env.errors import OCDriveError
from ocdrive_env.locations import parse_location
from ocdrive_env.world.pedestrians import CROSS_MID
from ocdrive_env.world.sim import World

LIMIT = 20 / 3.6


def _world(scene="urban", seed=0, **kw):
    w = World(WorldConfig(scene=scene, **kw), parse_location(scene, "train"))
    w.reset(seed)
    return w


def _drive(w, driver, seconds, on_frame=None):
    pid = PIDController(w.config.speed_limit, w.config.dt)
    events = []
    for _ in range(int(seconds * 12)):
        a = driver.act(None, w)
        cmd = pid(a, w.ego.speed, w.ego.yaw_rate) if isinstance(a, (int, np.integer)) else a
        ev = w.step(*cmd)
        events.append(ev)
        if on_frame is not None:
            on_frame(w, ev)
    return events


# --------------------------------------------------------------------------- discretisation
def _steer_for(kappa):
    return -np.arctan(2.7 * kappa) / np.radians(35)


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
def test_every_driver_meets_the_protocol():
    for d in (Expert(), ExpertPID(), ConstantDriver()):
        assert isinstance(d, Driver)
    w = _world()
    ex, pidx = Expert(), ExpertPID()
    ex.reset(w, seed=0)
    pidx.reset(w, seed=0)
    cmd = ex.act(None, w)
    assert cmd.shape == (3,) and 0 <= cmd[0] <= 1 and -1 <= cmd[1] <= 1 and 0 <= cmd[2] <= 1
    a = pidx.act(None, w)
    assert isinstance(a, int) and 0 <= a < 9


@pytest.mark.parametrize("driver", ["expert", "expert-pid"])
def test_expert_drives_the_town_without_incident(driver):
    w = _world("urban", seed=11)
    d = Expert() if driver == "expert" else ExpertPID()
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
    w = _world("urban", seed=6, n_pedestrians=0)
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


def test_constant_driver_is_worse_than_the_expert():
    w = _world("urban", seed=11)
    ev = _drive(w, ConstantDriver(), 60)
    bad = sum(e.new_collision for e in ev) + sum(e.offroad for e in ev)
    assert bad > 0


# --------------------------------------------------------------------------- noise
def test_noise_comes_on_schedule_and_is_flagged_with_the_7_frames_after():
    cfg = NoiseConfig(every_s=2.0, duration_min_s=0.5, duration_max_s=1.0)
    inj = NoiseInjector(cfg, dt=1 / 12, seed=3)
    clean = np.array([0.3, 0.1, 0.0])
    flags, after, steer = [], [], []
    for _ in range(12 * 10):
        cmd, n, a = inj.apply(clean)
        flags.append(n)
        after.append(a)
        steer.append(cmd[1])
        assert n or np.array_equal(cmd, clean)           # outside noise the command is untouched
        assert not (n and a)
    flags, after, steer = np.array(flags), np.array(after), np.array(steer)
    onsets = np.nonzero(flags & ~np.concatenate([[False], flags[:-1]]))[0]
    assert list(onsets) == [24, 48, 72, 96]
    for o in onsets:
        end = o + np.argmin(flags[o:])                   # first clean frame
        n = end - o
        assert 6 <= n <= 12                              # 0.5-1.0 s at 12 Hz
        assert after[end:end + 7].all() and not after[end + 7]
        off = steer[o:end] - clean[1]
        peak = int(np.argmax(np.abs(off)))
        assert np.sign(off).min() == np.sign(off).max()  # one sign per impulse
        assert cfg.steer_min * 0.5 <= abs(off[peak]) <= cfg.steer_max
        # triangular: rises to the peak, then falls
        assert np.all(np.diff(np.abs(off[:peak + 1])) >= -1e-12) and np.all(np.diff(np.abs(off[peak:])) <= 1e-12)
    assert not flags[:24].any() and not after[:24].any()


def test_noise_config_rejects_nonsense():
    with pytest.raises(OCDriveError):
        NoiseConfig(every_s=-1)
    with pytest.raises(OCDriveError):
        NoiseConfig(every_s=0.5, duration_max_s=1.0)
    assert NoiseInjector(NoiseConfig(every_s=0), 1 / 12, 0).apply([0.1, 0.0, 0.0])[1] is False


# --------------------------------------------------------------------------- recorded episodes
@pytest.fixture(scope="module")
def episode():
    spec = EpisodeSpec("OCDrive-Urban-v0", index=0, seed=21, frames=180, image_size=(48, 80),
                       noise=NoiseConfig(every_s=5.0))
    return drive_episode(spec)


def test_labels_are_the_discretised_expert_command(episode):
    f = episode.frames
    for t in range(len(episode)):
        assert f["label"][t] == discretise(f["expert_command"][t], float(f["speed"][t]), LIMIT)
    assert len(set(f["label"].tolist())) >= 2


def test_recorded_noise_matches_the_schedule(episode):
    f = episode.frames
    n = f["noise"]
    onsets = np.nonzero(n & ~np.concatenate([[False], n[:-1]]))[0]
    assert list(onsets) == [60, 120]
    differs = np.any(np.abs(f["executed_command"] - f["expert_command"]) > 1e-6, axis=1)
    assert not differs[~n].any() and differs[n].sum() >= n.sum() - 2
    for o in onsets:
        end = o + np.argmin(n[o:])
        assert f["after_noise"][end:end + 7].all() and not f["after_noise"][end + 7]


def test_future_speed_targets_match_the_logged_trajectory(episode):
    f = episode.frames
    pose, fut = f["pose"], f["future_speed"]
    T = len(episode)
    for t in range(0, T - 4, 7):
        # linear: distance between the logged poses 4 frames apart (straight-line, a lower bound
        # of the path length) over 1/3 s; angular: the logged heading change over 1/3 s
        chord = np.hypot(*(pose[t + 4, :2] - pose[t, :2])) * 3
        assert fut[t, 0] >= chord - 1e-3 and fut[t, 0] <= chord * 1.02 + 0.02
        dh = (pose[t + 4, 2] - pose[t, 2] + np.pi) % (2 * np.pi) - np.pi
        assert fut[t, 1] == pytest.approx(dh * 3, abs=1e-4)
        # and the mean of the logged speeds over those frames
        assert fut[t, 0] == pytest.approx(f["speed"][t:t + 5].mean(), abs=0.35)
    # hand-made trajectory: a quarter circle of radius 10 m driven in 12 frames
    ang = np.linspace(0, np.pi / 2, 13)
    traj = np.stack([10 * np.sin(ang), 10 * (1 - np.cos(ang)), ang], 1)
    out = future_speeds(traj, 1 / 12)
    assert out.shape == (9, 2)
    assert out[:, 1] == pytest.approx(np.full(9, (np.pi / 2 / 12) * 4 / (4 / 12)), rel=1e-6)
    assert out[:, 0] == pytest.approx(np.full(9, 2 * 10 * np.sin(np.pi / 48) * 12), rel=1e-6)


def test_episodes_are_reproducible():
    spec = EpisodeSpec("OCDrive-Highway-v0", index=3, seed=5, frames=40, image_size=(32, 48))
    a, b = drive_episode(spec), drive_episode(spec)
    for k in a.frames:
        assert np.array_equal(a.frames[k], b.frames[k]), k
    assert a.attrs == b.attrs and a.attrs["location"].startswith("highway/train-")

"""The drivers (ocdrive_agents.drivers: the Driver protocol, ExpertPID, ConstantDriver), the noise
injector (ocdrive_agents.data.noise), and recorded episodes (ocdrive_agents.data.episodes: labels,
noise flags and future-speed targets). The expert itself is tested in tests/ocdrive_env/test_expert.py."""

import numpy as np
import pytest

from ocdrive_agents.data.episodes import EpisodeSpec, drive_episode, future_speeds
from ocdrive_agents.data.noise import NoiseConfig, NoiseInjector
from ocdrive_agents.drivers import ConstantDriver, Driver, ExpertPID
from ocdrive_env.config import WorldConfig
from ocdrive_env.control import PIDController
from ocdrive_env.errors import OCDriveError
from ocdrive_env.expert import Expert, discretise
from ocdrive_env.locations import parse_location
from ocdrive_env.spec import FRAME_HZ, frames_for
from ocdrive_env.world.sim import World

LIMIT = WorldConfig().speed_limit
DT = 1 / FRAME_HZ


def _world(scene="urban", seed=0, **kw):
    w = World(WorldConfig(scene=scene, **kw), parse_location(scene, "train"))
    w.reset(seed)
    return w


def _drive(w, driver, seconds):
    """Drive ``w`` for ``seconds`` with a discrete ``driver`` through the shared PID; the events."""
    pid = PIDController(w.config.speed_limit, w.config.dt)
    return [w.step(*pid(driver.act(None, w), w.ego.speed, w.ego.yaw_rate))
            for _ in range(frames_for(seconds, w.config.frame_hz))]


# --------------------------------------------------------------------------- drivers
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


def test_expert_pid_acts_the_discretised_expert_command():
    w = _world(seed=3)
    ex, pidx = Expert(), ExpertPID()
    ex.reset(w, seed=2)
    pidx.reset(w, seed=2)
    pid = PIDController(w.config.speed_limit, w.config.dt)
    for _ in range(frames_for(5)):
        cmd = ex.act(None, w)
        a = pidx.act(None, w)
        assert a == discretise(cmd, w.ego.speed, w.config.speed_limit)
        w.step(*pid(a, w.ego.speed, w.ego.yaw_rate))


def test_constant_driver_is_worse_than_the_expert():
    w = _world("urban", seed=11)
    ev = _drive(w, ConstantDriver(), 60)
    bad = sum(e.new_collision for e in ev) + sum(e.offroad for e in ev)
    assert bad > 0


# --------------------------------------------------------------------------- noise
def test_noise_comes_on_schedule_and_is_flagged_with_the_7_frames_after():
    cfg = NoiseConfig(every_s=2.0, duration_min_s=0.5, duration_max_s=1.0)
    inj = NoiseInjector(cfg, dt=DT, seed=3)
    clean = np.array([0.3, 0.1, 0.0])
    flags, after, steer = [], [], []
    for _ in range(frames_for(10)):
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
        assert frames_for(cfg.duration_min_s) <= n <= frames_for(cfg.duration_max_s)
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
    assert NoiseInjector(NoiseConfig(every_s=0), DT, 0).apply([0.1, 0.0, 0.0])[1] is False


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
    out = future_speeds(traj, DT)
    assert out.shape == (9, 2)
    assert out[:, 1] == pytest.approx(np.full(9, (np.pi / 2 / 12) * 4 / (4 / 12)), rel=1e-6)
    assert out[:, 0] == pytest.approx(np.full(9, 2 * 10 * np.sin(np.pi / 48) * 12), rel=1e-6)


def test_episodes_are_reproducible():
    spec = EpisodeSpec("OCDrive-Highway-v0", index=3, seed=5, frames=40, image_size=(32, 48))
    a, b = drive_episode(spec), drive_episode(spec)
    for k in a.frames:
        assert np.array_equal(a.frames[k], b.frames[k]), k
    assert a.attrs == b.attrs and a.attrs["location"].startswith("highway/train-")

"""The one driving loop: the hooks see every frame in order, a hook can take the wheel, an int
action goes through the shared PID, and the loop drives a camera-less world as well as the env."""

import numpy as np
import pytest

from ocdrive_env.control import PIDController
from ocdrive_env.envs import OCDriveEnv

from ocdrive_agents.drivers import ConstantDriver, ExpertPID
from ocdrive_agents.driving import Hooks, SeparateCollisions, command_of, drive
from ocdrive_agents.evaluation.quality import BareWorld


class Log(Hooks):
    """Every callback, in order: (what, t, ...)."""

    def __init__(self, take_every: int | None = None, action=None):
        self.calls, self.take_every, self.action = [], take_every, action

    def choose(self, t, obs, info):
        self.calls.append(("choose", t))
        if self.take_every and t % self.take_every == 0:
            return self.action
        return None

    def record(self, t, obs, info, action, command, driver_acted):
        self.calls.append(("record", t, action, tuple(command), driver_acted))

    def stepped(self, t, obs, info):
        self.calls.append(("stepped", t))
        return obs, info


class Counting:
    """A constant driver that counts its actions."""

    def __init__(self, action):
        self.action, self.acted = action, 0

    def reset(self, env, seed=None):
        pass

    def act(self, obs, env):
        self.acted += 1
        return self.action


@pytest.fixture(scope="module")
def env():
    return OCDriveEnv(scene="urban", location="test-0", action_mode="continuous", image_size=(32, 48))


def test_each_hook_sees_each_frame_once_in_order(env):
    obs, info = env.reset(seed=3)
    log, driver = Log(), Counting(3)
    last_obs, last_info = drive(env, driver, 25, obs, info, [log])
    assert driver.acted == 25
    assert [c[:2] for c in log.calls] == [(what, t) for t in range(25) for what in ("choose", "record", "stepped")]
    assert all(c[4] for c in log.calls if c[0] == "record")            # the driver acted every frame
    assert last_info["time_s"] == pytest.approx(25 / 12.0)
    assert last_obs["image"].shape == (32, 48, 3)


def test_a_hook_takes_the_wheel_and_the_first_offer_wins(env):
    obs, info = env.reset(seed=4)
    first, second = Log(take_every=2, action=np.array([0.0, 0.0, 1.0])), Log(take_every=1, action=7)
    driver = Counting(3)
    drive(env, driver, 10, obs, info, [first, second])
    assert driver.acted == 0                                           # the second hook offers every frame
    records = [c for c in first.calls if c[0] == "record"]
    assert [r[4] for r in records] == [False] * 10
    assert [r[2] if isinstance(r[2], int) else "brake" for r in records] == ["brake", 7] * 5
    assert len([c for c in second.calls if c[0] == "choose"]) == 10     # every hook is asked every frame
    obs, info = env.reset(seed=4)
    driver = Counting(3)
    drive(env, driver, 10, obs, info, [Log(take_every=2, action=np.array([0.0, 0.0, 1.0]))])
    assert driver.acted == 5


def test_an_int_action_goes_through_the_shared_pid(env):
    obs, info = env.reset(seed=5)
    pid = PIDController(env.world_config.speed_limit, env.world_config.dt)
    log = Log()
    expected = []

    class Check(Hooks):
        def record(self, t, obs, info, action, command, driver_acted):
            e = env.world.ego
            expected.append(np.asarray(pid(3, e.speed, e.yaw_rate)))
            np.testing.assert_array_equal(command, expected[-1])
            assert command.dtype == np.float64

    drive(env, ConstantDriver(), 12, obs, info, [log, Check()])
    assert len(expected) == 12
    np.testing.assert_array_equal(command_of(env, np.array([0.5, 0.0, 0.0], np.float32)), [0.5, 0.0, 0.0])


def test_the_loop_drives_a_bare_world_without_camera():
    car = BareWorld("highway")
    car.reset(11)
    driver = ExpertPID()
    driver.reset(car, seed=1)
    log = Log()
    obs, info = drive(car, driver, 30, None, None, [log, SeparateCollisions(car, observe=False)], step=car.step)
    assert obs is None and set(info) == {"distance_m", "collision", "new_collision", "offroad", "red_light"}
    assert len([c for c in log.calls if c[0] == "stepped"]) == 30
    assert car.world.time_s == pytest.approx(30 * car.world.config.dt)

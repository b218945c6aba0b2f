"""The shared PID controller and the 9 discrete actions."""

import numpy as np
import pytest

from ocdrive_env.control import (ACTION_NAMES, PIDConfig, FAST, LEFT, RIGHT, SLOW, STOP, STRAIGHT, PIDController,
                                 action_index, split_action)
from ocdrive_env.errors import OCDriveError
from ocdrive_env.world.ego import Ego


def test_action_layout_is_three_lateral_by_three_longitudinal():
    assert action_index(LEFT, FAST) == 0
    assert action_index(STRAIGHT, STOP) == 5
    assert action_index(RIGHT, SLOW) == 7
    assert [split_action(a) for a in range(9)] == [(a // 3, a % 3) for a in range(9)]
    assert ACTION_NAMES[3] == "straight-fast" and ACTION_NAMES[8] == "right-stop"
    for bad in (-1, 9):
        with pytest.raises(OCDriveError, match="action"):
            split_action(bad)


def _drive(action, seconds=20.0, v0=0.0, limit=20 / 3.6):
    pid = PIDController(limit)
    ego = Ego(speed=v0)
    speeds, headings = [], []
    for _ in range(int(seconds * 12)):
        thr, st, br = pid(action, ego.speed, ego.yaw_rate)
        assert 0 <= thr <= 1 and 0 <= br <= 1 and -1 <= st <= 1
        for _ in range(3):
            ego.step(thr, st, br, 1 / 36)
        speeds.append(ego.speed)
        headings.append(ego.heading)
    return np.array(speeds), np.unwrap(np.array(headings)), ego


@pytest.mark.parametrize("lon,target", [(FAST, 20 / 3.6), (SLOW, 10 / 3.6), (STOP, 0.0)])
def test_pid_reaches_and_holds_each_target_speed(lon, target):
    speeds, _, _ = _drive(action_index(STRAIGHT, lon), v0=3.0)
    held = speeds[-5 * 12:]        # the last 5 s
    assert np.abs(held - target).max() < 0.15
    assert speeds[12:].max() < max(target, 3.0) + 0.8   # no big overshoot


def test_pid_turns_the_way_the_action_says():
    _, h_left, _ = _drive(action_index(LEFT, SLOW), seconds=6, v0=2.8)
    _, h_right, _ = _drive(action_index(RIGHT, SLOW), seconds=6, v0=2.8)
    _, h_str, _ = _drive(action_index(STRAIGHT, SLOW), seconds=6, v0=2.8)
    assert h_left[-1] - h_left[0] > 0.5          # counter-clockwise
    assert h_right[-1] - h_right[0] < -0.5
    assert abs(h_str[-1] - h_str[0]) < 1e-6
    # the turn follows the documented radius once settled
    speeds, h, _ = _drive(action_index(LEFT, FAST), seconds=8, v0=20 / 3.6)
    rate = np.diff(np.unwrap(h[-24:])).mean() * 12
    assert rate / speeds[-1] == pytest.approx(1 / PIDConfig().turn_radius_m, rel=0.1)

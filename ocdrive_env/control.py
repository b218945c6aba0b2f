"""The 9 discrete actions and the one shared PID controller every policy drives through.

Actions: lateral {left, straight, right} x longitudinal {fast, slow, stop}, with
``index = 3 * lateral + longitudinal``:

======  ==========  =============
index   lateral     longitudinal
======  ==========  =============
0       left        fast
1       left        slow
2       left        stop
3       straight    fast
4       straight    slow
5       straight    stop
6       right       fast
7       right       slow
8       right       stop
======  ==========  =============

Longitudinal: a PID on speed tracks the target speed: fast = the speed limit, slow = half of it,
stop = 0; its output is throttle when positive and brake when negative.

Lateral: left and right track a fixed path curvature of ``1 / turn_radius_m`` (default 5.5 m, an
urban corner) to that side; straight tracks zero curvature. The steering command is the
kinematic feed-forward ``atan(wheelbase * curvature)`` plus a proportional correction on the
measured yaw rate. At stop speed the wheels still steer, the car just does not turn.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import OCDriveError, check_range
from .spec import FRAME_HZ

LEFT, STRAIGHT, RIGHT = 0, 1, 2
FAST, SLOW, STOP = 0, 1, 2
N_ACTIONS = 9
LATERAL_NAMES = ("left", "straight", "right")
LONGITUDINAL_NAMES = ("fast", "slow", "stop")
ACTION_NAMES = tuple(f"{a}-{b}" for a in LATERAL_NAMES for b in LONGITUDINAL_NAMES)


def action_index(lateral: int, longitudinal: int) -> int:
    """``3 * lateral + longitudinal``."""
    return 3 * int(lateral) + int(longitudinal)


def split_action(action: int) -> tuple[int, int]:
    """``(lateral, longitudinal)`` of a discrete action."""
    a = int(action)
    if not 0 <= a < N_ACTIONS:
        raise OCDriveError(f"action={action!r} is out of range; expected an integer in [0, 8]")
    return a // 3, a % 3


@dataclass(frozen=True)
class PIDConfig:
    """Gains and targets of the shared controller."""

    kp_speed: float = 0.8       # throttle per m/s of speed error
    ki_speed: float = 0.15      # per m of integrated error
    kd_speed: float = 0.05
    integral_limit: float = 4.0
    turn_radius_m: float = 5.5
    kp_yaw: float = 0.3         # steer per rad/s of yaw-rate error
    slow_fraction: float = 0.5
    wheelbase_m: float = 2.7
    max_steer_deg: float = 35.0

    def __post_init__(self) -> None:
        check_range("turn_radius_m", self.turn_radius_m, 2.0, 1000.0)
        check_range("slow_fraction", self.slow_fraction, 0.0, 1.0, low_open=True)


class PIDController:
    """Turns a discrete action into ``(throttle, steer, brake)`` each frame.

    Args:
        speed_limit: m/s, the "fast" target.
        dt: seconds per frame (``1 / FRAME_HZ`` by default).
    """

    def __init__(self, speed_limit: float, dt: float = 1 / FRAME_HZ, config: PIDConfig = PIDConfig()) -> None:
        self.speed_limit = float(speed_limit)
        self.dt = float(dt)
        self.cfg = config
        self.reset()

    def reset(self) -> None:
        self._integral = 0.0
        self._prev_err: float | None = None

    def target_speed(self, longitudinal: int) -> float:
        return (self.speed_limit, self.speed_limit * self.cfg.slow_fraction, 0.0)[longitudinal]

    def target_curvature(self, lateral: int) -> float:
        return (1.0 / self.cfg.turn_radius_m, 0.0, -1.0 / self.cfg.turn_radius_m)[lateral]

    def __call__(self, action: int, speed: float, yaw_rate: float) -> tuple[float, float, float]:
        """Controls for one frame: ``(throttle in [0,1], steer in [-1,1] positive right, brake in [0,1])``."""
        lat, lon = split_action(action)
        c = self.cfg
        v_t = self.target_speed(lon)
        err = v_t - float(speed)
        self._integral = float(np.clip(self._integral + err * self.dt, -c.integral_limit, c.integral_limit))
        deriv = 0.0 if self._prev_err is None else (err - self._prev_err) / self.dt
        self._prev_err = err
        u = c.kp_speed * err + c.ki_speed * self._integral + c.kd_speed * deriv
        if v_t == 0.0:
            self._integral = min(self._integral, 0.0)
            u = min(u, -0.3) if speed < 0.5 else u
        throttle = float(np.clip(u, 0.0, 1.0))
        brake = float(np.clip(-u, 0.0, 1.0))
        kappa = self.target_curvature(lat)
        steer_angle = np.arctan(c.wheelbase_m * kappa) + c.kp_yaw * (kappa * speed - yaw_rate)
        steer = float(np.clip(-steer_angle / np.radians(c.max_steer_deg), -1.0, 1.0))
        return throttle, steer, brake

"""The ego car: a kinematic bicycle driven by throttle, steering and brake."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class EgoParams:
    """Ego car dimensions and actuator limits."""

    length_m: float = 4.5
    width_m: float = 1.85
    height_m: float = 1.5
    wheelbase_m: float = 2.7
    max_steer_deg: float = 35.0
    steer_lag_s: float = 0.08       # first-order lag of the steering actuator
    max_accel: float = 3.0          # m/s^2 at full throttle
    max_brake: float = 8.0          # m/s^2 at full brake
    drag: float = 0.05              # 1/s, rolling + air resistance (linearised)
    max_speed: float = 30.0         # m/s


@dataclass
class Ego:
    """Kinematic bicycle state. ``steer`` in the command is in [-1, 1], **positive turns right**
    (the convention of driving simulators such as CARLA and GTA); the state's ``steer_angle`` is
    in radians, positive to the left (counter-clockwise, like the heading)."""

    x: float = 0.0
    y: float = 0.0
    heading: float = 0.0
    speed: float = 0.0
    steer_angle: float = 0.0
    params: EgoParams = EgoParams()

    @property
    def xy(self) -> np.ndarray:
        return np.array([self.x, self.y])

    @property
    def yaw_rate(self) -> float:
        return self.speed * np.tan(self.steer_angle) / self.params.wheelbase_m

    def step(self, throttle: float, steer: float, brake: float, dt: float) -> None:
        """Integrate ``dt`` seconds under a constant command (throttle, brake in [0, 1])."""
        p = self.params
        target = -float(steer) * np.radians(p.max_steer_deg)
        self.steer_angle += (target - self.steer_angle) * min(1.0, dt / p.steer_lag_s)
        acc = float(throttle) * p.max_accel - float(brake) * p.max_brake - p.drag * self.speed
        v_new = self.speed + acc * dt      # clipped to [0, max_speed] as np.clip does (-0.0, nan kept)
        v_new = float(0.0 if v_new < 0.0 else p.max_speed if v_new > p.max_speed else v_new)
        v_mid = 0.5 * (self.speed + v_new)
        # rear-axle reference moved to the centre: beta is the slip angle at the centre
        lr = p.wheelbase_m / 2
        beta = np.arctan(0.5 * np.tan(self.steer_angle))
        self.x += v_mid * np.cos(self.heading + beta) * dt
        self.y += v_mid * np.sin(self.heading + beta) * dt
        self.heading = float((self.heading + v_mid / lr * np.sin(beta) * dt + np.pi) % (2 * np.pi) - np.pi)
        self.speed = v_new

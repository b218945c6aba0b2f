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

Soft lateral control (:class:`SoftAction`): a driver may hand the controller, instead of a bare
action, its whole distribution over the 9 actions. The longitudinal part is then the most probable
of the longitudinal marginal, and the lateral part steers to the *expected* curvature
``(p_left - p_right) / turn_radius_m``, any curvature between the two corners. That is what
holds a gentle curve: a 300 m bend is ``p_left`` = 0.018 every frame, where the argmax would need
a rare one-frame pulse of left. :func:`lateral_distribution` is the inverse: the lateral
distribution whose expectation is a given curvature (the soft training label of a continuous
steering command).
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
LATERAL_MODES: tuple[str, ...] = ("argmax", "expected", "hybrid")
"""How a driver executes a distribution over the actions: ``argmax`` (the paper: the most probable
of the 9), ``expected`` (the most probable longitudinal action, steering to the expected curvature
of the lateral marginal) or ``hybrid`` (as ``expected``, but a most probable left or right steers
its full corner): :func:`soft_action`."""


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


class SoftAction(int):
    """A discrete action that carries the curvature to steer to: what a driver returns to have the
    shared PID execute a distribution over the 9 actions (see the module docstring).

    It *is* the int of the representative discrete action (the most probable lateral and
    longitudinal ones), so that records and videos that store an action keep working; the PID
    reads :attr:`curvature` (1/m, positive left) instead of that action's lateral target.
    Build one with :func:`soft_action`.
    """

    curvature: float

    def __new__(cls, action: int, curvature: float) -> "SoftAction":
        obj = super().__new__(cls, int(action))
        obj.curvature = float(curvature)
        return obj

    def __repr__(self) -> str:
        return f"SoftAction({int(self)}, curvature={self.curvature:.4g})"


def corner_curvature(speed, turn_radius_m: float = PIDConfig.turn_radius_m, corner_accel: float = 0.0):
    """The curvature (1/m) of a full left or right: ``1 / turn_radius_m`` (the paper's corner), or
    with ``corner_accel > 0`` (m/s^2) the smaller ``corner_accel / speed^2``, so that at highway
    speed a turn is a lateral acceleration a camera policy can hold a bend with (4 m/s^2: a 196 m
    radius at 28 m/s) while a town's corners at turning speed keep ``turn_radius_m``. ``speed``:
    m/s, any shape."""
    k = 1.0 / float(turn_radius_m)
    if corner_accel > 0:
        k = np.minimum(k, float(corner_accel) / np.maximum(np.asarray(speed, dtype=np.float64), 1e-3) ** 2)
    return k


def soft_action(probs, turn_radius_m: float = PIDConfig.turn_radius_m, mode: str = "expected") -> SoftAction:
    """The :class:`SoftAction` of a distribution ``probs`` (``[9]``, any non-negative weights,
    normalised here) over the actions: the most probable longitudinal action of the marginal and,
    with ``mode="expected"``, the expected curvature of the lateral marginal (left ``+1 /
    turn_radius_m``, right ``-1 / ...``); with ``mode="hybrid"``, the corner of the most probable
    lateral action when it is left or right, the expected curvature when it is straight (turns as
    the argmax, gentle curves as the expectation; see :data:`LATERAL_MODES`); with
    ``mode="argmax"``, the most probable of the 9 actions at a corner of ``turn_radius_m`` (for a
    corner that is not the PID's own, :func:`corner_curvature`)."""
    p = np.asarray(probs, dtype=np.float64).reshape(3, 3)   # [lateral, longitudinal]
    total = p.sum()
    if not np.isfinite(total) or total <= 0 or np.any(p < 0):
        raise OCDriveError(f"probs={probs!r} must be 9 non-negative weights with a positive sum")
    p = p / total
    lat, lon = p.sum(axis=1), p.sum(axis=0)
    corner = {LEFT: 1.0 / float(turn_radius_m), STRAIGHT: 0.0, RIGHT: -1.0 / float(turn_radius_m)}
    if mode == "argmax":                            # the most probable of the 9, at this corner
        action = int(np.argmax(p))
        return SoftAction(action, corner[action // 3])
    side = int(np.argmax(lat))
    if mode == "hybrid" and side != STRAIGHT:
        curvature = corner[side]
    elif mode in ("expected", "hybrid"):
        curvature = (lat[LEFT] - lat[RIGHT]) / float(turn_radius_m)
    else:
        raise OCDriveError(f"mode={mode!r} is not one of {', '.join(LATERAL_MODES)}")
    return SoftAction(action_index(side, int(np.argmax(lon))), curvature)


def lateral_distribution(curvature, turn_radius_m=PIDConfig.turn_radius_m) -> np.ndarray:
    """``[..., 3]`` probabilities of (left, straight, right) whose expected curvature is
    ``curvature`` (1/m, positive left; any shape), clipped to the corners' ``1 / turn_radius_m``
    (a number, or an array that broadcasts with ``curvature``):
    all weight on one turn and straight, ``p_turn = |curvature| * turn_radius_m``."""
    u = np.clip(np.asarray(curvature, dtype=np.float64) * np.asarray(turn_radius_m, dtype=np.float64), -1.0, 1.0)
    return np.stack([np.maximum(u, 0.0), 1.0 - np.abs(u), np.maximum(-u, 0.0)], axis=-1)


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
        """Controls for one frame: ``(throttle in [0,1], steer in [-1,1] positive right, brake in [0,1])``.

        A :class:`SoftAction` steers to its own curvature (its longitudinal part is the action's)."""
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
        kappa = action.curvature if isinstance(action, SoftAction) else self.target_curvature(lat)
        steer_angle = np.arctan(c.wheelbase_m * kappa) + c.kp_yaw * (kappa * speed - yaw_rate)
        steer = float(np.clip(-steer_angle / np.radians(c.max_steer_deg), -1.0, 1.0))
        return throttle, steer, brake

"""The expert's parameters, what it decided last, and how a continuous command becomes one of the 9 actions."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ocdrive_env.control import FAST, LEFT, RIGHT, SLOW, STOP, STRAIGHT, action_index
from ocdrive_env.world.ego import EgoParams

EGO = EgoParams()


@dataclass(frozen=True)
class ExpertConfig:
    """The expert's driving parameters and the discretisation thresholds.

    Driving:
        lookahead_min_m, lookahead_time_s: pure-pursuit look-ahead ``max(min, 2.5 + time * speed)``.
        lane_change_lookahead_m: look-ahead while changing lanes (a smooth merge).
        lat_accel_max: m/s^2, sets the speed before curves (``sqrt(a * radius)``).
        accel_max, decel_comfort: IDM acceleration and comfortable deceleration, m/s^2.
        min_gap_m, time_headway_s: IDM jam distance and time headway to a leader.
        stop_margin_m: distance kept before a stop line or a busy crosswalk.
        corridor_margin_m: extra half-width of the ego's corridor when looking for obstacles.
        horizon_s: how far ahead other road users' motion is predicted.
        yield_time_s: a higher-priority vehicle this many seconds from its stop line has the way.
        max_wait_s: after waiting this long at a stop line (not counting red or yellow lights),
            stop yielding to approaching traffic; it never overrides a light.
        decel_red_mps2: hardest braking the expert uses to stop for a light that turned red after
            it committed to the intersection (it goes on if it cannot stop so).
        replan_distance_m: re-plan from the nearest lane when this far off the route.
        clear_after_s: after waiting this long at a stop line on green (for a gap, for the
            crossing pedestrians), the expert may still take its turn on the yellow, as traffic
            does (:meth:`~ocdrive_env.world.traffic.Traffic.clearing`); never on red.
    Discretisation (:func:`discretise`):
        curvature_threshold: |path curvature| (1/m) above which the label is left or right
            (0.04 = a 25 m radius; the PID turns at 1/5.5 m).
        fast_fraction, stop_fraction: of the speed limit; the speed the command reaches in
            ``label_horizon_s`` at its acceleration is labelled fast at or above
            ``fast_fraction``, stop below ``stop_fraction``, slow in between.
        label_horizon_s: see above.
    """

    lookahead_min_m: float = 4.0
    lookahead_time_s: float = 0.45
    lane_change_lookahead_m: float = 14.0
    lat_accel_max: float = 2.5
    accel_max: float = 2.0
    decel_comfort: float = 3.0
    min_gap_m: float = 2.5
    time_headway_s: float = 1.2
    stop_margin_m: float = 0.8
    corridor_margin_m: float = 0.45
    horizon_s: float = 3.0
    yield_time_s: float = 4.0
    max_wait_s: float = 5.0
    decel_red_mps2: float = 6.0
    replan_distance_m: float = 4.0
    clear_after_s: float = 1.0
    curvature_threshold: float = 0.04
    fast_fraction: float = 0.75
    stop_fraction: float = 0.2
    label_horizon_s: float = 1.0


@dataclass
class ExpertState:
    """What the expert decided in its last frame (for labels, logging and pictures).

    ``relevant``: the agent ids (those of :meth:`~ocdrive_env.world.sim.World.agents`) of the
    object the expert reacts to, its *relevant object*: the road user, light or crosswalk whose
    constraint set the speed (:mod:`ocdrive_env.expert`); ``()`` when nothing did (free driving,
    a curve) or when a rule with nothing to see did (a stop line it may not cross yet).
    """

    curvature: float = 0.0
    target_speed: float = 0.0
    accel: float = 0.0
    reason: str = "free"        # what limits the speed: free, curve, leader, stop-line, red-light, ...
    lane: int = -1
    committed: int = -1         # connector it is committed to, or -1
    waited_s: float = 0.0
    relevant: tuple[int, ...] = ()


def command_curvature(steer, ego: EgoParams = EGO):
    """Path curvature (1/m, positive = left) a steering command ``steer`` (positive right) asks
    for: a ``float`` for a number, a float64 array of its shape for an array of them."""
    kappa = np.tan(-np.asarray(steer, dtype=np.float64) * np.radians(ego.max_steer_deg)) / ego.wheelbase_m
    return float(kappa) if kappa.ndim == 0 else kappa


def discretise(command, speed: float, speed_limit: float, config: ExpertConfig = ExpertConfig(),
               ego: EgoParams = EGO) -> int:
    """The discrete action (0..8) closest in intent to a continuous ``(throttle, steer, brake)``.

    Lateral: the curvature the steering asks for, ``tan(-steer * max_steer_deg) / wheelbase_m``
    (the ego's :class:`~ocdrive_env.world.ego.EgoParams`: 35 deg, 2.7 m): left above
    ``+curvature_threshold``, right below ``-curvature_threshold``, else straight.

    Longitudinal: the speed the car would reach in ``label_horizon_s`` at the commanded
    acceleration (``max_accel * throttle - max_brake * brake - drag * speed``, the ego's actuator
    model: 3, 8 m/s^2 and 0.05 /s), as a fraction of the speed limit: fast at or above
    ``fast_fraction``, stop below ``stop_fraction``, slow in between.
    """
    throttle, steer, brake = (float(c) for c in command)
    kappa = command_curvature(steer, ego)
    if kappa > config.curvature_threshold:
        lat = LEFT
    elif kappa < -config.curvature_threshold:
        lat = RIGHT
    else:
        lat = STRAIGHT
    acc = throttle * ego.max_accel - brake * ego.max_brake - ego.drag * speed
    v_next = max(0.0, speed + acc * config.label_horizon_s)
    frac = v_next / max(speed_limit, 1e-6)
    lon = FAST if frac >= config.fast_fraction else (STOP if frac < config.stop_fraction else SLOW)
    return action_index(lat, lon)

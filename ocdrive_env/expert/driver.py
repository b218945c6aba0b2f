"""The expert itself: each frame, localise on the route, steer by pure pursuit, set the speed."""

from __future__ import annotations

import numpy as np

from .config import ExpertConfig, ExpertState, discretise
from .lane_change import LaneChanger
from .obstacles import obstacles
from .right_of_way import RightOfWay
from .route import Route

OFF_ROUTE_M = 1.5
"""Farther than this from the route the expert recovers at half the speed limit."""


def world_of(env):
    """The simulator behind an OCDrive env, any Gymnasium wrapper of one, or a bare ``World``."""
    base = getattr(env, "unwrapped", env)
    return getattr(base, "world", base)


def _idm(v: float, v0: float, gap: float, dv: float, cfg: ExpertConfig) -> float:
    """IDM acceleration (m/s^2) at speed ``v`` towards ``v0`` with a leader ``gap`` m ahead
    (bumper to bumper; inf when free) that is ``dv`` m/s slower."""
    v0 = max(v0, 0.1)
    free = 1.0 - (max(v, 0.0) / v0) ** 4
    if not np.isfinite(gap):
        return cfg.accel_max * free
    s_star = cfg.min_gap_m + max(0.0, v * cfg.time_headway_s + v * dv / (2 * np.sqrt(cfg.accel_max * cfg.decel_comfort)))
    return cfg.accel_max * (free - (s_star / max(gap, 0.05)) ** 2)


class Expert:
    """The privileged expert (see :mod:`ocdrive_env.expert`). ``act`` returns ``float[3]``.

    Attributes:
        route: the :class:`~ocdrive_env.expert.route.Route` it follows.
        right_of_way: its :class:`~ocdrive_env.expert.right_of_way.RightOfWay` state.
        lane_changer: its :class:`~ocdrive_env.expert.lane_change.LaneChanger` (highway).
        last: the :class:`ExpertState` of its last frame.
    """

    action_mode = "continuous"

    def __init__(self, config: ExpertConfig = ExpertConfig()) -> None:
        self.cfg = config
        self.last = ExpertState()
        self.route = Route(config)
        self.right_of_way = RightOfWay(config)
        self.lane_changer = LaneChanger()

    # ------------------------------------------------------------------ protocol
    def reset(self, env, seed: int | None = None) -> None:
        """Start driving ``env`` (call after ``env.reset``); ``seed`` fixes the random route."""
        self.route.reset(seed)
        self.right_of_way.reset()
        self.lane_changer.reset()
        self.last = ExpertState()

    def act(self, obs, env) -> np.ndarray:
        """The continuous command ``(throttle, steer, brake)`` for the current frame."""
        return self.command(world_of(env))

    def label(self, env) -> int:
        """The expert's discrete action for the current frame (for DAgger labels)."""
        w = world_of(env)
        cmd = self.command(w)
        return discretise(cmd, w.ego.speed, w.config.speed_limit, self.cfg)

    # ------------------------------------------------------------------ the decision
    def command(self, w) -> np.ndarray:
        """The command ``float64[3]`` (throttle, steer, brake) for the current state of world ``w``."""
        e = w.ego
        dt = w.config.dt
        route = self.route
        s0 = route.localise(w)
        if not w.is_urban:
            self.lane_changer.maybe_change(w, route, s0)
            s0 = route.project(w, route.lanes[0], e.xy)[0]
        P, A, _ = route.path(w, s0)
        v = e.speed
        kappa, steer = self._pure_pursuit(w, P, v)
        v0, reason = self._free_speed(w, P, A)
        a, reason, relevant = self._acceleration(w, P, A, s0, v, v0, reason, dt)
        throttle, brake = _pedals(a, v, w.ego_params)
        self.lane_changer.tick(dt)
        self.last = ExpertState(curvature=float(kappa), target_speed=float(max(0.0, v + a * self.cfg.label_horizon_s)),
                                accel=a, reason=reason, lane=int(route.lanes[0]), committed=route.committed,
                                waited_s=self.right_of_way.waited, relevant=relevant)
        return np.array([throttle, steer, brake], dtype=np.float64)

    def _pure_pursuit(self, w, P: np.ndarray, v: float) -> tuple[float, float]:
        """Path curvature (1/m) and steering command of pure pursuit from the rear axle towards
        the first point of the path ``P [n, 2]`` at least the look-ahead distance away."""
        cfg, e, p = self.cfg, w.ego, w.ego_params
        c, sn = np.cos(e.heading), np.sin(e.heading)
        rear = e.xy - 0.5 * p.wheelbase_m * np.array([c, sn])
        ld = cfg.lane_change_lookahead_m if self.lane_changer.changing else \
            max(cfg.lookahead_min_m, 2.5 + cfg.lookahead_time_s * v)
        dxy = P - rear
        dist = np.hypot(dxy[:, 0], dxy[:, 1])
        ahead = (dxy[:, 0] * c + dxy[:, 1] * sn) > 0
        cand = np.nonzero(ahead & (dist >= ld))[0]
        j = int(cand[0]) if len(cand) else len(P) - 1
        tx, ty = dxy[j]
        lat = -tx * sn + ty * c
        lon = tx * c + ty * sn
        d2 = max(tx * tx + ty * ty, 1e-6)
        kappa = 2.0 * lat / d2
        if lon < 0.5:   # target behind or beside (heading far off): turn hard towards it
            kappa = np.sign(lat) / 4.0
        delta = float(np.arctan(p.wheelbase_m * kappa))
        return kappa, float(np.clip(-delta / np.radians(p.max_steer_deg), -1.0, 1.0))

    def _free_speed(self, w, P: np.ndarray, A: np.ndarray) -> tuple[float, str]:
        """The speed to aim for without other road users: the limit, lowered before the curves
        of the path (a lateral-acceleration cap), and halved when off the route."""
        cfg = self.cfg
        limit = w.config.speed_limit
        v0, reason = limit, "free"
        if len(P) > 3:
            seg = np.diff(P, axis=0)
            hh = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
            ds = np.maximum(np.hypot(seg[:, 0], seg[:, 1]), 1e-3)
            curv = np.abs(np.diff(hh)) / (0.5 * (ds[1:] + ds[:-1]))
            # smooth over ~3 m so one sampling kink is not a hairpin
            if len(curv) >= 3:
                curv = np.convolve(curv, np.ones(3) / 3, mode="same")
            v_curve = np.sqrt(cfg.lat_accel_max / np.maximum(curv, 1e-4))
            s_c = A[1:-1]
            v_allow = np.sqrt(v_curve ** 2 + 2 * cfg.decel_comfort * 0.6 * np.maximum(s_c - 1.0, 0.0))
            k = int(np.argmin(v_allow))
            if v_allow[k] < v0:
                v0, reason = float(v_allow[k]), "curve"
        # off the route, recover slowly
        off = self.route.project(w, self.route.lanes[0], w.ego.xy)[1]
        if off > OFF_ROUTE_M:
            v0 = min(v0, 0.5 * limit)
        return v0, reason

    def _acceleration(self, w, P: np.ndarray, A: np.ndarray, s0: float, v: float, v0: float, reason: str,
                      dt: float) -> tuple[float, str, tuple[int, ...]]:
        """The IDM acceleration towards ``v0`` against the nearest constraint (road users in the
        corridor, stop lines, busy crosswalks), what limits it, and the agent ids of the binding
        constraint's object (the relevant object; ``()`` when no constraint binds)."""
        cfg, p = self.cfg, w.ego_params
        half = p.length_m / 2
        constraints = obstacles(w, cfg, P, A, v)
        constraints += self.right_of_way.rules(w, self.route, s0, v, dt)
        a = _idm(v, v0, np.inf, 0.0, cfg)
        relevant: tuple[int, ...] = ()
        for gap, vl, why, ids in constraints:
            ai = _idm(v, v0, gap - half, v - vl, cfg)
            if ai < a:
                a, reason, relevant = ai, why, ids
        return float(np.clip(a, -p.max_brake, cfg.accel_max)), reason, relevant


def _pedals(a: float, v: float, p) -> tuple[float, float]:
    """Throttle and brake in [0, 1] that give acceleration ``a`` at speed ``v`` through the ego's
    actuator model ``p`` (:class:`~ocdrive_env.world.ego.EgoParams`); held braked at standstill."""
    if a >= 0 or -a < p.drag * v:
        throttle = float(np.clip((a + p.drag * v) / p.max_accel, 0.0, 1.0))
        brake = 0.0
    else:
        throttle = 0.0
        brake = float(np.clip((-a - p.drag * v) / p.max_brake, 0.0, 1.0))
    if v < 0.3 and a < 0.2:
        throttle, brake = 0.0, max(brake, 0.3)   # hold at standstill
    return throttle, brake

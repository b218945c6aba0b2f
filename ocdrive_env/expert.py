"""The privileged expert: drives from the simulator state, like GTA V's navigation AI in the paper.

It lives in ``ocdrive_env`` because it is part of the world's privileged machinery (the env's
``expert_labels=True`` asks it for the action of every frame).

It is the demonstrator of every dataset, the reference row of every results table, the driver
that takes over during interventions and the labeller of DAgger, so it must be near-perfect and
must be able to start from any state (mid-intersection, off the lane, just after a crash).

How it drives, each frame (:meth:`Expert.act`):

1. **Route.** It keeps a list of lanes ahead (the lane under the car first) and extends it with a
   random successor at each intersection, so it follows a random path. It re-localises on the
   route every frame, and re-plans from the nearest lane running its way when it is more than a
   few metres off the route (after noise, a crash or a take-over).
2. **Steering.** Pure pursuit on the route's centre line: the curvature of the circle through
   the rear axle and a point ``lookahead`` metres ahead, turned into a steering angle by the
   bicycle model. On the highway a lane change is a switch of the route to the next lane with a
   longer look-ahead.
3. **Speed.** The speed limit, lowered before curves (a lateral-acceleration cap), and the
   Intelligent Driver Model (the same law as the traffic) against the nearest of: a vehicle or
   pedestrian in its corridor now or in the next seconds (every road user's future is
   predicted: vehicles along their own routes, pedestrians straight ahead), the stop line of an
   intersection it may not enter yet, and a zebra crossing with someone on it.
4. **Right of way.** At a stop line it enters only when no traffic holds or occupies a
   conflicting path, no vehicle with higher priority is about to, the exit crosswalk is clear and
   the exit lane has room (the rules the traffic itself obeys); after waiting ``max_wait_s`` it
   stops yielding to approaching traffic but still needs every conflicting path free. On the
   highway it changes lanes past a slower leader when the gaps ahead and behind are safe.

The output is the continuous command ``(throttle, steer, brake)``; :func:`discretise` maps it to
one of the 9 actions of :mod:`ocdrive_env.control` with the documented thresholds of
:class:`ExpertConfig`.

The expert meets the drivers' protocol of ``ocdrive_agents.drivers``: ``reset(env, seed)`` then
``act(obs, env)`` per frame (here a continuous command, an array of 3).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .control import FAST, LEFT, RIGHT, SLOW, STOP, STRAIGHT, action_index
from .world.ego import EgoParams
from .world.pedestrians import CROSS, CROSS_MID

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
        max_wait_s: after waiting this long at a stop line, stop yielding to approaching traffic.
        replan_distance_m: re-plan from the nearest lane when this far off the route.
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
    replan_distance_m: float = 4.0
    curvature_threshold: float = 0.04
    fast_fraction: float = 0.75
    stop_fraction: float = 0.2
    label_horizon_s: float = 1.0


@dataclass
class ExpertState:
    """What the expert decided in its last frame (for labels, logging and pictures)."""

    curvature: float = 0.0
    target_speed: float = 0.0
    accel: float = 0.0
    reason: str = "free"        # what limits the speed: free, curve, leader, stop-line, crosswalk, ...
    lane: int = -1
    committed: int = -1         # connector it is committed to, or -1
    waited_s: float = 0.0


# --------------------------------------------------------------------------- discretisation
def command_curvature(steer: float, ego: EgoParams = EGO) -> float:
    """Path curvature (1/m, positive = left) a steering command ``steer`` (positive right) asks for."""
    return float(np.tan(-float(steer) * np.radians(ego.max_steer_deg)) / ego.wheelbase_m)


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


def _idm(v: float, v0: float, gap: float, dv: float, cfg: ExpertConfig) -> float:
    v0 = max(v0, 0.1)
    free = 1.0 - (max(v, 0.0) / v0) ** 4
    if not np.isfinite(gap):
        return cfg.accel_max * free
    s_star = cfg.min_gap_m + max(0.0, v * cfg.time_headway_s + v * dv / (2 * np.sqrt(cfg.accel_max * cfg.decel_comfort)))
    return cfg.accel_max * (free - (s_star / max(gap, 0.05)) ** 2)


def world_of(env):
    """The simulator behind an OCDrive env, any Gymnasium wrapper of one, or a bare ``World``."""
    base = getattr(env, "unwrapped", env)
    return getattr(base, "world", base)


# --------------------------------------------------------------------------- the expert
class Expert:
    """The privileged expert (see the module docstring). ``act`` returns ``float[3]``."""

    action_mode = "continuous"

    def __init__(self, config: ExpertConfig = ExpertConfig()) -> None:
        self.cfg = config
        self.last = ExpertState()
        self.rng = np.random.default_rng(0)
        self.route: list[int] = []
        self.committed = -1
        self.waited = 0.0
        self.lc_cooldown = 0.0
        self.lc_timer = 0.0
        self._hint: dict[int, int] = {}
        self.block = ""     # why the last right-of-way check said no (for debugging and logs)

    # ------------------------------------------------------------------ protocol
    def reset(self, env, seed: int | None = None) -> None:
        """Start driving ``env`` (call after ``env.reset``); ``seed`` fixes the random route."""
        self.rng = np.random.default_rng(seed)
        self.route = []
        self.committed = -1
        self.waited = 0.0
        self.lc_cooldown = 0.0
        self.lc_timer = 0.0
        self._hint = {}
        self.last = ExpertState()

    def act(self, obs, env) -> np.ndarray:
        """The continuous command ``(throttle, steer, brake)`` for the current frame."""
        return self.command(world_of(env))

    def label(self, env) -> int:
        """The expert's discrete action for the current frame (for DAgger labels)."""
        w = world_of(env)
        cmd = self.command(w)
        return discretise(cmd, w.ego.speed, w.config.speed_limit, self.cfg)

    # ------------------------------------------------------------------ route
    def _project(self, w, lane: int, xy: np.ndarray) -> tuple[float, float, float]:
        """(s, distance, heading difference) of ``xy`` on ``lane``."""
        L = w.lanes
        o0, o1 = L.point_offset[lane], L.point_offset[lane + 1]
        base = o0
        if o1 - o0 > 160:
            # a long lane (the highway loop): search a window around the point nearest last time
            hint = self._hint.get(lane)
            if hint is None:
                d = np.hypot(L.points[o0:o1, 0] - xy[0], L.points[o0:o1, 1] - xy[1])
                hint = o0 + int(np.argmin(d))
            lo, hi = max(o0, hint - 40), min(o1, hint + 60)
            base, o1 = lo, hi
        a, b = L.points[base:o1 - 1], L.points[base + 1:o1]
        ab = b - a
        l2 = np.maximum((ab * ab).sum(1), 1e-12)
        t = np.clip(((xy - a) * ab).sum(1) / l2, 0.0, 1.0)
        d = xy - (a + ab * t[:, None])
        dist = np.hypot(d[:, 0], d[:, 1])
        i = int(np.argmin(dist))
        if base != o0 and (i == 0 or i == len(dist) - 1) and lane in self._hint:
            del self._hint[lane]   # walked off the window (or wrapped round the loop): search it all
            return self._project(w, lane, xy)
        if o1 - o0 > 160:
            self._hint[lane] = base + i
        s = float(L.cum[base + i] - L.start_s[lane] + t[i] * np.sqrt(l2[i]))
        return s, float(dist[i]), float(L.seg_heading[base + i])

    def _extend(self, w, min_m: float = 90.0) -> None:
        info, L = w.lane_info, w.lanes
        total = sum(L.length[ln] for ln in self.route[1:])
        while total < min_m:
            last = self.route[-1]
            if L.closed[last]:
                break
            succ = info[last].successors
            if not succ:
                break
            nxt = int(succ[self.rng.integers(len(succ))]) if len(succ) > 1 else int(succ[0])
            self.route.append(nxt)
            total += L.length[nxt]

    def _replan(self, w) -> None:
        lane, _, _, _ = w.nearest_lane()
        self.route = [int(lane)]
        self.committed = -1
        self._extend(w)

    def _localise(self, w) -> float:
        """Advance the route to the lane under the car; returns s on route[0]."""
        e = w.ego
        xy = e.xy
        if not self.route:
            self._replan(w)
        for _ in range(4):
            s, dist, hd = self._project(w, self.route[0], xy)
            ang = abs((hd - e.heading + np.pi) % (2 * np.pi) - np.pi)
            L0 = w.lanes.length[self.route[0]]
            if len(self.route) > 1 and s >= L0 - 0.05:
                s1, d1, _ = self._project(w, self.route[1], xy)
                if d1 <= dist + 0.5:
                    if self.route.pop(0) == self.committed:
                        self.committed = -1
                    continue
            if dist > self.cfg.replan_distance_m or ang > np.radians(80):
                self._replan(w)
                continue
            break
        if self.committed >= 0 and self.committed not in self.route:
            self.committed = -1
        self._extend(w)
        return s

    # ------------------------------------------------------------------ path ahead
    def _path(self, w, s0: float, length: float = 70.0):
        """Points ``[n, 2]`` along the route from the car, their arc length from the car, and the
        route index each point belongs to."""
        L = w.lanes
        if L.closed[self.route[0]]:
            ln = self.route[0]
            o0, o1 = L.point_offset[ln], L.point_offset[ln + 1]
            n = o1 - o0 - 1                      # the closed polyline repeats its first point last
            c = L.cum[o0:o1] - L.start_s[ln]
            i0 = int(np.searchsorted(c, s0, side="right"))
            step = L.length[ln] / n
            idx = i0 + np.arange(int(length / step) + 2)
            A = np.where(idx >= n, c[idx % n] + L.length[ln] - s0, c[idx % n] - s0)
            P = L.points[o0 + idx % n]
            xy0, _ = L.pose(np.array([ln]), np.array([s0]))
            return np.vstack([xy0, P]), np.concatenate([[0.0], A]), np.zeros(len(A) + 1, np.int64)
        pts, arc, owner = [], [], []
        base = -s0
        for k, ln in enumerate(self.route):
            o0, o1 = L.point_offset[ln], L.point_offset[ln + 1]
            p = L.points[o0:o1]
            c = L.cum[o0:o1] - L.start_s[ln]
            reps = 3 if L.closed[ln] else 1
            for r in range(reps):
                sel = (base + c > -0.01) if (k == 0 and r == 0) else np.ones(len(c), bool)
                if len(pts) and sel.any():
                    sel &= np.arange(len(c)) > 0   # the first point repeats the previous lane's last
                pts.append(p[sel])
                arc.append(base + c[sel])
                owner.append(np.full(int(sel.sum()), k))
                base += L.length[ln]
                if base > length:
                    break
            if base > length:
                break
        P = np.vstack(pts)
        A = np.concatenate(arc)
        O = np.concatenate(owner)
        # start the path at the car's own projection
        xy0, _ = L.pose(np.array([self.route[0]]), np.array([min(s0, L.length[self.route[0]])]))
        P = np.vstack([xy0, P])
        A = np.concatenate([[0.0], A])
        O = np.concatenate([[0], O])
        keep = np.concatenate([[True], np.diff(A) > 1e-6]) & (A <= length + 2.0)
        return P[keep], A[keep], O[keep]

    # ------------------------------------------------------------------ the decision
    def command(self, w) -> np.ndarray:
        cfg = self.cfg
        e, p = w.ego, w.ego_params
        dt = w.config.dt
        limit = w.config.speed_limit
        s0 = self._localise(w)
        if not w.is_urban:
            self._lane_change(w, s0)
            s0 = self._project(w, self.route[0], e.xy)[0]
        P, A, O = self._path(w, s0)
        v = e.speed
        # ---------------- steering: pure pursuit from the rear axle
        c, sn = np.cos(e.heading), np.sin(e.heading)
        rear = e.xy - 0.5 * p.wheelbase_m * np.array([c, sn])
        ld = cfg.lane_change_lookahead_m if self.lc_timer > 0 else max(cfg.lookahead_min_m, 2.5 + cfg.lookahead_time_s * v)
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
        steer = float(np.clip(-delta / np.radians(p.max_steer_deg), -1.0, 1.0))

        # ---------------- speed
        v0 = limit
        reason = "free"
        # curves ahead: the path's curvature from its headings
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
        off = self._project(w, self.route[0], e.xy)[1]
        if off > 1.5:
            v0 = min(v0, 0.5 * limit)
        half = p.length_m / 2
        constraints: list[tuple[float, float, str]] = []     # (gap, leader speed along the path, reason)
        constraints += self._obstacles(w, P, A, v)
        constraints += self._rules(w, s0, v, dt)
        a = _idm(v, v0, np.inf, 0.0, cfg)
        for gap, vl, why in constraints:
            ai = _idm(v, v0, gap - half, v - vl, cfg)
            if ai < a:
                a, reason = ai, why
        a = float(np.clip(a, -p.max_brake, cfg.accel_max))
        if a >= 0 or -a < p.drag * v:
            throttle = float(np.clip((a + p.drag * v) / p.max_accel, 0.0, 1.0))
            brake = 0.0
        else:
            throttle = 0.0
            brake = float(np.clip((-a - p.drag * v) / p.max_brake, 0.0, 1.0))
        if v < 0.3 and a < 0.2:
            throttle, brake = 0.0, max(brake, 0.3)   # hold at standstill
        self.lc_timer = max(0.0, self.lc_timer - dt)
        self.lc_cooldown = max(0.0, self.lc_cooldown - dt)
        self.last = ExpertState(curvature=float(kappa), target_speed=float(max(0.0, v + a * cfg.label_horizon_s)),
                                accel=a, reason=reason, lane=int(self.route[0]), committed=self.committed,
                                waited_s=self.waited)
        return np.array([throttle, steer, brake], dtype=np.float64)

    # ------------------------------------------------------------------ other road users
    def _obstacles(self, w, P, A, v) -> list[tuple[float, float, str]]:
        """Road users in the corridor along the path, now or within the prediction horizon."""
        cfg, e, p = self.cfg, w.ego, w.ego_params
        out = []
        reach = A[-1]
        times = np.array([0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0])
        times = times[times <= cfg.horizon_s]
        seg = np.diff(P, axis=0)
        hp = np.arctan2(seg[:, 1], seg[:, 0])
        hp = np.concatenate([hp, hp[-1:]])
        groups = []
        tr = w.traffic
        if len(tr):
            near = np.nonzero(np.hypot(tr.xy[:, 0] - e.x, tr.xy[:, 1] - e.y) < reach + 10)[0]
            if len(near):
                fut = self._traffic_future(w, near, times)        # [n, T, 3]
                groups.append(("vehicle", fut, tr.v[near], tr.length[near], tr.width[near]))
        peds = w.pedestrians
        if peds is not None and len(peds):
            near = np.nonzero(np.hypot(peds.xy[:, 0] - e.x, peds.xy[:, 1] - e.y) < reach + 10)[0]
            if len(near):
                # only pedestrians on the roadway: walkers on the sidewalk and those waiting at
                # the kerb (they wait for a gap that counts the ego) are not in the way
                near = near[np.isin(peds.state[near], (CROSS, CROSS_MID))]
            if len(near):
                vel = peds.v[near]
                h = peds.heading[near]
                fut = np.empty((len(near), len(times), 3))
                fut[..., 0] = peds.xy[near, 0, None] + np.cos(h)[:, None] * vel[:, None] * times
                fut[..., 1] = peds.xy[near, 1, None] + np.sin(h)[:, None] * vel[:, None] * times
                fut[..., 2] = h[:, None]
                groups.append(("pedestrian", fut, vel, np.full(len(near), 0.45), np.full(len(near), 0.55)))
        half_w = p.width_m / 2
        for kind, fut, vel, length, width in groups:
            n, T = fut.shape[:2]
            q = fut[..., :2].reshape(-1, 2)
            d = q[:, None, :] - P[None, :, :]
            dist = np.hypot(d[..., 0], d[..., 1])
            i = np.argmin(dist, axis=1)
            hpi = hp[i]
            rel = q - P[i]
            lat = np.abs(-rel[:, 0] * np.sin(hpi) + rel[:, 1] * np.cos(hpi))
            lon = rel[:, 0] * np.cos(hpi) + rel[:, 1] * np.sin(hpi)
            s_along = A[i] + lon
            dh = (fut[..., 2].reshape(-1) - hpi)
            ext_lat = np.abs(np.sin(dh)) * np.repeat(length, T) / 2 + np.abs(np.cos(dh)) * np.repeat(width, T) / 2
            ext_lon = np.abs(np.cos(dh)) * np.repeat(length, T) / 2 + np.abs(np.sin(dh)) * np.repeat(width, T) / 2
            margin = cfg.corridor_margin_m + (0.6 if kind == "pedestrian" else 0.0)
            inside = (lat < half_w + ext_lat + margin) & (s_along > -ext_lon) & (s_along < reach)
            # at the end of the path the nearest point is the last one: only count real overlaps
            inside &= (i < len(P) - 1) | (np.abs(lon) < 1.0)
            inside = inside.reshape(n, T)
            if not inside.any():
                continue
            s_al = s_along.reshape(n, T)
            el = ext_lon.reshape(n, T)
            along_v = vel[:, None] * np.cos(dh.reshape(n, T))
            for r in np.nonzero(inside.any(axis=1))[0]:
                if s_al[r, 0] < -1.0 and not inside[r, 0]:
                    continue   # behind the ego now: it is the follower's job to keep clear
                ts = np.nonzero(inside[r])[0]
                t0 = ts[0]
                gap = float(s_al[r, t0] - el[r, t0])
                if t0 == 0:
                    # in the corridor now: a leader (moving our way) or an obstacle
                    vl = float(max(along_v[r, 0], 0.0))
                    out.append((gap, vl if kind == "vehicle" else 0.0, kind))
                else:
                    # enters the corridor later: stop short of where it enters unless we pass first
                    t = times[t0]
                    if gap < v * t + 0.5 * cfg.accel_max * t * t + 6.0:   # we could be there by then
                        out.append((gap, 0.0, f"{kind}-crossing"))
        return out

    def _traffic_future(self, w, rows: np.ndarray, times: np.ndarray) -> np.ndarray:
        """Poses ``[n, T, 3]`` of traffic vehicles ``rows`` at ``times``, along their routes at their
        current speed (stopped vehicles stay put)."""
        tr, L = w.traffic, w.lanes
        n, T = len(rows), len(times)
        lane = np.repeat(tr.lane[rows], T)
        s = np.repeat(tr.s[rows], T) + np.outer(tr.v[rows], times).reshape(-1)
        routes = [tr.routes[r] for r in rows]
        step = np.zeros(n * T, np.int64)
        for _ in range(3):
            over = s > L.length[lane]
            if not over.any():
                break
            for k in np.nonzero(over)[0]:
                ln = int(lane[k])
                if L.closed[ln]:
                    s[k] -= L.length[ln]
                    continue
                r = routes[k // T]
                if step[k] < len(r):
                    s[k] -= L.length[ln]
                    lane[k] = r[step[k]]
                    step[k] += 1
                else:
                    s[k] = L.length[ln]
        xy, h = L.pose(lane, s)
        out = np.empty((n, T, 3))
        out[..., :2] = xy.reshape(n, T, 2)
        out[..., 2] = h.reshape(n, T)
        return out

    # ------------------------------------------------------------------ intersections and crosswalks
    def _rules(self, w, s0: float, v: float, dt: float) -> list[tuple[float, float, str]]:
        if not w.is_urban:
            return []
        cfg, info, L = self.cfg, w.lane_info, w.lanes
        out = []
        cur = self.route[0]
        busy = w.pedestrians.crosswalk_busy(len(w.geometry.crosswalks)) if w.pedestrians is not None \
            else np.zeros(len(w.geometry.crosswalks), bool)
        # busy crosswalks ahead on the route (not once on them)
        base = -s0
        front = w.ego_params.length_m / 2
        for k, ln in enumerate(self.route[:3]):
            for cw, a, b in info[ln].crosswalks or []:
                if busy[cw]:
                    d_front = base + a
                    d_back = base + b
                    if d_back > -front and d_front > front - 0.3:
                        out.append((d_front + cfg.min_gap_m - cfg.stop_margin_m, 0.0, "crosswalk"))
            base += L.length[ln]
            if base > 60:
                break
        # the stop line before the next connector
        if info[cur].kind == "road" and len(self.route) > 1 and info[self.route[1]].kind == "connector":
            con = self.route[1]
            to_end = L.length[cur] - s0
            to_line = to_end - info[cur].stop_back_m
            if self.committed != con:
                decide = to_line - front < max(v * v / (2 * cfg.decel_comfort) + 6.0, 8.0)
                if decide and self._may_enter(w, con, busy):
                    self.committed = con
                else:
                    out.append((to_line + cfg.min_gap_m - cfg.stop_margin_m, 0.0, "stop-line"))
                    if v < 0.3 and to_line - front < 3.0:
                        self.waited += dt
            else:
                # committed but still able to stop comfortably: re-check the paths are free
                if to_line - front > v * v / (2 * cfg.decel_comfort) + 1.0 and not self._may_enter(w, con, busy):
                    self.committed = -1
                    out.append((to_line + cfg.min_gap_m - cfg.stop_margin_m, 0.0, "stop-line"))
        else:
            if info[cur].kind == "connector":
                self.waited = 0.0
        return out

    def _may_enter(self, w, con: int, busy: np.ndarray) -> bool:
        tr, info, L = w.traffic, w.lane_info, w.lanes
        conflicts = w.geometry.conflicts[con]
        taken = set(r for r in tr.reserved if r >= 0)
        on_con = tr.is_connector[tr.lane] if len(tr) else np.zeros(0, bool)
        taken |= set(int(x) for x in tr.lane[on_con])
        for k in range(len(tr)):
            pv = tr.prev[k]
            if pv >= 0 and tr.is_connector[pv] and tr.s[k] < tr.length[k] + 1.0:
                taken.add(int(pv))
        if any(c in taken for c in conflicts):
            self.block = "conflict-taken"
            return False
        patient = self.waited > self.cfg.max_wait_s
        if not patient and len(tr):
            prio = info[con].priority
            for k in range(len(tr)):
                r = tr.routes[k]
                if not r or r[0] not in conflicts or tr.is_connector[tr.lane[k]]:
                    continue
                if info[r[0]].priority <= prio:
                    continue
                to_line = L.length[tr.lane[k]] - tr.s[k] - tr.length[k] / 2
                if to_line / max(tr.v[k], 0.5) < self.cfg.yield_time_s:
                    self.block = "priority"
                    return False
        exit_lane = info[con].successors[0]
        for cw, a, b in info[exit_lane].crosswalks or []:
            if busy[cw]:
                self.block = "exit-crosswalk"
                return False
        on_exit = np.nonzero(tr.lane == exit_lane)[0] if len(tr) else []
        if len(on_exit):
            first = on_exit[np.argmin(tr.s[on_exit])]
            if tr.s[first] - tr.length[first] / 2 < w.ego_params.length_m + 3.0:
                self.block = "exit-full"
                return False
        self.block = ""
        return True

    # ------------------------------------------------------------------ highway lane changes
    def _lane_change(self, w, s0: float) -> None:
        if self.lc_cooldown > 0 or self.lc_timer > 0:
            return
        tr, info, L = w.traffic, w.lane_info, w.lanes
        cur = self.route[0]
        li = info[cur]
        if li.left < 0 and li.right < 0:
            return
        e = w.ego
        own = self._lane_gaps(w, cur, s0)
        if own[0] > 35.0 or own[1] > 0.92 * w.config.speed_limit:
            return
        for target in (li.left, li.right):
            if target < 0:
                continue
            s_t = float(L.transfer(np.array([cur]), np.array([s0]), np.array([target]))[0])
            ahead, v_ahead, behind, v_behind = self._lane_gaps(w, target, s_t)
            if ahead > own[0] + 10.0 and behind > 8.0 + max(v_behind - e.speed, 0.0) * 3.0 + e.speed * 0.5:
                self.route = [int(target)]
                self.lc_timer = 3.0
                self.lc_cooldown = 8.0
                return

    def _lane_gaps(self, w, lane: int, s: float) -> tuple[float, float, float, float]:
        """Gap ahead, its vehicle's speed, gap behind, its speed, on ``lane`` around ``s``
        (lane changers count in both lanes)."""
        tr, L = w.traffic, w.lanes
        half = w.ego_params.length_m / 2
        ahead, v_a, behind, v_b = np.inf, np.inf, np.inf, 0.0
        if not len(tr):
            return ahead, v_a, behind, v_b
        Ln = L.length[lane]
        xy, h = L.pose(np.array([lane]), np.array([s]))
        d = tr.xy - xy[0]
        lat = -d[:, 0] * np.sin(h[0]) + d[:, 1] * np.cos(h[0])
        same = (tr.lane == lane) | (np.abs(lat) < 2.0)
        for k in np.nonzero(same)[0]:
            if tr.lane[k] == lane:
                ds = (tr.s[k] - s + Ln / 2) % Ln - Ln / 2 if L.closed[lane] else tr.s[k] - s
            else:
                ds = d[k, 0] * np.cos(h[0]) + d[k, 1] * np.sin(h[0])
            g = abs(ds) - half - tr.length[k] / 2
            if ds >= 0 and g < ahead:
                ahead, v_a = g, tr.v[k]
            elif ds < 0 and g < behind:
                behind, v_b = g, tr.v[k]
        return ahead, v_a, behind, v_b

"""Traffic vehicles: lane-following IDM drivers on the compiled lane graph.

Each vehicle lives on a lane at an arc length ``s`` (a Frenet state), so its position costs one
vectorised lookup and it never searches for its lane. Longitudinal control is the Intelligent
Driver Model (highway-env's ``IDMVehicle`` law, with urban parameters) against the nearest of:
the vehicle ahead along its route, a stop line it may not pass yet, an occupied zebra crossing,
or anything standing in its corridor (the ego, a pedestrian crossing mid-block).

Right of way at intersections is a reservation: a vehicle may enter a connector (a path
through an intersection box) only when it is first in its lane, no conflicting connector is
reserved or occupied, no vehicle with higher priority is about to enter a conflicting one, its
exit crosswalk is clear and its exit lane has room. At a signalised intersection it also needs
its light (:func:`~ocdrive_env.world.signals.held_by_light`: not red, not a yellow it can still
stop for), and it yields only to vehicles whose light lets them go; a vehicle that reserved its
path before the light changed goes on. A vehicle that stood waiting at its stop line on green
(a left-turner waiting for a gap in the oncoming traffic and for the crossing pedestrians) takes
its turn on the yellow or the all-red after it (:meth:`Traffic.clearing`), as real drivers
waiting in the box clear it at the end of the green: the yellow stops the oncoming traffic, so
every waiting turner gets through once a cycle. highway-env's ``RegulatedRoad`` instead
deep-copies vehicles to predict pairwise conflicts every tick; reservations are O(vehicles) and
cannot deadlock, because a reservation is only taken when the whole path is free.

On the highway (loop lanes with left/right neighbours) vehicles change lanes with a MOBIL-like
rule: a slower leader, a bigger gap next door, and a safe gap behind.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .crossings import CrosswalkBands
from .lanes import LaneInfo, LaneTable
from .leaders import corridor, csr, fronts, lane_rows
from .scene import VEHICLE, AgentArrays
from .signals import GREEN, RED, YELLOW
from .traffic_drive import advance, desired_speeds, green_wait, light_holds

CAR_COLORS = np.array([
    [200, 30, 30], [30, 60, 170], [230, 230, 230], [25, 25, 25], [150, 150, 155], [200, 170, 20],
    [20, 120, 60], [120, 20, 30], [90, 140, 200], [240, 120, 20], [100, 80, 60], [180, 180, 190],
], dtype=np.uint8)


@dataclass(frozen=True)
class DriverParams:
    """IDM parameters (the law of highway-env's ``IDMVehicle``; urban values)."""

    accel_max: float = 2.0          # m/s^2
    decel_comfort: float = 3.0      # m/s^2
    decel_max: float = 8.0          # m/s^2, emergency
    min_gap_m: float = 2.5          # jam distance
    time_headway_s: float = 1.2
    delta: float = 4.0
    lookahead_m: float = 45.0
    turn_speed_factor: float = 0.65  # on turning connectors
    yield_time_s: float = 4.0        # a lower-priority vehicle waits for one this close (time)
    max_wait_s: float = 8.0          # after waiting this long at a stop line, go when paths are free
    lane_change_duration_s: float = 2.5
    clear_after_s: float = 1.0       # waited this long at its line on green: it may still go on the yellow
    clear_window_s: float = 5.0      # ... or the all-red, up to this long after the green (yellow + all-red)
    at_line_m: float = 4.0           # front this close to the stop line: waiting at it (IDM stops min_gap_m before)


def params_for_lights(timing, params: DriverParams = DriverParams()) -> DriverParams:
    """``params`` with ``clear_window_s`` set to the yellow plus the all-red of ``timing`` (a
    :class:`~ocdrive_env.world.signals.SignalTiming`)."""
    return replace(params, clear_window_s=float(timing.yellow_s + timing.all_red_s))


def vehicle_dims(rng: np.random.Generator) -> tuple[float, float, float]:
    """Length, width and height (m) of a new vehicle: 80 % cars, 15 % vans, 5 % trucks."""
    kind = rng.random()
    if kind < 0.8:
        return rng.uniform(4.0, 4.8), rng.uniform(1.7, 1.9), rng.uniform(1.4, 1.6)
    if kind < 0.95:
        return rng.uniform(5.0, 5.6), rng.uniform(1.9, 2.1), rng.uniform(1.9, 2.3)
    return rng.uniform(7.0, 9.0), rng.uniform(2.3, 2.5), rng.uniform(2.8, 3.3)


def idm(v: np.ndarray, v0: np.ndarray, gap: np.ndarray, dv: np.ndarray, p: DriverParams) -> np.ndarray:
    """IDM acceleration. ``gap`` bumper to bumper (inf when free), ``dv`` = own speed - leader speed."""
    v0 = np.maximum(v0, 0.1)
    s_star = p.min_gap_m + np.maximum(0.0, v * p.time_headway_s + v * dv / (2 * np.sqrt(p.accel_max * p.decel_comfort)))
    free = 1 - (v / v0) ** p.delta
    inter = np.where(np.isfinite(gap), (s_star / np.maximum(gap, 0.05)) ** 2, 0.0)
    return np.clip(p.accel_max * (free - inter), -p.decel_max, p.accel_max)


class Traffic:
    """All traffic vehicles of a scene (structure of arrays; rows are vehicles)."""

    def __init__(self, lanes: LaneTable, info: list[LaneInfo], conflicts: list[set[int]] | None,
                 rng: np.random.Generator, speed_limit: float, params: DriverParams = DriverParams()) -> None:
        self.lanes, self.info, self.rng, self.p = lanes, info, rng, params
        self.conflicts = conflicts or [set() for _ in info]
        self.speed_limit = float(speed_limit)
        self.ids = np.zeros(0, np.int64)
        self.lane = np.zeros(0, np.int64)
        self.s = np.zeros(0)
        self.v = np.zeros(0)
        self.v0 = np.zeros(0)
        self.length = np.zeros(0)
        self.width = np.zeros(0)
        self.height = np.zeros(0)
        self.color = np.zeros((0, 3), np.uint8)
        self.lat = np.zeros(0)        # lateral offset during a lane change, decays to 0
        self.stopped_for = np.zeros(0)  # seconds at standstill
        self.routes: list[list[int]] = []   # upcoming lanes, route[0] is the next one
        self.reserved: list[int] = []       # connector reserved, or -1
        self.prev: list[int] = []           # lane before the current one
        self.lc_timer = np.zeros(0)
        self.held_stopped = np.zeros(0)  # seconds standing still while holding a reservation not yet entered
        self.waited_go = np.zeros(0)     # seconds at standstill that no light explains (patience)
        self.held = np.zeros(0, bool)    # held by its light at the last tick
        self.waited_green = np.zeros(0)  # seconds standing at its stop line while its light was green
        self.since_green = np.zeros(0)   # seconds since its light was last green
        self._lane_light: np.ndarray | None = None
        self.xy = np.zeros((0, 2))
        self.heading = np.zeros(0)
        self.accel = np.zeros(0)
        self.is_connector = np.array([li.kind == "connector" for li in info])
        self.is_turn = np.array([li.turn != "straight" for li in info])
        self.road_lanes = np.array([li.index for li in info if li.kind != "connector"])
        self.stop_back = np.array([li.stop_back_m for li in info])
        self.bands = CrosswalkBands(lanes, info)
        self._band_busy: np.ndarray | None = None
        self._band_lane = [li.index for li in info for _ in li.crosswalks or []]
        self._band_span = [(float(a), float(b)) for li in info for _, a, b in li.crosswalks or []]
        self._band_cw = np.array([cw for li in info for cw, _, _ in li.crosswalks or []], np.int64)
        self._busy_on: dict[int, list[tuple[float, float]]] = {}
        self._lane_length = lanes.length.tolist()
        self._is_con = self.is_connector.tolist()
        self._stop_back = self.stop_back.tolist()
        # connectors leaving the same approach lane share their first metres
        self.siblings: list[list[int]] = [[] for _ in info]
        for li in info:
            cons = [c for c in li.successors if info[c].kind == "connector"]
            for c in cons:
                self.siblings[c] = [o for o in cons if o != c]
        self._sib_ptr, self._sib_flat = csr(self.siblings)
        self._lane_length_arr = np.asarray(lanes.length, np.float64)
        self._left = np.array([li.left for li in info], np.int64)
        self._right = np.array([li.right for li in info], np.int64)
        self._lane_csr: tuple = (None, None, None)  # (by_lane dict, its CSR ptr, flat) of the last _by_lane

    def __len__(self) -> int:
        return len(self.ids)

    # ------------------------------------------------------------------ population
    def _extend_route(self, k: int) -> None:
        r = self.routes[k]
        last = r[-1] if r else int(self.lane[k])
        while len(r) < 3:
            succ = self.info[last].successors
            if not succ:
                break
            last = int(succ[self.rng.integers(len(succ))]) if len(succ) > 1 else int(succ[0])
            r.append(last)

    def add(self, vid: int, lane: int, s: float, v: float | None = None) -> None:
        """Place a new vehicle (random size and colour) at ``s`` on ``lane``."""
        rng = self.rng
        L, W, H = vehicle_dims(rng)
        v0 = self.speed_limit * rng.uniform(0.8, 1.0)
        self.ids = np.append(self.ids, vid)
        self.lane = np.append(self.lane, lane)
        self.s = np.append(self.s, s)
        self.v = np.append(self.v, v0 * 0.8 if v is None else v)
        self.v0 = np.append(self.v0, v0)
        self.length = np.append(self.length, L)
        self.width = np.append(self.width, W)
        self.height = np.append(self.height, H)
        self.color = np.vstack([self.color, CAR_COLORS[rng.integers(len(CAR_COLORS))]])
        self.lat = np.append(self.lat, 0.0)
        self.stopped_for = np.append(self.stopped_for, 0.0)
        self.lc_timer = np.append(self.lc_timer, rng.uniform(0, 2))
        self.held_stopped = np.append(self.held_stopped, 0.0)
        self.waited_go = np.append(self.waited_go, 0.0)
        self.held = np.append(self.held, False)
        self.waited_green = np.append(self.waited_green, 0.0)
        self.since_green = np.append(self.since_green, 0.0)
        self.accel = np.append(self.accel, 0.0)
        self.routes.append([])
        self.reserved.append(-1)
        self.prev.append(-1)
        self._extend_route(len(self.ids) - 1)
        self._update_pose()

    def remove(self, rows: np.ndarray) -> None:
        """Despawn the vehicles at ``rows``."""
        keep = np.ones(len(self.ids), bool)
        keep[np.asarray(rows, dtype=np.int64)] = False
        for name in ("ids", "lane", "s", "v", "v0", "length", "width", "height", "color", "lat",
                     "stopped_for", "lc_timer", "held_stopped", "waited_go", "held", "waited_green", "since_green", "accel",
                     "xy",
                     "heading"):
            setattr(self, name, getattr(self, name)[keep])
        self.routes = [r for r, k in zip(self.routes, keep) if k]
        self.reserved = [r for r, k in zip(self.reserved, keep) if k]
        self.prev = [r for r, k in zip(self.prev, keep) if k]

    def free_spot(self, lane: int, s: float, clearance: float = 12.0) -> bool:
        """Whether no vehicle (on any lane, lane-changers included) is within ``clearance`` metres."""
        if len(self.ids) == 0:
            return True
        xy, _ = self.lanes.pose(np.array([lane]), np.array([s]))
        return not bool(np.any(np.hypot(self.xy[:, 0] - xy[0, 0], self.xy[:, 1] - xy[0, 1]) < clearance))

    def _update_pose(self) -> None:
        if len(self.ids) == 0:
            self.xy = np.zeros((0, 2))
            self.heading = np.zeros(0)
            return
        self.xy, self.heading = self.lanes.pose(self.lane, self.s, self.lat)

    def arrays(self, copy: bool = True) -> AgentArrays:
        """The vehicles as agents; with ``copy=False`` the rows share the traffic's own arrays
        (for a caller that copies them anyway, as :meth:`AgentArrays.concat` with ``views``)."""
        c = np.ndarray.copy if copy else np.asarray
        return AgentArrays(ids=c(self.ids), kind=np.full(len(self.ids), VEHICLE, np.int64), xy=c(self.xy),
                           heading=c(self.heading), length=c(self.length), width=c(self.width),
                           height=c(self.height), color=c(self.color), speed=c(self.v))

    # ------------------------------------------------------------------ one tick
    def step(self, dt: float, obstacles_xy: np.ndarray, obstacles_radius: np.ndarray,
             crosswalk_busy: np.ndarray, ego_xy: np.ndarray | None, ego_claim: frozenset[int] = frozenset(),
             ego_pose: tuple[float, float, float] | None = None, lane_light: np.ndarray | None = None,
             band_busy: np.ndarray | None = None) -> None:
        """Advance every vehicle by ``dt`` seconds.

        Args:
            obstacles_xy: ``float[M, 2]`` things to stop for when in a vehicle's corridor (the ego,
                pedestrians on the road). obstacles_radius: ``float[M]`` their half size.
            crosswalk_busy: ``bool[C]`` crosswalks with a pedestrian on them.
            ego_xy: the ego position: no vehicle enters an intersection path that passes near it
                (urban), or None.
            ego_claim: connectors the ego is on or is committed to (too close to stop): treated as
                reserved, so no vehicle enters a path that conflicts with them.
            ego_pose: ``(x, y, heading)`` of the ego; no vehicle changes lanes into the ego's flank.
            lane_light: ``int8[n_lanes]`` the light governing each lane
                (:mod:`~ocdrive_env.world.signals` states, -1 where none), or None (no lights).
            band_busy: ``bool[B]`` per lane stretch of a crosswalk (:attr:`bands`), whether a
                pedestrian is in it or about to be; when given, a vehicle waits only for its own
                lane's stretch instead of the whole ``crosswalk_busy`` crosswalk.
        """
        n = len(self.ids)
        if n == 0:
            return
        self._lane_light = lane_light
        self.held = self.held_by_light(lane_light)
        self._band_busy = band_busy
        by_lane = self._by_lane()
        reserved = set(r for r in self.reserved if r >= 0) | self._occupied() | set(ego_claim)
        gap, lead_v, approaching = self._fronts(by_lane, crosswalk_busy)
        if len(obstacles_xy):
            gap, lead_v = self._corridor(gap, lead_v, obstacles_xy, obstacles_radius)
        self._reserve(approaching, reserved, crosswalk_busy, by_lane, ego_xy)
        self._drive(dt, gap, lead_v)
        self._lane_transitions()
        self._lane_changes(dt, by_lane, ego_pose)
        self._update_pose()

    def to_stop_line(self) -> np.ndarray:
        """``float[n]`` metres from each vehicle's front bumper to the stop line at the end of
        its lane (meaningful on road lanes that end at an intersection)."""
        L = self.lanes.length
        return L[self.lane] - self.s - self.length / 2 - self.stop_back[self.lane]

    def held_by_light(self, lane_light: np.ndarray | None) -> np.ndarray:
        """``bool[n]``: vehicles their light holds at the stop line now (none when
        ``lane_light`` is None); a vehicle holding a reservation is not held, nor, on yellow, one
        that waited at its line on green (:meth:`clearing`)."""
        if lane_light is None or len(self.ids) == 0:
            return np.zeros(len(self.ids), bool)
        p = self.p
        held = light_holds(lane_light, self.lane, self.v, self.s, self.length, self.lanes.length, self.stop_back,
                           float(p.decel_comfort), self.waited_green, self.since_green, RED, YELLOW,
                           float(p.clear_after_s), float(p.clear_window_s))
        if held.any():
            held &= np.asarray(self.reserved) != self._next_lanes()
        return held

    def _next_lanes(self) -> np.ndarray:
        """``int64[n]``: the next lane of each vehicle's route (-1 where it has none)."""
        return np.array([r[0] if r else -1 for r in self.routes], np.int64)

    def clearing(self, light: np.ndarray) -> np.ndarray:
        """``bool[n]``: vehicles that may still take their turn now, on the yellow or the
        all-red after it (within ``clear_window_s`` of the end of the green): each waited at
        least ``clear_after_s`` at its stop line while the light (``light``, ``int[n]`` per
        vehicle) was green (it was in the box, as far as the lights go)."""
        light = np.asarray(light)
        return (((light == YELLOW) | (light == RED)) & (self.waited_green >= self.p.clear_after_s)
                & (self.since_green < self.p.clear_window_s))

    def _by_lane(self) -> dict[int, list[int]]:
        """Vehicles on each lane, sorted by s; half-way through a lane change, a body still
        blocks the lane it left. Its CSR (:func:`~ocdrive_env.world.leaders.lane_rows`) is kept
        for :meth:`_fronts`."""
        by_lane: dict[int, list[int]] = {}
        lanes, lat = self.lane.tolist(), self.lat.tolist()
        order = np.argsort(self.s, kind="stable")
        self._lane_csr = (by_lane, *lane_rows(order, self.lane, self.lat, self._left, self._right,
                                                   len(self._lane_length)))
        for k in order.tolist():
            by_lane.setdefault(lanes[k], []).append(k)
            if abs(lat[k]) > 0.6:
                li = self.info[lanes[k]]
                origin = li.left if lat[k] > 0 else li.right
                if origin >= 0:
                    by_lane.setdefault(origin, []).append(k)
        return by_lane

    def _occupied(self) -> set[int]:
        """Connectors with a vehicle on them (one that just left a connector still has its tail
        in the box)."""
        occupied = set(self.lane[self.is_connector[self.lane]].tolist())
        prev = np.asarray(self.prev, np.int64)
        tail = (prev >= 0) & (self.s < self.length + 1.0)
        tail[tail] = self.is_connector[prev[tail]]
        occupied.update(prev[tail].tolist())
        return occupied

    def taken_connectors(self) -> set[int]:
        """Connectors reserved or occupied by traffic (a vehicle just out of one still has its tail
        in the box): what the ego must not enter across (the expert, and what holds the ego)."""
        return {int(r) for r in self.reserved if r >= 0} | {int(c) for c in self._occupied()}

    def _busy_stretches(self, crosswalk_busy: np.ndarray) -> dict[int, list[tuple[float, float]]]:
        """Per lane, the ``(s_start, s_end)`` of its crosswalk stretches busy this tick (lanes
        without one left out): its own band when :attr:`_band_busy` is given, else the whole
        crosswalk of ``crosswalk_busy``."""
        if self._band_busy is not None:
            busy = self._band_busy
        elif len(self._band_cw):
            busy = np.asarray(crosswalk_busy, bool)[self._band_cw]
        else:
            return {}
        out: dict[int, list[tuple[float, float]]] = {}
        for b in np.nonzero(busy)[0].tolist():
            out.setdefault(self._band_lane[b], []).append(self._band_span[b])
        return out

    def _fronts(self, by_lane: dict[int, list[int]], crosswalk_busy: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, list[tuple[int, int, float]]]:
        """Per vehicle, the gap (bumper to bumper, ``float[n]``, inf when free) to and the speed
        (``float[n]``) of what it follows: the nearest of its leader along the route (the first
        vehicle ahead on its lane, then along its route, within ``lookahead_m``; vehicles still
        in the shared first metres of a sibling connector count), the stop line before a
        connector not yet reserved (the vehicle is then in the returned ``approaching`` list of
        ``(vehicle, connector, time to stop line)``, by vehicle) and a busy crosswalk stretch
        ahead. One compiled pass: :func:`~ocdrive_env.world.leaders.fronts`."""
        busy_on = self._busy_on = self._busy_stretches(crosswalk_busy)
        n_lanes = len(self._lane_length)
        if self._lane_csr[0] is by_lane:   # made with it by _by_lane (not modified since)
            veh_ptr, veh_flat = self._lane_csr[1:]
        else:
            veh_ptr, veh_flat = csr(list(by_lane.values()), n_lanes, list(by_lane))
        route_ptr, route_flat = csr(self.routes)
        bkeys = sorted(busy_on)
        busy_ptr = np.zeros(n_lanes + 1, np.int64)
        for ln in bkeys:
            busy_ptr[ln + 1] = len(busy_on[ln])
        np.cumsum(busy_ptr, out=busy_ptr)
        spans = np.array([ab for ln in bkeys for ab in busy_on[ln]], np.float64).reshape(-1, 2)
        gap, lead_v, ak, ac, at = fronts(
            self.lane, self.s, self.length / 2, self.v, route_ptr, route_flat, veh_ptr, veh_flat,
            self._sib_ptr, self._sib_flat, busy_ptr, spans[:, 0].copy(), spans[:, 1].copy(),
            self._lane_length_arr, self.is_connector, np.array(self.reserved, np.int64),
            self.stop_back, float(self.p.lookahead_m))
        return gap, lead_v, list(zip(ak.tolist(), ac.tolist(), at.tolist()))

    def _leader(self, k: int, lane_k: int, route: list[int], by_lane: dict[int, list[int]],
                values: tuple[list[float], list[float], list[float]], entering: dict[int, list[int]]
                ) -> tuple[float, float] | None:
        """The rule that :func:`~ocdrive_env.world.leaders.fronts` compiles (kept as its
        reference, for the tests): gap to and speed of the first vehicle ahead of ``k`` along its lane ``lane_k``, then
        its ``route``, within ``lookahead_m``; vehicles just entering a sibling connector count.
        ``values``: ``(s, half length, v)`` per vehicle, as lists. ``entering``: per connector,
        the vehicles still in the shared first metres of its siblings (filled as needed)."""
        L, sib = self._lane_length, self.siblings
        s, half, v = values
        ks = by_lane[lane_k]
        pos = ks.index(k)
        dist_base = -s[k]
        s_k = s[k]
        for depth, ln in enumerate([lane_k] + route):
            if dist_base > self.p.lookahead_m:
                break
            cand = ks[pos + 1:] if depth == 0 else by_lane.get(ln, [])
            if sib[ln]:   # on or before a connector: a sibling's vehicle still in the shared metres
                if ln not in entering:
                    entering[ln] = [j for o in sib[ln] for j in by_lane.get(o, ()) if s[j] < 2 * half[j] + 8.0]
                cand = cand + ([j for j in entering[ln] if s_k < s[j]] if depth == 0 else entering[ln])
            if cand:
                j = min(cand, key=s.__getitem__) if sib[ln] else cand[0]
                return dist_base + s[j] - half[k] - half[j], v[j]
            dist_base += L[ln]
        return None

    def _corridor(self, gap: np.ndarray, lead_v: np.ndarray, obstacles_xy: np.ndarray,
                  obstacles_radius: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``gap``, ``lead_v`` lowered for obstacles (the ego, jaywalkers) standing in a
        vehicle's corridor ahead (:func:`~ocdrive_env.world.leaders.corridor`)."""
        return corridor(gap, lead_v, self.xy, np.cos(self.heading), np.sin(self.heading), self.length,
                        self.width, np.asarray(obstacles_xy, np.float64),
                        np.asarray(obstacles_radius, np.float64), float(self.p.lookahead_m))

    def _reserve(self, approaching: list[tuple[int, int, float]], reserved: set[int], crosswalk_busy: np.ndarray,
                 by_lane: dict[int, list[int]], ego_xy: np.ndarray | None) -> None:
        """Intersection reservations, first come first served within a tick: a vehicle first in
        its lane and close enough to decide reserves its connector when it may enter."""
        p = self.p
        for k, con, ttl in sorted(approaching, key=lambda a: a[2]):
            if int(self.lane[k]) not in by_lane or by_lane[int(self.lane[k])][-1] != k:
                continue
            if ttl * max(self.v[k], 0.5) > max(self.v[k] ** 2 / (2 * p.decel_comfort) + 6.0, 8.0):
                continue  # not close enough to decide yet
            if self.held[k]:
                continue  # red, or a yellow it can still stop for
            if self._may_enter(k, con, reserved, approaching, crosswalk_busy, by_lane, ego_xy):
                self.reserved[k] = con
                self.held_stopped[k] = 0.0
                reserved.add(con)

    def _drive(self, dt: float, gap: np.ndarray, lead_v: np.ndarray) -> None:
        """Speeds and positions by the IDM (slower on and before turns); a vehicle that reserved
        a path but then had to stop before it (someone stepped onto the zebra) gives the path
        back after a while instead of blocking the intersection."""
        p, L = self.p, self.lanes.length
        v0 = desired_speeds(self.v0, self.lane, self.s, self._next_lanes(), L, self.is_turn,
                            float(p.turn_speed_factor))
        a = idm(self.v, v0, gap, self.v - lead_v, p)
        self.accel = a
        self.v, self.s, self.stopped_for, self.waited_go, give_back = advance(
            self.v, self.s, a, float(dt), self.stopped_for, self.waited_go, self.held,
            np.asarray(self.reserved, np.int64), self.lane, self.held_stopped)
        if self._lane_light is not None:
            # seconds at the stop line, stopped, on green (kept through the clearing window after
            # the green, reset after it, on a connector, and when not waiting at the line on green)
            self.since_green, self.waited_green = green_wait(
                self._lane_light, self.lane, self.v, self.s, self.length, L, self.stop_back, self.is_connector,
                self.since_green, self.waited_green, float(dt), GREEN, float(p.at_line_m), float(p.clear_window_s))
        for k in np.nonzero(give_back)[0].tolist():
            self.reserved[k] = -1
        self.lat = self.lat * np.exp(-dt / (p.lane_change_duration_s / 4))

    def _lane_transitions(self) -> None:
        """Vehicles past the end of their lane move on to the next lane of their route (a
        reservation ends once its connector is left)."""
        L = self.lanes.length
        for k in np.nonzero(self.s >= L[self.lane])[0]:
            while self.s[k] >= L[self.lane[k]]:
                self.s[k] -= L[self.lane[k]]
                old = int(self.lane[k])
                if self.lanes.closed[old]:
                    continue
                nxt = self.routes[k].pop(0) if self.routes[k] else old
                self.prev[k] = old
                self.lane[k] = nxt
                if self.reserved[k] != nxt and self.is_connector[old]:
                    self.reserved[k] = -1
                self._extend_route(k)
        res, prev = np.asarray(self.reserved, np.int64), np.asarray(self.prev, np.int64)
        left = (res >= 0) & (self.lane != res) & (prev == res)   # left the connector it reserved
        left[left] = self.is_connector[prev[left]]
        for k in np.nonzero(left)[0].tolist():
            self.reserved[k] = -1

    def _may_enter(self, k, con, reserved, approaching, crosswalk_busy, by_lane, ego_xy) -> bool:
        if any(c in reserved for c in self.conflicts[con]):
            return False
        prio = self.info[con].priority
        # a vehicle that has waited long at the line (not counting red lights) stops yielding to
        # approaching traffic (it still needs every conflicting path free): no one starves on a
        # minor road; a vehicle held by its light is not yielded to
        patient = self.waited_go[k] > self.p.max_wait_s
        for j, cj, ttl in ([] if patient else approaching):
            if j != k and cj in self.conflicts[con] and self.info[cj].priority > prio and ttl < self.p.yield_time_s \
                    and not self.held[j] and by_lane[int(self.lane[j])][-1] == j:
                return False
        exit_lane = self.info[con].successors[0]
        if self._busy_on.get(exit_lane):   # a busy stretch of its exit crosswalk
            return False
        on_exit = by_lane.get(exit_lane, [])
        if on_exit and self.s[on_exit[0]] - self.length[on_exit[0]] / 2 < self.length[k] + 3.0:
            return False
        if ego_xy is not None:
            pts = self.lanes.polyline(con)
            if np.min(np.hypot(pts[:, 0] - ego_xy[0], pts[:, 1] - ego_xy[1])) < 3.5:
                return False
            ext_pts = self.lanes.polyline(exit_lane)[:6]
            if np.min(np.hypot(ext_pts[:, 0] - ego_xy[0], ext_pts[:, 1] - ego_xy[1])) < 3.0:
                return False
        return True

    def _lane_changes(self, dt: float, by_lane: dict[int, list[int]], ego_pose=None) -> None:
        """MOBIL-like lane changes on lanes that have neighbours (the highway); the ego counts as a
        vehicle of the lane it is in."""
        self.lc_timer -= dt
        for k in np.nonzero(self.lc_timer <= 0)[0]:
            self.lc_timer[k] = self.rng.uniform(1.0, 3.0)
            li = self.info[int(self.lane[k])]
            if li.left < 0 and li.right < 0:
                continue
            own_gap = self._gap_ahead(k, int(self.lane[k]), self.s[k], by_lane)
            if own_gap > 30 or self.v[k] > 0.95 * self.v0[k]:
                continue
            for target in (li.left, li.right):
                if target < 0:
                    continue
                s_t = float(self.lanes.transfer(np.array([self.lane[k]]), np.array([self.s[k]]), np.array([target]))[0])
                ahead = self._gap_ahead(k, target, s_t, by_lane)
                behind = self._gap_behind(k, target, s_t, by_lane)
                if ahead > own_gap + 8 and behind > 8 + self.v[k] * 1.0 and \
                        not self._ego_blocks(target, s_t, ego_pose):
                    side = 1.0 if target == li.left else -1.0
                    self.lane[k] = target
                    self.s[k] = s_t
                    self.lat[k] = -side * self.info[target].width
                    by_lane.setdefault(target, []).append(int(k))
                    break

    def _ego_blocks(self, lane: int, s: float, ego_pose) -> bool:
        if ego_pose is None:
            return False
        xy, h = self.lanes.pose(np.array([lane]), np.array([s]))
        dx, dy = ego_pose[0] - xy[0, 0], ego_pose[1] - xy[0, 1]
        lon = dx * np.cos(h[0]) + dy * np.sin(h[0])
        lat = -dx * np.sin(h[0]) + dy * np.cos(h[0])
        return bool(abs(lat) < 2.8 and -14.0 < lon < 16.0)

    def _others(self, lane: int, by_lane: dict[int, list[int]], k: int) -> list[int]:
        return [j for j in by_lane.get(lane, []) if j != k]

    def _gap_ahead(self, k: int, lane: int, s: float, by_lane) -> float:
        best = np.inf
        Ln = self.lanes.length[lane]
        for j in self._others(lane, by_lane, k):
            d = (self.s[j] - s) % Ln if self.lanes.closed[lane] else self.s[j] - s
            if 0 <= d < best:
                best = d - (self.length[j] + self.length[k]) / 2
        return best

    def _gap_behind(self, k: int, lane: int, s: float, by_lane) -> float:
        best = np.inf
        Ln = self.lanes.length[lane]
        for j in self._others(lane, by_lane, k):
            d = (s - self.s[j]) % Ln if self.lanes.closed[lane] else s - self.s[j]
            if 0 <= d < best:
                best = d - (self.length[j] + self.length[k]) / 2
        return best

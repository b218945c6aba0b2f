"""The expert at intersections and zebra crossings (urban): when it may enter, when it stops.

At a stop line it enters only when no traffic holds or occupies a conflicting path, no vehicle
with higher priority is about to, the exit crosswalk is clear and the exit lane has room (the
rules the traffic itself obeys); after waiting ``max_wait_s`` it stops yielding to approaching
traffic but still needs every conflicting path free. It stops before a busy crosswalk ahead.
"""

from __future__ import annotations

import numpy as np

from .config import ExpertConfig
from .obstacles import Constraint
from .route import Route

CROSSWALK_LOOKAHEAD_M = 60.0
"""Busy crosswalks are looked for on the route this far ahead."""


class RightOfWay:
    """The expert's right-of-way state: seconds ``waited`` at the current stop line and why the
    last check said no (``block``, for debugging and logs)."""

    def __init__(self, config: ExpertConfig) -> None:
        self.cfg = config
        self.waited = 0.0
        self.block = ""

    def reset(self) -> None:
        self.waited = 0.0

    def rules(self, w, route: Route, s0: float, v: float, dt: float) -> list[Constraint]:
        """Stops before busy crosswalks and before the stop line of a connector the ego may not
        enter yet (commits ``route`` to the connector when it may)."""
        if not w.is_urban:
            return []
        busy = w.pedestrians.crosswalk_busy(len(w.geometry.crosswalks)) if w.pedestrians is not None \
            else np.zeros(len(w.geometry.crosswalks), bool)
        return self._crosswalks(w, route, s0, busy) + self._stop_line(w, route, s0, v, dt, busy)

    def _crosswalks(self, w, route: Route, s0: float, busy: np.ndarray) -> list[Constraint]:
        """Busy crosswalks ahead on the route (not once on them)."""
        cfg, info, L = self.cfg, w.lane_info, w.lanes
        out = []
        base = -s0
        front = w.ego_params.length_m / 2
        for ln in route.lanes[:3]:
            for cw, a, b in info[ln].crosswalks or []:
                if busy[cw]:
                    d_front = base + a
                    d_back = base + b
                    if d_back > -front and d_front > front - 0.3:
                        out.append((d_front + cfg.min_gap_m - cfg.stop_margin_m, 0.0, "crosswalk"))
            base += L.length[ln]
            if base > CROSSWALK_LOOKAHEAD_M:
                break
        return out

    def _stop_line(self, w, route: Route, s0: float, v: float, dt: float, busy: np.ndarray
                   ) -> list[Constraint]:
        """The stop line before the next connector: commit when close enough to decide and
        allowed in; while committed but still able to stop comfortably, re-check the paths."""
        cfg, info, L = self.cfg, w.lane_info, w.lanes
        cur = route.lanes[0]
        if not (info[cur].kind == "road" and len(route.lanes) > 1 and info[route.lanes[1]].kind == "connector"):
            if info[cur].kind == "connector":
                self.waited = 0.0
            return []
        out = []
        front = w.ego_params.length_m / 2
        con = route.lanes[1]
        to_line = L.length[cur] - s0 - info[cur].stop_back_m
        stop = (to_line + cfg.min_gap_m - cfg.stop_margin_m, 0.0, "stop-line")
        if route.committed != con:
            decide = to_line - front < max(v * v / (2 * cfg.decel_comfort) + 6.0, 8.0)
            if decide and self.may_enter(w, con, busy):
                route.committed = con
            else:
                out.append(stop)
                if v < 0.3 and to_line - front < 3.0:
                    self.waited += dt
        elif to_line - front > v * v / (2 * cfg.decel_comfort) + 1.0 and not self.may_enter(w, con, busy):
            route.committed = -1
            out.append(stop)
        return out

    def may_enter(self, w, con: int, busy: np.ndarray) -> bool:
        """Whether the ego may enter connector ``con`` now (sets ``block`` to why not)."""
        tr, info = w.traffic, w.lane_info
        conflicts = w.geometry.conflicts[con]
        taken = _taken_connectors(tr)
        if any(c in taken for c in conflicts):
            self.block = "conflict-taken"
            return False
        patient = self.waited > self.cfg.max_wait_s
        if not patient and self._priority_traffic_coming(w, con, conflicts):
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

    def _priority_traffic_coming(self, w, con: int, conflicts: set[int]) -> bool:
        """A vehicle about to enter a conflicting connector of higher priority within ``yield_time_s``."""
        tr, info, L = w.traffic, w.lane_info, w.lanes
        if not len(tr):
            return False
        prio = info[con].priority
        for k in range(len(tr)):
            r = tr.routes[k]
            if not r or r[0] not in conflicts or tr.is_connector[tr.lane[k]]:
                continue
            if info[r[0]].priority <= prio:
                continue
            to_line = L.length[tr.lane[k]] - tr.s[k] - tr.length[k] / 2
            if to_line / max(tr.v[k], 0.5) < self.cfg.yield_time_s:
                return True
        return False


def _taken_connectors(tr) -> set[int]:
    """Connectors reserved or occupied by traffic (a vehicle that just left one still has its
    tail in the box)."""
    taken = set(r for r in tr.reserved if r >= 0)
    on_con = tr.is_connector[tr.lane] if len(tr) else np.zeros(0, bool)
    taken |= set(int(x) for x in tr.lane[on_con])
    for k in range(len(tr)):
        pv = tr.prev[k]
        if pv >= 0 and tr.is_connector[pv] and tr.s[k] < tr.length[k] + 1.0:
            taken.add(int(pv))
    return taken

"""The expert's route: the lanes ahead of the car, re-localised every frame, and the path along them.

The route is a list of lanes, the lane under the car first, extended at each intersection with
the connector the world's planned route takes there (:class:`~ocdrive_env.world.route_plan.RoutePlan`,
``world.route_plan``: a seeded random path every driver of the world shares; a bare world without
a plan falls back on the route's own seeded draws). Every frame it advances to the lane under the
car, drops what no longer agrees with the plan (the plan moved on after the car left it), and
re-plans from the nearest lane running the car's way when the car is more than
``replan_distance_m`` off the route (after noise, a crash or a take-over).
"""

from __future__ import annotations

import numpy as np

from ocdrive_env.world.route_plan import project_on_lane
from .config import ExpertConfig

LONG_LANE_POINTS = 160
"""Lanes with more points than this (the highway loop) are searched in a window around the last hit."""
ROUTE_AHEAD_M = 90.0
"""The route is extended until it holds this many metres beyond its first lane."""
PATH_AHEAD_M = 70.0
"""Length of the path the expert looks along."""


class Route:
    """The lanes the expert will drive (``lanes[0]`` under the car) and the connector it is
    committed to at the next intersection (``committed``, -1 if none)."""

    def __init__(self, config: ExpertConfig, seed: int | None = 0) -> None:
        self.cfg = config
        self.reset(seed)

    def reset(self, seed: int | None) -> None:
        """Forget the route; ``seed`` fixes the random choices at intersections."""
        self.rng = np.random.default_rng(seed)
        self.lanes: list[int] = []
        self.committed = -1
        self._hint: dict[int, int] = {}

    def project(self, w, lane: int, xy: np.ndarray) -> tuple[float, float, float]:
        """(s, distance, heading difference) of ``xy`` on ``lane``."""
        L = w.lanes
        o0, o1 = L.point_offset[lane], L.point_offset[lane + 1]
        base = o0
        if o1 - o0 > LONG_LANE_POINTS:
            # a long lane (the highway loop): search a window around the point nearest last time
            hint = self._hint.get(lane)
            if hint is None:
                d = np.hypot(L.points[o0:o1, 0] - xy[0], L.points[o0:o1, 1] - xy[1])
                hint = o0 + int(np.argmin(d))
            lo, hi = max(o0, hint - 40), min(o1, hint + 60)
            base, o1 = lo, hi
        s, dist, heading, k = project_on_lane(L, lane, xy, base, o1)
        if base != o0 and (k == base or k == o1 - 2) and lane in self._hint:
            del self._hint[lane]   # walked off the window (or wrapped round the loop): search it all
            return self.project(w, lane, xy)
        if o1 - o0 > LONG_LANE_POINTS:
            self._hint[lane] = k
        return s, dist, heading

    def extend(self, w, min_m: float = ROUTE_AHEAD_M) -> None:
        """Append the planned successors until the route holds ``min_m`` metres beyond its first lane."""
        L = w.lanes
        total = sum(L.length[ln] for ln in self.lanes[1:])
        while total < min_m:
            last = self.lanes[-1]
            if L.closed[last]:
                break
            nxt = self._next(w, last)
            if nxt < 0:
                break
            self.lanes.append(nxt)
            total += L.length[nxt]

    def _next(self, w, lane: int) -> int:
        """The successor of ``lane`` on the route: the world's plan's choice, or (a bare world
        without a plan) a draw of the route's own rng; -1 when it has none."""
        plan = getattr(w, "route_plan", None)
        if plan is not None:
            return plan.choice(lane)
        succ = w.lane_info[lane].successors
        if not succ:
            return -1
        return int(succ[self.rng.integers(len(succ))]) if len(succ) > 1 else int(succ[0])

    def agree(self, w) -> None:
        """Cut the route after the first lane whose successor on it is no longer the plan's (the
        plan draws afresh once the car has left its route); :meth:`extend` refills it."""
        if getattr(w, "route_plan", None) is None:
            return
        for k in range(len(self.lanes) - 1):
            if self.lanes[k + 1] != w.route_plan.choice(self.lanes[k]):
                del self.lanes[k + 1:]
                return

    def replan(self, w) -> None:
        """A new route from the nearest lane running the car's way."""
        lane, _, _, _ = w.nearest_lane()
        self.lanes = [int(lane)]
        self.committed = -1
        self.extend(w)

    def localise(self, w) -> float:
        """Advance the route to the lane under the car (re-planning when off it); returns s on
        ``lanes[0]``."""
        e = w.ego
        xy = e.xy
        if not self.lanes:
            self.replan(w)
        for _ in range(4):
            s, dist, hd = self.project(w, self.lanes[0], xy)
            ang = abs((hd - e.heading + np.pi) % (2 * np.pi) - np.pi)
            L0 = w.lanes.length[self.lanes[0]]
            if len(self.lanes) > 1 and s >= L0 - 0.05:
                s1, d1, _ = self.project(w, self.lanes[1], xy)
                if d1 <= dist + 0.5:
                    if self.lanes.pop(0) == self.committed:
                        self.committed = -1
                    continue
            if dist > self.cfg.replan_distance_m or ang > np.radians(80):
                self.replan(w)
                continue
            break
        self.agree(w)
        if self.committed >= 0 and self.committed not in self.lanes:
            self.committed = -1
        self.extend(w)
        return s

    def path(self, w, s0: float, length: float = PATH_AHEAD_M) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Points ``[n, 2]`` along the route from the car (at ``s0`` on ``lanes[0]``), their arc
        length ``[n]`` from the car, and the route index ``[n]`` each point belongs to."""
        if w.lanes.closed[self.lanes[0]]:
            return self._loop_path(w, s0, length)
        return self._chain_path(w, s0, length)

    def _loop_path(self, w, s0: float, length: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`path` on a closed lane (the highway loop), wrapping round it."""
        L = w.lanes
        ln = self.lanes[0]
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

    def _chain_path(self, w, s0: float, length: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`path` along a chain of open lanes, starting at the car's own projection."""
        L = w.lanes
        pts, arc, owner = [], [], []
        base = -s0
        for k, ln in enumerate(self.lanes):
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
        xy0, _ = L.pose(np.array([self.lanes[0]]), np.array([min(s0, L.length[self.lanes[0]])]))
        P = np.vstack([xy0, P])
        A = np.concatenate([[0.0], A])
        O = np.concatenate([[0], O])
        keep = np.concatenate([[True], np.diff(A) > 1e-6]) & (A <= length + 2.0)
        return P[keep], A[keep], O[keep]

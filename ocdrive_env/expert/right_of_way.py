"""The expert at intersections and zebra crossings (urban): when it may enter, when it stops.

At a signalised stop line it first obeys the light (:func:`~ocdrive_env.world.signals.held_by_light`,
the rule traffic obeys): it stops on red (reason ``"red-light"``), and on yellow while it can
still stop comfortably (``"yellow-light"``); committed before the light changed, it stops on
yellow if it still can comfortably and on red if it can at ``decel_red_mps2``, else goes on.
Having waited at the line on green for ``clear_after_s`` (a left turn waiting for a gap and for
the crossing pedestrians), it may still take its turn on the yellow (never on red), as traffic
does: the yellow stops the oncoming traffic.
Then, as at every stop line, it enters only when no traffic holds or occupies a conflicting
path, no vehicle with higher priority is about to (vehicles their own light holds do not count:
on green it yields only to the oncoming traffic of its own green), the exit crosswalk is clear
and the exit lane has room (the rules the traffic itself obeys); after waiting ``max_wait_s``
(time before a red or yellow light does not count) it stops yielding to approaching traffic but
still needs every conflicting path free. It stops before a busy crosswalk ahead.

Each constraint names what it stops for (its ``ids``, agent ids of
:meth:`~ocdrive_env.world.sim.World.agents`): a red or yellow light its signal's heads
(:mod:`ocdrive_env.world.signal_heads`), a busy crosswalk the pedestrians in the ego's stretch
of it; a stop line the ego may not cross yet names nothing (a rule, not an object to see).
"""

from __future__ import annotations

import numpy as np

from ocdrive_env.world.pedestrians import CROSS
from ocdrive_env.world.signal_heads import head_table
from ocdrive_env.world.signals import GREEN, NO_LIGHT, RED, YELLOW, held_by_light

from .config import ExpertConfig
from .obstacles import Constraint
from .route import Route

CROSSWALK_LOOKAHEAD_M = 60.0
"""Busy crosswalks are looked for on the route this far ahead."""
RECHECK_MARGIN_M = 0.3
"""Committed but still able to stop this far (plus the comfortable braking distance) before the
line, the expert re-checks its path every frame: a car that pulls away from the line (at green,
when traffic decides at the same instant) still yields to a path taken in the same frame."""


class RightOfWay:
    """The expert's right-of-way state: seconds ``waited`` at the current stop line (``waited_green``:
    of them, standing at the line on green, kept through the yellow) and why the last check said
    no (``block``, for debugging and logs)."""

    def __init__(self, config: ExpertConfig) -> None:
        self.cfg = config
        self.waited = 0.0
        self.waited_green = 0.0
        self.block = ""

    def reset(self) -> None:
        self.waited = 0.0
        self.waited_green = 0.0

    def rules(self, w, route: Route, s0: float, v: float, dt: float) -> list[Constraint]:
        """Stops before busy crosswalks and before the stop line of a connector the ego may not
        enter yet (commits ``route`` to the connector when it may)."""
        if not w.is_urban:
            return []
        bands = w.traffic.bands
        # per lane stretch of each crosswalk (ocdrive_env.world.crossings): the ego waits only
        # for pedestrians in, or stepping into, its own lane
        walkers = w.pedestrians.on_crossings() if w.pedestrians is not None else None
        busy = bands.busy(*walkers) if walkers is not None else np.zeros(len(bands), bool)
        return self._crosswalks(w, route, s0, busy, walkers) + self._stop_line(w, route, s0, v, dt, busy)

    def _crosswalks(self, w, route: Route, s0: float, busy: np.ndarray, walkers) -> list[Constraint]:
        """Busy crosswalks ahead on the route (not once on them); ``walkers``: what
        :meth:`~ocdrive_env.world.pedestrians.Pedestrians.on_crossings` gave (for their ids)."""
        cfg, info, L = self.cfg, w.lane_info, w.lanes
        out = []
        base = -s0
        front = w.ego_params.length_m / 2
        of_lane = w.traffic.bands.of_lane
        for ln in route.lanes[:3]:
            for j, (cw, a, b) in enumerate(info[ln].crosswalks or []):
                if busy[of_lane[ln][j]]:
                    d_front = base + a
                    d_back = base + b
                    if d_back > -front and d_front > front - 0.3:
                        out.append((d_front + cfg.min_gap_m - cfg.stop_margin_m, 0.0, "crosswalk",
                                    _walkers_in(w, of_lane[ln][j], walkers)))
            base += L.length[ln]
            if base > CROSSWALK_LOOKAHEAD_M:
                break
        return out

    def _stop_line(self, w, route: Route, s0: float, v: float, dt: float, busy: np.ndarray
                   ) -> list[Constraint]:
        """The stop line before the next connector: stop for the light; otherwise commit when
        close enough to decide and allowed in; while committed but still able to stop
        comfortably, re-check the paths."""
        cfg, info, L = self.cfg, w.lane_info, w.lanes
        cur = route.lanes[0]
        if not (info[cur].kind == "road" and len(route.lanes) > 1 and info[route.lanes[1]].kind == "connector"):
            if info[cur].kind == "connector":
                self.waited = 0.0
            self.waited_green = 0.0
            return []
        front = w.ego_params.length_m / 2
        con = route.lanes[1]
        to_line = L.length[cur] - s0 - info[cur].stop_back_m
        gap = to_line + cfg.min_gap_m - cfg.stop_margin_m
        self._count_green_wait(w, cur, v, to_line - front, dt)
        light = self.light_hold(w, cur, v, to_line - front, route.committed == con)
        if light:
            route.committed = -1
            self.block = light
            return [(gap, 0.0, light, signal_head_ids(w, cur))]
        stop = (gap, 0.0, "stop-line", ())
        out = []
        if route.committed != con:
            decide = to_line - front < max(v * v / (2 * cfg.decel_comfort) + 6.0, 8.0)
            if decide and self.may_enter(w, con, busy):
                route.committed = con
            else:
                out.append(stop)
                if v < 0.3 and to_line - front < 3.0:
                    self.waited += dt
        elif to_line - front > v * v / (2 * cfg.decel_comfort) + RECHECK_MARGIN_M and not self.may_enter(w, con, busy):
            route.committed = -1
            out.append(stop)
        return out

    def _count_green_wait(self, w, lane: int, v: float, to_front: float, dt: float) -> None:
        """Advance ``waited_green``: seconds stopped at the line of road ``lane`` (front
        ``to_front`` m before it) on green; kept on yellow, reset on red or no light."""
        lane_light = getattr(w, "lane_light", None)
        light = int(lane_light[lane]) if lane_light is not None else NO_LIGHT
        if light == GREEN and v < 0.3 and to_front < 3.0:
            self.waited_green += dt
        elif light != YELLOW:
            self.waited_green = 0.0

    def light_hold(self, w, lane: int, v: float, to_front: float, committed: bool) -> str:
        """``"red-light"`` or ``"yellow-light"`` when the light of road ``lane`` holds the ego
        (front bumper ``to_front`` m before its stop line, at ``v`` m/s; ``committed``: it had
        committed to the intersection), else ``""``."""
        lane_light = getattr(w, "lane_light", None)
        light = int(lane_light[lane]) if lane_light is not None else NO_LIGHT
        if light not in (RED, YELLOW):
            return ""
        if light == YELLOW and self.waited_green >= self.cfg.clear_after_s:
            return ""   # waited at the line through the green: take the turn on the yellow
        # not committed, a car that nosed over the line still waits for green
        d = to_front if committed else max(to_front, 0.0)
        if not held_by_light(light, v, d, self.cfg.decel_comfort):
            return ""
        if light == RED and committed and v * v / (2 * self.cfg.decel_red_mps2) >= to_front:
            return ""   # committed on yellow and cannot stop now: clear the line
        return "red-light" if light == RED else "yellow-light"

    def may_enter(self, w, con: int, busy: np.ndarray) -> bool:
        """Whether the ego may enter connector ``con`` now (sets ``block`` to why not); ``busy``:
        ``bool[B]`` the busy crosswalk stretches (:class:`~ocdrive_env.world.crossings.CrosswalkBands`)."""
        tr, info = w.traffic, w.lane_info
        conflicts = w.geometry.conflicts[con]
        taken = tr.taken_connectors()
        if any(c in taken for c in conflicts):
            self.block = "conflict-taken"
            return False
        patient = self.waited > self.cfg.max_wait_s
        if not patient and self._priority_traffic_coming(w, con, conflicts):
            self.block = "priority"
            return False
        exit_lane = info[con].successors[0]
        for j, (cw, a, b) in enumerate(info[exit_lane].crosswalks or []):
            if busy[tr.bands.of_lane[exit_lane][j]]:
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
        """A vehicle about to enter a conflicting connector of higher priority within
        ``yield_time_s`` that its own light lets go."""
        tr, info, L = w.traffic, w.lane_info, w.lanes
        if not len(tr) or not conflicts:
            return False
        nxt = np.array([r[0] if r else -1 for r in tr.routes])
        cand = np.isin(nxt, list(conflicts)) & ~tr.is_connector[tr.lane]
        if not cand.any():
            return False
        rows = np.nonzero(cand)[0]
        prio = np.array([info[c].priority for c in nxt[rows]])
        rows = rows[prio > info[con].priority]
        if not len(rows):
            return False
        to_line = L.length[tr.lane[rows]] - tr.s[rows] - tr.length[rows] / 2
        coming = to_line / np.maximum(tr.v[rows], 0.5) < self.cfg.yield_time_s
        lane_light = getattr(w, "lane_light", None)
        if lane_light is not None and coming.any():
            coming &= ~tr.held_by_light(lane_light)[rows]
        return bool(coming.any())


def signal_head_ids(w, lane: int) -> tuple[int, ...]:
    """The agent ids of the heads of the signal governing road ``lane`` of world ``w`` (``()``
    when no signal governs it)."""
    signals = getattr(w, "signals", None)
    sig = int(signals.lane_signal[lane]) if signals is not None else -1
    if sig < 0:
        return ()
    tab = head_table(signals)
    return tuple(int(i) for i in tab.agents.ids[tab.signal == sig])


def _walkers_in(w, band: int, walkers) -> tuple[int, ...]:
    """The agent ids of the pedestrians that make crosswalk stretch ``band`` busy (each one's
    :meth:`~ocdrive_env.world.crossings.CrosswalkBands.busy` alone); ``walkers``: the
    ``(xy, heading, speed, crosswalk)`` of the pedestrians on a crossing, or ``None``."""
    if walkers is None:
        return ()
    peds, bands = w.pedestrians, w.traffic.bands
    ids = peds.ids[peds.state == CROSS]
    xy, heading, speed, cw = walkers
    out = []
    for k in np.nonzero(cw == bands.cw[band])[0]:
        if bands.busy(xy[k:k + 1], heading[k:k + 1], speed[k:k + 1], cw[k:k + 1])[band]:
            out.append(int(ids[k]))
    return tuple(out)

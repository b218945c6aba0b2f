"""What the ego does wrong, and what legitimately holds it.

Two questions the closed-loop evaluation asks of the world every frame:

* **Did the ego run a red light?** (:class:`RedLightWatch`) A red light is run on the frame the
  ego's *front bumper* crosses the stop line of a lane whose governing light was :data:`RED` at
  the start of that frame (the state the driver saw when it chose its command). Entering on
  yellow is legal; a car already past the line when the light turns red is not a runner (it
  clears the box). The line is the one of the road lane under the ego while its front is still
  before it (the lane :meth:`~ocdrive_env.world.sim.World.governing_signal` reads), so crossing it
  on the lane's own connector, or cutting a corner, both count.
* **Is the ego legitimately held?** (:func:`ego_held`) The reason it may stand still now, or
  ``""``; one of :data:`HOLD_REASONS`, checked in this order:

  ``"red-light"`` / ``"yellow-light"``
      the light governing the ego (:meth:`~ocdrive_env.world.sim.World.governing_signal`: the
      road lane under it, front not more than 1 m past the stop line) is red / yellow and the
      front is within :data:`LIGHT_HOLD_M` of the stop line;
  ``"pedestrian"``
      a pedestrian on the roadway in the corridor ahead (front bumper to
      :data:`PEDESTRIAN_AHEAD_M` ahead, the ego's half width plus :data:`PEDESTRIAN_LATERAL_M`
      to each side), or a busy crosswalk on the ego's path starting within
      :data:`CROSSWALK_AHEAD_M` of its front (and not yet behind it), or, waiting at a stop line
      (as for ``"yield"``), a busy crosswalk at the start of its exit's road lane;
  ``"queue"``
      a stopped or slow vehicle (below :data:`SLOW_MPS`) within :data:`QUEUE_GAP_M` bumper to
      bumper ahead: along the ego's lane and the lanes it may continue into (every branch), or in
      the straight corridor ahead of the ego as wide as both bodies (a vehicle stopped across its
      path in an intersection);
  ``"yield"``
      the ego waits at a stop line (front within :data:`YIELD_LINE_M` of it, on a road lane that
      ends at an intersection) while a connector conflicting with its exit (the connector the
      episode's route plan chose, or every exit of the lane without a plan) is reserved or
      occupied by traffic, a vehicle with priority is about to enter one (within
      :data:`YIELD_TIME_S` of its stop line, and not held by its own light), or the exit lane
      has no room for the ego (the tail of a vehicle on it within the ego's length plus 3 m of
      its start).

* **Is the ego stuck?** (:class:`StuckClock`) The honest rule of the closed-loop evaluation and
  of the expert benchmark: no progress (:data:`PROGRESS_M` along the road) for ``stuck_s``
  seconds *while nothing holds it* (held time pauses that clock), or for ``hard_stuck_s``
  seconds whatever holds it (a deadlock, or a hold that never ends).

All of it is a few vectorised distance tests on the vehicles and pedestrians near the ego, and a
walk of at most a few lanes: cheap enough for every frame.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from .signals import LIGHT_NAMES, NO_LIGHT, RED, YELLOW

if TYPE_CHECKING:
    from .sim import World

HOLD_REASONS: tuple[str, ...] = ("red-light", "yellow-light", "pedestrian", "queue", "yield")
"""Why the ego may legitimately stand still (:func:`ego_held`), in the order they are checked."""

LIGHT_HOLD_M = 40.0
"""A red or yellow light holds the ego when its front is at most this far before the stop line
(further back, a car standing still is not waiting for the light but for nothing)."""
QUEUE_GAP_M = 12.0
"""A stopped or slow vehicle at most this far ahead, bumper to bumper, holds the ego (a queue)."""
SLOW_MPS = 2.0
"""A vehicle slower than this (m/s) is stopped or slow."""
PEDESTRIAN_AHEAD_M = 12.0
"""A pedestrian on the roadway at most this far ahead of the front bumper, in the corridor, holds
the ego."""
PEDESTRIAN_LATERAL_M = 1.5
"""The pedestrian corridor is the ego's half width plus this to each side (a walker about to
step in front)."""
CROSSWALK_AHEAD_M = 15.0
"""A busy crosswalk on the path whose near edge is at most this far ahead of the front holds the ego."""
YIELD_LINE_M = 6.0
"""Waiting at a stop line: the front at most this far before it (or up to 1 m past it)."""
YIELD_TIME_S = 4.0
"""A vehicle with priority this many seconds (or fewer) from its stop line has the way."""
ARM_M = 12.0
"""The red-light watch looks at a stop line only when the front is this close to its middle (plus
one frame's travel): a wide approach's outer lane is within it."""
CROSSING_LATERAL_M = 1.5
"""A stop line is crossed only by a front bumper within the lane's half width plus this of the
lane's centre (a car on the next lane crosses its own line, not this one)."""


def light_state_name(state: int) -> str:
    """``"green"``, ``"yellow"``, ``"red"``, or ``"none"`` for :data:`NO_LIGHT`."""
    return "none" if state == NO_LIGHT else LIGHT_NAMES[int(state)]


def light_info(w: World, red_light: int = -1) -> dict:
    """The env's ``info`` about lights: ``light_signal`` (the signal governing the ego, or -1),
    ``light_state`` (its state's name, ``"none"`` when no light governs the ego) and ``red_light``
    (the signal whose red the ego ran this frame, or -1)."""
    sig = w.governing_signal()
    state = int(w.signals.states(w.time_s)[sig]) if sig >= 0 else NO_LIGHT
    return {"light_signal": sig, "light_state": light_state_name(state), "red_light": int(red_light)}


# --------------------------------------------------------------------------- the road ahead
def _front(w: World) -> np.ndarray:
    """``float[2]`` the middle of the ego's front bumper."""
    e = w.ego
    return e.xy + w.ego_params.length_m / 2 * np.array([np.cos(e.heading), np.sin(e.heading)])


def ego_lane(w: World) -> tuple[int, float] | None:
    """``(lane, s)`` of the lane under the ego running its way (within 45 degrees), or ``None``."""
    near = w.lanes.nearest(w.ego.xy, w.ego.heading, max_heading_diff=np.radians(45))
    return None if near is None else (int(near[0]), float(near[1]))


def path_ahead(w: World, lane: int, s: float, reach: float) -> dict[int, float]:
    """``{lane: offset}`` of the ego's lane and every lane it may continue into (all branches)
    whose start is less than ``reach`` metres ahead; ``offset`` is where the lane starts, in
    metres ahead of the ego's centre (negative for its own lane)."""
    L, info = w.lanes.length, w.lane_info
    out = {lane: -s}
    frontier = [lane]
    while frontier:
        nxt = []
        for ln in frontier:
            start = out[ln] + L[ln]
            if start >= reach:
                continue
            for succ in info[ln].successors:
                if succ not in out:
                    out[succ] = start
                    nxt.append(succ)
        frontier = nxt
    return out


def _to_line(w: World, lane: int, s: float) -> float:
    """Metres from the ego's front bumper to the stop line of road lane ``lane`` (negative past it)."""
    return float(w.lanes.length[lane] - w.lane_info[lane].stop_back_m - s - w.ego_params.length_m / 2)


# --------------------------------------------------------------------------- red lights
class RedLightWatch:
    """Finds the frame the ego runs a red light (see the module docstring).

    :meth:`arm` after every reset and step notes the stop line ahead of the ego and its light
    now; :meth:`crossed` after the next step says whether the front went over that line on red.
    Only a stop line within :data:`ARM_M` of the front is noted (the lane is looked up only
    then): no car crosses a line further away in one frame.
    """

    def __init__(self) -> None:
        self.signal = -1
        self.state = NO_LIGHT
        self._line: tuple[np.ndarray, np.ndarray, float] | None = None   # point, direction, half width
        self._signals = None
        self._stops = np.zeros((0, 2))

    def _near_a_line(self, w: World) -> bool:
        if self._signals is not w.signals:
            self._signals = w.signals
            self._stops = np.array([s.stop_xy for s in w.signals.signals]).reshape(-1, 2)
        if not len(self._stops):
            return False
        d = self._stops - _front(w)
        return bool(np.min(d[:, 0] ** 2 + d[:, 1] ** 2) < (ARM_M + w.ego.speed * w.config.dt) ** 2)

    def arm(self, w: World) -> None:
        """Note the stop line the ego's front is before now (``signal`` -1 when none)."""
        self.signal, self.state, self._line = -1, NO_LIGHT, None
        if w.signals is None or not self._near_a_line(w):
            return
        here = ego_lane(w)
        if here is None:
            return
        lane, s = here
        sig = int(w.signals.lane_signal[lane])
        if sig < 0 or _to_line(w, lane, s) <= 0.0:
            return
        at = w.lanes.length[lane] - w.lane_info[lane].stop_back_m
        xy, h = w.lanes.pose(np.array([lane]), np.array([at]))
        self.signal, self.state = sig, int(w.lane_light[lane])
        self._line = (xy[0], np.array([np.cos(h[0]), np.sin(h[0])]), w.lane_info[lane].width / 2)

    def crossed(self, w: World) -> int:
        """The signal whose red light the ego's front ran since :meth:`arm`, or -1."""
        if self._line is None or self.state != RED:
            return -1
        point, u, half = self._line
        d = _front(w) - point
        along = float(d @ u)
        lateral = float(-d[0] * u[1] + d[1] * u[0])
        return self.signal if along >= 0.0 and abs(lateral) < half + CROSSING_LATERAL_M else -1


# --------------------------------------------------------------------------- what holds the ego
def governing(w: World, here: tuple[int, float] | None) -> int:
    """The signal governing an ego on ``here`` (:func:`ego_lane`), or -1: the rule of
    :meth:`~ocdrive_env.world.sim.World.governing_signal` (the road lane's signal while the front
    is at most 1 m past its stop line), without looking the lane up again."""
    if w.signals is None or here is None:
        return -1
    sig = int(w.signals.lane_signal[here[0]])
    return sig if sig >= 0 and _to_line(w, *here) > -1.0 else -1


def _light_hold(w: World, here: tuple[int, float] | None) -> str:
    sig = governing(w, here)
    if sig < 0 or _to_line(w, *here) > LIGHT_HOLD_M:
        return ""
    state = int(w.signals.states(w.time_s)[sig])
    return "red-light" if state == RED else "yellow-light" if state == YELLOW else ""


def _ahead(w: World, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(along, lateral)`` of points ``xy [n, 2]`` in the ego's frame (metres from its centre)."""
    e = w.ego
    c, s = np.cos(e.heading), np.sin(e.heading)
    d = xy - e.xy
    return d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c


def _pedestrian_hold(w: World, path: dict[int, float]) -> bool:
    peds = w.pedestrians
    if peds is None or not len(peds):
        return False
    half_l, half_w = w.ego_params.length_m / 2, w.ego_params.width_m / 2
    on_road = peds.crossing_mask()
    if on_road.any():
        along, lat = _ahead(w, peds.xy[on_road])
        if np.any((along > 0.0) & (along < half_l + PEDESTRIAN_AHEAD_M) & (np.abs(lat) < half_w + PEDESTRIAN_LATERAL_M)):
            return True
    busy = peds.crosswalk_busy(len(w.geometry.crosswalks))
    if not busy.any():
        return False
    for ln, off in path.items():
        for cw, a, b in w.lane_info[ln].crosswalks or []:
            if busy[cw] and off + b > -half_l and off + a - half_l < CROSSWALK_AHEAD_M:
                return True
    return False


def _queue_hold(w: World, path: dict[int, float]) -> bool:
    tr = w.traffic
    if not len(tr):
        return False
    slow = tr.v < SLOW_MPS
    if not slow.any():
        return False
    half_l, half_w = w.ego_params.length_m / 2, w.ego_params.width_m / 2
    along, lat = _ahead(w, tr.xy)
    corridor = (along > 0.0) & (along - half_l - tr.length / 2 < QUEUE_GAP_M) & (np.abs(lat) < half_w + tr.width / 2)
    if np.any(slow & corridor):
        return True
    L, closed = w.lanes.length, w.lanes.closed
    for k in np.nonzero(slow)[0]:
        ln = int(tr.lane[k])
        if ln not in path:
            continue
        ahead = path[ln] + tr.s[k]
        if closed[ln] and ahead < 0.0:
            ahead += L[ln]
        if ahead > 0.0 and ahead - half_l - tr.length[k] / 2 < QUEUE_GAP_M:
            return True
    return False


def _priority_coming(w: World, exits: list[int]) -> bool:
    """A vehicle within :data:`YIELD_TIME_S` of entering a connector that conflicts with one of
    ``exits`` and has priority over it, and that its own light lets go."""
    tr, info = w.traffic, w.lane_info
    conflicts = w.geometry.conflicts
    nxt = np.array([r[0] if r else -1 for r in tr.routes])
    rows = np.nonzero((nxt >= 0) & ~tr.is_connector[tr.lane])[0]
    rows = [k for k in rows if any(nxt[k] in conflicts[c] and info[nxt[k]].priority > info[c].priority for c in exits)]
    if not rows:
        return False
    rows = np.asarray(rows)
    to_line = w.lanes.length[tr.lane[rows]] - tr.s[rows] - tr.length[rows] / 2
    coming = to_line / np.maximum(tr.v[rows], 0.5) < YIELD_TIME_S
    if hasattr(tr, "held_by_light"):
        coming &= ~tr.held_by_light(w.lane_light)[rows]
    return bool(coming.any())


def _exits(w: World, lane: int) -> list[int]:
    """The connectors the ego may take at the end of ``lane``: the one the episode's route plan
    chose (:class:`~ocdrive_env.world.route_plan.RoutePlan`), else every one."""
    exits = [c for c in w.lane_info[lane].successors if w.lane_info[c].kind == "connector"]
    plan = getattr(w, "route_plan", None)
    if plan is not None and len(exits) > 1:
        chosen = plan.choice(lane)
        if chosen in exits:
            return [chosen]
    return exits


def _yield_hold(w: World, here: tuple[int, float]) -> str:
    """``"pedestrian"`` (the exit crosswalk is busy), ``"yield"`` or ``""`` for an ego waiting at
    the stop line of ``here``'s lane."""
    lane, s = here
    info = w.lane_info[lane]
    if info.kind != "road" or not (-1.0 < _to_line(w, lane, s) < YIELD_LINE_M):
        return ""
    exits = _exits(w, lane)
    if not exits:
        return ""
    peds = w.pedestrians
    if peds is not None and len(peds):
        busy = peds.crosswalk_busy(len(w.geometry.crosswalks))
        if any(busy[cw] for e in exits for cw, _, _ in w.lane_info[w.lane_info[e].successors[0]].crosswalks or []):
            return "pedestrian"
    tr = w.traffic
    if not len(tr):
        return ""
    taken = tr.taken_connectors()
    if any(c in taken for e in exits for c in w.geometry.conflicts[e]):
        return "yield"
    room = w.ego_params.length_m + 3.0
    for e in exits:
        on_exit = np.nonzero(tr.lane == w.lane_info[e].successors[0])[0]
        if len(on_exit) and np.min(tr.s[on_exit] - tr.length[on_exit] / 2) < room:
            return "yield"
    return "yield" if _priority_coming(w, exits) else ""


PROGRESS_M = 1.0
"""Metres of progress along the road that restart both stuck clocks."""
STUCK_S = 15.0
"""Seconds without progress, nothing holding the ego, before it is stuck."""
HARD_STUCK_S = 60.0
"""Seconds without progress, held or not, before it is stuck anyway (longer than a light cycle)."""


class StuckClock:
    """The two stuck clocks (see the module docstring), advanced once per frame by :meth:`tick`.

    Attributes:
        no_progress_s: seconds without progress, held or not. idle_s: of those, the seconds
            nothing held the ego. held: what held it at the last tick (:func:`ego_held`), or ``""``.
        limit: the clock that made the ego stuck in this standstill (``"stuck_s"`` or
            ``"hard_stuck_s"``), or ``""``. hard: whether the hard clock has fired in it.
    """

    def __init__(self, stuck_s: float = STUCK_S, hard_stuck_s: float = HARD_STUCK_S) -> None:
        self.stuck_s, self.hard_stuck_s = float(stuck_s), float(hard_stuck_s)
        self.reset()

    def reset(self) -> None:
        """Both clocks from zero (after progress, a take-over, a new episode)."""
        self.moved, self.no_progress_s, self.idle_s, self.held = 0.0, 0.0, 0.0, ""
        self.limit, self.hard = "", False

    def tick(self, w: World, progress_m: float, dt: float) -> tuple[bool, bool]:
        """Advance by one frame of ``dt`` seconds in which the ego made ``progress_m`` metres;
        returns ``(stuck, hard)``: whether the ego became stuck on this frame (once per
        standstill, by either clock) and whether the hard clock fired on it (once)."""
        self.moved += max(float(progress_m), 0.0)
        if self.moved >= PROGRESS_M:
            self.reset()
            return False, False
        self.no_progress_s += dt
        self.held = ego_held(w)
        if not self.held:
            self.idle_s += dt
        stuck = hard = False
        if not self.limit and (self.idle_s >= self.stuck_s or self.no_progress_s >= self.hard_stuck_s):
            self.limit = "stuck_s" if self.idle_s >= self.stuck_s else "hard_stuck_s"
            stuck = True
        if not self.hard and self.no_progress_s >= self.hard_stuck_s:
            self.hard = hard = True
        return stuck, hard


def ego_held(w: World) -> str:
    """Why the ego may stand still now (one of :data:`HOLD_REASONS`), or ``""`` when nothing
    legitimately holds it (see the module docstring for the rules and distances)."""
    here = ego_lane(w)
    light = _light_hold(w, here)
    if light:
        return light
    reach = max(QUEUE_GAP_M + 10.0, CROSSWALK_AHEAD_M) + w.ego_params.length_m
    path = path_ahead(w, *here, reach) if here is not None else {}
    if _pedestrian_hold(w, path):
        return "pedestrian"
    if _queue_hold(w, path):
        return "queue"
    return _yield_hold(w, here) if here is not None and w.is_urban else ""


__all__ = ["HOLD_REASONS", "LIGHT_HOLD_M", "QUEUE_GAP_M", "SLOW_MPS", "PEDESTRIAN_AHEAD_M", "PEDESTRIAN_LATERAL_M",
           "CROSSWALK_AHEAD_M", "YIELD_LINE_M", "YIELD_TIME_S", "ARM_M", "CROSSING_LATERAL_M", "light_state_name", "light_info", "ego_lane",
           "path_ahead", "governing", "RedLightWatch", "ego_held", "PROGRESS_M", "STUCK_S", "HARD_STUCK_S", "StuckClock"]

"""The episode's planned route: a seeded random turn at every intersection, shared by every driver.

As in conditional imitation learning (Codevilla et al. 2018), each episode follows a random
path, and the policy is told the turn it is to take next (:data:`~ocdrive_env.spec.COMMANDS`).
The plan lives in the world, not in a driver, so that every driver of the world (the env's
labelling expert, the expert through the PID, the expert that takes over after an incident) and
the ``command`` observation agree on the same turns.

**Choices.** The plan's choice for an approach lane (a road lane ending at an intersection) is
one of its connectors, drawn at random among them. The draw is a hash of a key taken from the
world's ``sub_rngs["route"]`` at reset, the lane and how many times the ego has passed that
lane's intersection before (:meth:`RoutePlan.choice`): it does not depend on who asks first or
how far ahead anyone looks, only on the episode seed and the driving. Once the ego has passed the
intersection (it is on a road lane again), the choice of the approach it came from is forgotten,
so a later visit of the same approach draws afresh (a random path, not a loop).

**Where the ego is.** :meth:`RoutePlan.update` (each frame) keeps the road lane the ego is on
(``current``). In an intersection box the approach stays current until the ego is on a road lane
again. Arriving on the road lane the plan leads to (the exit of the chosen connector) follows the
plan; arriving anywhere else (a wrong turn, a lane change, a re-placement after a crash) is a
*deviation*: it is counted (``deviations``) and the plan goes on from there, with fresh choices.

**The command.** :meth:`RoutePlan.command`: the turn of the chosen connector once the ego's
front is within :data:`~ocdrive_env.spec.COMMAND_DISTANCE_M` of the stop line, and while it is
in the box; ``"follow"`` elsewhere, and always on the highway (no intersections). A corner with
one exit still says left or right.
"""

from __future__ import annotations

import numpy as np

from ..spec import COMMAND_DISTANCE_M, COMMANDS, FOLLOW, ROUTE_INFO_LANES
from .lanes import LaneInfo, LaneTable, closest, project_segments

_MASK = (1 << 64) - 1
STAY_ON_FRACTION = 0.75
"""The ego stays on its current road lane while within this fraction of a lane width of its centre
line (heading within :data:`MAX_HEADING_DIFF`); it arrives on another road lane once within half a
lane width of that one (hysteresis against flicker between two lanes of the same road)."""
MAX_HEADING_DIFF = np.radians(60.0)
"""A lane runs the ego's way when its heading is within this of the ego's."""


def _mix(x: int) -> int:
    """The splitmix64 finaliser: a well-mixed 64-bit integer from ``x``."""
    x = (x ^ (x >> 30)) * 0xBF58476D1CE4E5B9 & _MASK
    x = (x ^ (x >> 27)) * 0x94D049BB133111EB & _MASK
    return x ^ (x >> 31)


def project_on_lane(lanes: LaneTable, lane: int, xy: np.ndarray, lo: int, hi: int) -> tuple[float, float, float, int]:
    """``(s, distance, lane heading, k)`` of point ``xy [2]`` projected on the polyline of ``lane``
    between the table's points ``lo`` and ``hi`` (exclusive; the whole lane is
    ``point_offset[lane]``, ``point_offset[lane + 1]``): arc length on the lane, distance to it,
    heading of the nearest segment and the table index ``k`` of that segment's first point."""
    L = lanes
    l2, t, _, dist, hd = project_segments(L.points, L.seg_heading, np.arange(lo, hi - 1), float(xy[0]),
                                          float(xy[1]))
    i = closest(dist, hd, False, 0.0, 0.0)
    s = float(L.cum[lo + i] - L.start_s[lane] + t[i] * np.sqrt(l2[i]))
    return s, float(dist[i]), float(L.seg_heading[lo + i]), lo + i


class RoutePlan:
    """The planned route of one episode (see the module docstring).

    Args:
        lanes, lane_info: the scene's lane table and lane graph.
        rng: the world's ``sub_rngs["route"]``; one integer is drawn from it (the key).
        urban: whether the scene has intersections (on the highway the plan only tracks the lane).

    Attributes:
        current: the road lane the ego is on (the approach while it is in an intersection box), or -1.
        deviations: times the ego left the plan (arrived on a road lane the plan did not lead to).
        passed: intersections passed as planned.
    """

    def __init__(self, lanes: LaneTable, lane_info: list[LaneInfo], rng: np.random.Generator, urban: bool) -> None:
        self.lanes, self.info, self.urban = lanes, lane_info, urban
        self.key = int(rng.integers(1 << 62))
        self.visits = np.zeros(len(lane_info), np.int64)
        self._chosen: dict[int, int] = {}
        self._s, self._at = 0.0, None        # arc length on the current lane, at which ego (x, y)
        self.current = -1
        self.deviations = 0
        self.passed = 0

    # ------------------------------------------------------------------ the choices
    def choice(self, lane: int) -> int:
        """The successor the plan takes at the end of ``lane`` (its only one, or a seeded
        random one of several), or -1 when it has none."""
        succ = self.info[lane].successors
        if len(succ) <= 1:
            return int(succ[0]) if succ else -1
        got = self._chosen.get(lane)
        if got is None:
            h = _mix(_mix(self.key ^ (lane * 0x9E3779B97F4A7C15 & _MASK)) ^ int(self.visits[lane]))
            got = self._chosen[lane] = int(succ[h % len(succ)])
        return got

    def _forget(self, lane: int) -> None:
        """The ego has left ``lane`` behind: its next visit draws afresh."""
        self._chosen.pop(lane, None)
        self.visits[lane] += 1

    def ahead(self, n: int = ROUTE_INFO_LANES) -> np.ndarray:
        """``int64[n]``: the planned lanes from the current one on (current first; connectors and
        road lanes in driving order), padded with -1."""
        out = np.full(n, -1, np.int64)
        lane = self.current
        for k in range(n):
            if lane < 0:
                break
            out[k] = lane
            if self.lanes.closed[lane]:
                break
            lane = self.choice(lane)
        return out

    # ------------------------------------------------------------------ following the ego
    def start(self, xy: np.ndarray, heading: float) -> None:
        """Begin at the lane under the ego (no deviation counted)."""
        near = self.lanes.nearest(xy, heading, max_heading_diff=MAX_HEADING_DIFF)
        self.current = int(near[0]) if near is not None else -1
        self._at = None

    def update(self, xy: np.ndarray, heading: float) -> None:
        """Follow the ego to pose ``(xy, heading)`` (call after every move of the ego)."""
        if self.current >= 0 and self._on(self.current, xy, heading):
            return
        near = self.lanes.nearest(xy, heading, max_heading_diff=MAX_HEADING_DIFF)
        if near is None:
            return
        lane = int(near[0])
        if self.info[lane].kind == "connector" or abs(near[2]) > 0.5 * self.info[lane].width:
            return            # in a box, or between lanes: the current lane stays
        self._arrive(lane)
        self._s, self._at = float(near[1]), (float(xy[0]), float(xy[1]))

    def _arrive(self, lane: int) -> None:
        """The ego is now on road lane ``lane`` (another than the current one): judge and move on.
        On the highway (no intersections, lane changes are free) the lane is only tracked."""
        prev = self.current
        if prev >= 0 and self.urban:
            if self.info[prev].kind == "road" and lane == self.exit_of(prev):
                self.passed += 1
            else:
                self.deviations += 1
            self._forget(prev)
        self.current = lane

    def _on(self, lane: int, xy: np.ndarray, heading: float) -> bool:
        """Whether the ego still is on ``lane`` (:data:`STAY_ON_FRACTION`); keeps its arc length
        there for :meth:`to_stop_line_m`."""
        if self.lanes.closed[lane]:
            near = self.lanes.nearest(xy, heading, max_heading_diff=MAX_HEADING_DIFF)
            return near is not None and int(near[0]) == lane
        s, dist, h = self._project(lane, xy)
        self._s, self._at = s, (float(xy[0]), float(xy[1]))
        return dist <= STAY_ON_FRACTION * self.info[lane].width and \
            abs((h - heading + np.pi) % (2 * np.pi) - np.pi) <= MAX_HEADING_DIFF

    def exit_of(self, lane: int) -> int:
        """The road lane the plan leads to from road lane ``lane`` (through its chosen connector), or -1."""
        con = self.choice(lane)
        if con < 0 or self.info[con].kind != "connector":
            return -1
        return int(self.info[con].successors[0])

    def _project(self, lane: int, xy: np.ndarray) -> tuple[float, float, float]:
        """``(s, distance, lane heading)`` of ``xy`` projected on ``lane``."""
        o0, o1 = self.lanes.point_offset[lane], self.lanes.point_offset[lane + 1]
        return project_on_lane(self.lanes, lane, xy, o0, o1)[:3]

    # ------------------------------------------------------------------ the command
    def to_stop_line_m(self, xy: np.ndarray, front_m: float) -> float:
        """Metres from the ego's front (``front_m`` ahead of its centre ``xy``) to the stop line at
        the end of the current lane along it (negative once past it, in the box); ``inf`` when the
        current lane does not end at an intersection (the highway)."""
        lane = self.current
        if lane < 0 or self.info[lane].kind != "road" or not self.info[lane].successors:
            return float("inf")
        if self._at != (float(xy[0]), float(xy[1])):     # not where the last update left it
            self._s, self._at = self._project(lane, xy)[0], (float(xy[0]), float(xy[1]))
        return float(self.lanes.length[lane] - self.info[lane].stop_back_m - self._s - front_m)

    def command(self, xy: np.ndarray, front_m: float, to_line_m: float | None = None) -> int:
        """The index in :data:`~ocdrive_env.spec.COMMANDS` of the command for the ego now
        (``to_line_m``: :meth:`to_stop_line_m` if the caller has it already)."""
        if (self.to_stop_line_m(xy, front_m) if to_line_m is None else to_line_m) > COMMAND_DISTANCE_M:
            return FOLLOW
        con = self.choice(self.current)
        if con < 0 or self.info[con].kind != "connector":
            return FOLLOW
        return COMMANDS.index(self.info[con].turn)

"""Lanes compiled to polylines, for fast vectorised position queries.

highway-env's lanes (``StraightLane``, ``PolyLaneFixedWidth``) are exact but answer one point at a
time, and its ``RoadNetwork.get_closest_lane_index`` scans every lane. The simulator instead keeps
every lane as a polyline sampled about every metre, all concatenated in one table, so the
positions of all vehicles come from one ``np.searchsorted`` and the lane under a point comes from a
uniform grid of segments.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit


@dataclass
class LaneInfo:
    """Topology and semantics of one lane (the geometry lives in :class:`LaneTable`).

    Attributes:
        index: position in the table.
        key: highway-env lane index ``(from_node, to_node, lane_id)``.
        width: metres.
        successors: lanes a vehicle may continue into at the end of this one.
        kind: ``"road"`` (between intersections), ``"connector"`` (inside an intersection) or ``"loop"``.
        turn: for connectors, ``"straight"``, ``"left"`` or ``"right"``.
        node: for connectors, the intersection node; for road lanes, the node it ends at.
        start_node: for road lanes, the node it starts at.
        priority: right-of-way rank of a connector (higher goes first).
        left, right: adjacent same-direction lanes (highway lane changes), or -1.
        crosswalks: ``(crosswalk_index, s_start, s_end)`` bands of this lane covered by a zebra crossing.
        stop_back_m: distance from the end of a road lane back to its stop line.
    """

    index: int
    key: tuple
    width: float
    successors: list[int]
    kind: str
    turn: str = "straight"
    node: int = -1
    start_node: int = -1
    priority: int = 0
    left: int = -1
    right: int = -1
    crosswalks: list[tuple[int, float, float]] | None = None
    stop_back_m: float = 0.5


class LaneTable:
    """All lanes of a scene as concatenated polylines.

    Args:
        polylines: one ``float[n_i, 2]`` per lane (n_i >= 2), in driving direction.
        closed: per lane, whether the polyline is a loop (its last point joins its first).
    """

    def __init__(self, polylines: list[np.ndarray], closed: list[bool] | None = None) -> None:
        closed = closed or [False] * len(polylines)
        pts, cum, offsets, seg_lane = [], [], [0], []
        total = 0.0
        lengths = []
        for i, p in enumerate(polylines):
            p = np.asarray(p, dtype=np.float64)
            if closed[i]:
                p = np.vstack([p, p[:1]])
            seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
            c = np.concatenate([[0.0], np.cumsum(seg)])
            pts.append(p)
            cum.append(c + total)
            lengths.append(c[-1])
            # a tiny gap between lanes keeps the global cumulative abscissa strictly increasing
            total += c[-1] + 1.0
            offsets.append(offsets[-1] + len(p))
            seg_lane.append(np.full(len(p) - 1, i))
        self.n_lanes = len(polylines)
        self.points = np.vstack(pts)
        self.cum = np.concatenate(cum)
        self.point_offset = np.asarray(offsets)
        self.start_s = self.cum[self.point_offset[:-1]]
        self.length = np.asarray(lengths)
        self.closed = np.asarray(closed, dtype=bool)
        # per point: heading of the segment that starts there (last point: previous segment)
        d = np.diff(self.points, axis=0)
        h = np.arctan2(d[:, 1], d[:, 0])
        self.seg_heading = np.concatenate([h, h[-1:]])
        last = self.point_offset[1:] - 1
        self.seg_heading[last] = self.seg_heading[last - 1]
        self.seg_lane = np.concatenate(seg_lane)
        self.seg_start = np.concatenate([np.arange(self.point_offset[i], self.point_offset[i + 1] - 1) for i in range(self.n_lanes)])
        self._grid: dict[tuple[int, int], np.ndarray] | None = None
        self._near_key: tuple[bytes, float] | None = None   # the last point :meth:`nearest` measured
        self._near_geom: tuple | None = None
        self._near_answers: dict = {}   # (heading, max_heading_diff) -> answer, at that point

    # ------------------------------------------------------------------ queries along lanes
    def locate(self, lane: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Point index and fraction for arc-length ``s`` on ``lane`` (both ``[N]``)."""
        lane, s = np.broadcast_arrays(np.asarray(lane, dtype=np.int64), np.asarray(s, dtype=np.float64))
        i, frac = _locate(self.cum, self.start_s, self.length, self.point_offset, lane.ravel(), s.ravel())
        return i.reshape(lane.shape), frac.reshape(lane.shape)

    def pose(self, lane: np.ndarray, s: np.ndarray, lateral: np.ndarray | float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Positions ``[N, 2]`` and headings ``[N]`` at ``s`` along ``lane``, ``lateral`` metres to the left."""
        i, f = self.locate(lane, s)
        xy = self.points[i] * (1 - f)[:, None] + self.points[i + 1] * f[:, None]
        h = self.seg_heading[i]
        lateral = np.asarray(lateral, dtype=np.float64)
        if np.any(lateral != 0):
            xy = xy + np.stack([-np.sin(h), np.cos(h)], -1) * np.broadcast_to(lateral, h.shape)[:, None]
        return xy, h

    def transfer(self, lane_from: np.ndarray, s: np.ndarray, lane_to: np.ndarray) -> np.ndarray:
        """Arc length on ``lane_to`` abreast of ``s`` on ``lane_from`` (lanes sampled point for point)."""
        i, f = self.locate(lane_from, s)
        j = i - self.point_offset[lane_from] + self.point_offset[lane_to]
        j = np.clip(j, self.point_offset[lane_to], self.point_offset[np.asarray(lane_to) + 1] - 2)
        return self.cum[j] - self.start_s[lane_to] + f * (self.cum[j + 1] - self.cum[j])

    def polyline(self, lane: int) -> np.ndarray:
        return self.points[self.point_offset[lane]:self.point_offset[lane + 1]]

    # ------------------------------------------------------------------ queries by position
    def _build_grid(self, cell: float) -> None:
        self._cell = cell
        a = self.points[self.seg_start]
        b = self.points[self.seg_start + 1]
        lo = np.floor(np.minimum(a, b) / cell).astype(int) - 1
        hi = np.floor(np.maximum(a, b) / cell).astype(int) + 1
        grid: dict[tuple[int, int], list[int]] = {}
        for k in range(len(a)):
            for cx in range(lo[k, 0], hi[k, 0] + 1):
                for cy in range(lo[k, 1], hi[k, 1] + 1):
                    grid.setdefault((cx, cy), []).append(k)
        self._grid = {key: np.asarray(v) for key, v in grid.items()}

    def _near_segments(self, xy: np.ndarray, cell: float) -> tuple | None:
        """The segments of the grid cell under ``xy`` and the point's projection on each:
        ``(cand [m], p0 [m], L2 [m], t [m], d [m, 2], dist [m], hd [m])``, or None outside the
        grid. The last point's answer is kept: the world asks about the ego several times a frame."""
        key = (xy.tobytes(), float(cell))
        if key == self._near_key:
            return self._near_geom
        self._near_answers = {}
        if self._grid is None:
            self._build_grid(cell)
        geom = None
        cand = self._grid.get((int(np.floor(xy[0] / self._cell)), int(np.floor(xy[1] / self._cell))))
        if cand is not None:
            p0 = self.seg_start[cand]
            geom = (cand, p0) + project_segments(self.points, self.seg_heading, p0, xy[0], xy[1])
        self._near_key, self._near_geom = key, geom
        return geom

    def nearest(self, xy: np.ndarray, heading: float | None = None, max_heading_diff: float = np.pi / 2,
                cell: float = 8.0) -> tuple[int, float, float, float] | None:
        """The lane nearest a point, optionally only among lanes heading within ``max_heading_diff``.

        Returns ``(lane, s, lateral, lane_heading)`` (lateral > 0 left of the lane), or ``None``
        when no lane passes within about one grid cell.
        """
        geom = self._near_segments(np.asarray(xy, dtype=np.float64), cell)
        if geom is None:
            return None
        ask = None if heading is None else (float(heading), float(max_heading_diff))
        if ask in self._near_answers:
            return self._near_answers[ask]
        self._near_answers[ask] = answer = self._nearest_of(geom, heading, max_heading_diff)
        return answer

    def _nearest_of(self, geom: tuple, heading: float | None, max_heading_diff: float
                    ) -> tuple[int, float, float, float] | None:
        """:meth:`nearest` among the segments ``geom`` of :meth:`_near_segments`."""
        cand, p0, L2, t, d, dist, hd = geom
        k = closest(dist, hd, heading is not None, 0.0 if heading is None else float(heading),
                     float(max_heading_diff))
        if k < 0:
            return None
        lane = int(self.seg_lane[cand[k]])
        s = float(self.cum[p0[k]] - self.start_s[lane] + t[k] * np.sqrt(L2[k]))
        c, sn = np.cos(hd[k]), np.sin(hd[k])
        lateral = float(-sn * d[k, 0] + c * d[k, 1])
        return lane, s, lateral, float(hd[k])


@njit(cache=True, nogil=True)
def _locate(cum, start_s, length, point_offset, lane, s):
    """:meth:`LaneTable.locate` of ``lane``, ``s`` (``[N]`` each): ``s`` clamped to the lane,
    the last point at or before it on the table's cumulative abscissa ``cum`` (kept within the
    lane's segments) and the fraction ``[0, 1]`` of that segment."""
    n = len(lane)
    idx = np.empty(n, np.int64)
    frac = np.empty(n)
    for k in range(n):
        ln = lane[k]
        g = start_s[ln] + min(max(s[k], 0.0), length[ln])
        i = np.searchsorted(cum, g, side="right") - 1
        i = min(max(i, point_offset[ln]), point_offset[ln + 1] - 2)
        seg = cum[i + 1] - cum[i]
        f = (g - cum[i]) / seg if seg > 0 else 0.0
        idx[k], frac[k] = i, min(max(f, 0.0), 1.0)
    return idx, frac


@njit(cache=True, nogil=True)
def project_segments(points, seg_heading, p0, x, y):
    """The point ``(x, y)`` projected on the segments from ``points[p0]`` to ``points[p0 + 1]``
    (``p0 [m]``): ``(L2 [m] squared lengths (at least 1e-12), t [m] the projection's fraction in
    [0, 1], d [m, 2] the offset from the projection, dist [m] its length, hd [m] the segments'
    headings)``, as the numpy expressions ``np.maximum``, ``np.clip`` and ``np.hypot`` would."""
    m = len(p0)
    L2, t, dist, hd = np.empty(m), np.empty(m), np.empty(m), np.empty(m)
    d = np.empty((m, 2))
    for k in range(m):
        i = p0[k]
        ax, ay = points[i, 0], points[i, 1]
        abx, aby = points[i + 1, 0] - ax, points[i + 1, 1] - ay
        l2 = max(abx * abx + aby * aby, 1e-12)
        f = ((x - ax) * abx + (y - ay) * aby) / l2
        f = f if f > 0.0 else 0.0                  # as np.clip: +0.0 for -0.0
        f = f if f < 1.0 else 1.0
        dx, dy = x - (ax + abx * f), y - (ay + aby * f)
        L2[k], t[k], hd[k] = l2, f, seg_heading[i]
        d[k, 0], d[k, 1], dist[k] = dx, dy, np.hypot(dx, dy)
    return L2, t, d, dist, hd


@njit(cache=True, nogil=True)
def closest(dist, hd, by_heading, heading, max_heading_diff):
    """The first index of the smallest finite ``dist [m]`` (only where ``hd [m]`` is within
    ``max_heading_diff`` of ``heading`` if ``by_heading``), or -1 where there is none."""
    best, k_best = np.inf, -1
    for k in range(len(dist)):
        if by_heading and not abs((hd[k] - heading + np.pi) % (2 * np.pi) - np.pi) <= max_heading_diff:
            continue
        if dist[k] < best:
            best, k_best = dist[k], k
    return k_best


@njit(cache=True, nogil=True)
def paths_passing(cons, pts, starts, counts, seg_heading, point_offset, x, y, heading, max_diff):
    """The connectors ``cons [c]`` (their polylines end to end: points ``pts [M, 2]``, the first
    point ``starts [c]`` and number of points ``counts [c]`` of each) passing within 2.5 m of
    ``(x, y)`` with their segment at the first nearest point heading strictly within
    ``max_diff`` of ``heading``: ``int64[k]``, in order (the ego's claim in an intersection)."""
    out = np.empty(len(cons), np.int64)
    n = 0
    for c in range(len(cons)):
        best, i_best = np.inf, 0
        for j in range(counts[c]):
            d = np.hypot(pts[starts[c] + j, 0] - x, pts[starts[c] + j, 1] - y)
            if d < best:
                best, i_best = d, j
        hd = seg_heading[point_offset[cons[c]] + min(i_best, counts[c] - 2)]
        if best < 2.5 and abs((hd - heading + np.pi) % (2 * np.pi) - np.pi) < max_diff:
            out[n] = cons[c]
            n += 1
    return out[:n]

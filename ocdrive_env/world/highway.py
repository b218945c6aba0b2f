"""Procedural highway circuits: a closed loop with gentle curves, 2 to 4 lanes each way.

The centre line is a smooth closed curve ``r(theta) = R0 (1 + a2 cos(2 theta + p2) + a3 cos(3 theta + p3))``
resampled every 2 m; its length (2 to 3 km) and the circuit being closed mean a drive never runs
out of road. Lanes are offsets of the centre line on both sides of a median with a concrete
barrier; all lanes of one direction are sampled point for point, so a lane change maps ``s``
exactly (:meth:`LaneTable.transfer`). Lane ``k`` is counted from the median outwards.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from highway_env.road.lane import LineType, PolyLaneFixedWidth
from highway_env.road.road import RoadNetwork

from .lanes import LaneInfo, LaneTable
from .scene import StaticScene


@dataclass(frozen=True)
class HighwayLayout:
    """Sizes of a generated circuit (metres)."""

    radius_m: float = 420.0
    lane_width_m: float = 3.6
    min_lanes: int = 2
    max_lanes: int = 4
    median_m: float = 2.0
    shoulder_m: float = 2.0
    step_m: float = 2.0


@dataclass
class Highway:
    seed: int
    layout: HighwayLayout
    n_lanes: int
    centre: np.ndarray          # float[N, 2] closed centre line (last point != first)
    normal: np.ndarray          # float[N, 2] unit normals pointing outwards (right of direction A)
    lanes: LaneTable
    lane_info: list[LaneInfo]
    drivable: list[np.ndarray]
    barriers: np.ndarray        # float[B, 4, 2] median barrier pieces
    scene: StaticScene
    network: RoadNetwork
    half_width_m: float

    def station(self, xy: np.ndarray) -> float:
        """Arc length along the centre line of the point nearest ``xy``."""
        d = np.hypot(self.centre[:, 0] - xy[0], self.centre[:, 1] - xy[1])
        return float(np.argmin(d) * self._step)

    @property
    def _step(self) -> float:
        return float(self.length_m / len(self.centre))

    @property
    def length_m(self) -> float:
        return float(np.sum(np.hypot(*np.diff(np.vstack([self.centre, self.centre[:1]]), axis=0).T)))


def _strip(line: np.ndarray, normal: np.ndarray, a: float, b: float, chunk: int) -> list[np.ndarray]:
    """Polygons covering offsets [a, b] along a closed polyline, ``chunk`` points each."""
    out = []
    n = len(line)
    for i in range(0, n, chunk):
        idx = np.arange(i, min(i + chunk, n) + 1) % n
        left = line[idx] + normal[idx] * a
        right = line[idx] + normal[idx] * b
        out.append(np.vstack([left, right[::-1]]))
    return out


def _dashed(line: np.ndarray, normal: np.ndarray, off: float, half_w: float, dash_pts: int, gap_pts: int) -> list[np.ndarray]:
    out = []
    n = len(line)
    period = dash_pts + gap_pts
    for i in range(0, n - dash_pts, period):
        idx = np.arange(i, i + dash_pts + 1) % n
        out.append(np.vstack([line[idx] + normal[idx] * (off - half_w), (line[idx] + normal[idx] * (off + half_w))[::-1]]))
    return out


def generate_highway(seed: int, layout: HighwayLayout = HighwayLayout()) -> Highway:
    """Generate the circuit of ``seed`` (deterministic)."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x41A9]))
    n_lanes = int(rng.integers(layout.min_lanes, layout.max_lanes + 1))
    centre, normal = _centre_line(rng, layout)
    table, infos, net = _lanes(centre, normal, n_lanes, layout)
    half = layout.median_m / 2 + n_lanes * layout.lane_width_m + layout.shoulder_m
    bar = _median_barrier(centre, normal)
    fps, hts, cols = _scenery(rng, centre, normal, half)
    fp_all = np.concatenate([bar, np.array(fps).reshape(-1, 4, 2)])
    ht_all = np.concatenate([np.full(len(bar), BARRIER_HEIGHT_M), np.array(hts)])
    col_all = np.vstack([np.tile([BARRIER_RGB], (len(bar), 1)), np.array(cols).reshape(-1, 3)]).astype(np.uint8)
    pts = np.vstack([centre + normal * (half + 70), centre - normal * (half + 70)])
    bounds = (float(pts[:, 0].min()), float(pts[:, 1].min()), float(pts[:, 0].max()), float(pts[:, 1].max()))
    roads, sidewalks, white, yellow = _surfaces(centre, normal, n_lanes, layout, half)
    scene = StaticScene(bounds=bounds, sidewalks=sidewalks, roads=roads, markings_white=white, markings_yellow=yellow,
                        building_footprints=fp_all, building_heights=ht_all, building_colors=col_all)
    return Highway(seed=int(seed), layout=layout, n_lanes=n_lanes, centre=centre, normal=normal, lanes=table,
                   lane_info=infos, drivable=_drivable(centre, normal, half), barriers=bar, scene=scene,
                   network=net, half_width_m=half)


BARRIER_HEIGHT_M = 0.8
BARRIER_RGB = [185, 185, 180]
_CHUNK = 25   # centre-line points per ground polygon


def _centre_line(rng: np.random.Generator, layout: HighwayLayout) -> tuple[np.ndarray, np.ndarray]:
    """The closed centre line ``float[N, 2]`` resampled every ``step_m``, and its unit normals
    ``float[N, 2]`` pointing outwards (right of counter-clockwise travel)."""
    a2, a3 = rng.uniform(0.08, 0.22), rng.uniform(0.0, 0.05)
    p2, p3 = rng.uniform(0, 2 * np.pi, 2)
    th = np.linspace(0, 2 * np.pi, 20000, endpoint=False)
    r = layout.radius_m * (1 + a2 * np.cos(2 * th + p2) + a3 * np.cos(3 * th + p3))
    dense = np.stack([r * np.cos(th), r * np.sin(th)], -1)
    seg = np.hypot(*np.diff(np.vstack([dense, dense[:1]]), axis=0).T)
    cum = np.concatenate([[0], np.cumsum(seg)])
    total = cum[-1]
    n = int(round(total / layout.step_m))
    s = np.linspace(0, total, n, endpoint=False)
    closed = np.vstack([dense, dense[:1]])
    centre = np.stack([np.interp(s, cum, closed[:, 0]), np.interp(s, cum, closed[:, 1])], -1)
    tangent = np.roll(centre, -1, axis=0) - np.roll(centre, 1, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    normal = np.stack([tangent[:, 1], -tangent[:, 0]], -1)   # right of counter-clockwise travel = outwards
    return centre, normal


def _lanes(centre: np.ndarray, normal: np.ndarray, n_lanes: int, layout: HighwayLayout
           ) -> tuple[LaneTable, list[LaneInfo], RoadNetwork]:
    """Direction A (counter-clockwise) lanes outside the median, then direction B (clockwise)
    inside; each a closed loop, ``left``/``right`` its neighbours."""
    w = layout.lane_width_m
    med = layout.median_m / 2
    polylines, infos, closed_flags = [], [], []
    net = RoadNetwork()
    for direction, sign in (("a", 1.0), ("b", -1.0)):
        base = len(polylines)
        for k in range(n_lanes):
            off = sign * (med + (k + 0.5) * w)
            pts = centre + normal * off
            if sign < 0:
                pts = pts[::-1]
            idx = len(polylines)
            polylines.append(pts)
            closed_flags.append(True)
            infos.append(LaneInfo(index=idx, key=(f"{direction}0", f"{direction}1", k), width=w,
                                  successors=[idx], kind="loop", left=base + k - 1 if k > 0 else -1,
                                  right=base + k + 1 if k < n_lanes - 1 else -1, crosswalks=[]))
            net.add_lane(f"{direction}0", f"{direction}1", PolyLaneFixedWidth(
                [tuple(p) for p in pts[::10]], width=w, line_types=(LineType.NONE, LineType.NONE)))
    return LaneTable(polylines, closed_flags), infos, net


def _drivable(centre: np.ndarray, normal: np.ndarray, half: float) -> list[np.ndarray]:
    """Counter-clockwise quads (right side first) of the asphalt, one per centre-line segment,
    for the point-in-polygon test."""
    nxt = np.roll(np.arange(len(centre)), -1)
    return [np.array([centre[i] + normal[i] * half, centre[nxt[i]] + normal[nxt[i]] * half,
                      centre[nxt[i]] - normal[nxt[i]] * half, centre[i] - normal[i] * half]) for i in range(len(centre))]


def _surfaces(centre: np.ndarray, normal: np.ndarray, n_lanes: int, layout: HighwayLayout, half: float
              ) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """Ground polygons: the asphalt, the verges (as sidewalks), white edge lines and dashed lane
    separators, yellow lines along the median."""
    w, med = layout.lane_width_m, layout.median_m / 2
    roads = _strip(centre, normal, -half, half, _CHUNK)
    white, yellow = [], []
    edge = med + n_lanes * w
    for sign in (1.0, -1.0):
        white += _strip(centre, normal, sign * (edge - 0.08), sign * (edge + 0.08), _CHUNK)
        yellow += _strip(centre, normal, sign * (med + 0.1), sign * (med + 0.25), _CHUNK)
        for k in range(1, n_lanes):
            white += _dashed(centre, normal, sign * (med + k * w), 0.08, 2, 4)
    sidewalks = _strip(centre, normal, -half - 1.5, -half, _CHUNK) + _strip(centre, normal, half, half + 1.5, _CHUNK)
    return roads, sidewalks, white, yellow


def _median_barrier(centre: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """The median barrier: short concrete pieces ``float[B, 4, 2]`` (static obstacles), 0.6 m wide."""
    bar = []
    for i in range(0, len(centre), 5):
        j = (i + 5) % len(centre)
        bar.append(np.array([centre[i] - normal[i] * 0.3, centre[j] - normal[j] * 0.3,
                             centre[j] + normal[j] * 0.3, centre[i] + normal[i] * 0.3]))
    return np.array(bar)


def _scenery(rng: np.random.Generator, centre: np.ndarray, normal: np.ndarray, half: float
             ) -> tuple[list[np.ndarray], list[float], list[np.ndarray]]:
    """A few buildings well off the road (clear of it anywhere on the circuit): footprints
    ``float[4, 2]`` (counter-clockwise), heights, colours."""
    fps, hts, cols = [], [], []
    for i in rng.choice(len(centre), size=40, replace=False):
        side = rng.choice([-1.0, 1.0])
        dist = half + rng.uniform(15, 60)
        c = centre[i] + normal[i] * side * dist
        t = np.array([normal[i][1], -normal[i][0]])
        L, D = rng.uniform(10, 30), rng.uniform(8, 20)
        q = np.array([c - t * L / 2 - normal[i] * D / 2, c + t * L / 2 - normal[i] * D / 2,
                      c + t * L / 2 + normal[i] * D / 2, c - t * L / 2 + normal[i] * D / 2])
        dmin = np.min(np.hypot(centre[:, None, 0] - q[None, :, 0], centre[:, None, 1] - q[None, :, 1]))
        if dmin > half + 8:
            area = 0.5 * np.sum(q[:, 0] * np.roll(q[:, 1], -1) - np.roll(q[:, 0], -1) * q[:, 1])
            fps.append(q if area > 0 else q[::-1])
            hts.append(rng.uniform(5, 20))
            cols.append(rng.integers(110, 210, 3))
    return fps, hts, cols

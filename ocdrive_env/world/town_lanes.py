"""The lane graph of a procedural town: road lanes, connectors through the intersections, which
connectors conflict, and the zebra crossings on every arm.

Phases 2-4 of :func:`~ocdrive_env.world.town.generate_town`. Road lanes are named
``(f"o{p}_{q}", f"i{q}_{p}", k)``: from the exit of node ``p`` towards ``q`` to the entry of
``q`` from ``p``, lane ``k`` counted from the centre line outwards. Connectors inside node ``c``
are ``(f"i{c}_{p}", f"o{c}_{q}", k)``. Every connector has a priority: at a major/minor crossing
the minor road yields, at a minor/minor crossing the east-west road has the right of way, and
left turns yield to oncoming traffic of the same road.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from highway_env.road.lane import LineType, PolyLaneFixedWidth, StraightLane
from highway_env.road.road import RoadNetwork

from .geometry import fillet, line_points, oriented_rect
from .lanes import LaneInfo, LaneTable
from .town_grid import DIRS, TownGrid

_NO_LINES = (LineType.NONE, LineType.NONE)


@dataclass
class Crosswalk:
    """A zebra crossing over one arm of an intersection.

    Attributes:
        node: intersection node index. arm: neighbour node the arm leads to.
        quad: ``float[4, 2]`` outline of the band on the road.
        ends: ``float[2, 2]`` the two landing points on the sidewalks (pedestrian path).
        lanes: lanes crossing it.
    """

    node: int
    arm: int
    quad: np.ndarray
    ends: np.ndarray
    lanes: list[int] = field(default_factory=list)


@dataclass
class LaneGraph:
    """The town's lanes as they are built: ``polylines`` and ``infos`` per lane index, the
    highway-env ``net``, ``road_lane[(p, q, k)]`` the index of road lane ``k`` from ``p`` to
    ``q``; then the compiled ``table`` and per lane the connectors it ``conflicts`` with."""

    width: float
    net: RoadNetwork = field(default_factory=RoadNetwork)
    polylines: list[np.ndarray] = field(default_factory=list)
    infos: list[LaneInfo] = field(default_factory=list)
    road_lane: dict[tuple[int, int, int], int] = field(default_factory=dict)
    table: LaneTable | None = None
    conflicts: list[set[int]] = field(default_factory=list)

    def add_lane(self, key, pts: np.ndarray, kind: str, **kw) -> int:
        """Register a lane (``pts`` its centre line ``float[n, 2]``); returns its index."""
        idx = len(self.polylines)
        self.polylines.append(pts)
        self.infos.append(LaneInfo(index=idx, key=key, width=self.width, successors=[], kind=kind, **kw))
        if kind == "road" or kw.get("turn") == "straight":
            lane = StraightLane(pts[0], pts[-1], width=self.width, line_types=_NO_LINES)
        else:
            lane = PolyLaneFixedWidth([tuple(p) for p in pts], width=self.width, line_types=_NO_LINES)
        self.net.add_lane(key[0], key[1], lane)
        return idx


def build_lanes(grid: TownGrid) -> LaneGraph:
    """Road lanes, connectors, the compiled lane table and the connectors' conflicts."""
    lg = LaneGraph(width=grid.layout.lane_width_m)
    _road_lanes(grid, lg)
    _connectors(grid, lg)
    lg.table = LaneTable(lg.polylines)
    lg.conflicts = _conflicts(lg.table, lg.infos)
    return lg


def _road_lanes(grid: TownGrid, lg: LaneGraph) -> None:
    """The lanes of every road, from the box of one node to the box of the next."""
    w = lg.width
    for p in range(len(grid.grid_index)):
        for d, q in sorted(grid.arms[p].items()):
            u = DIRS[d]
            r = np.array([u[1], -u[0]])
            for k in range(grid.n_lanes(p, d)):
                off = (k + 0.5) * w
                a = grid.nodes[p] + u * grid.ext(p, d) + r * off
                b = grid.nodes[q] - u * grid.ext(q, d) + r * off
                lg.road_lane[(p, q, k)] = lg.add_lane((f"o{p}_{q}", f"i{q}_{p}", k), line_points(a, b, 2.0),
                                                      "road", node=q, start_node=p)


def _cross(u_in: np.ndarray, u_out: np.ndarray) -> float:
    return u_in[0] * u_out[1] - u_in[1] * u_out[0]


def _moves(grid: TownGrid, c: int, din: int, p: int) -> dict[int, list[tuple[int, int, str]]]:
    """Per lane ``k`` of the approach from ``p`` into node ``c``: ``(exit node, exit lane, turn)``
    of its moves. Straight on from every lane, right from the outer lane, left from the inner
    one; a lane left without a move turns into every other arm."""
    arms = grid.arms[c]
    u_in = -DIRS[din]                      # travelling from p towards c
    n_in = grid.n_lanes(c, din)
    moves: dict[int, list[tuple[int, int, str]]] = {k: [] for k in range(n_in)}
    for dout, q in arms.items():
        if q == p:
            continue
        cross = _cross(u_in, DIRS[dout])
        turn = "straight" if abs(cross) < 0.5 else ("left" if cross > 0 else "right")
        n_out = grid.n_lanes(c, dout)
        if turn == "straight":
            for k in range(n_in):
                moves[k].append((q, min(k, n_out - 1), turn))
        elif turn == "right":
            moves[n_in - 1].append((q, n_out - 1, turn))
        else:
            moves[0].append((q, 0, turn))
    for k in range(n_in):
        if not moves[k]:
            for dout, q in arms.items():
                if q != p:
                    turn = "left" if _cross(u_in, DIRS[dout]) > 0 else "right"
                    moves[k].append((q, min(k, grid.n_lanes(c, dout) - 1), turn))
    return moves


def _approach_priority(grid: TownGrid, c: int, din: int, n_in: int) -> int:
    """Priority of the connectors of one approach, before the left-turn rule: major roads
    (4 * 2) over minor ones (4 * 1), and the east-west road of a minor crossing first (+2)."""
    i, j = grid.grid_index[c]
    major = n_in == 2 or (j in grid.major_x and din in (0, 2)) or (i in grid.major_y and din in (1, 3))
    prio_road = 2 if major else 1
    ew_bonus = 1 if din in (0, 2) else 0    # minor/minor crossings: the east-west road goes first
    return 4 * prio_road + 2 * ew_bonus


def _connectors(grid: TownGrid, lg: LaneGraph) -> None:
    """The paths through every node box: straight lines, and constant-radius turns."""
    connector_count: dict[tuple[str, str], int] = {}
    for c in range(len(grid.grid_index)):
        for din, p in grid.arms[c].items():
            u_in = -DIRS[din]
            moves = _moves(grid, c, din, p)
            base_prio = _approach_priority(grid, c, din, len(moves))
            for k in range(len(moves)):
                lin = lg.road_lane[(p, c, k)]
                for q, m, turn in moves[k]:
                    lout = lg.road_lane[(c, q, m)]
                    s0 = lg.polylines[lin][-1]
                    e0 = lg.polylines[lout][0]
                    if turn == "straight":
                        pts = line_points(s0, e0, 1.0)
                    else:
                        t = float(np.dot(e0 - s0, u_in))
                        pts = fillet(s0, s0 + u_in * t, e0, 1.0)
                    prio = base_prio + (0 if turn == "left" else 1)
                    key = (f"i{c}_{p}", f"o{c}_{q}")
                    n_same = connector_count.get(key, 0)
                    connector_count[key] = n_same + 1
                    ci = lg.add_lane((*key, n_same), pts, "connector", turn=turn, node=c, start_node=c,
                                     priority=prio)
                    lg.infos[lin].successors.append(ci)
                    lg.infos[ci].successors.append(lout)


def _swept(table: LaneTable, c: int) -> np.ndarray:
    """Centres ``float[3n, 2]`` of the three discs (3 m apart) of a body swept along lane ``c``."""
    p = table.polyline(c)
    h = table.seg_heading[table.point_offset[c]:table.point_offset[c + 1]]
    u = np.stack([np.cos(h), np.sin(h)], -1)
    return np.concatenate([p - 3.0 * u, p, p + 3.0 * u])


def _conflicts(table: LaneTable, infos: list[LaneInfo]) -> list[set[int]]:
    """Per lane, the connectors of the same node it must not share the box with: paths closer
    than a car's width, or merging. A body as three discs (centres 3 m apart, radius 1.45 m)
    covers vehicles up to 9 x 2.5 m; two connectors conflict when the discs swept along them
    ever touch, or when they merge."""
    conflicts: list[set[int]] = [set() for _ in infos]
    by_node: dict[int, list[int]] = {}
    for li in infos:
        if li.kind == "connector":
            by_node.setdefault(li.node, []).append(li.index)
    pred = {}
    for li in infos:
        for s in li.successors:
            if infos[s].kind == "connector":
                pred[s] = li.index
    for cons in by_node.values():
        discs = {a: _swept(table, a) for a in cons}
        for a_i, a in enumerate(cons):
            for b in cons[a_i + 1:]:
                if pred[a] == pred[b]:
                    continue  # same approach lane: they only diverge (followers see the sibling)
                d = np.linalg.norm(discs[a][:, None, :] - discs[b][None, :, :], axis=-1)
                if d.min() < 2.9 or infos[a].successors[0] == infos[b].successors[0]:
                    conflicts[a].add(b)
                    conflicts[b].add(a)
    return conflicts


def add_crosswalks(grid: TownGrid, lg: LaneGraph) -> list[Crosswalk]:
    """A zebra crossing on every arm, just outside the box, with a stop line before it: the
    lanes crossing it learn where it is (``LaneInfo.crosswalks``, ``stop_back_m``)."""
    sw, cwl = grid.layout.sidewalk_width_m, grid.layout.crosswalk_length_m
    infos = lg.infos
    crosswalks: list[Crosswalk] = []
    for c in range(len(grid.grid_index)):
        for d, q in sorted(grid.arms[c].items()):
            u = DIRS[d]
            r = np.array([u[1], -u[0]])
            hw = grid.half_width(c, d)          # kerb to kerb, over the parking strips too
            mid = grid.nodes[c] + u * (grid.ext(c, d) + cwl / 2)
            quad = oriented_rect(mid, u, cwl / 2, hw)
            ends = np.array([mid + r * (hw + sw / 2), mid - r * (hw + sw / 2)])
            cw = Crosswalk(node=c, arm=q, quad=quad, ends=ends)
            ci = len(crosswalks)
            for k in range(grid.n_lanes(c, d)):
                dep = lg.road_lane[(c, q, k)]
                app = lg.road_lane[(q, c, k)]
                cw.lanes += [dep, app]
                infos[dep].crosswalks = (infos[dep].crosswalks or []) + [(ci, 0.0, cwl)]
                L = lg.table.length[app]
                infos[app].crosswalks = (infos[app].crosswalks or []) + [(ci, L - cwl, L)]
                infos[app].stop_back_m = cwl + 0.5
            crosswalks.append(cw)
    return crosswalks

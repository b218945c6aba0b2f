"""Procedural towns: a grid of 4-way, T and corner intersections with sidewalks and buildings.

A town is generated from one integer seed, deterministically. The layout:

* ``nx x ny`` intersection nodes (default 4 x 4, at least 3 x 3) on a grid whose block lengths
  vary (60 to 110 m by default). The outer ring makes T junctions and corners; a few interior
  links are removed so that some interior nodes become T junctions too.
* One row and one column (sometimes two) are *major* roads with two lanes each way; the others
  are *minor* roads with one lane each way. At a major/minor crossing the minor road yields; at
  a minor/minor crossing the east-west road has the right of way. Left turns yield to oncoming
  traffic of the same road.
* Every approach has a zebra crossing and a stop line just before the intersection box.
  Sidewalks run along both sides of every road; buildings stand back from the sidewalks.

The lanes are registered in a highway-env :class:`~highway_env.road.road.RoadNetwork` (so the
usual highway-env tools work on ``town.network``) and compiled into a :class:`LaneTable` for the
simulator. Road lanes are named ``(f"o{p}_{q}", f"i{q}_{p}", k)``: from the exit of node ``p``
towards ``q`` to the entry of ``q`` from ``p``, lane ``k`` counted from the centre line outwards.
Connectors inside node ``c`` are ``(f"i{c}_{p}", f"o{c}_{q}", k)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from highway_env.road.lane import LineType, PolyLaneFixedWidth, StraightLane
from highway_env.road.road import RoadNetwork

from .lanes import LaneInfo, LaneTable
from .scene import StaticScene

DIRS = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])  # E, N, W, S


@dataclass(frozen=True)
class TownLayout:
    """Sizes of a generated town (metres). Defaults give a 4 x 4 town about 300 m across."""

    nx: int = 4
    ny: int = 4
    block_min_m: float = 60.0
    block_max_m: float = 110.0
    lane_width_m: float = 3.5
    sidewalk_width_m: float = 3.0
    crosswalk_length_m: float = 3.0
    box_margin_m: float = 4.0
    removed_links: int = 1
    building_setback_m: float = 1.5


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
class Town:
    """A generated town: geometry, lane graph, pedestrian graph, and the static scene."""

    seed: int
    layout: TownLayout
    nodes: np.ndarray                      # float[N, 2] intersection centres
    grid_index: list[tuple[int, int]]
    arms: list[dict[int, int]]             # per node: direction (0 E, 1 N, 2 W, 3 S) -> neighbour
    major_x: set[int]                      # rows (j) that are major east-west roads
    major_y: set[int]                      # columns (i) that are major north-south roads
    extent: np.ndarray                     # float[N, 2] half-size of each node's box along x, y
    lanes: LaneTable
    lane_info: list[LaneInfo]
    conflicts: list[set[int]]              # per lane: connectors it must not share the box with
    crosswalks: list[Crosswalk]
    ped_nodes: np.ndarray                  # float[P, 2] pedestrian graph points
    ped_edges: list[list[tuple[int, int]]]  # per point: (neighbour point, crosswalk index or -1)
    ped_sidewalk_edges: list[tuple[int, int, int]]  # (a, b, road edge id) long sidewalk edges
    drivable: list[np.ndarray]             # convex quads of the asphalt
    scene: StaticScene
    network: RoadNetwork

    def road_half_width(self, p: int, q: int) -> float:
        i = 0 if self.grid_index[p][1] == self.grid_index[q][1] else 1
        major = (self.grid_index[p][1] in self.major_x) if i == 0 else (self.grid_index[p][0] in self.major_y)
        return (2 if major else 1) * self.layout.lane_width_m


def _bezier(p0: np.ndarray, c: np.ndarray, p1: np.ndarray, step: float = 1.0) -> np.ndarray:
    approx = np.linalg.norm(c - p0) + np.linalg.norm(p1 - c)
    n = max(8, int(np.ceil(approx / step)) + 1)
    t = np.linspace(0, 1, n)[:, None]
    return (1 - t) ** 2 * p0 + 2 * (1 - t) * t * c + t ** 2 * p1


def _fillet(p0: np.ndarray, corner: np.ndarray, p1: np.ndarray, step: float = 1.0) -> np.ndarray:
    """A 90-degree turn from ``p0`` to ``p1`` whose tangents meet at ``corner``: a circular arc of
    the largest radius that fits (the shorter leg), joined by straight pieces to the longer leg.
    Constant curvature, so a car steering a fixed radius can follow it."""
    a, b = corner - p0, p1 - corner
    la, lb = float(np.linalg.norm(a)), float(np.linalg.norm(b))
    ua, ub = a / la, b / lb
    r = min(la, lb)
    t0 = corner - ua * r                      # arc start, on the incoming leg
    t1 = corner + ub * r                      # arc end, on the outgoing leg
    centre = t0 + (t1 - corner)               # the corner reflected through the chord's midpoint
    a0 = np.arctan2(*(t0 - centre)[::-1])
    a1 = np.arctan2(*(t1 - centre)[::-1])
    da = (a1 - a0 + np.pi) % (2 * np.pi) - np.pi
    n = max(6, int(np.ceil(abs(da) * r / step)) + 1)
    ang = a0 + da * np.linspace(0, 1, n)
    arc = centre + r * np.stack([np.cos(ang), np.sin(ang)], -1)
    parts = []
    if la - r > 1e-6:
        parts.append(_line(p0, t0, step)[:-1])
    parts.append(arc)
    if lb - r > 1e-6:
        parts.append(_line(t1, p1, step)[1:])
    return np.vstack(parts)


def _line(p0: np.ndarray, p1: np.ndarray, step: float = 1.0) -> np.ndarray:
    n = max(2, int(np.ceil(np.linalg.norm(p1 - p0) / step)) + 1)
    t = np.linspace(0, 1, n)[:, None]
    return p0 + (p1 - p0) * t


def _rect(center: np.ndarray, u: np.ndarray, half_len: float, half_w: float) -> np.ndarray:
    r = np.array([u[1], -u[0]])
    c = np.asarray(center, dtype=np.float64)
    q = np.array([c - u * half_len - r * half_w, c + u * half_len - r * half_w,
                  c + u * half_len + r * half_w, c - u * half_len + r * half_w])
    return _ccw(q)


def _ccw(poly: np.ndarray) -> np.ndarray:
    x, y = poly[:, 0], poly[:, 1]
    area = 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)
    return poly if area >= 0 else poly[::-1].copy()


def _aabb(x0, y0, x1, y1) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)


def _dashes(p0: np.ndarray, p1: np.ndarray, width: float, dash: float, gap: float) -> list[np.ndarray]:
    d = p1 - p0
    L = float(np.linalg.norm(d))
    u = d / max(L, 1e-9)
    out = []
    s = gap / 2
    while s + dash <= L:
        c = p0 + u * (s + dash / 2)
        out.append(_rect(c, u, dash / 2, width / 2))
        s += dash + gap
    return out


def generate_town(seed: int, layout: TownLayout = TownLayout()) -> Town:
    """Generate the town of ``seed`` (deterministic: same seed, same town, bit for bit)."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x70E7]))
    nx, ny, w = layout.nx, layout.ny, layout.lane_width_m
    xs = np.concatenate([[0.0], np.cumsum(rng.uniform(layout.block_min_m, layout.block_max_m, nx - 1))])
    ys = np.concatenate([[0.0], np.cumsum(rng.uniform(layout.block_min_m, layout.block_max_m, ny - 1))])
    xs = np.round(xs - xs.mean(), 1)
    ys = np.round(ys - ys.mean(), 1)
    grid_index = [(i, j) for j in range(ny) for i in range(nx)]
    nid = {g: k for k, g in enumerate(grid_index)}
    nodes = np.array([[xs[i], ys[j]] for i, j in grid_index])
    n_major = 2 if rng.random() < 0.35 and min(nx, ny) >= 4 else 1
    major_x = set(int(v) for v in rng.choice(np.arange(ny), size=n_major, replace=False))
    major_y = set(int(v) for v in rng.choice(np.arange(nx), size=n_major, replace=False))

    arms: list[dict[int, int]] = [dict() for _ in grid_index]
    for k, (i, j) in enumerate(grid_index):
        for d, (di, dj) in enumerate([(1, 0), (0, 1), (-1, 0), (0, -1)]):
            g = (i + di, j + dj)
            if g in nid:
                arms[k][d] = nid[g]
    # remove a few interior links between 4-way nodes, on minor roads only, making T junctions
    interior_links = []
    for k, (i, j) in enumerate(grid_index):
        for d in (0, 1):
            q = arms[k].get(d)
            if q is None:
                continue
            minor = (j not in major_x) if d == 0 else (i not in major_y)
            if minor and len(arms[k]) == 4 and len(arms[q]) == 4:
                interior_links.append((k, d, q))
    rng.shuffle(interior_links)
    removed = 0
    for k, d, q in interior_links:
        if removed >= layout.removed_links:
            break
        if len(arms[k]) == 4 and len(arms[q]) == 4:
            del arms[k][d]
            del arms[q][(d + 2) % 4]
            removed += 1

    def n_lanes(p: int, d: int) -> int:
        i, j = grid_index[p]
        return (2 if j in major_x else 1) if d in (0, 2) else (2 if i in major_y else 1)

    # half-size of each node's box: the half width of the crossing road plus a margin
    extent = np.zeros((len(grid_index), 2))
    for k in range(len(grid_index)):
        hx = max([n_lanes(k, d) * w for d in (1, 3) if d in arms[k]], default=0.0)
        hy = max([n_lanes(k, d) * w for d in (0, 2) if d in arms[k]], default=0.0)
        extent[k] = (hx + layout.box_margin_m, hy + layout.box_margin_m)

    def ext(p: int, d: int) -> float:
        return extent[p][0] if d in (0, 2) else extent[p][1]

    net = RoadNetwork()
    polylines: list[np.ndarray] = []
    infos: list[LaneInfo] = []
    road_lane: dict[tuple[int, int, int], int] = {}   # (p, q, k) -> lane index

    def add_lane(key, pts, kind, **kw) -> int:
        idx = len(polylines)
        polylines.append(pts)
        infos.append(LaneInfo(index=idx, key=key, width=w, successors=[], kind=kind, **kw))
        if kind == "road" or kw.get("turn") == "straight":
            lane = StraightLane(pts[0], pts[-1], width=w, line_types=(LineType.NONE, LineType.NONE))
        else:
            lane = PolyLaneFixedWidth([tuple(p) for p in pts], width=w, line_types=(LineType.NONE, LineType.NONE))
        net.add_lane(key[0], key[1], lane)
        return idx

    for p in range(len(grid_index)):
        for d, q in sorted(arms[p].items()):
            u = DIRS[d]
            r = np.array([u[1], -u[0]])
            for k in range(n_lanes(p, d)):
                off = (k + 0.5) * w
                a = nodes[p] + u * ext(p, d) + r * off
                b = nodes[q] - u * ext(q, d) + r * off
                road_lane[(p, q, k)] = add_lane((f"o{p}_{q}", f"i{q}_{p}", k), _line(a, b, 2.0), "road",
                                                node=q, start_node=p)

    # connectors
    connector_count: dict[tuple[str, str], int] = {}
    for c in range(len(grid_index)):
        for din, p in arms[c].items():
            u_in = -DIRS[din]                      # travelling from p towards c
            n_in = n_lanes(c, din)
            moves: dict[int, list[tuple[int, int, str]]] = {k: [] for k in range(n_in)}
            for dout, q in arms[c].items():
                if q == p:
                    continue
                u_out = DIRS[dout]
                cross = u_in[0] * u_out[1] - u_in[1] * u_out[0]
                turn = "straight" if abs(cross) < 0.5 else ("left" if cross > 0 else "right")
                n_out = n_lanes(c, dout)
                if turn == "straight":
                    for k in range(n_in):
                        moves[k].append((q, min(k, n_out - 1), turn))
                elif turn == "right":
                    moves[n_in - 1].append((q, n_out - 1, turn))
                else:
                    moves[0].append((q, 0, turn))
            for k in range(n_in):
                if not moves[k]:
                    for dout, q in arms[c].items():
                        if q != p:
                            u_out = DIRS[dout]
                            cross = u_in[0] * u_out[1] - u_in[1] * u_out[0]
                            turn = "left" if cross > 0 else "right"
                            moves[k].append((q, min(k, n_lanes(c, dout) - 1), turn))
            prio_road = 2 if n_in == 2 or (grid_index[c][1] in major_x and din in (0, 2)) or (grid_index[c][0] in major_y and din in (1, 3)) else 1
            # minor/minor crossings: the east-west road goes first
            ew_bonus = 1 if din in (0, 2) else 0
            for k in range(n_in):
                lin = road_lane[(p, c, k)]
                for j, (q, m, turn) in enumerate(moves[k]):
                    lout = road_lane[(c, q, m)]
                    s0 = polylines[lin][-1]
                    e0 = polylines[lout][0]
                    if turn == "straight":
                        pts = _line(s0, e0, 1.0)
                    else:
                        u_out = (polylines[lout][1] - e0) / np.linalg.norm(polylines[lout][1] - e0)
                        t = float(np.dot(e0 - s0, u_in))
                        ctrl = s0 + u_in * t
                        pts = _fillet(s0, ctrl, e0, 1.0)
                    prio = 4 * prio_road + 2 * ew_bonus + (0 if turn == "left" else 1)
                    key = (f"i{c}_{p}", f"o{c}_{q}")
                    n_same = connector_count.get(key, 0)
                    connector_count[key] = n_same + 1
                    ci = add_lane((*key, n_same), pts, "connector", turn=turn, node=c, start_node=c, priority=prio)
                    infos[lin].successors.append(ci)
                    infos[ci].successors.append(lout)

    table = LaneTable(polylines)

    # conflicts between connectors of one node: paths closer than a car's width, or merging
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
    # A body as three discs (centres 3 m apart, radius 1.45 m) covers vehicles up to 9 x 2.5 m;
    # two connectors conflict when the discs swept along them ever touch, or when they merge.
    def swept(c: int) -> np.ndarray:
        p = table.polyline(c)
        h = table.seg_heading[table.point_offset[c]:table.point_offset[c + 1]]
        u = np.stack([np.cos(h), np.sin(h)], -1)
        return np.concatenate([p - 3.0 * u, p, p + 3.0 * u])

    for c, cons in by_node.items():
        discs = {a: swept(a) for a in cons}
        for a_i, a in enumerate(cons):
            for b in cons[a_i + 1:]:
                if pred[a] == pred[b]:
                    continue  # same approach lane: they only diverge (followers see the sibling)
                d = np.linalg.norm(discs[a][:, None, :] - discs[b][None, :, :], axis=-1)
                if d.min() < 2.9 or infos[a].successors[0] == infos[b].successors[0]:
                    conflicts[a].add(b)
                    conflicts[b].add(a)

    # crosswalks on every arm, just outside the box
    sw = layout.sidewalk_width_m
    cwl = layout.crosswalk_length_m
    crosswalks: list[Crosswalk] = []
    for c in range(len(grid_index)):
        for d, q in sorted(arms[c].items()):
            u = DIRS[d]
            r = np.array([u[1], -u[0]])
            hw = n_lanes(c, d) * w
            mid = nodes[c] + u * (ext(c, d) + cwl / 2)
            quad = _rect(mid, u, cwl / 2, hw)
            ends = np.array([mid + r * (hw + sw / 2), mid - r * (hw + sw / 2)])
            cw = Crosswalk(node=c, arm=q, quad=quad, ends=ends)
            ci = len(crosswalks)
            for k in range(n_lanes(c, d)):
                dep = road_lane[(c, q, k)]
                app = road_lane[(q, c, k)]
                cw.lanes += [dep, app]
                infos[dep].crosswalks = (infos[dep].crosswalks or []) + [(ci, 0.0, cwl)]
                L = table.length[app]
                infos[app].crosswalks = (infos[app].crosswalks or []) + [(ci, L - cwl, L)]
                infos[app].stop_back_m = cwl + 0.5
            crosswalks.append(cw)

    # pedestrian graph: a corner point per quadrant of each node, plus the crosswalk landings
    ped_pts: list[np.ndarray] = []
    ped_edges: list[list[tuple[int, int]]] = []

    def ped_point(xy) -> int:
        ped_pts.append(np.asarray(xy, dtype=np.float64))
        ped_edges.append([])
        return len(ped_pts) - 1

    def link(a: int, b: int, cw: int = -1) -> None:
        ped_edges[a].append((b, cw))
        ped_edges[b].append((a, cw))

    corner = {}
    for c in range(len(grid_index)):
        hx, hy = extent[c] - layout.box_margin_m
        for sx in (1, -1):
            for sy in (1, -1):
                corner[(c, sx, sy)] = ped_point(nodes[c] + [sx * (hx + sw / 2), sy * (hy + sw / 2)])
    landing = {}
    for ci, cw in enumerate(crosswalks):
        c = cw.node
        a, b = (ped_point(cw.ends[0]), ped_point(cw.ends[1]))
        link(a, b, ci)
        for pidx, end in ((a, cw.ends[0]), (b, cw.ends[1])):
            sx = 1 if end[0] > nodes[c][0] else -1
            sy = 1 if end[1] > nodes[c][1] else -1
            link(pidx, corner[(c, sx, sy)])
            d = [k for k, v in arms[c].items() if v == cw.arm][0]
            landing[(c, d, sx, sy)] = pidx
    sidewalk_edges: list[tuple[int, int, int]] = []
    edge_ids: dict[tuple[int, int], int] = {}
    for c in range(len(grid_index)):
        for d, q in arms[c].items():
            if d not in (0, 1):
                continue
            eid = edge_ids.setdefault((c, q), len(edge_ids))
            for s_ in (1, -1):
                if d == 0:   # east: north side sy=+1 and south side sy=-1
                    a = landing[(c, 0, 1, s_)]
                    b = landing[(q, 2, -1, s_)]
                else:        # north: east side sx=+1 and west side sx=-1
                    a = landing[(c, 1, s_, 1)]
                    b = landing[(q, 3, s_, -1)]
                link(a, b)
                sidewalk_edges.append((a, b, eid))
        for d in range(4):
            if d in arms[c]:
                continue
            # no arm on this side: the two corners on that side are joined by a sidewalk
            if d == 0:
                link(corner[(c, 1, 1)], corner[(c, 1, -1)])
            elif d == 2:
                link(corner[(c, -1, 1)], corner[(c, -1, -1)])
            elif d == 1:
                link(corner[(c, 1, 1)], corner[(c, -1, 1)])
            else:
                link(corner[(c, 1, -1)], corner[(c, -1, -1)])

    # ---------------------------------------------------------------- the static scene
    roads, sidewalks, stripes, white, yellow, drivable = [], [], [], [], [], []
    for c in range(len(grid_index)):
        hx, hy = extent[c]
        box = _aabb(nodes[c][0] - hx, nodes[c][1] - hy, nodes[c][0] + hx, nodes[c][1] + hy)
        roads.append(box)
        drivable.append(box)
        hxr, hyr = hx - layout.box_margin_m, hy - layout.box_margin_m
        for d in range(4):
            u = DIRS[d]
            if d in arms[c]:
                continue
            # sidewalk across a side without an arm
            if d in (0, 2):
                x0 = nodes[c][0] + u[0] * hx
                x1 = nodes[c][0] + u[0] * (hxr + sw)
                sidewalks.append(_aabb(min(x0, x1) - 0.0, nodes[c][1] - hyr - sw, max(x0, x1), nodes[c][1] + hyr + sw))
            else:
                y0 = nodes[c][1] + u[1] * hy
                y1 = nodes[c][1] + u[1] * (hyr + sw)
                sidewalks.append(_aabb(nodes[c][0] - hxr - sw, min(y0, y1), nodes[c][0] + hxr + sw, max(y0, y1)))
    for (c, q), eid in edge_ids.items():
        d = [k for k, v in arms[c].items() if v == q][0]
        u = DIRS[d]
        r = np.array([u[1], -u[0]])
        hw = n_lanes(c, d) * w
        a = nodes[c] + u * extent[c][0 if d == 0 else 1]
        b = nodes[q] - u * extent[q][0 if d == 0 else 1]
        L = float(np.linalg.norm(b - a))
        mid = (a + b) / 2
        rr = _rect(mid, u, L / 2, hw)
        roads.append(rr)
        drivable.append(rr)
        full_a, full_b = nodes[c], nodes[q]
        Lf = float(np.linalg.norm(full_b - full_a))
        midf = (full_a + full_b) / 2
        for s_ in (1, -1):
            sidewalks.append(_rect(midf + r * s_ * (hw + sw / 2), u, Lf / 2, sw / 2))
        # markings: centre line (yellow), lane separators (white dashed), edge lines, stop lines
        a_m = a + u * (cwl + 1.0)
        b_m = b - u * (cwl + 1.0)
        Lm = float(np.linalg.norm(b_m - a_m))
        if Lm > 2:
            midm = (a_m + b_m) / 2
            yellow.append(_rect(midm + r * 0.12, u, Lm / 2, 0.06))
            yellow.append(_rect(midm - r * 0.12, u, Lm / 2, 0.06))
            for s_ in (1, -1):
                white.append(_rect(midm + r * s_ * (hw - 0.25), u, Lm / 2, 0.08))
                if n_lanes(c, d) == 2:
                    white += _dashes(a_m + r * s_ * w, b_m + r * s_ * w, 0.14, 3.0, 6.0)
        # stop lines across the approach lanes at both ends
        for node_end, sgn in ((q, 1), (c, -1)):
            end_pt = b if sgn == 1 else a
            uu = u * sgn
            rr_ = np.array([uu[1], -uu[0]])
            sl = end_pt - uu * (cwl + 0.5)
            white.append(_rect(sl + rr_ * hw / 2, uu, 0.2, hw / 2 - 0.1))
    for ci, cw in enumerate(crosswalks):
        u = DIRS[[k for k, v in arms[cw.node].items() if v == cw.arm][0]]
        r = np.array([u[1], -u[0]])
        hw = n_lanes(cw.node, [k for k, v in arms[cw.node].items() if v == cw.arm][0]) * w
        mid = cw.quad.mean(axis=0)
        n_str = int(hw * 2 / 1.0)
        for t in np.linspace(-hw + 0.5, hw - 0.5, n_str):
            stripes.append(_rect(mid + r * t, u, cwl / 2 - 0.2, 0.25))

    # buildings inside each block and around the town, standing back from the sidewalks
    fps, hts, cols = [], [], []
    xmin, xmax = xs.min(), xs.max()
    ymin, ymax = ys.min(), ys.max()
    margin = 2 * w + sw + layout.building_setback_m
    col_edges_x = list(xs)
    col_edges_y = list(ys)
    cells = []
    for a_i in range(-1, nx):
        for b_j in range(-1, ny):
            x0 = col_edges_x[a_i] if a_i >= 0 else xmin - 45.0
            x1 = col_edges_x[a_i + 1] if a_i + 1 < nx else xmax + 45.0
            y0 = col_edges_y[b_j] if b_j >= 0 else ymin - 45.0
            y1 = col_edges_y[b_j + 1] if b_j + 1 < ny else ymax + 45.0
            cells.append((a_i, b_j, x0, x1, y0, y1))
    road_rects = roads + sidewalks

    def clear_of_roads(fp: np.ndarray) -> bool:
        lo, hi = fp.min(0), fp.max(0)
        for rp in road_rects:
            rlo, rhi = rp.min(0), rp.max(0)
            if lo[0] < rhi[0] + 0.5 and hi[0] > rlo[0] - 0.5 and lo[1] < rhi[1] + 0.5 and hi[1] > rlo[1] - 0.5:
                return False
        return True

    palette = np.array([[176, 164, 148], [150, 120, 100], [190, 190, 180], [120, 110, 120],
                        [200, 180, 150], [140, 150, 160], [170, 100, 80], [210, 205, 195]])
    for a_i, b_j, x0, x1, y0, y1 in cells:
        bx0, bx1 = x0 + margin, x1 - margin
        by0, by1 = y0 + margin, y1 - margin
        if bx1 - bx0 < 8 or by1 - by0 < 8:
            continue
        depth = min(14.0, (by1 - by0) / 2 - 1, (bx1 - bx0) / 2 - 1)
        # a row of buildings along each of the four sides of the block
        for side in range(4):
            if side in (0, 1):   # south and north sides run along x
                lo_, hi_ = bx0, bx1
            else:
                lo_, hi_ = by0 + depth + 1, by1 - depth - 1
            t = lo_
            while t < hi_ - 5:
                width_b = min(rng.uniform(8, 22), hi_ - t)
                dpt = rng.uniform(0.6, 1.0) * depth
                if side == 0:
                    fp = _aabb(t, by0, t + width_b, by0 + dpt)
                elif side == 1:
                    fp = _aabb(t, by1 - dpt, t + width_b, by1)
                elif side == 2:
                    fp = _aabb(bx0, t, bx0 + dpt, t + width_b)
                else:
                    fp = _aabb(bx1 - dpt, t, bx1, t + width_b)
                if width_b > 4 and clear_of_roads(fp):
                    fps.append(fp)
                    hts.append(rng.uniform(6, 28))
                    cols.append(palette[rng.integers(len(palette))] + rng.integers(-15, 16, 3))
                t += width_b + rng.uniform(1.0, 5.0)
    all_pts = np.vstack([np.vstack(roads), np.vstack(sidewalks)] + ([np.vstack(fps)] if fps else []))
    bounds = (float(all_pts[:, 0].min()) - 5, float(all_pts[:, 1].min()) - 5,
              float(all_pts[:, 0].max()) + 5, float(all_pts[:, 1].max()) + 5)
    scene = StaticScene(
        bounds=bounds, sidewalks=sidewalks, roads=roads, crosswalk_stripes=stripes,
        markings_white=white, markings_yellow=yellow,
        building_footprints=np.array(fps).reshape(-1, 4, 2),
        building_heights=np.array(hts, dtype=np.float64),
        building_colors=np.clip(np.array(cols).reshape(-1, 3), 0, 255).astype(np.uint8),
    )
    for li in infos:
        li.crosswalks = li.crosswalks or []
    return Town(
        seed=int(seed), layout=layout, nodes=nodes, grid_index=grid_index, arms=arms,
        major_x=major_x, major_y=major_y, extent=extent, lanes=table, lane_info=infos,
        conflicts=conflicts, crosswalks=crosswalks, ped_nodes=np.array(ped_pts), ped_edges=ped_edges,
        ped_sidewalk_edges=sidewalk_edges, drivable=drivable, scene=scene, network=net,
    )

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
  Between the outer driving lane and the kerb runs a parking strip (``parking_lane_m``, part of
  the drivable asphalt; :mod:`.parked` puts the parked cars there). Sidewalks run along both
  sides of every road; buildings stand back from the sidewalks.

The lanes are registered in a highway-env :class:`~highway_env.road.road.RoadNetwork` (so the
usual highway-env tools work on ``town.network``) and compiled into a :class:`LaneTable` for the
simulator. Road lanes are named ``(f"o{p}_{q}", f"i{q}_{p}", k)``: from the exit of node ``p``
towards ``q`` to the entry of ``q`` from ``p``, lane ``k`` counted from the centre line outwards.
Connectors inside node ``c`` are ``(f"i{c}_{p}", f"o{c}_{q}", k)``.

:func:`generate_town` runs the phases in order: the grid (:mod:`.town_grid`), the lane graph
and crosswalks (:mod:`.town_lanes`), the pedestrian graph (here), the ground and the buildings
(:mod:`.town_scene`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from highway_env.road.road import RoadNetwork

from .lanes import LaneInfo, LaneTable
from .parked import KerbSlots, kerb_slots
from .scene import StaticScene
from .town_grid import DIRS, TownGrid, TownLayout, build_grid
from .town_lanes import Crosswalk, add_crosswalks, build_lanes
from .town_scene import build_buildings, build_ground, static_scene

__all__ = ["DIRS", "TownLayout", "Crosswalk", "Town", "generate_town"]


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
    parking: KerbSlots                     # where cars may park (:mod:`.parked`)

    def road_lanes_each_way(self, p: int, q: int) -> int:
        """Driving lanes each way of the road between neighbours ``p`` and ``q``."""
        i = 0 if self.grid_index[p][1] == self.grid_index[q][1] else 1
        major = (self.grid_index[p][1] in self.major_x) if i == 0 else (self.grid_index[p][0] in self.major_y)
        return 2 if major else 1

    def road_half_width(self, p: int, q: int) -> float:
        """Centre line to kerb of the road between ``p`` and ``q`` (driving lanes and parking strip)."""
        return self.road_lanes_each_way(p, q) * self.layout.lane_width_m + self.layout.parking_lane_m


def generate_town(seed: int, layout: TownLayout = TownLayout()) -> Town:
    """Generate the town of ``seed`` (deterministic: same seed, same town, bit for bit)."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x70E7]))
    grid = build_grid(rng, layout)
    lanes = build_lanes(grid)
    crosswalks = add_crosswalks(grid, lanes)
    peds = _PedestrianGraph(grid, crosswalks)
    ground = build_ground(grid, crosswalks, peds.edge_ids)
    scene = static_scene(ground, *build_buildings(rng, grid, ground))
    for li in lanes.infos:
        li.crosswalks = li.crosswalks or []
    return Town(
        seed=int(seed), layout=layout, nodes=grid.nodes, grid_index=grid.grid_index, arms=grid.arms,
        major_x=grid.major_x, major_y=grid.major_y, extent=grid.extent, lanes=lanes.table,
        lane_info=lanes.infos, conflicts=lanes.conflicts, crosswalks=crosswalks,
        ped_nodes=np.array(peds.points), ped_edges=peds.edges, ped_sidewalk_edges=peds.sidewalk_edges,
        drivable=ground.drivable, scene=scene, network=lanes.net,
        parking=kerb_slots(seed, layout, lanes.table, lanes.infos),
    )


class _PedestrianGraph:
    """Where pedestrians walk: a corner point per quadrant of each node, the two landings of
    every crosswalk (joined across it), the long sidewalk edges along every road, and the
    sidewalk across a side of a node without an arm.

    Attributes:
        points: ``float[2]`` per graph point. edges: per point, ``(neighbour, crosswalk index or -1)``.
        sidewalk_edges: ``(a, b, road id)`` of the long sidewalk edges. edge_ids: ``(node, east
        or north neighbour) -> road id``.
    """

    def __init__(self, grid: TownGrid, crosswalks: list[Crosswalk]) -> None:
        self.points: list[np.ndarray] = []
        self.edges: list[list[tuple[int, int]]] = []
        self.sidewalk_edges: list[tuple[int, int, int]] = []
        self.edge_ids: dict[tuple[int, int], int] = {}
        sw = grid.layout.sidewalk_width_m
        corner = {}
        for c in range(len(grid.grid_index)):
            hx, hy = grid.extent[c] - grid.layout.box_margin_m
            for sx in (1, -1):
                for sy in (1, -1):
                    corner[(c, sx, sy)] = self._point(grid.nodes[c] + [sx * (hx + sw / 2), sy * (hy + sw / 2)])
        landing = self._landings(grid, crosswalks, corner)
        for c in range(len(grid.grid_index)):
            self._sidewalks(grid, c, landing)
            self._closed_sides(grid, c, corner)

    def _point(self, xy) -> int:
        self.points.append(np.asarray(xy, dtype=np.float64))
        self.edges.append([])
        return len(self.points) - 1

    def _link(self, a: int, b: int, cw: int = -1) -> None:
        self.edges[a].append((b, cw))
        self.edges[b].append((a, cw))

    def _landings(self, grid: TownGrid, crosswalks: list[Crosswalk], corner: dict) -> dict:
        """Both landings of every crosswalk, linked across it and to their corner points;
        returns ``(node, arm direction, sx, sy) -> landing point``."""
        landing = {}
        for ci, cw in enumerate(crosswalks):
            c = cw.node
            a, b = (self._point(cw.ends[0]), self._point(cw.ends[1]))
            self._link(a, b, ci)
            for pidx, end in ((a, cw.ends[0]), (b, cw.ends[1])):
                sx = 1 if end[0] > grid.nodes[c][0] else -1
                sy = 1 if end[1] > grid.nodes[c][1] else -1
                self._link(pidx, corner[(c, sx, sy)])
                landing[(c, grid.direction(c, cw.arm), sx, sy)] = pidx
        return landing

    def _sidewalks(self, grid: TownGrid, c: int, landing: dict) -> None:
        """The sidewalks on both sides of the roads from node ``c`` east and north."""
        for d, q in grid.arms[c].items():
            if d not in (0, 1):
                continue
            eid = self.edge_ids.setdefault((c, q), len(self.edge_ids))
            for s_ in (1, -1):
                if d == 0:   # east: north side sy=+1 and south side sy=-1
                    a = landing[(c, 0, 1, s_)]
                    b = landing[(q, 2, -1, s_)]
                else:        # north: east side sx=+1 and west side sx=-1
                    a = landing[(c, 1, s_, 1)]
                    b = landing[(q, 3, s_, -1)]
                self._link(a, b)
                self.sidewalk_edges.append((a, b, eid))

    def _closed_sides(self, grid: TownGrid, c: int, corner: dict) -> None:
        """No arm on a side: the two corners on that side are joined by a sidewalk."""
        for d in range(4):
            if d in grid.arms[c]:
                continue
            if d == 0:
                self._link(corner[(c, 1, 1)], corner[(c, 1, -1)])
            elif d == 2:
                self._link(corner[(c, -1, 1)], corner[(c, -1, -1)])
            elif d == 1:
                self._link(corner[(c, 1, 1)], corner[(c, -1, 1)])
            else:
                self._link(corner[(c, 1, -1)], corner[(c, -1, -1)])

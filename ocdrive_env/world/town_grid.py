"""The grid of a procedural town: intersection nodes, their arms, major roads and box sizes.

Phase 1 of :func:`~ocdrive_env.world.town.generate_town`: ``nx x ny`` nodes on a grid whose
block lengths vary; one row and one column (sometimes two) are major roads with two lanes each
way, the others minor roads with one lane each way; a few interior links between 4-way nodes
on minor roads are removed, making T junctions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DIRS = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])  # E, N, W, S
"""Unit vector of each arm direction: 0 east, 1 north, 2 west, 3 south."""
_STEPS = [(1, 0), (0, 1), (-1, 0), (0, -1)]   # grid step (di, dj) of each direction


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
    parking_lane_m: float = 2.4
    """Width of the parking strip between the outer driving lane and the kerb, on both sides of
    every road (0: none). Driving lanes keep their place relative to the centre line; the
    kerbs, sidewalks, crosswalks, node boxes and buildings stand this much further out. 2.4 m
    holds a 2.1 m wide van with 0.1 m to the kerb and 0.2 m to the lane."""


@dataclass
class TownGrid:
    """The nodes of a town and how they connect.

    Attributes:
        xs, ys: ``float[nx]``, ``float[ny]`` grid line coordinates (centred on 0).
        grid_index: ``(i, j)`` of each node. nodes: ``float[N, 2]`` node centres.
        major_x: rows ``j`` that are major east-west roads; major_y: columns ``i`` that are
            major north-south roads.
        arms: per node, direction (0 E, 1 N, 2 W, 3 S) -> neighbour node.
        extent: ``float[N, 2]`` half-size of each node's box along x, y.
    """

    layout: TownLayout
    xs: np.ndarray
    ys: np.ndarray
    grid_index: list[tuple[int, int]]
    nodes: np.ndarray
    major_x: set[int]
    major_y: set[int]
    arms: list[dict[int, int]]
    extent: np.ndarray | None = None

    def n_lanes(self, p: int, d: int) -> int:
        """Lanes each way of the road leaving node ``p`` in direction ``d``."""
        i, j = self.grid_index[p]
        return (2 if j in self.major_x else 1) if d in (0, 2) else (2 if i in self.major_y else 1)

    def half_width(self, p: int, d: int) -> float:
        """Centre line to kerb of the road leaving node ``p`` in direction ``d``: its driving
        lanes and the parking strip."""
        return self.n_lanes(p, d) * self.layout.lane_width_m + self.layout.parking_lane_m

    def ext(self, p: int, d: int) -> float:
        """Half-size of node ``p``'s box along direction ``d``."""
        return self.extent[p][0] if d in (0, 2) else self.extent[p][1]

    def direction(self, c: int, q: int) -> int:
        """The direction of node ``c``'s arm towards neighbour ``q``."""
        return [k for k, v in self.arms[c].items() if v == q][0]


def build_grid(rng: np.random.Generator, layout: TownLayout) -> TownGrid:
    """The grid of a town, drawn from ``rng`` (block lengths, major roads, removed links)."""
    nx, ny = layout.nx, layout.ny
    xs = np.concatenate([[0.0], np.cumsum(rng.uniform(layout.block_min_m, layout.block_max_m, nx - 1))])
    ys = np.concatenate([[0.0], np.cumsum(rng.uniform(layout.block_min_m, layout.block_max_m, ny - 1))])
    xs = np.round(xs - xs.mean(), 1)
    ys = np.round(ys - ys.mean(), 1)
    grid_index = [(i, j) for j in range(ny) for i in range(nx)]
    nodes = np.array([[xs[i], ys[j]] for i, j in grid_index])
    n_major = 2 if rng.random() < 0.35 and min(nx, ny) >= 4 else 1
    major_x = set(int(v) for v in rng.choice(np.arange(ny), size=n_major, replace=False))
    major_y = set(int(v) for v in rng.choice(np.arange(nx), size=n_major, replace=False))
    arms = _arms(rng, layout, grid_index, major_x, major_y)
    grid = TownGrid(layout=layout, xs=xs, ys=ys, grid_index=grid_index, nodes=nodes, major_x=major_x,
                    major_y=major_y, arms=arms)
    grid.extent = _extents(grid)
    return grid


def _arms(rng: np.random.Generator, layout: TownLayout, grid_index: list[tuple[int, int]],
          major_x: set[int], major_y: set[int]) -> list[dict[int, int]]:
    """Every node's neighbours, less ``removed_links`` random interior links between 4-way
    nodes, on minor roads only (making T junctions)."""
    nid = {g: k for k, g in enumerate(grid_index)}
    arms: list[dict[int, int]] = [dict() for _ in grid_index]
    for k, (i, j) in enumerate(grid_index):
        for d, (di, dj) in enumerate(_STEPS):
            g = (i + di, j + dj)
            if g in nid:
                arms[k][d] = nid[g]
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
    return arms


def _extents(grid: TownGrid) -> np.ndarray:
    """Half-size of each node's box: the half width (kerb to kerb) of the crossing road plus a margin."""
    margin = grid.layout.box_margin_m
    extent = np.zeros((len(grid.grid_index), 2))
    for k in range(len(grid.grid_index)):
        hx = max([grid.half_width(k, d) for d in (1, 3) if d in grid.arms[k]], default=0.0)
        hy = max([grid.half_width(k, d) for d in (0, 2) if d in grid.arms[k]], default=0.0)
        extent[k] = (hx + margin, hy + margin)
    return extent

"""What a procedural town looks like: asphalt, sidewalks, markings, zebra stripes and buildings.

The last phases of :func:`~ocdrive_env.world.town.generate_town`: every node box and road is
asphalt with sidewalks along both sides (and across a side without an arm); roads get a double
yellow centre line, white edge lines, dashed lane separators on major roads and stop lines;
every crosswalk gets zebra stripes; buildings stand back from the sidewalks inside each block
and around the town.
"""

from __future__ import annotations

import numpy as np

from .geometry import aabb, dashes, oriented_rect
from .scene import StaticScene
from .town_grid import DIRS, TownGrid
from .town_lanes import Crosswalk

BUILDING_PALETTE = np.array([[176, 164, 148], [150, 120, 100], [190, 190, 180], [120, 110, 120],
                             [200, 180, 150], [140, 150, 160], [170, 100, 80], [210, 205, 195]])
OUTSKIRTS_M = 45.0
"""Depth of the ring of blocks around the town."""


class Ground:
    """The town's ground polygons (each ``float64[n, 2]``) by layer, and the drivable quads."""

    def __init__(self) -> None:
        self.roads: list[np.ndarray] = []
        self.sidewalks: list[np.ndarray] = []
        self.stripes: list[np.ndarray] = []
        self.white: list[np.ndarray] = []
        self.yellow: list[np.ndarray] = []
        self.drivable: list[np.ndarray] = []


def build_ground(grid: TownGrid, crosswalks: list[Crosswalk], edge_ids: dict[tuple[int, int], int]) -> Ground:
    """The node boxes, then the roads ``edge_ids`` (node pair -> road id), then the zebra stripes."""
    ground = Ground()
    _node_boxes(grid, ground)
    for (c, q) in edge_ids:
        _road(grid, ground, c, q)
    _zebra_stripes(grid, ground, crosswalks)
    return ground


def _node_boxes(grid: TownGrid, ground: Ground) -> None:
    """Each node's asphalt box, and a sidewalk across every side without an arm."""
    sw, margin = grid.layout.sidewalk_width_m, grid.layout.box_margin_m
    for c in range(len(grid.grid_index)):
        hx, hy = grid.extent[c]
        nx_, ny_ = grid.nodes[c]
        box = aabb(nx_ - hx, ny_ - hy, nx_ + hx, ny_ + hy)
        ground.roads.append(box)
        ground.drivable.append(box)
        hxr, hyr = hx - margin, hy - margin
        for d in range(4):
            u = DIRS[d]
            if d in grid.arms[c]:
                continue
            if d in (0, 2):
                x0 = nx_ + u[0] * hx
                x1 = nx_ + u[0] * (hxr + sw)
                ground.sidewalks.append(aabb(min(x0, x1) - 0.0, ny_ - hyr - sw, max(x0, x1), ny_ + hyr + sw))
            else:
                y0 = ny_ + u[1] * hy
                y1 = ny_ + u[1] * (hyr + sw)
                ground.sidewalks.append(aabb(nx_ - hxr - sw, min(y0, y1), nx_ + hxr + sw, max(y0, y1)))


def _road(grid: TownGrid, ground: Ground, c: int, q: int) -> None:
    """The road from node ``c`` east or north to ``q``: asphalt, sidewalks along the full length,
    markings (centre line yellow, lane separators white dashed, edge lines) and stop lines."""
    w, sw, cwl = grid.layout.lane_width_m, grid.layout.sidewalk_width_m, grid.layout.crosswalk_length_m
    d = grid.direction(c, q)
    u = DIRS[d]
    r = np.array([u[1], -u[0]])
    hw = grid.half_width(c, d)        # centre line to kerb (the parking strip is asphalt too)
    dw = grid.n_lanes(c, d) * w       # centre line to the outer edge of the driving lanes
    a = grid.nodes[c] + u * grid.extent[c][0 if d == 0 else 1]
    b = grid.nodes[q] - u * grid.extent[q][0 if d == 0 else 1]
    L = float(np.linalg.norm(b - a))
    rr = oriented_rect((a + b) / 2, u, L / 2, hw)
    ground.roads.append(rr)
    ground.drivable.append(rr)
    full_a, full_b = grid.nodes[c], grid.nodes[q]
    Lf = float(np.linalg.norm(full_b - full_a))
    midf = (full_a + full_b) / 2
    for s_ in (1, -1):
        ground.sidewalks.append(oriented_rect(midf + r * s_ * (hw + sw / 2), u, Lf / 2, sw / 2))
    a_m = a + u * (cwl + 1.0)
    b_m = b - u * (cwl + 1.0)
    Lm = float(np.linalg.norm(b_m - a_m))
    if Lm > 2:
        midm = (a_m + b_m) / 2
        ground.yellow.append(oriented_rect(midm + r * 0.12, u, Lm / 2, 0.06))
        ground.yellow.append(oriented_rect(midm - r * 0.12, u, Lm / 2, 0.06))
        for s_ in (1, -1):
            ground.white.append(oriented_rect(midm + r * s_ * (dw - 0.25), u, Lm / 2, 0.08))
            if grid.n_lanes(c, d) == 2:
                ground.white += dashes(a_m + r * s_ * w, b_m + r * s_ * w, 0.14, 3.0, 6.0)
    # stop lines across the approach lanes at both ends
    for sgn in (1, -1):
        end_pt = b if sgn == 1 else a
        uu = u * sgn
        rr_ = np.array([uu[1], -uu[0]])
        sl = end_pt - uu * (cwl + 0.5)
        ground.white.append(oriented_rect(sl + rr_ * dw / 2, uu, 0.2, dw / 2 - 0.1))


def _zebra_stripes(grid: TownGrid, ground: Ground, crosswalks: list[Crosswalk]) -> None:
    cwl = grid.layout.crosswalk_length_m
    for cw in crosswalks:
        d = grid.direction(cw.node, cw.arm)
        u = DIRS[d]
        r = np.array([u[1], -u[0]])
        hw = grid.half_width(cw.node, d)
        mid = cw.quad.mean(axis=0)
        n_str = int(hw * 2 / 1.0)
        for t in np.linspace(-hw + 0.5, hw - 0.5, n_str):
            ground.stripes.append(oriented_rect(mid + r * t, u, cwl / 2 - 0.2, 0.25))


def _blocks(grid: TownGrid) -> list[tuple[float, float, float, float]]:
    """``(x0, x1, y0, y1)`` of every block between grid lines, and of the ring around the town."""
    xs, ys = list(grid.xs), list(grid.ys)
    nx, ny = grid.layout.nx, grid.layout.ny
    xmin, xmax, ymin, ymax = grid.xs.min(), grid.xs.max(), grid.ys.min(), grid.ys.max()
    cells = []
    for a_i in range(-1, nx):
        for b_j in range(-1, ny):
            x0 = xs[a_i] if a_i >= 0 else xmin - OUTSKIRTS_M
            x1 = xs[a_i + 1] if a_i + 1 < nx else xmax + OUTSKIRTS_M
            y0 = ys[b_j] if b_j >= 0 else ymin - OUTSKIRTS_M
            y1 = ys[b_j + 1] if b_j + 1 < ny else ymax + OUTSKIRTS_M
            cells.append((x0, x1, y0, y1))
    return cells


def _clear_of(fp: np.ndarray, rects: list[np.ndarray]) -> bool:
    """Whether footprint ``fp``'s bounding box keeps 0.5 m from every one of ``rects``'."""
    lo, hi = fp.min(0), fp.max(0)
    for rp in rects:
        rlo, rhi = rp.min(0), rp.max(0)
        if lo[0] < rhi[0] + 0.5 and hi[0] > rlo[0] - 0.5 and lo[1] < rhi[1] + 0.5 and hi[1] > rlo[1] - 0.5:
            return False
    return True


def build_buildings(rng: np.random.Generator, grid: TownGrid, ground: Ground
                    ) -> tuple[list[np.ndarray], list[float], list[np.ndarray]]:
    """A row of buildings along each of the four sides of every block, standing back from the
    roads and sidewalks: footprints ``float[4, 2]``, heights and colours, drawn from ``rng``."""
    w, sw = grid.layout.lane_width_m, grid.layout.sidewalk_width_m
    margin = 2 * w + grid.layout.parking_lane_m + sw + grid.layout.building_setback_m
    road_rects = ground.roads + ground.sidewalks
    fps, hts, cols = [], [], []
    for x0, x1, y0, y1 in _blocks(grid):
        bx0, bx1 = x0 + margin, x1 - margin
        by0, by1 = y0 + margin, y1 - margin
        if bx1 - bx0 < 8 or by1 - by0 < 8:
            continue
        depth = min(14.0, (by1 - by0) / 2 - 1, (bx1 - bx0) / 2 - 1)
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
                    fp = aabb(t, by0, t + width_b, by0 + dpt)
                elif side == 1:
                    fp = aabb(t, by1 - dpt, t + width_b, by1)
                elif side == 2:
                    fp = aabb(bx0, t, bx0 + dpt, t + width_b)
                else:
                    fp = aabb(bx1 - dpt, t, bx1, t + width_b)
                if width_b > 4 and _clear_of(fp, road_rects):
                    fps.append(fp)
                    hts.append(rng.uniform(6, 28))
                    cols.append(BUILDING_PALETTE[rng.integers(len(BUILDING_PALETTE))] + rng.integers(-15, 16, 3))
                t += width_b + rng.uniform(1.0, 5.0)
    return fps, hts, cols


def static_scene(ground: Ground, fps: list[np.ndarray], hts: list[float], cols: list[np.ndarray]) -> StaticScene:
    """The town's :class:`StaticScene`, its bounds 5 m around everything in it."""
    all_pts = np.vstack([np.vstack(ground.roads), np.vstack(ground.sidewalks)] + ([np.vstack(fps)] if fps else []))
    bounds = (float(all_pts[:, 0].min()) - 5, float(all_pts[:, 1].min()) - 5,
              float(all_pts[:, 0].max()) + 5, float(all_pts[:, 1].max()) + 5)
    return StaticScene(
        bounds=bounds, sidewalks=ground.sidewalks, roads=ground.roads, crosswalk_stripes=ground.stripes,
        markings_white=ground.white, markings_yellow=ground.yellow,
        building_footprints=np.array(fps).reshape(-1, 4, 2),
        building_heights=np.array(hts, dtype=np.float64),
        building_colors=np.clip(np.array(cols).reshape(-1, 3), 0, 255).astype(np.uint8),
    )

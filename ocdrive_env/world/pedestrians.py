"""Pedestrians: a road-user type highway-env does not have.

Pedestrians walk a graph laid on the sidewalks (corner points and zebra-crossing landings of
every intersection, joined along the blocks). At each graph point they pick a random next edge
(not straight back unless there is no other). Before a zebra crossing they wait for a gap in the
traffic; at a crossing with lights (:mod:`ocdrive_env.world.signals`) they wait for their walk
phase instead, then go when the cars that their light does not hold leave them a gap (a car
waiting at its red line does not hold them; one waiting in the box to turn does), so groups
gather at the kerb; those on the crossing when the phase ends walk on.
On a long sidewalk they now and then cross the road mid-block instead, after looking both ways. While crossing they are obstacles for the traffic (see
:mod:`ocdrive_env.world.traffic`); the ego can hit them like any road object.
"""

from __future__ import annotations

import numpy as np

from .scene import PEDESTRIAN, AgentArrays

WALK, WAIT, CROSS, WAIT_MID, CROSS_MID = 0, 1, 2, 3, 4
CROSSING_PACE = 1.25
"""Pedestrians cross the road this much faster than they walk."""

CLOTHES = np.array([
    [40, 40, 60], [180, 30, 40], [30, 90, 160], [220, 200, 60], [60, 120, 60], [200, 200, 200],
    [90, 60, 40], [150, 60, 150], [20, 20, 20], [240, 140, 40],
], dtype=np.uint8)


class Pedestrians:
    """All pedestrians of a town (structure of arrays plus a short plan of legs each).

    Args:
        ped_nodes: ``float[P, 2]`` graph points. ped_edges: per point ``(neighbour, crosswalk or -1)``.
        sidewalk_pairs: per long sidewalk edge ``(a, b)``, the edge across the road ``(a2, b2)``
            walked the same way, for mid-block crossings.
        crosswalk_centres: ``float[C, 2]``.
        rng: the world's generator.
        midblock_prob: chance, per long sidewalk edge walked, of crossing mid-block.
        lit_crosswalks: ``bool[C]`` crosswalks with pedestrian lights (see :meth:`step`'s
            ``walk``); None: none.
    """

    GIVE_UP_S = 30.0
    """At a crossing without lights, a pedestrian who waited this long for a gap turns back."""
    GIVE_UP_LIT_S = 90.0
    """At a crossing with lights, the same (longer than a cycle: they wait for their walk)."""

    def __init__(self, ped_nodes: np.ndarray, ped_edges: list[list[tuple[int, int]]],
                 sidewalk_pairs: dict[tuple[int, int], tuple[int, int]], crosswalk_centres: np.ndarray,
                 rng: np.random.Generator, midblock_prob: float = 0.15,
                 lit_crosswalks: np.ndarray | None = None) -> None:
        self.nodes, self.edges, self.pairs = ped_nodes, ped_edges, sidewalk_pairs
        self.cw_centres = crosswalk_centres
        self.rng = rng
        self.midblock_prob = midblock_prob
        self.ids = np.zeros(0, np.int64)
        self.xy = np.zeros((0, 2))
        self.heading = np.zeros(0)
        self.speed = np.zeros(0)        # walking speed when moving
        self.v = np.zeros(0)            # current speed
        self.height = np.zeros(0)
        self.color = np.zeros((0, 3), np.uint8)
        self.state = np.zeros(0, np.int64)
        self.crosswalk = np.zeros(0, np.int64)   # crosswalk waited at / being crossed, or -1
        self.waited = np.zeros(0)
        self.node: list[int] = []       # graph point last reached (or being walked away from)
        self.prev_node: list[int] = []  # the one before it (not walked straight back to)
        # legs still to walk: (goal xy, mode WALK | CROSS | CROSS_MID, crosswalk, graph point reached)
        self.plan: list[list[tuple[np.ndarray, int, int, int]]] = []
        # after a crosswalk empties, it stays closed to new walkers for a while so that the
        # waiting cars get their turn (otherwise a stream of pedestrians starves them)
        self.closed_for = np.zeros(len(crosswalk_centres))
        self.cooldown_s = 8.0
        self._busy_before = np.zeros(len(crosswalk_centres), bool)
        self.busy_for = np.zeros(len(crosswalk_centres))
        self.lit = np.zeros(len(crosswalk_centres), bool) if lit_crosswalks is None else np.asarray(lit_crosswalks, bool)

    def __len__(self) -> int:
        return len(self.ids)

    def add(self, pid: int, a: int, b: int, frac: float) -> None:
        """Place a pedestrian ``frac`` of the way along the sidewalk from point ``a`` to ``b``."""
        rng = self.rng
        p = self.nodes[a] + frac * (self.nodes[b] - self.nodes[a])
        d = self.nodes[b] - self.nodes[a]
        self.ids = np.append(self.ids, pid)
        self.xy = np.vstack([self.xy, p])
        self.heading = np.append(self.heading, np.arctan2(d[1], d[0]))
        self.speed = np.append(self.speed, rng.uniform(1.0, 1.6))
        self.v = np.append(self.v, 0.0)
        self.height = np.append(self.height, rng.uniform(1.55, 1.9))
        self.color = np.vstack([self.color, CLOTHES[rng.integers(len(CLOTHES))]])
        self.state = np.append(self.state, WALK)
        self.crosswalk = np.append(self.crosswalk, -1)
        self.waited = np.append(self.waited, 0.0)
        self.node.append(a)
        self.prev_node.append(b)
        self.plan.append([(self._edge_point(a, b, rng.uniform(-0.7, 0.7)), WALK, -1, b)])

    def _edge_point(self, a: int, b: int, off: float) -> np.ndarray:
        d = self.nodes[b] - self.nodes[a]
        left = np.array([-d[1], d[0]]) / max(float(np.hypot(d[0], d[1])), 1e-9)
        return self.nodes[b] + left * off

    def arrays(self) -> AgentArrays:
        n = len(self.ids)
        return AgentArrays(ids=self.ids.copy(), kind=np.full(n, PEDESTRIAN, np.int64), xy=self.xy.copy(),
                           heading=self.heading.copy(), length=np.full(n, 0.45), width=np.full(n, 0.55),
                           height=self.height.copy(), color=self.color.copy(), speed=self.v.copy())

    def crossing_mask(self) -> np.ndarray:
        """``bool[N]`` pedestrians on the roadway (crossing at a zebra or mid-block)."""
        return (self.state == CROSS) | (self.state == CROSS_MID)

    def crosswalk_busy(self, n_crosswalks: int) -> np.ndarray:
        """``bool[C]``: crosswalks with a pedestrian on them."""
        busy = np.zeros(n_crosswalks, bool)
        busy[self.crosswalk[self.state == CROSS]] = True
        return busy

    def on_crossings(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(xy [P, 2], heading [P], walking speed [P], crosswalk [P])`` of the pedestrians on
        a zebra crossing (for :meth:`~ocdrive_env.world.crossings.CrosswalkBands.busy`)."""
        on = self.state == CROSS
        return self.xy[on], self.heading[on], self.speed[on] * CROSSING_PACE, self.crosswalk[on]

    @staticmethod
    def gap_ok(point: np.ndarray, veh_xy: np.ndarray, veh_heading: np.ndarray, veh_v: np.ndarray,
               ignore: np.ndarray | None = None) -> bool:
        """Whether no vehicle is coming at ``point`` soon (3.5 s plus a margin) or standing close
        to it; ``ignore`` (``bool[n]``, optional): vehicles that do not count (held by their light)."""
        if len(veh_xy) == 0:
            return True
        d = point[None, :] - veh_xy
        dist = np.hypot(d[:, 0], d[:, 1])
        toward = d[:, 0] * np.cos(veh_heading) + d[:, 1] * np.sin(veh_heading) > -2.5
        # a standing car may pull away: keep 6 m from it too
        reach = np.where(veh_v > 0.5, veh_v * 3.5 + 6.0, 6.0)
        near = toward & (dist < reach)
        if ignore is not None:
            near &= ~ignore
        return not bool(np.any(near))

    def _at_kerb(self, k: int, dt: float, goal: np.ndarray, mode: int, cw: int, reach_node: int,
                 vehicles: tuple, walk: np.ndarray | None) -> bool:
        """Pedestrian ``k`` waits at the kerb before crossing (``mode`` CROSS at crosswalk ``cw``,
        or CROSS_MID); returns whether it starts crossing now. ``vehicles``: ``(xy, heading,
        speed, held)`` of :meth:`step`."""
        veh_xy, veh_heading, veh_v, veh_held = vehicles
        self.state[k] = WAIT if mode == CROSS else WAIT_MID
        self.crosswalk[k] = cw
        self.v[k] = 0.0
        point = self.cw_centres[cw] if mode == CROSS else (self.xy[k] + goal) / 2
        d = goal - self.xy[k]
        self.heading[k] = np.arctan2(d[1], d[0])
        lit = mode == CROSS and bool(self.lit[cw])
        if lit:
            # the lights share the crossing out: walk phase, and no car moving onto it
            go = walk is not None and bool(walk[cw]) and self.gap_ok(point, veh_xy, veh_heading, veh_v, veh_held)
        else:
            # walkers may join others already crossing, for a while
            closed = mode == CROSS and ((self.closed_for[cw] > 0 and not self._busy_before[cw])
                                        or self.busy_for[cw] > 10.0)
            go = not closed and self.gap_ok(point, veh_xy, veh_heading, veh_v)
        if go:
            self.state[k] = mode
            self.waited[k] = 0.0
            return True
        self.waited[k] += dt
        if mode == CROSS and self.waited[k] > (self.GIVE_UP_LIT_S if lit else self.GIVE_UP_S):
            # give up: walk back the way it came
            self.plan[k] = []
            self.state[k] = WALK
            self.crosswalk[k] = -1
            self.waited[k] = 0.0
            self.prev_node[k] = reach_node
        return False

    def _plan_next(self, k: int) -> None:
        rng = self.rng
        node = self.node[k]
        prev = self.prev_node[k]
        options = [(b, cw) for b, cw in self.edges[node] if b != prev] or list(self.edges[node])
        b, cw = options[rng.integers(len(options))]
        off = rng.uniform(-0.7, 0.7)
        if cw >= 0:
            self.plan[k].append((self._edge_point(node, b, off), CROSS, cw, b))
            return
        pair = self.pairs.get((node, b))
        if pair is not None and rng.random() < self.midblock_prob:
            frac = rng.uniform(0.3, 0.7)
            a2, b2 = pair
            here = self.nodes[node] + frac * (self.nodes[b] - self.nodes[node])
            there = self.nodes[a2] + frac * (self.nodes[b2] - self.nodes[a2])
            self.plan[k] += [(here, WALK, -1, -1), (there, CROSS_MID, -1, -1),
                             (self._edge_point(a2, b2, off), WALK, -1, b2)]
            return
        self.plan[k].append((self._edge_point(node, b, off), WALK, -1, b))

    def step(self, dt: float, veh_xy: np.ndarray, veh_heading: np.ndarray, veh_v: np.ndarray,
             walk: np.ndarray | None = None, veh_held: np.ndarray | None = None,
             veh_size: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """Advance every pedestrian by ``dt``; ``veh_*`` are all vehicles (traffic and ego).

        ``walk``: ``bool[C]`` per crosswalk, whether its lights let pedestrians start crossing
        now (:meth:`~ocdrive_env.world.signals.Signals.walk`; read at lit crosswalks only), or None.
        ``veh_held``: ``bool[n]`` vehicles their light holds before their stop line (pedestrians
        at a lit crosswalk do not wait for them), or None. ``veh_size``: ``(length, width)`` of
        the vehicles: a pedestrian on the road does not walk into one (it waits while one stands
        in its next step), or None.
        """
        busy = self.crosswalk_busy(len(self.closed_for))
        self.closed_for = np.maximum(self.closed_for - dt, 0.0)
        self.closed_for[self._busy_before & ~busy] = self.cooldown_s
        self._busy_before = busy
        self.busy_for = np.where(busy, self.busy_for + dt, 0.0)
        for k in range(len(self.ids)):
            if not self.plan[k]:
                self._plan_next(k)
            goal, mode, cw, reach_node = self.plan[k][0]
            st = self.state[k]
            if mode in (CROSS, CROSS_MID) and st not in (CROSS, CROSS_MID):
                if not self._at_kerb(k, dt, goal, mode, cw, reach_node, (veh_xy, veh_heading, veh_v, veh_held), walk):
                    continue
            d = goal - self.xy[k]
            dist = float(np.hypot(d[0], d[1]))
            step = self.speed[k] * dt * (CROSSING_PACE if mode != WALK else 1.0)
            if dist > 1e-6:
                self.heading[k] = np.arctan2(d[1], d[0])
            if mode != WALK and veh_size is not None and dist > 1e-6 and \
                    _blocked(self.xy[k] + d / dist * min(step + BODY_CLEARANCE_M, dist), veh_xy, veh_heading, veh_size):
                self.v[k] = 0.0          # a car stands in the way: wait on the road until it moves
                continue
            if dist > step:
                self.xy[k] += d / dist * step
                self.v[k] = step / dt
                continue
            self.xy[k] = goal.copy()
            self.v[k] = dist / dt
            self.plan[k].pop(0)
            self.state[k] = WALK
            self.crosswalk[k] = -1
            if reach_node >= 0:
                self.prev_node[k] = self.node[k]
                self.node[k] = reach_node


BODY_CLEARANCE_M = 0.5
"""A crossing pedestrian keeps this far from the body of a vehicle in its way."""


def _blocked(point: np.ndarray, veh_xy: np.ndarray, veh_heading: np.ndarray,
             veh_size: tuple[np.ndarray, np.ndarray]) -> bool:
    """Whether ``point`` lies inside a vehicle's body grown by the pedestrian's half size."""
    if len(veh_xy) == 0:
        return False
    d = point[None, :] - veh_xy
    c, s_ = np.cos(veh_heading), np.sin(veh_heading)
    lon = d[:, 0] * c + d[:, 1] * s_
    lat = -d[:, 0] * s_ + d[:, 1] * c
    length, width = veh_size
    return bool(np.any((np.abs(lon) < length / 2 + 0.3) & (np.abs(lat) < width / 2 + 0.3)))

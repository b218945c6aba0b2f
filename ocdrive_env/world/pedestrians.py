"""Pedestrians: a road-user type highway-env does not have.

Pedestrians walk a graph laid on the sidewalks (corner points and zebra-crossing landings of
every intersection, joined along the blocks). At each graph point they pick a random next edge
(not straight back unless there is no other). Before a zebra crossing they wait for a gap in the
traffic; at a crossing with lights (:mod:`ocdrive_env.world.signals`) they wait for their walk
phase instead, then go when the cars that their light does not hold leave them a gap (a car
waiting at its red line does not hold them; one waiting in the box to turn does), so groups
gather at the kerb; those on the crossing when the phase ends walk on.
On a long sidewalk they now and then cross the road mid-block instead, after looking both ways.
While crossing they are obstacles for the traffic (see
:mod:`ocdrive_env.world.traffic`); the ego can hit them like any road object.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .scene import PEDESTRIAN, AgentArrays

WALK, WAIT, CROSS, WAIT_MID, CROSS_MID = 0, 1, 2, 3, 4
CROSSING_PACE = 1.25
"""Pedestrians cross the road this much faster than they walk."""
PED_LENGTH_M, PED_WIDTH_M = 0.45, 0.55
"""A pedestrian's footprint along and across its heading, metres (as an agent)."""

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
        self._legs_seen: list = []   # the first legs the arrays of _current_legs were made from
        self._legs: tuple | None = None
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

    def arrays(self, copy: bool = True) -> AgentArrays:
        """The pedestrians as agents; with ``copy=False`` the rows share the pedestrians' own
        arrays (for a caller that copies them anyway, as :meth:`AgentArrays.concat` with ``views``)."""
        n = len(self.ids)
        c = np.ndarray.copy if copy else np.asarray
        return AgentArrays(ids=c(self.ids), kind=np.full(n, PEDESTRIAN, np.int64), xy=c(self.xy),
                           heading=c(self.heading), length=np.full(n, PED_LENGTH_M), width=np.full(n, PED_WIDTH_M),
                           height=c(self.height), color=c(self.color), speed=c(self.v))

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
        return bool(gaps_ok(np.asarray(point, np.float64)[None], veh_xy, veh_heading, veh_v, ignore)[0])

    def _at_kerb(self, rows: np.ndarray, dt: float, legs: tuple, vehicles: tuple,
                 walk: np.ndarray | None) -> np.ndarray:
        """Pedestrians ``rows`` wait at the kerb before crossing (their leg's mode CROSS at its
        crosswalk, or CROSS_MID); returns ``bool[len(rows)]``: whether each starts crossing now.
        ``legs``: ``(goal, mode, crosswalk, graph point)`` of their current legs; ``vehicles``:
        ``(xy, heading, speed, held)`` of :meth:`step`."""
        goal, mode, cw, reach_node = legs
        veh_xy, veh_heading, veh_v, veh_held = vehicles
        d = goal - self.xy[rows]
        self.heading[rows] = np.arctan2(d[:, 1], d[:, 0])
        n_veh = len(veh_xy)
        veh = (np.asarray(veh_xy, np.float64), np.cos(veh_heading), np.sin(veh_heading),
               np.asarray(veh_v, np.float64)) if n_veh else (np.zeros((0, 2)), _NO_F, _NO_F, _NO_F)
        held = np.zeros(n_veh, bool) if veh_held is None else np.asarray(veh_held, bool)
        centres = np.asarray(self.cw_centres, np.float64).reshape(-1, 2)
        walk_cw = np.zeros(len(self.lit), bool) if walk is None else np.asarray(walk, bool)
        go, give_up = _kerb_rows(rows, mode, cw, goal, self.xy, self.state, self.crosswalk, self.v, self.waited,
                                 centres, self.lit, walk_cw, self.closed_for, self._busy_before, self.busy_for,
                                 *veh, held, dt, self.GIVE_UP_LIT_S, self.GIVE_UP_S)
        for k, back in zip(rows[give_up].tolist(), reach_node[give_up].tolist()):
            # give up: walk back the way it came
            self.plan[k] = []
            self.state[k] = WALK
            self.crosswalk[k] = -1
            self.waited[k] = 0.0
            self.prev_node[k] = back
        return go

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

        Every pedestrian moves on its own (they do not see each other), so the step is done for
        all at once; the only random draws, new legs, come first in pedestrian order.
        """
        busy = self.crosswalk_busy(len(self.closed_for))
        self.closed_for = np.maximum(self.closed_for - dt, 0.0)
        self.closed_for[self._busy_before & ~busy] = self.cooldown_s
        self._busy_before = busy
        self.busy_for = np.where(busy, self.busy_for + dt, 0.0)
        if not len(self.ids):
            return
        for k, legs in enumerate(self.plan):
            if not legs:
                self._plan_next(k)
        legs = self._current_legs()
        moving = np.ones(len(self.ids), bool)
        on_road = (legs[1] == CROSS) | (legs[1] == CROSS_MID)
        kerb = np.nonzero(on_road & ~self.crossing_mask())[0]
        if len(kerb):
            moving[kerb] = self._at_kerb(kerb, dt, tuple(a[kerb] for a in legs),
                                         (veh_xy, veh_heading, veh_v, veh_held), walk)
        rows = np.nonzero(moving)[0]
        self._walk(rows, dt, tuple(a[rows] for a in legs), veh_xy, veh_heading, veh_size)

    def _current_legs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The first leg of every plan: ``(goal [N, 2], mode [N], crosswalk [N], graph point [N])``.
        Only the rows whose first leg changed since the last call (another leg object) are
        rebuilt; the arrays may be the last call's: do not modify them."""
        firsts = [legs[0] for legs in self.plan]
        seen = self._legs_seen
        if self._legs is not None and len(seen) == len(firsts):
            changed = [k for k, (a, b) in enumerate(zip(firsts, seen)) if a is not b]
            if not changed:
                return self._legs
            if len(changed) * 4 < len(firsts):
                goal, mode, cw, reach = (a.copy() for a in self._legs)
                for k in changed:
                    goal[k], mode[k], cw[k], reach[k] = firsts[k]
                self._legs, self._legs_seen = (goal, mode, cw, reach), firsts
                return self._legs
        goal, mode, cw, reach = zip(*firsts)
        # one concatenation of the 2-vectors is several times cheaper than np.array of a list of arrays
        self._legs = (np.concatenate(goal).astype(np.float64, copy=False).reshape(-1, 2), np.array(mode, np.int64),
                      np.array(cw, np.int64), np.array(reach, np.int64))
        self._legs_seen = firsts
        return self._legs

    def _walk(self, rows: np.ndarray, dt: float, legs: tuple, veh_xy: np.ndarray, veh_heading: np.ndarray,
              veh_size: tuple[np.ndarray, np.ndarray] | None) -> None:
        """Pedestrians ``rows`` walk their current legs ``(goal, mode, crosswalk, graph point)``
        for ``dt``; those that reach their goal go on to their next leg."""
        goal, mode, _, reach_node = legs
        d = goal - self.xy[rows]
        dist = np.hypot(d[:, 0], d[:, 1])
        turn = dist > 1e-6
        self.heading[rows[turn]] = np.arctan2(d[turn, 1], d[turn, 0])
        check = veh_size is not None and len(veh_xy) > 0 and bool((turn & (mode != WALK)).any())
        if check:
            bodies = (np.cos(veh_heading), np.sin(veh_heading), np.asarray(veh_size[0], np.float64),
                      np.asarray(veh_size[1], np.float64))
            veh = np.asarray(veh_xy, np.float64)
        else:
            bodies, veh = (_NO_F, _NO_F, _NO_F, _NO_F), np.zeros((0, 2))
        there = _walk_rows(self.xy, self.v, self.state, self.crosswalk, self.speed, rows, d, dist, goal, mode, dt,
                           check, veh, *bodies)
        k = rows[there]
        for kk, node in zip(k.tolist(), reach_node[there].tolist()):
            self.plan[kk].pop(0)
            if node >= 0:
                self.prev_node[kk] = self.node[kk]
                self.node[kk] = node


BODY_CLEARANCE_M = 0.5
"""A crossing pedestrian keeps this far from the body of a vehicle in its way."""


def gaps_ok(points: np.ndarray, veh_xy: np.ndarray, veh_heading: np.ndarray, veh_v: np.ndarray,
            ignore: np.ndarray | None = None) -> np.ndarray:
    """``bool[m]``: per point (``float[m, 2]``), whether no vehicle (``veh_* [n]``) is coming at
    it soon (3.5 s plus a margin) or standing close to it; ``ignore`` (``bool[n]``, optional):
    vehicles that do not count (held by their light)."""
    if len(veh_xy) == 0 or len(points) == 0:
        return np.ones(len(points), bool)
    skip = np.zeros(len(veh_xy), bool) if ignore is None else np.asarray(ignore, bool)
    return _gaps_ok(np.asarray(points, np.float64), np.asarray(veh_xy, np.float64), np.cos(veh_heading),
                    np.sin(veh_heading), np.asarray(veh_v, np.float64), skip)


@njit(cache=True, nogil=True)
def _gaps_ok(points, veh_xy, c, s, v, skip):
    """:func:`gaps_ok` with the vehicles' heading cosines ``c`` and sines ``s`` and ``skip``
    for ``ignore``: a vehicle not skipped is near a point when the point is less than 2.5 m
    behind it along its heading and within ``3.5 v + 6`` m (6 m when ``v <= 0.5`` m/s: a
    standing car may pull away)."""
    out = np.ones(len(points), np.bool_)
    for i in range(len(points)):
        for j in range(len(veh_xy)):
            if skip[j]:
                continue
            d0, d1 = points[i, 0] - veh_xy[j, 0], points[i, 1] - veh_xy[j, 1]
            reach = v[j] * 3.5 + 6.0 if v[j] > 0.5 else 6.0
            if d0 * c[j] + d1 * s[j] > -2.5 and math.hypot(d0, d1) < reach:
                out[i] = False
                break
    return out


_NO_F = np.zeros(0)


@njit(cache=True, nogil=True)
def _kerb_rows(rows, mode, cw, goal, xy, state, crosswalk, v, waited, centres, lit_cw, walk_cw, closed_for,
               busy_before, busy_for, veh_xy, vc, vs, vv, held, dt, give_up_lit, give_up_s):
    """The pedestrians ``rows`` at the kerb (legs ``mode``, ``cw``, ``goal``): each waits
    (``state``, ``crosswalk``, ``v``, ``waited`` updated in place) or starts crossing.

    At a lit crosswalk (``lit_cw [C]``) one starts on the walk phase (``walk_cw``) when no
    vehicle that its light does not hold (``held``) is coming at the crosswalk's centre; at an
    unlit one, when the crossing is not closed to newcomers (``closed_for > 0`` and not busy
    before, or busy for over 10 s) and no vehicle comes; mid-block, when none comes at the
    middle of the crossing (:func:`_gaps_ok`; vehicles ``veh_xy``, heading cosines ``vc``,
    sines ``vs``, speeds ``vv``). Returns ``go`` and ``give_up`` (``bool[m]``: waited at a
    zebra longer than ``give_up_lit`` or ``give_up_s`` seconds)."""
    m = len(rows)
    go = np.zeros(m, np.bool_)
    give_up = np.zeros(m, np.bool_)
    n_cw = len(lit_cw)
    pt = np.empty((1, 2))
    no_skip = np.zeros(len(veh_xy), np.bool_)
    for i in range(m):
        p = rows[i]
        zebra = mode[i] == CROSS
        c = cw[i]
        state[p] = WAIT if zebra else WAIT_MID
        crosswalk[p] = c
        v[p] = 0.0
        on = c >= 0 and n_cw > 0
        k = c if c > 0 else 0
        if zebra:
            if len(centres):
                pt[0, 0], pt[0, 1] = centres[k, 0], centres[k, 1]
            else:
                pt[0, 0], pt[0, 1] = 0.0, 0.0
        else:
            pt[0, 0], pt[0, 1] = (xy[p, 0] + goal[i, 0]) / 2, (xy[p, 1] + goal[i, 1]) / 2
        lit = zebra and on and lit_cw[k]
        if lit:
            if on and walk_cw[k]:
                go[i] = _gaps_ok(pt, veh_xy, vc, vs, vv, held)[0]
        else:
            closed = zebra and on and ((closed_for[k] > 0 and not busy_before[k]) or busy_for[k] > 10.0)
            if not closed:
                go[i] = _gaps_ok(pt, veh_xy, vc, vs, vv, no_skip)[0]
        if go[i]:
            state[p] = mode[i]
            waited[p] = 0.0
        else:
            waited[p] += dt
            give_up[i] = zebra and waited[p] > (give_up_lit if lit else give_up_s)
    return go, give_up


_NO_F = np.zeros(0)


@njit(cache=True, nogil=True)
def _walk_rows(xy, v, state, crosswalk, speed, rows, d, dist, goal, mode, dt, check, veh_xy, c, s, length,
               width):
    """The pedestrians ``rows`` walk ``dt`` towards their goals (``d [m, 2]`` goal - position,
    ``dist`` its length, ``goal``, ``mode``): at their pace (:data:`CROSSING_PACE` faster when
    not on a walk leg), the whole way if it is shorter; with ``check``, one crossing the road
    stays put while its next step (plus :data:`BODY_CLEARANCE_M`) lies in a vehicle's body
    (``veh_xy``, heading cosines ``c`` and sines ``s``, ``length``, ``width``). Updates ``xy``,
    ``v``, and ``state``, ``crosswalk`` of those that arrive; returns ``bool[m]``: arrived."""
    there = np.zeros(len(rows), np.bool_)
    for i in range(len(rows)):
        p = rows[i]
        step = speed[p] * dt * (CROSSING_PACE if mode[i] != WALK else 1.0)
        safe = dist[i] if dist[i] > 0 else 1.0
        u0, u1 = d[i, 0] / safe, d[i, 1] / safe
        if check and dist[i] > 1e-6 and mode[i] != WALK:
            reach = min(step + BODY_CLEARANCE_M, dist[i])
            blocked = _inside_bodies(np.array([[xy[p, 0] + u0 * reach, xy[p, 1] + u1 * reach]]), veh_xy, c, s,
                                     length, width)[0]
            if blocked:
                v[p] = 0.0          # a car stands in the way: wait on the road until it moves
                continue
        if dist[i] > step:
            xy[p, 0] += u0 * step
            xy[p, 1] += u1 * step
            v[p] = step / dt
        else:
            xy[p, 0], xy[p, 1] = goal[i, 0], goal[i, 1]
            v[p] = dist[i] / dt
            state[p] = WALK
            crosswalk[p] = -1
            there[i] = True
    return there


def _blocked(points: np.ndarray, veh_xy: np.ndarray, veh_heading: np.ndarray,
             veh_size: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """``bool[m]``: whether each point (``float[m, 2]``) lies inside a vehicle's body grown by
    the pedestrian's half size."""
    if len(veh_xy) == 0:
        return np.zeros(len(points), bool)
    length, width = veh_size
    return _inside_bodies(np.asarray(points, np.float64), np.asarray(veh_xy, np.float64), np.cos(veh_heading),
                          np.sin(veh_heading), np.asarray(length, np.float64), np.asarray(width, np.float64))


@njit(cache=True, nogil=True)
def _inside_bodies(points, veh_xy, c, s, length, width):
    """``bool[m]``: per point, whether it is within ``length / 2 + 0.3`` m along and
    ``width / 2 + 0.3`` m across a vehicle (heading cosines ``c``, sines ``s``)."""
    out = np.zeros(len(points), np.bool_)
    for i in range(len(points)):
        for j in range(len(veh_xy)):
            d0, d1 = points[i, 0] - veh_xy[j, 0], points[i, 1] - veh_xy[j, 1]
            if (abs(d0 * c[j] + d1 * s[j]) < length[j] / 2 + 0.3
                    and abs(-d0 * s[j] + d1 * c[j]) < width[j] / 2 + 0.3):
                out[i] = True
                break
    return out


def _per_crosswalk(values: np.ndarray, cw: np.ndarray) -> np.ndarray:
    """``bool[m]``: ``values`` (``bool[C]``) at crosswalks ``cw`` (``int[m]``; False where -1)."""
    if not len(values):
        return np.zeros(len(cw), bool)
    return np.where(cw >= 0, values[np.maximum(cw, 0)], False)

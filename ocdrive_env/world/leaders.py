"""Compiled kernel of :meth:`Traffic._fronts <ocdrive_env.world.traffic.Traffic>`: what each
vehicle follows (its leader, a stop line, a busy crosswalk stretch), as one numba pass.

Lists of variable length travel as CSR pairs ``(ptr, flat)``: the entries of row ``i`` are
``flat[ptr[i]:ptr[i + 1]]``. The arithmetic is the same, in the same order, as the Python loop
it replaces, so the results are bit-identical.
"""

from __future__ import annotations

from itertools import chain

import numpy as np
from numba import njit


def csr(rows: list, n_rows: int | None = None, keys: list | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(ptr int64[R + 1], flat int64[...])`` of a list of int lists (``rows``), or, with
    ``keys`` and ``n_rows``, of the rows ``rows[i]`` at row index ``keys[i]`` (others empty)."""
    if keys is not None:
        lens = [0] * n_rows
        for key, r in zip(keys, rows):
            lens[key] = len(r)
        rows = [rows[i] for i in sorted(range(len(keys)), key=keys.__getitem__)]
    else:
        lens = list(map(len, rows))
    ptr = np.zeros(len(lens) + 1, np.int64)
    ptr[1:] = np.fromiter(lens, np.int64, len(lens)).cumsum()
    return ptr, np.fromiter(chain.from_iterable(rows), np.int64, int(ptr[-1]))


@njit(cache=True, nogil=True)
def lane_rows(order, lane, lat, left, right, n_lanes):
    """The CSR ``(ptr int64[n_lanes + 1], flat int64[...])`` of the vehicles on each lane in the
    order ``order`` (by s): vehicle ``k`` on ``lane[k]``, and half-way through a lane change
    (``|lat[k]| > 0.6``) also on the lane it left (``left`` / ``right`` per lane, -1 for none),
    as ``csr`` of ``Traffic._by_lane``'s rows gives it."""
    n = order.shape[0]
    ent_lane = np.empty(2 * n, np.int64)
    ent_k = np.empty(2 * n, np.int64)
    m = 0
    for i in range(n):
        k = order[i]
        ln = lane[k]
        ent_lane[m] = ln
        ent_k[m] = k
        m += 1
        if abs(lat[k]) > 0.6:
            o = left[ln] if lat[k] > 0 else right[ln]
            if o >= 0:
                ent_lane[m] = o
                ent_k[m] = k
                m += 1
    ptr = np.zeros(n_lanes + 1, np.int64)
    for j in range(m):
        ptr[ent_lane[j] + 1] += 1
    for ln in range(n_lanes):
        ptr[ln + 1] += ptr[ln]
    fill = ptr[:n_lanes].copy()
    flat = np.empty(m, np.int64)
    for j in range(m):
        ln = ent_lane[j]
        flat[fill[ln]] = ent_k[j]
        fill[ln] += 1
    return ptr, flat


@njit(cache=True, nogil=True)
def _leader(k, s, half, v, lane_k, route, veh_ptr, veh_flat, sib_ptr, sib_flat, L, lookahead):
    """``(found, gap, speed)`` of the first vehicle ahead of ``k`` along its lane ``lane_k``,
    then its ``route`` (``int64[r]``), within ``lookahead`` m; vehicles in the first metres of a
    sibling connector count (see ``Traffic._leader``)."""
    pos = veh_ptr[lane_k]
    while veh_flat[pos] != k:
        pos += 1
    dist_base = -s[k]
    s_k = s[k]
    for d in range(len(route) + 1):
        ln = lane_k if d == 0 else route[d - 1]
        if dist_base > lookahead:
            break
        c0 = pos + 1 if d == 0 else veh_ptr[ln]
        c1 = veh_ptr[ln + 1]
        if sib_ptr[ln + 1] == sib_ptr[ln]:
            if c1 > c0:
                j = veh_flat[c0]
                return True, dist_base + s[j] - half[k] - half[j], v[j]
        else:
            best = -1
            for i in range(c0, c1):
                j = veh_flat[i]
                if best < 0 or s[j] < s[best]:
                    best = j
            for t in range(sib_ptr[ln], sib_ptr[ln + 1]):
                o = sib_flat[t]
                for i in range(veh_ptr[o], veh_ptr[o + 1]):
                    j = veh_flat[i]
                    if s[j] < 2 * half[j] + 8.0 and (d > 0 or s_k < s[j]):
                        if best < 0 or s[j] < s[best]:
                            best = j
            if best >= 0:
                return True, dist_base + s[best] - half[k] - half[best], v[best]
        dist_base += L[ln]
    return False, 0.0, 0.0


@njit(cache=True, nogil=True)
def fronts(lane, s, half, v, route_ptr, route_flat, veh_ptr, veh_flat, sib_ptr, sib_flat, busy_ptr,
           busy_a, busy_b, L, is_con, reserved, stop_back, lookahead):
    """Per vehicle (``n`` of them: ``lane``, ``s``, ``half`` length, speed ``v``), the gap to and
    speed of what it follows: its leader (:func:`_leader`), the stop line before a connector it
    has not reserved, a busy crosswalk stretch ahead (``busy_a``, ``busy_b`` per lane row of
    ``busy_ptr``). Rows: ``route`` (upcoming lanes), ``veh`` (vehicles per lane, by s), ``sib``
    (sibling connectors). Per lane: length ``L``, ``is_con``, ``stop_back``; per vehicle its
    ``reserved`` connector or -1. Returns ``gap float64[n]`` (inf when free), ``lead_v``, and the
    approaching vehicles (by vehicle): ``int64[a]`` vehicle, ``int64[a]`` connector, ``float64[a]``
    time to the stop line."""
    n = len(lane)
    gap = np.empty(n)
    lead_v = np.empty(n)
    app_k = np.empty(n, np.int64)
    app_con = np.empty(n, np.int64)
    app_t = np.empty(n)
    na = 0
    any_busy = len(busy_a) > 0
    for k in range(n):
        lane_k, s_k, half_k = lane[k], s[k], half[k]
        route = route_flat[route_ptr[k]:route_ptr[k + 1]]
        g_k, v_k = np.inf, 0.0
        found, lg, lv = _leader(k, s, half, v, lane_k, route, veh_ptr, veh_flat, sib_ptr, sib_flat, L,
                                lookahead)
        if found and lg < g_k:
            g_k, v_k = lg, lv
        nxt = route[0] if len(route) else -1
        if nxt >= 0 and is_con[nxt] and not is_con[lane_k] and reserved[k] != nxt:
            to_line = L[lane_k] - s_k - half_k
            app_k[na], app_con[na] = k, nxt
            app_t[na] = to_line / (0.5 if 0.5 > v[k] else v[k])
            na += 1
            stop = to_line - stop_back[lane_k]
            if stop < g_k:
                g_k, v_k = (0.0 if 0.0 > stop else stop), 0.0
        if any_busy:
            base = -s_k
            for d in range(len(route) + 1):
                ln = lane_k if d == 0 else route[d - 1]
                if base > lookahead:
                    break
                for b in range(busy_ptr[ln], busy_ptr[ln + 1]):
                    d_front = base + busy_a[b] - half_k
                    if base + busy_b[b] + half_k > 0 and d_front > -0.5:   # not yet on it
                        g = d_front - 1.0
                        if g < g_k:
                            g_k, v_k = (0.0 if 0.0 > g else g), 0.0
                base += L[ln]
        gap[k], lead_v[k] = g_k, v_k
    return gap, lead_v, app_k[:na], app_con[:na], app_t[:na]


@njit(cache=True, nogil=True)
def corridor(gap, lead_v, xy, c, s, length, width, obstacles_xy, obstacles_radius, lookahead):
    """``gap``, ``lead_v`` (``float64[n]``) lowered for obstacles (``obstacles_xy [m, 2]``, half
    size ``obstacles_radius [m]``) standing in a vehicle's corridor ahead: within
    ``lookahead`` m along its heading (``c``, ``s``: its cosine and sine) and half its width
    plus the obstacle's radius plus 0.6 m aside. Returns new arrays."""
    n, m = len(gap), len(obstacles_radius)
    gap_out, lead_out = gap.copy(), lead_v.copy()
    for k in range(n):
        best = np.inf
        for j in range(m):
            d0, d1 = obstacles_xy[j, 0] - xy[k, 0], obstacles_xy[j, 1] - xy[k, 1]
            lon = d0 * c[k] + d1 * s[k]
            lat = -d0 * s[k] + d1 * c[k]
            if lon > 0 and lon < lookahead and abs(lat) < width[k] / 2 + obstacles_radius[j] + 0.6:
                g = lon - length[k] / 2 - obstacles_radius[j]
                if g < best:
                    best = g
        if best < gap[k]:
            t = best - 1.0
            gap_out[k], lead_out[k] = (t if t > 0.0 else 0.0), 0.0
    return gap_out, lead_out

"""Other road users in the expert's way: every road user's motion is predicted over a few
seconds (vehicles along their own routes, pedestrians straight ahead), and each one that is in
the ego's corridor along the path, now or later, becomes a constraint on the expert's speed.

A constraint is ``(gap, leader speed along the path, reason, ids)``: the IDM then keeps the gap;
``ids`` (a tuple of agent ids, those of :meth:`~ocdrive_env.world.sim.World.agents`) names the
object behind it, here the vehicle's or pedestrian's own id (the right-of-way rules name a
light's heads, the pedestrians on a crosswalk, or nothing).
"""

from __future__ import annotations

import numpy as np

from ocdrive_env.world.pedestrians import CROSS, CROSS_MID
from ocdrive_env.world.scene import KIND_NAMES, PEDESTRIAN, VEHICLE

from .config import ExpertConfig

PREDICTION_TIMES_S = np.array([0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0])
"""Instants at which other road users' positions are predicted (up to ``horizon_s``)."""
PEDESTRIAN_SIZE_M = (0.45, 0.55)
"""Length and width of a pedestrian's footprint."""

Constraint = tuple[float, float, str, tuple[int, ...]]


def obstacles(w, cfg: ExpertConfig, P: np.ndarray, A: np.ndarray, v: float) -> list[Constraint]:
    """Road users in the corridor along the path ``P [n, 2]`` (arc lengths ``A [n]``), now or
    within the prediction horizon, for an ego at speed ``v``."""
    times = PREDICTION_TIMES_S[PREDICTION_TIMES_S <= cfg.horizon_s]
    seg = np.diff(P, axis=0)
    hp = np.arctan2(seg[:, 1], seg[:, 0])
    hp = np.concatenate([hp, hp[-1:]])
    out = []
    for group in _predicted(w, A[-1], times):
        out += _in_corridor(cfg, *group, P, A, hp, w.ego_params.width_m / 2, v, times)
    return out


def _predicted(w, reach: float, times: np.ndarray) -> list[tuple]:
    """``(kind, future poses [n, T, 3], speeds [n], lengths [n], widths [n], ids int64[n])`` of the
    vehicles and of the pedestrians on the roadway within ``reach + 10`` m of the ego."""
    e = w.ego
    groups = []
    tr = w.traffic
    if len(tr):
        near = np.nonzero(np.hypot(tr.xy[:, 0] - e.x, tr.xy[:, 1] - e.y) < reach + 10)[0]
        if len(near):
            fut = traffic_future(w, near, times)        # [n, T, 3]
            groups.append((KIND_NAMES[VEHICLE], fut, tr.v[near], tr.length[near], tr.width[near], tr.ids[near]))
    peds = w.pedestrians
    if peds is not None and len(peds):
        near = np.nonzero(np.hypot(peds.xy[:, 0] - e.x, peds.xy[:, 1] - e.y) < reach + 10)[0]
        if len(near):
            # only pedestrians on the roadway: walkers on the sidewalk and those waiting at
            # the kerb (they wait for a gap that counts the ego) are not in the way
            near = near[np.isin(peds.state[near], (CROSS, CROSS_MID))]
        if len(near):
            vel = peds.v[near]
            h = peds.heading[near]
            fut = np.empty((len(near), len(times), 3))
            fut[..., 0] = peds.xy[near, 0, None] + np.cos(h)[:, None] * vel[:, None] * times
            fut[..., 1] = peds.xy[near, 1, None] + np.sin(h)[:, None] * vel[:, None] * times
            fut[..., 2] = h[:, None]
            length, width = PEDESTRIAN_SIZE_M
            groups.append((KIND_NAMES[PEDESTRIAN], fut, vel, np.full(len(near), length),
                           np.full(len(near), width), peds.ids[near]))
    return groups


def _in_corridor(cfg: ExpertConfig, kind: str, fut: np.ndarray, vel: np.ndarray, length: np.ndarray,
                 width: np.ndarray, ids: np.ndarray, P: np.ndarray, A: np.ndarray, hp: np.ndarray, half_w: float,
                 v: float, times: np.ndarray) -> list[Constraint]:
    """Constraints from one group of predicted road users (``ids [n]`` their agent ids): one in
    the corridor now is a leader (moving our way) or an obstacle; one entering it later is stopped
    short of unless the ego passes first. ``hp [n]``: the path's headings; ``half_w``: the ego's
    half width."""
    reach = A[-1]
    n, T = fut.shape[:2]
    q = fut[..., :2].reshape(-1, 2)
    d = q[:, None, :] - P[None, :, :]
    dist = np.hypot(d[..., 0], d[..., 1])
    i = np.argmin(dist, axis=1)
    hpi = hp[i]
    rel = q - P[i]
    lat = np.abs(-rel[:, 0] * np.sin(hpi) + rel[:, 1] * np.cos(hpi))
    lon = rel[:, 0] * np.cos(hpi) + rel[:, 1] * np.sin(hpi)
    s_along = A[i] + lon
    dh = (fut[..., 2].reshape(-1) - hpi)
    ext_lat = np.abs(np.sin(dh)) * np.repeat(length, T) / 2 + np.abs(np.cos(dh)) * np.repeat(width, T) / 2
    ext_lon = np.abs(np.cos(dh)) * np.repeat(length, T) / 2 + np.abs(np.sin(dh)) * np.repeat(width, T) / 2
    margin = cfg.corridor_margin_m + (0.6 if kind == KIND_NAMES[PEDESTRIAN] else 0.0)
    inside = (lat < half_w + ext_lat + margin) & (s_along > -ext_lon) & (s_along < reach)
    # at the end of the path the nearest point is the last one: only count real overlaps
    inside &= (i < len(P) - 1) | (np.abs(lon) < 1.0)
    inside = inside.reshape(n, T)
    if not inside.any():
        return []
    s_al = s_along.reshape(n, T)
    el = ext_lon.reshape(n, T)
    along_v = vel[:, None] * np.cos(dh.reshape(n, T))
    out = []
    for r in np.nonzero(inside.any(axis=1))[0]:
        if s_al[r, 0] < -1.0 and not inside[r, 0]:
            continue   # behind the ego now: it is the follower's job to keep clear
        ts = np.nonzero(inside[r])[0]
        t0 = ts[0]
        gap = float(s_al[r, t0] - el[r, t0])
        if t0 == 0:
            # in the corridor now: a leader (moving our way) or an obstacle
            vl = float(max(along_v[r, 0], 0.0))
            out.append((gap, vl if kind == KIND_NAMES[VEHICLE] else 0.0, kind, (int(ids[r]),)))
        else:
            # enters the corridor later: stop short of where it enters unless we pass first
            t = times[t0]
            if gap < v * t + 0.5 * cfg.accel_max * t * t + 6.0:   # we could be there by then
                out.append((gap, 0.0, f"{kind}-crossing", (int(ids[r]),)))
    return out


def traffic_future(w, rows: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Poses ``[n, T, 3]`` of traffic vehicles ``rows`` at ``times``, along their routes at their
    current speed (stopped vehicles stay put; those their light holds stop at their stop line)."""
    tr, L = w.traffic, w.lanes
    n, T = len(rows), len(times)
    lane = np.repeat(tr.lane[rows], T)
    s = np.repeat(tr.s[rows], T) + np.outer(tr.v[rows], times).reshape(-1)
    lane_light = getattr(w, "lane_light", None)
    if lane_light is not None:
        held = tr.held_by_light(lane_light)[rows]
        if held.any():
            # traffic never enters on a light that holds it (see ocdrive_env.world.traffic)
            line = tr.s[rows] + tr.to_stop_line()[rows]
            cap = np.repeat(np.where(held, np.maximum(line, tr.s[rows]), np.inf), T)
            s = np.minimum(s, cap)
    routes = [tr.routes[r] for r in rows]
    step = np.zeros(n * T, np.int64)
    for _ in range(3):
        over = s > L.length[lane]
        if not over.any():
            break
        for k in np.nonzero(over)[0]:
            ln = int(lane[k])
            if L.closed[ln]:
                s[k] -= L.length[ln]
                continue
            r = routes[k // T]
            if step[k] < len(r):
                s[k] -= L.length[ln]
                lane[k] = r[step[k]]
                step[k] += 1
            else:
                s[k] = L.length[ln]
    xy, h = L.pose(lane, s)
    out = np.empty((n, T, 3))
    out[..., :2] = xy.reshape(n, T, 2)
    out[..., 2] = h.reshape(n, T)
    return out

"""The expert's lane changes on the highway: past a slower leader when the gaps are safe.

A lane change is a switch of the route to the next lane, driven with a longer look-ahead
(``lane_change_lookahead_m``) for ``CHANGE_S`` seconds; another one waits ``COOLDOWN_S``.
"""

from __future__ import annotations

import numpy as np

from .route import Route

CHANGE_S = 3.0
"""How long a lane change is driven with the long look-ahead."""
COOLDOWN_S = 8.0
"""Seconds after a lane change before the next one."""
FREE_GAP_M = 35.0
"""No lane change while the gap ahead is at least this long ..."""
FREE_SPEED_FRACTION = 0.92
"""... or the leader drives at least this fraction of the speed limit."""


class LaneChanger:
    """Seconds left of the current lane change (``timer``) and until the next may start (``cooldown``)."""

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.timer = 0.0
        self.cooldown = 0.0

    @property
    def changing(self) -> bool:
        return self.timer > 0

    def tick(self, dt: float) -> None:
        """One frame of ``dt`` seconds has passed."""
        self.timer = max(0.0, self.timer - dt)
        self.cooldown = max(0.0, self.cooldown - dt)

    def maybe_change(self, w, route: Route, s0: float) -> None:
        """Switch ``route`` to a neighbour lane (left first) when the own lane is slow and the
        neighbour's gaps ahead and behind are safe; ``s0``: the car's arc length on its lane."""
        if self.cooldown > 0 or self.timer > 0:
            return
        L = w.lanes
        cur = route.lanes[0]
        li = w.lane_info[cur]
        if li.left < 0 and li.right < 0:
            return
        e = w.ego
        own = lane_gaps(w, cur, s0)
        if own[0] > FREE_GAP_M or own[1] > FREE_SPEED_FRACTION * w.config.speed_limit:
            return
        for target in (li.left, li.right):
            if target < 0:
                continue
            s_t = float(L.transfer(np.array([cur]), np.array([s0]), np.array([target]))[0])
            ahead, v_ahead, behind, v_behind = lane_gaps(w, target, s_t)
            if ahead > own[0] + 10.0 and behind > 8.0 + max(v_behind - e.speed, 0.0) * 3.0 + e.speed * 0.5:
                route.lanes = [int(target)]
                self.timer = CHANGE_S
                self.cooldown = COOLDOWN_S
                return


def lane_gaps(w, lane: int, s: float) -> tuple[float, float, float, float]:
    """Gap ahead, its vehicle's speed, gap behind, its speed, on ``lane`` around ``s``
    (lane changers count in both lanes)."""
    tr, L = w.traffic, w.lanes
    half = w.ego_params.length_m / 2
    ahead, v_a, behind, v_b = np.inf, np.inf, np.inf, 0.0
    if not len(tr):
        return ahead, v_a, behind, v_b
    Ln = L.length[lane]
    xy, h = L.pose(np.array([lane]), np.array([s]))
    d = tr.xy - xy[0]
    lat = -d[:, 0] * np.sin(h[0]) + d[:, 1] * np.cos(h[0])
    same = (tr.lane == lane) | (np.abs(lat) < 2.0)
    for k in np.nonzero(same)[0]:
        if tr.lane[k] == lane:
            ds = (tr.s[k] - s + Ln / 2) % Ln - Ln / 2 if L.closed[lane] else tr.s[k] - s
        else:
            ds = d[k, 0] * np.cos(h[0]) + d[k, 1] * np.sin(h[0])
        g = abs(ds) - half - tr.length[k] / 2
        if ds >= 0 and g < ahead:
            ahead, v_a = g, tr.v[k]
        elif ds < 0 and g < behind:
            behind, v_b = g, tr.v[k]
    return ahead, v_a, behind, v_b

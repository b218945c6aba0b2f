"""Compiled kernels of :meth:`Traffic._drive <ocdrive_env.world.traffic.Traffic>`: each vehicle's
desired speed (slower on and before turns) and, after the IDM, its speed, position and waiting
clocks for one tick. The arithmetic is the same, in the same order, as the numpy expressions
they replace (``np.maximum``, ``np.minimum`` and ``np.where`` included), so the results are
bit-identical; the IDM itself (powers) stays in numpy."""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def desired_speeds(v0, lane, s, nxt, lane_length, is_turn, turn_factor):
    """``float64[n]``: the free speeds ``v0 [n]`` times ``turn_factor`` on a turn (``is_turn``
    per lane), and at most that within 15 m of the end of a lane before a turn (``nxt [n]``: the
    next lane, -1 where none)."""
    out = np.empty(len(v0))
    for i in range(len(v0)):
        w = v0[i]
        if is_turn[lane[i]]:
            w = w * turn_factor
        n = nxt[i]
        if n >= 0 and lane_length[lane[i]] - s[i] < 15 and is_turn[n]:
            b = v0[i] * turn_factor
            w = w if w <= b else b                   # np.minimum
        out[i] = w
    return out


@njit(cache=True, nogil=True)
def advance(v, s, a, dt, stopped_for, waited_go, held, reserved, lane, held_stopped):
    """One tick after the IDM's accelerations ``a [n]``: new speeds (at least 0), positions,
    ``stopped_for`` and ``waited_go`` (seconds at standstill, the latter not held by a light).
    A vehicle that holds a reservation (``reserved [n]``, -1 where none) not yet entered and
    stands adds ``dt`` to ``held_stopped`` (in place); past 2 s it gives the path back: returns
    ``(v, s, stopped_for, waited_go, give_back bool[n])`` (``held_stopped`` of those reset)."""
    n = len(v)
    v1, s1, sf, wg = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    give_back = np.zeros(n, np.bool_)
    for i in range(n):
        x = v[i] + a[i] * dt
        x = x if (x >= 0.0 or np.isnan(x)) else 0.0   # np.maximum(x, 0.0)
        v1[i] = x
        s1[i] = s[i] + x * dt
        sf[i] = stopped_for[i] + dt if x < 0.1 else 0.0
        wg[i] = waited_go[i] + dt if (x < 0.1 and not held[i]) else 0.0
        if reserved[i] >= 0 and lane[i] != reserved[i] and x < 0.3:
            held_stopped[i] += dt
            if held_stopped[i] > 2.0:
                held_stopped[i] = 0.0
                give_back[i] = True
    return v1, s1, sf, wg, give_back


@njit(cache=True, nogil=True)
def green_wait(lane_light, lane, v, s, length, lane_length, stop_back, is_connector, since_green, waited_green,
               dt, green, at_line_m, clear_window_s):
    """New ``(since_green, waited_green)`` (``[n]`` each) of vehicles on ``lane [n]`` (lights
    ``lane_light`` per lane): ``since_green`` is 0 on ``green``, else grows by ``dt``;
    ``waited_green`` grows while standing (``v < 0.1``) on green with the front bumper within
    ``at_line_m`` of the stop line of a road lane (not a connector; ``s``, ``length`` per
    vehicle, ``lane_length``, ``stop_back`` per lane), is kept through ``clear_window_s``
    after the green, and is 0 otherwise."""
    n = len(v)
    sg, wg = np.empty(n), np.empty(n)
    for i in range(n):
        ln = lane[i]
        g = lane_light[ln] == green
        road = not is_connector[ln]
        sg[i] = 0.0 if g else since_green[i] + dt
        to_line = lane_length[ln] - s[i] - length[i] / 2 - stop_back[ln]
        if g and v[i] < 0.1 and to_line < at_line_m and road:
            wg[i] = waited_green[i] + dt
        elif not g and road and sg[i] < clear_window_s:
            wg[i] = waited_green[i]
        else:
            wg[i] = 0.0
    return sg, wg


@njit(cache=True, nogil=True)
def light_holds(lane_light, lane, v, s, length, lane_length, stop_back, decel, waited_green, since_green,
                red, yellow, clear_after_s, clear_window_s):
    """``bool[n]``: vehicles on ``lane [n]`` that their light (``lane_light`` per lane) holds
    before the stop line (:func:`~ocdrive_env.world.signals.held_by_light` of the front bumper's
    distance to it), unless on yellow or red they waited ``clear_after_s`` at the line on green
    less than ``clear_window_s`` ago (``Traffic.clearing``)."""
    n = len(v)
    held = np.zeros(n, np.bool_)
    for i in range(n):
        ln = lane[i]
        light = lane_light[ln]
        to_line = lane_length[ln] - s[i] - length[i] / 2 - stop_back[ln]
        if to_line > -0.3 and (light == red or (light == yellow and v[i] * v[i] / (2.0 * decel) < to_line)):
            held[i] = not (waited_green[i] >= clear_after_s and since_green[i] < clear_window_s)
    return held

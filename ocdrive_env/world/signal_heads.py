"""Where the heads of a traffic light stand, how big they are, and the heads as agents.

Each approach has two heads, both facing the approaching traffic: a *near* head on a pole at the
right-hand corner by the stop line (legible from far up the approach) and a *far* head on a pole
at the far right-hand corner across the intersection (legible when waiting at the stop line,
where the near head has left the camera's view). Poles stand on the sidewalk (or the verge),
never on the asphalt, so their footprints stay disjoint from every vehicle's.

A head is an object (:data:`~ocdrive_env.world.scene.TRAFFIC_LIGHT`) in
:meth:`~ocdrive_env.world.sim.World.agents` (:func:`head_agents`): its footprint is the housing's
(``HEAD_SIZE_M[0]`` deep along the direction it faces, ``HEAD_SIZE_M[1]`` wide), its height the
top of the housing (the far head is :data:`FAR_HEAD_SCALE` times larger, mounting included); the
camera draws it as a pole from the ground, the housing and three lamps
on its front (red top, yellow, green bottom; :mod:`ocdrive_env.sensors.bodies`), the lit one
bright. Heads are larger and lower than real ones (a real head is about 0.35 x 1.0 m), so that
the lit lamp stays legible in the 96 x 160 camera over the whole approach:
``tests/ocdrive_env/test_signal_render.py`` measures it.

Ids: head ``k`` (signals in order, each signal's heads in order) has id ``HEAD_ID_BASE + k``,
far above the ids of vehicles and pedestrians (which count up from 1) and inside ``int32``.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np

from .scene import TRAFFIC_LIGHT, AgentArrays
from .town_grid import DIRS

HEAD_HEIGHT_M = 3.6
"""Height of a head's centre above the ground."""
HEAD_SIZE_M = (0.5, 0.9, 2.25)
"""Depth, width and height of a head's housing (three lamps one above the other)."""
LAMP_SIZE_M = 0.7
"""Side of a lamp (square, on the housing's front)."""
LAMP_DEPTH_M = 0.06
"""How far a lamp stands out of the housing's front (inside the head's footprint)."""
POLE_WIDTH_M = 0.22
"""Side of a pole (square), centred under the housing."""
POLE_INSET_M = 0.8
"""Poles stand this far inside the sidewalk from the kerb."""
FAR_HEAD_SCALE = 1.3
"""The far head is this much larger than the near one in every dimension, its mounting height
included (it is read from 20 to 45 m away, while the near head has left the view)."""
HOUSING_RGB = (34, 36, 34)
"""Body colour of a head (the camera's housing colour)."""
HEAD_ID_BASE = 2 ** 30
"""Head ``k`` has agent id ``HEAD_ID_BASE + k`` (vehicle and pedestrian ids count up from 1)."""


def place_heads(town, signal) -> tuple[np.ndarray, np.ndarray]:
    """Centres ``float[2, 3]`` and facing directions ``float[2]`` of the near and far heads of
    ``signal`` (a :class:`~ocdrive_env.world.signals.Signal`) in ``town``."""
    c, d = signal.node, signal.direction
    u = DIRS[d]                       # from the node out along the approach's arm
    facing = float(np.arctan2(u[1], u[0]))   # heads face the traffic coming in from the arm
    travel = -u                       # the approaching traffic drives towards the node
    right = np.array([travel[1], -travel[0]])
    lanes_w = len(signal.lanes) * town.layout.lane_width_m
    kerb = town.road_half_width(c, signal.arm)           # centre line to kerb (lanes, parking strip)
    kerb_far = town.road_half_width(c, town.arms[c][(d + 2) % 4]) if (d + 2) % 4 in town.arms[c] else kerb
    ext = town.extent[c][0] if d in (0, 2) else town.extent[c][1]
    # stop_xy is the middle of the approach's lanes, lanes_w / 2 right of the centre line
    near = signal.stop_xy + right * (kerb - lanes_w / 2 + POLE_INSET_M)
    far = town.nodes[c] - u * (ext + town.layout.crosswalk_length_m + 0.5) + right * (kerb_far + POLE_INSET_M)
    xyz = np.array([[near[0], near[1], HEAD_HEIGHT_M], [far[0], far[1], HEAD_HEIGHT_M * FAR_HEAD_SCALE]])
    return xyz, np.array([facing, facing])


@dataclass(frozen=True)
class HeadTable:
    """The heads of one episode's signals, flat (static: built once per :class:`Signals`).

    Attributes:
        agents: the heads as :class:`AgentArrays` (``light`` unset).
        signal: ``int64[n]`` the signal of each head.
    """

    agents: AgentArrays
    signal: np.ndarray


_TABLES: "weakref.WeakKeyDictionary[object, HeadTable]" = weakref.WeakKeyDictionary()


def head_table(signals) -> HeadTable:
    """The :class:`HeadTable` of ``signals`` (a :class:`~ocdrive_env.world.signals.Signals`),
    cached for the object's life."""
    tab = _TABLES.get(signals)
    if tab is None:
        tab = _build_table(signals)
        _TABLES[signals] = tab
    return tab


def _build_table(signals) -> HeadTable:
    sig = [s for s in signals.signals]
    xyz = np.concatenate([s.heads_xyz for s in sig]) if sig else np.zeros((0, 3))
    yaw = np.concatenate([s.heads_yaw for s in sig]) if sig else np.zeros(0)
    owner = np.concatenate([np.full(len(s.heads_yaw), s.index, np.int64) for s in sig]) if sig \
        else np.zeros(0, np.int64)
    n = len(yaw)
    d, w, h = HEAD_SIZE_M
    # a head of centre height z is HEAD_HEIGHT_M's head scaled by z / HEAD_HEIGHT_M (the camera's
    # template keeps the proportions)
    scale = xyz[:, 2] / HEAD_HEIGHT_M
    agents = AgentArrays(
        ids=HEAD_ID_BASE + np.arange(n, dtype=np.int64), kind=np.full(n, TRAFFIC_LIGHT, np.int64),
        xy=xyz[:, :2].astype(np.float64), heading=yaw.astype(np.float64), length=d * scale,
        width=w * scale, height=xyz[:, 2] + h * scale / 2,
        color=np.tile(np.array(HOUSING_RGB, np.uint8), (n, 1)), speed=np.zeros(n))
    return HeadTable(agents=agents, signal=owner)


def head_agents(signals, t: float) -> AgentArrays:
    """Every head of ``signals`` as an agent of kind ``TRAFFIC_LIGHT`` at time ``t`` (seconds
    since the episode start), ``light`` its signal's state (``Signals.states(t)``)."""
    a = head_table(signals).agents
    light = head_lights(signals, t)
    return AgentArrays(ids=a.ids, kind=a.kind, xy=a.xy, heading=a.heading, length=a.length, width=a.width,
                       height=a.height, color=a.color, speed=a.speed, light=light)


def head_lights(signals, t: float) -> np.ndarray:
    """``int8[H]``: the lit lamp of every head of ``signals`` at time ``t`` (its signal's state)."""
    tab = head_table(signals)
    return signals.states(t).astype(np.int8)[tab.signal] if len(tab.agents) else np.zeros(0, np.int8)


def stop_lines(town, signals) -> np.ndarray:
    """``float64[S, 2, 2]``: each signal's stop line across its lanes (two end points), for
    maps."""
    out = np.zeros((len(signals.signals), 2, 2))
    w = town.layout.lane_width_m
    for s in signals.signals:
        travel = -DIRS[s.direction]
        right = np.array([travel[1], -travel[0]])
        half = len(s.lanes) * w / 2
        out[s.index] = (s.stop_xy - right * half, s.stop_xy + right * half)
    return out


def signal_bars(world) -> tuple[np.ndarray, np.ndarray] | None:
    """``(float64[S, 2, 2] stop lines, uint8[S] states now)`` of a
    :class:`~ocdrive_env.world.sim.World`'s signals, for the top-down map; None without lights."""
    if world.signals is None or not len(world.signals):
        return None
    return stop_lines(world.geometry, world.signals), world.signals.states(world.time_s)

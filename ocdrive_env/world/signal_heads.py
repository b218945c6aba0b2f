"""Where the heads of a traffic light stand, and how big they are.

Each approach has two heads, both facing the approaching traffic: a *near* head on a pole at the
right-hand corner by the stop line (legible from far up the approach) and a *far* head on a pole
at the far right-hand corner across the intersection (legible when waiting at the stop line,
where the near head has left the camera's view).
"""

from __future__ import annotations

import numpy as np

from .town_grid import DIRS

HEAD_HEIGHT_M = 4.2
"""Height of a head's centre above the ground."""
HEAD_SIZE_M = (0.45, 0.7, 1.8)
"""Depth, width and height of a head (three lamps one above the other)."""
POLE_INSET_M = 0.8
"""Poles stand this far inside the sidewalk from the kerb."""


def place_heads(town, signal) -> tuple[np.ndarray, np.ndarray]:
    """Centres ``float[2, 3]`` and facing directions ``float[2]`` of the near and far heads of
    ``signal`` (a :class:`~ocdrive_env.world.signals.Signal`) in ``town``."""
    c, d = signal.node, signal.direction
    u = DIRS[d]                       # from the node out along the approach's arm
    facing = float(np.arctan2(u[1], u[0]))   # heads face the traffic coming in from the arm
    travel = -u                       # the approaching traffic drives towards the node
    right = np.array([travel[1], -travel[0]])
    lanes_in = len(signal.lanes)
    hw = lanes_in * town.layout.lane_width_m            # kerb of the approach's side
    kerb_far = town.road_half_width(c, town.arms[c][(d + 2) % 4]) if (d + 2) % 4 in town.arms[c] else hw
    ext = town.extent[c][0] if d in (0, 2) else town.extent[c][1]
    near = signal.stop_xy + right * (hw + POLE_INSET_M)
    far = town.nodes[c] - u * (ext + town.layout.crosswalk_length_m + 0.5) + right * (kerb_far + POLE_INSET_M)
    xyz = np.array([[near[0], near[1], HEAD_HEIGHT_M], [far[0], far[1], HEAD_HEIGHT_M]])
    return xyz, np.array([facing, facing])

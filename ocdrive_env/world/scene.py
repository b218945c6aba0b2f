"""What a scene looks like to anyone outside the simulator: static geometry and agent arrays.

Coordinates everywhere in OCDrive: metres, right-handed, x east, y north, z up; headings in
radians, counter-clockwise from +x. Traffic drives on the right.

The camera (:mod:`ocdrive_env.sensors.camera`) and the top-down map read only these two structures, so
they never depend on how the simulator stores its state.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numba import njit

# Agent kinds (also the box classes of the observation).
VEHICLE = 0
PEDESTRIAN = 1
TRAFFIC_LIGHT = 2
KIND_NAMES: tuple[str, ...] = ("vehicle", "pedestrian", "traffic_light")
"""Name of each agent kind, indexed by kind (``KIND_NAMES[VEHICLE] == "vehicle"``).

This is THE list of box classes (``box_class`` of the observation, both box streams; the
detector's classes; the recall-by-class of :mod:`ocdrive_env.sensors.detector_eval`):

====  =================  ===================================================================
 0    ``vehicle``        cars, vans, trucks and buses, moving or parked
 1    ``pedestrian``     people on sidewalks and crosswalks
 2    ``traffic_light``  the head (housing and lamps, not the pole) of a traffic signal
                         (:mod:`ocdrive_env.world.signal_heads`); static, ``speed`` 0
====  =================  ===================================================================
"""

# Ground layers, painted in this order (later on top).
GROUND_GRASS = 0
GROUND_SIDEWALK = 1
GROUND_ROAD = 2
GROUND_CROSSWALK = 3
GROUND_MARKING_WHITE = 4
GROUND_MARKING_YELLOW = 5


@dataclass(frozen=True)
class StaticScene:
    """Static, flat-ground geometry of one location.

    Attributes:
        bounds: (xmin, ymin, xmax, ymax) of everything in the scene, metres.
        sidewalks: list of polygons, each ``float64[N, 2]`` (x, y), counter-clockwise.
        roads: list of drivable asphalt polygons, ``float64[N, 2]``.
        crosswalk_stripes: list of zebra stripe quads, ``float64[4, 2]``.
        markings_white: list of solid white lines as polygons ``float64[N, 2]`` (already
            given their painted width; dashed lines are split into one polygon per dash).
        markings_yellow: as ``markings_white``, yellow centre lines.
        building_footprints: ``float64[B, 4, 2]`` corners of each building, counter-clockwise.
        building_heights: ``float64[B]`` metres.
        building_colors: ``uint8[B, 3]`` RGB.
    """

    bounds: tuple[float, float, float, float]
    sidewalks: list[np.ndarray] = field(default_factory=list)
    roads: list[np.ndarray] = field(default_factory=list)
    crosswalk_stripes: list[np.ndarray] = field(default_factory=list)
    markings_white: list[np.ndarray] = field(default_factory=list)
    markings_yellow: list[np.ndarray] = field(default_factory=list)
    building_footprints: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 2)))
    building_heights: np.ndarray = field(default_factory=lambda: np.zeros((0,)))
    building_colors: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.uint8))

    def ground_layers(self) -> list[tuple[int, list[np.ndarray]]]:
        """(layer, polygons) in painting order, for rasterisers."""
        return [
            (GROUND_SIDEWALK, self.sidewalks),
            (GROUND_ROAD, self.roads),
            (GROUND_CROSSWALK, self.crosswalk_stripes),
            (GROUND_MARKING_WHITE, self.markings_white),
            (GROUND_MARKING_YELLOW, self.markings_yellow),
        ]


@dataclass
class AgentArrays:
    """Every road user except the ego at one instant, one row per agent.

    Attributes:
        ids: ``int64[N]`` stable object ids (unique within an episode, never reused; > 0).
        kind: ``int64[N]`` one of :data:`KIND_NAMES` (``VEHICLE``, ``PEDESTRIAN``, ``TRAFFIC_LIGHT``).
        xy: ``float64[N, 2]`` centre of the footprint on the ground.
        heading: ``float64[N]`` radians (a traffic light head: the direction it faces).
        length, width, height: ``float64[N]`` metres (footprint length along heading; a traffic
            light: the head's depth and width, and the height of its top above the ground).
        color: ``uint8[N, 3]`` RGB body colour.
        speed: ``float64[N]`` m/s along heading.
        light: optional ``int8[N]``: the lit lamp of a traffic light head
            (:data:`~ocdrive_env.world.signals.GREEN`, ``YELLOW``, ``RED``), -1 for every
            other agent or a dark head; None (no traffic lights) is the same as all -1.
    """

    ids: np.ndarray
    kind: np.ndarray
    xy: np.ndarray
    heading: np.ndarray
    length: np.ndarray
    width: np.ndarray
    height: np.ndarray
    color: np.ndarray
    speed: np.ndarray
    light: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    def lights(self) -> np.ndarray:
        """``int8[N]`` :attr:`light`, with -1 everywhere when it is None."""
        if self.light is None:
            return np.full(len(self), -1, np.int8)
        return np.asarray(self.light, np.int8)

    @staticmethod
    def concat(parts: "list[AgentArrays]", views: bool = False) -> "AgentArrays":
        """The rows of ``parts``, in order (``light`` stays None unless a part has one).
        ``views``: the parts share memory with their owners, so a lone part is copied too (else
        it is returned as it is)."""
        parts = [p for p in parts if len(p)] or parts[:1]
        if len(parts) == 1 and not views:
            return parts[0]
        cols = {f: np.concatenate([getattr(p, f) for p in parts]) for f in _ROW_FIELDS}
        if any(p.light is not None for p in parts):
            cols["light"] = np.concatenate([p.lights() for p in parts])
        return AgentArrays(**cols)

    @staticmethod
    def empty() -> "AgentArrays":
        z = np.zeros((0,))
        return AgentArrays(
            ids=np.zeros((0,), np.int64), kind=np.zeros((0,), np.int64), xy=np.zeros((0, 2)),
            heading=z, length=z, width=z, height=z, color=np.zeros((0, 3), np.uint8), speed=z,
        )

    def corners(self) -> np.ndarray:
        """``float64[N, 4, 2]`` footprint corners, counter-clockwise from front-right."""
        return box_corners(self.xy, self.heading, self.length, self.width)


_ROW_FIELDS = ("ids", "kind", "xy", "heading", "length", "width", "height", "color", "speed")
"""The fields of :class:`AgentArrays` every agent has (``light`` is optional)."""


def box_corners(xy: np.ndarray, heading: np.ndarray, length: np.ndarray, width: np.ndarray) -> np.ndarray:
    """Footprint corners of oriented rectangles.

    Args:
        xy: ``float[N, 2]`` centres. heading, length, width: ``float[N]``.
    Returns:
        ``float64[N, 4, 2]``: front-right, front-left, rear-left, rear-right (counter-clockwise).
    """
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    c, s = np.cos(heading), np.sin(heading)
    if (isinstance(length, np.ndarray) and isinstance(width, np.ndarray) and np.ndim(c) == 1
            and c.dtype == length.dtype == width.dtype == np.float64
            and len(c) == len(xy) == len(length) == len(width) and length.ndim == width.ndim == 1):
        return _box_corners(xy, c, s, length, width)    # the same arithmetic, compiled
    half_l, half_w = np.asarray(length) / 2, np.asarray(width) / 2
    fx, fy = c * half_l, s * half_l                        # forward half-length vector
    lx, ly = -s * half_w, c * half_w                       # leftward half-width vector
    x, y = xy[:, 0], xy[:, 1]
    out = np.empty(np.broadcast_shapes(x.shape, np.shape(fx), np.shape(lx)) + (4, 2))
    xf, yf, xb, yb = x + fx, y + fy, x - fx, y - fy
    out[:, 0, 0], out[:, 0, 1] = xf - lx, yf - ly
    out[:, 1, 0], out[:, 1, 1] = xf + lx, yf + ly
    out[:, 2, 0], out[:, 2, 1] = xb + lx, yb + ly
    out[:, 3, 0], out[:, 3, 1] = xb - lx, yb - ly
    return out


@njit(cache=True, nogil=True)
def _box_corners(xy, c, s, length, width):
    """:func:`box_corners` of ``N`` boxes from their centres ``xy [N, 2]``, heading cosines
    ``c`` and sines ``s``, ``length`` and ``width`` (``[N]`` each), operation for operation."""
    out = np.empty((len(xy), 4, 2))
    for i in range(len(xy)):
        hl, hw = length[i] / 2, width[i] / 2
        fx, fy, lx, ly = c[i] * hl, s[i] * hl, -s[i] * hw, c[i] * hw
        xf, yf, xb, yb = xy[i, 0] + fx, xy[i, 1] + fy, xy[i, 0] - fx, xy[i, 1] - fy
        out[i, 0, 0], out[i, 0, 1] = xf - lx, yf - ly
        out[i, 1, 0], out[i, 1, 1] = xf + lx, yf + ly
        out[i, 2, 0], out[i, 2, 1] = xb + lx, yb + ly
        out[i, 3, 0], out[i, 3, 1] = xb - lx, yb - ly
    return out

"""Parked cars along the kerbs of a town: static vehicles in the parking strip of every road.

Every road has a parking strip (``TownLayout.parking_lane_m``) between its outer driving lane
and the kerb, on both sides. The strip is cut into *kerb slots* of ``SLOT_LENGTH_M`` once per
town (:func:`kerb_slots`, stored on the :class:`~ocdrive_env.world.town.Town`): none within
``CLEARANCE_M`` of either end of the road (the crosswalk and the box at the start, the stop line,
crosswalk and box at the end), and about ``DRIVEWAY_SHARE`` of them are driveways, kept free in
every episode (drawn from the town seed, so a town's driveways do not move).

Each episode fills ``WorldConfig.parked_fraction`` of the other slots (:meth:`ParkedCars.place`,
drawn from the world's ``sub_rngs["parked"]`` stream so that parked cars shift no other draw):
a car or a van with the traffic's sizes and colours (:func:`~ocdrive_env.world.traffic.vehicle_dims`;
trucks do not fit the strip), heading the way the traffic on its side drives, ``KERB_GAP_M`` from
the kerb, jittered along its slot. A parked car never reaches into a driving lane: its inner side
stays at least ``LANE_GAP_M`` outside the outer lane's edge.

Parked cars are vehicles that never move (speed 0): the camera draws and boxes them like traffic,
the ego collides with them (a ``"vehicle"`` collision with the parked car's id), traffic and the
expert do not brake for them (they are outside every lane's corridor). Their ids are
``PARKED_ID_BASE + slot``, a range of their own, so they never shift the ids of the traffic and
pedestrians.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .scene import VEHICLE, AgentArrays, box_corners
from .traffic import CAR_COLORS, vehicle_dims

SLOT_LENGTH_M = 6.5
"""Length of kerb per parked car (the longest van, 5.6 m, plus room to manoeuvre)."""
CLEARANCE_M = 8.0
"""No parked car within this distance of a crosswalk, a stop line or an intersection box."""
DRIVEWAY_SHARE = 0.1
"""Share of the kerb slots that are driveways (never parked on)."""
KERB_GAP_M = 0.1
"""Between a parked car's outer side and the kerb."""
LANE_GAP_M = 0.2
"""At least this between a parked car's inner side and the outer driving lane's edge."""
PARKED_ID_BASE = 2 ** 29
"""Parked car ids are ``PARKED_ID_BASE + slot`` (traffic and pedestrians count up from 1; traffic
light heads from :data:`~ocdrive_env.world.signal_heads.HEAD_ID_BASE`, 2 ** 30)."""


@dataclass(frozen=True)
class KerbSlots:
    """Where a town's cars may park, one row per slot.

    Attributes:
        lane: ``int64[S]`` the outer road lane beside the slot (the car parks on its right).
        s: ``float64[S]`` arc length of the slot's centre along that lane.
        xy: ``float64[S, 2]`` the slot's centre on the lane's centre line.
        heading: ``float64[S]`` the lane's heading there.
        driveway: ``bool[S]`` slots never parked on.
        kerb_offset_m: lane centre to kerb, to the right (half a lane plus the strip).
        max_width_m: widest car that fits between the kerb and the lane with the gaps.
    """

    lane: np.ndarray
    s: np.ndarray
    xy: np.ndarray
    heading: np.ndarray
    driveway: np.ndarray
    kerb_offset_m: float
    max_width_m: float

    def __len__(self) -> int:
        return int(self.lane.shape[0])


def kerb_slots(town_seed: int, layout, lanes, lane_info) -> KerbSlots:
    """The kerb slots of a town (deterministic from ``town_seed``): beside the outer lane of every
    road, from ``crosswalk_length_m + CLEARANCE_M`` after its start to as much before its end."""
    rows_lane, rows_s = [], []
    keys = {tuple(li.key) for li in lane_info if li.kind == "road"}
    for li in lane_info:
        if li.kind != "road" or layout.parking_lane_m <= 0 or (li.key[0], li.key[1], li.key[2] + 1) in keys:
            continue   # only the outer lane of a road borders the strip
        s0 = layout.crosswalk_length_m + CLEARANCE_M
        s1 = float(lanes.length[li.index]) - layout.crosswalk_length_m - CLEARANCE_M
        n = int((s1 - s0) // SLOT_LENGTH_M)
        if n <= 0:
            continue
        first = s0 + (s1 - s0 - n * SLOT_LENGTH_M) / 2 + SLOT_LENGTH_M / 2
        rows_lane += [li.index] * n
        rows_s += list(first + SLOT_LENGTH_M * np.arange(n))
    lane = np.array(rows_lane, np.int64)
    s = np.array(rows_s, np.float64)
    xy, heading = lanes.pose(lane, s) if len(lane) else (np.zeros((0, 2)), np.zeros(0))
    rng = np.random.default_rng(np.random.SeedSequence([int(town_seed), 0xCA4B]))
    w, strip = layout.lane_width_m, layout.parking_lane_m
    return KerbSlots(lane=lane, s=s, xy=np.asarray(xy, np.float64).reshape(-1, 2), heading=np.asarray(heading),
                     driveway=rng.random(len(lane)) < DRIVEWAY_SHARE, kerb_offset_m=w / 2 + strip,
                     max_width_m=strip - KERB_GAP_M - LANE_GAP_M)


class ParkedCars:
    """The parked cars of one episode (structure of arrays, one row per car, like the traffic's).

    Attributes:
        ids, slot: ``int64[N]``. xy: ``float64[N, 2]`` footprint centres. heading, length, width,
        height: ``float64[N]``. color: ``uint8[N, 3]``. radius: ``float64[N]`` half the
        diagonal of each footprint. footprints: ``float64[N, 4, 2]`` their corners (:meth:`corners`).
    """

    def __init__(self, ids: np.ndarray, slot: np.ndarray, xy: np.ndarray, heading: np.ndarray, length: np.ndarray,
                 width: np.ndarray, height: np.ndarray, color: np.ndarray) -> None:
        self.ids, self.slot, self.xy, self.heading = ids, slot, xy, heading
        self.length, self.width, self.height, self.color = length, width, height, color
        self.radius = np.hypot(length, width) / 2   # of each footprint (the collision check's cull)
        self.footprints = box_corners(xy, heading, length, width)   # they never move
        self._arrays = AgentArrays(ids=ids, kind=np.full(len(ids), VEHICLE, np.int64), xy=xy, heading=heading,
                                   length=length, width=width, height=height, color=color,
                                   speed=np.zeros(len(ids)))

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    @staticmethod
    def empty() -> "ParkedCars":
        z = np.zeros(0)
        return ParkedCars(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2)), z, z, z, z,
                          np.zeros((0, 3), np.uint8))

    @staticmethod
    def place(slots: KerbSlots, fraction: float, rng: np.random.Generator) -> "ParkedCars":
        """Fill ``fraction`` of the slots that are not driveways, drawing from ``rng``."""
        n = len(slots)
        filled = np.nonzero((rng.random(n) < fraction) & ~slots.driveway)[0] if n else np.zeros(0, np.int64)
        dims = np.array([_parked_dims(rng, slots.max_width_m) for _ in filled]).reshape(-1, 3)
        color = CAR_COLORS[rng.integers(len(CAR_COLORS), size=len(filled))]
        room = np.maximum((SLOT_LENGTH_M - dims[:, 0]) / 2 - 0.4, 0.0)
        along = rng.uniform(-1.0, 1.0, len(filled)) * room
        h = slots.heading[filled]
        fwd = np.stack([np.cos(h), np.sin(h)], -1)
        right = np.stack([np.sin(h), -np.cos(h)], -1)
        lateral = slots.kerb_offset_m - KERB_GAP_M - dims[:, 1] / 2
        xy = slots.xy[filled] + fwd * along[:, None] + right * lateral[:, None]
        return ParkedCars(ids=PARKED_ID_BASE + filled.astype(np.int64), slot=filled.astype(np.int64), xy=xy,
                          heading=h.copy(), length=dims[:, 0].copy(), width=dims[:, 1].copy(),
                          height=dims[:, 2].copy(), color=color.astype(np.uint8))

    def arrays(self) -> AgentArrays:
        """The parked cars as agents (vehicles at speed 0); the same arrays every call: do not
        modify them."""
        return self._arrays

    def corners(self) -> np.ndarray:
        """``float64[N, 4, 2]`` footprints (a copy of :attr:`footprints`)."""
        return self.footprints.copy()


def _parked_dims(rng: np.random.Generator, max_width: float) -> tuple[float, float, float]:
    """A car or van of the traffic's sizes that fits the strip (redrawn until it does)."""
    while True:
        dims = vehicle_dims(rng)
        if dims[1] <= max_width and dims[0] <= SLOT_LENGTH_M - 0.8:
            return dims

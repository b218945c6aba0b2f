"""Which lanes of a zebra crossing pedestrians are on, or about to step into.

A crosswalk spans every lane of its arm; a car crossing it needs only its own lane's stretch
clear. Each *band* is one lane's stretch of one crosswalk (the ``(crosswalk, s_start, s_end)``
entries of :attr:`~ocdrive_env.world.lanes.LaneInfo.crosswalks`). A band is busy when a
pedestrian on that crosswalk is within it, or will walk into it within
:data:`STEP_IN_S` seconds, counting :data:`BAND_MARGIN_M` beyond the lane's edges. Crowds at
lit crossings then still let turning cars through behind them.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .lanes import LaneInfo, LaneTable

STEP_IN_S = 2.0
"""A pedestrian who will reach a lane's stretch within this many seconds makes it busy."""
BAND_MARGIN_M = 1.0
"""Clearance beyond each edge of the lane (a car body and a step)."""


class CrosswalkBands:
    """The bands of every lane crossing a crosswalk.

    Attributes:
        of_lane: per lane, the band index of each entry of its ``crosswalks`` list.
        cw: ``int64[B]`` the crosswalk of each band. centre: ``float[B, 2]`` the lane's centre in
            the band. normal: ``float[B, 2]`` the unit normal of the lane there (the walking axis).
        half: ``float[B]`` half the lane width plus :data:`BAND_MARGIN_M`.
    """

    def __init__(self, lanes: LaneTable, info: list[LaneInfo]) -> None:
        self.of_lane: list[list[int]] = []
        lane_ids, mids, cws, half = [], [], [], []
        for li in info:
            own = []
            for cw, a, b in li.crosswalks or []:
                own.append(len(cws))
                lane_ids.append(li.index)
                mids.append(0.5 * (a + b))
                cws.append(cw)
                half.append(li.width / 2 + BAND_MARGIN_M)
            self.of_lane.append(own)
        self.cw = np.array(cws, np.int64)
        self.half = np.array(half)
        if len(cws):
            xy, h = lanes.pose(np.array(lane_ids, np.int64), np.array(mids))
            self.centre = xy
            self.normal = np.stack([-np.sin(h), np.cos(h)], -1)
        else:
            self.centre = self.normal = np.zeros((0, 2))

    def __len__(self) -> int:
        return len(self.cw)

    def busy(self, xy: np.ndarray, heading: np.ndarray, speed: np.ndarray, crosswalk: np.ndarray) -> np.ndarray:
        """``bool[B]`` bands with a pedestrian in them or stepping in soon.

        Args:
            xy, heading, speed, crosswalk: ``[P, ...]`` the pedestrians on a zebra crossing
                (position, walking direction, walking speed, crosswalk index).
        """
        if not len(xy) or not len(self.cw):
            return np.zeros(len(self.cw), bool)
        heading = np.asarray(heading)
        return _bands_busy(self.cw, self.centre, self.normal, self.half, np.asarray(xy, np.float64),
                           np.cos(heading), np.sin(heading), np.asarray(speed, np.float64),
                           np.asarray(crosswalk, np.int64))


@njit(cache=True, nogil=True)
def _bands_busy(cw, centre, normal, half, xy, cos_h, sin_h, speed, crosswalk):
    """``bool[B]``: the bands (crosswalk ``cw``, lane centre ``centre``, walking axis
    ``normal``, half width ``half``) with one of the pedestrians (``xy [P, 2]``, heading
    cosine and sine, walking ``speed``, ``crosswalk``) of their crosswalk in them now or
    within :data:`STEP_IN_S` seconds, along the walking axis."""
    out = np.zeros(len(cw), np.bool_)
    for b in range(len(cw)):
        for p in range(len(xy)):
            if cw[b] != crosswalk[p]:
                continue
            lat = (xy[p, 0] - centre[b, 0]) * normal[b, 0] + (xy[p, 1] - centre[b, 1]) * normal[b, 1]
            end = lat + speed[p] * STEP_IN_S * (cos_h[p] * normal[b, 0] + sin_h[p] * normal[b, 1])
            if max(lat, end) > -half[b] and min(lat, end) < half[b]:
                out[b] = True
                break
    return out

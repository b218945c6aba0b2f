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

from .lanes import LaneInfo, LaneTable

STEP_IN_S = 2.0
"""A pedestrian who will reach a lane's stretch within this many seconds makes it busy."""
BAND_MARGIN_M = 1.0
"""Clearance beyond each edge of the lane (a car body and a step)."""


_NONE = np.zeros(0, np.intp)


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
        self._of_cw: dict[int, np.ndarray] = {}   # crosswalk -> its bands
        for c in np.unique(self.cw).tolist():
            self._of_cw[c] = np.nonzero(self.cw == c)[0]

    def __len__(self) -> int:
        return len(self.cw)

    def busy(self, xy: np.ndarray, heading: np.ndarray, speed: np.ndarray, crosswalk: np.ndarray) -> np.ndarray:
        """``bool[B]`` bands with a pedestrian in them or stepping in soon.

        Args:
            xy, heading, speed, crosswalk: ``[P, ...]`` the pedestrians on a zebra crossing
                (position, walking direction, walking speed, crosswalk index).
        """
        out = np.zeros(len(self.cw), bool)
        if not len(xy) or not len(self.cw):
            return out
        # only the bands of crosswalks with someone on them can be busy
        sel = np.concatenate([self._of_cw.get(c, _NONE) for c in set(np.asarray(crosswalk).tolist())])
        if not len(sel):
            return out
        sel.sort()
        cw, centre, normal, half = self.cw[sel], self.centre[sel], self.normal[sel], self.half[sel]
        same = cw[:, None] == crosswalk[None, :]                             # [b, P]
        d = xy[None, :, :] - centre[:, None, :]
        # [b, P] along the walking axis (the two-term sum written out: the same additions, fewer calls)
        lat = d[..., 0] * normal[:, None, 0] + d[..., 1] * normal[:, None, 1]
        step = speed[None, :] * STEP_IN_S * (np.cos(heading)[None, :] * normal[:, None, 0] +
                                             np.sin(heading)[None, :] * normal[:, None, 1])
        lo, hi = np.minimum(lat, lat + step), np.maximum(lat, lat + step)
        inside = (hi > -half[:, None]) & (lo < half[:, None])
        out[sel] = (same & inside).any(axis=1)
        return out

"""Every road user of a frame in one :class:`~ocdrive_env.world.scene.AgentArrays` (``World.agents``).

The rows are, in order, the traffic's vehicles, the parked cars, the pedestrians and the
traffic light heads, exactly as ``AgentArrays.concat`` of the four groups' arrays would give
them (fresh arrays, nothing shared with the world). The parked cars and the heads do not move,
and the constant columns (kinds, the pedestrians' footprint, the lamps of every agent but the
heads) only change with the groups' sizes, so they are kept between frames: a frame costs one
concatenation per moving column.
"""

from __future__ import annotations

import numpy as np

from .pedestrians import PED_LENGTH_M, PED_WIDTH_M
from .scene import PEDESTRIAN, VEHICLE, AgentArrays
from .signal_heads import head_lights, head_table

_MOVING = ("ids", "xy", "heading", "height", "color")
"""Columns read from the traffic and the pedestrians as they are (speed is their ``v``)."""


class AgentRoster:
    """Joins a world's road users into one :class:`AgentArrays` per frame (see the module
    docstring); keeps the constant columns of the last group sizes."""

    def __init__(self) -> None:
        self._key: tuple | None = None
        self._const: dict[str, np.ndarray | None] = {}

    def join(self, traffic, parked, pedestrians, signals, t: float) -> AgentArrays:
        """The agents at time ``t`` (s): ``traffic`` (:class:`~ocdrive_env.world.traffic.Traffic`),
        ``parked`` (:class:`~ocdrive_env.world.parked.ParkedCars`), ``pedestrians`` and ``signals``
        (either may be None)."""
        n_tr = len(traffic.ids)
        peds = pedestrians if pedestrians is not None and len(pedestrians) else None
        heads = head_table(signals).agents if signals is not None and len(signals) else None
        pk = parked.arrays() if len(parked) else None
        n_pd = len(peds.ids) if peds is not None else 0
        key = (n_tr, n_pd, id(pk), id(heads))
        if key != self._key:
            self._build(n_tr, pk, n_pd, heads)
            self._key = key
            self._refs = (pk, heads)  # keeps the ids in the key from being reused
        k = self._const
        groups = [g for g in ((traffic, n_tr), (pk, None), (peds, n_pd), (heads, None))
                  if g[0] is not None and (g[1] is None or g[1] > 0)] or [(traffic, n_tr)]
        cols = {f: np.concatenate([getattr(g, f) for g, _ in groups]) for f in _MOVING}
        cols["speed"] = np.concatenate([g.v if n is not None else g.speed for g, n in groups])
        cols["length"] = np.concatenate([k["ped_length"] if g is peds else g.length for g, _ in groups])
        cols["width"] = np.concatenate([k["ped_width"] if g is peds else g.width for g, _ in groups])
        cols["kind"] = k["kind"].copy()
        light = None
        if k["light"] is not None:
            light = k["light"].copy()
            light[len(light) - len(heads):] = head_lights(signals, t)
        return AgentArrays(**cols, light=light)

    def _build(self, n_tr: int, pk: AgentArrays | None, n_pd: int, heads: AgentArrays | None) -> None:
        """The constant columns for these group sizes (an empty group is left out, as in
        ``AgentArrays.concat``)."""
        kinds = [np.full(n_tr, VEHICLE, np.int64)]
        lights = [np.full(n_tr, -1, np.int8)]
        for part in (pk, None if n_pd == 0 else n_pd, heads):
            if part is None:
                continue
            if isinstance(part, int):
                kinds.append(np.full(part, PEDESTRIAN, np.int64))
                lights.append(np.full(part, -1, np.int8))
            else:
                kinds.append(part.kind)
                lights.append(part.lights())
        self._const = {"kind": np.concatenate(kinds), "ped_length": np.full(n_pd, PED_LENGTH_M),
                       "ped_width": np.full(n_pd, PED_WIDTH_M),
                       "light": np.concatenate(lights) if heads is not None and len(heads) else None}

"""Per-pixel semantic labels of a camera frame: what the renderer knows about every pixel.

``Camera.render(..., labels=True)`` fills :attr:`~ocdrive_env.sensors.frame.CameraFrame.labels`,
a ``uint8[H, W]`` map of the classes :data:`CLASS_NAMES`; without ``labels`` nothing here runs,
so a normal frame costs what it did. The labels are read from the buffers the frame is drawn
from, not guessed from colours:

* **objects**: the face buffer says which face covers a pixel (buildings and traffic-light poles
  carry no instance id); the instance buffer names the agent, whose kind gives ``vehicle``
  (moving and parked alike) or ``pedestrian``; a traffic light head (housing and lamps) is
  labelled by its state, ``light_red`` / ``light_yellow`` / ``light_green``, when its lit lamp is
  in the frame (``CameraFrame.lit_lamp``), and ``light_unseen`` otherwise (a head seen from the
  side or from behind, or a dark one), so the light's state is a class of its own as in Learning
  by Cheating, and only where the pixels show it;
* **ground**: the ground layers (``StaticScene.ground_layers()``) rasterised without
  anti-aliasing into a label clipmap of the same levels, windows and rows as the colour one
  (:mod:`~ocdrive_env.sensors.ground`), sampled with the nearest texel; crosswalk stripes and the
  white and yellow lines are all ``marking``;
* **sky**: the rows above the horizon and the ground beyond ``far_m`` (drawn as haze).

Every pixel whose ``instance`` is an agent's id gets that agent's class, and no other pixel does
(``tests/env/test_labels.py`` checks it against the instance buffer and the boxes).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import cv2
import numpy as np

from ocdrive_env.world.scene import (GROUND_CROSSWALK, GROUND_MARKING_WHITE, GROUND_MARKING_YELLOW, GROUND_ROAD,
                                     GROUND_SIDEWALK, PEDESTRIAN, TRAFFIC_LIGHT, VEHICLE, AgentArrays)
from ocdrive_env.world.signals import GREEN, RED, YELLOW

from .bodies import POLE
from .raster import ONE, SHIFT

if TYPE_CHECKING:
    from .frame import Paint
    from .ground import GroundView

CLASS_NAMES: tuple[str, ...] = ("sky", "grass", "sidewalk", "road", "marking", "building", "pole", "vehicle",
                                "pedestrian", "light_red", "light_yellow", "light_green", "light_unseen")
"""The label classes, in the order of their codes (``labels == CLASS_NAMES.index("road")``)."""
N_CLASSES = len(CLASS_NAMES)
(SKY, GRASS, SIDEWALK, ROAD, MARKING, BUILDING, POLE_CLASS, VEHICLE_CLASS, PEDESTRIAN_CLASS, LIGHT_RED, LIGHT_YELLOW,
 LIGHT_GREEN, LIGHT_UNSEEN) = range(N_CLASSES)

GROUND_CLASS = {GROUND_SIDEWALK: SIDEWALK, GROUND_ROAD: ROAD, GROUND_CROSSWALK: MARKING,
                GROUND_MARKING_WHITE: MARKING, GROUND_MARKING_YELLOW: MARKING}
"""The class of each ground layer (grass, the ground under everything, is :data:`GRASS`)."""
LIGHT_CLASS = {RED: LIGHT_RED, YELLOW: LIGHT_YELLOW, GREEN: LIGHT_GREEN}


class GroundLabels:
    """The label clipmap of one camera's ground: one ``uint8[S, S]`` texture per colour level,
    re-rasterised when the camera leaves its window (as :meth:`GroundView.update_level` does)."""

    def __init__(self, ground: GroundView) -> None:
        self.ground = ground
        self.keys: list[tuple[int, int] | None] = [None] * len(ground.levels)
        self.tex: list[np.ndarray | None] = [None] * len(ground.levels)
        self.origin: list[tuple[float, float]] = [(0.0, 0.0)] * len(ground.levels)

    def _level(self, k: int, cxw: float, cyw: float) -> None:
        lv = self.ground.levels[k]
        key = (int(round(cxw / lv.step)), int(round(cyw / lv.step)))
        if key == self.keys[k]:
            return
        S = self.ground.config.texture_window_px
        res = lv.res
        ox, oy = key[0] * lv.step - S / 2 * res, key[1] * lv.step + S / 2 * res
        tex = self.tex[k] if self.tex[k] is not None else np.empty((S, S), np.uint8)
        tex.fill(GRASS)
        x1, y0 = ox + S * res, oy - S * res
        for layer, verts, starts, bb in self.ground.layers:
            hit = np.flatnonzero((bb[:, 0] < x1) & (bb[:, 2] > ox) & (bb[:, 1] < oy) & (bb[:, 3] > y0))
            if len(hit) == 0:
                continue
            px = ((verts[:, 0] - ox) / res - 0.5) * ONE
            py = ((oy - verts[:, 1]) / res - 0.5) * ONE
            P = np.round(np.clip(np.stack([px, py], 1), -2e8, 2e8)).astype(np.int32)
            code = GROUND_CLASS.get(layer, GRASS)
            for i in hit:   # one call per polygon, as the colour texture is drawn
                cv2.fillPoly(tex, [P[starts[i]:starts[i + 1]]], code, cv2.LINE_8, SHIFT)
        self.tex[k], self.keys[k], self.origin[k] = tex, key, (ox, oy)

    def labels(self, cam: np.ndarray, c: float, s: float) -> np.ndarray:
        """``uint8[H, W]``: the ground class of every ground pixel, :data:`SKY` elsewhere."""
        g = self.ground
        out = np.full((g.H, g.W), SKY, np.uint8)
        s0 = g.sky_rows_end
        for level, r0, r1 in g.bands:
            self._level(level, cam[0], cam[1])
            res = g.levels[level].res
            ox, oy = self.origin[level]
            M = np.array([[c / res, -s / res, (cam[0] - ox) / res - 0.5],
                          [-s / res, -c / res, (oy - cam[1]) / res - 0.5]])
            maps = cv2.transform(g.ab[r0 - s0:r1 - s0], M)
            cv2.remap(self.tex[level], maps, None, cv2.INTER_NEAREST, dst=out[r0:r1],
                      borderMode=cv2.BORDER_CONSTANT, borderValue=GRASS)
        return out


def agent_classes(agents: AgentArrays, lit_ids: np.ndarray | None = None) -> np.ndarray:
    """``uint8[N]``: the label class of each agent row: vehicles, pedestrians, and the traffic
    lights whose id is in ``lit_ids`` (None: all) by their state, the others ``light_unseen``."""
    kind = np.asarray(agents.kind)
    out = np.full(len(kind), VEHICLE_CLASS, np.uint8)
    out[kind == PEDESTRIAN] = PEDESTRIAN_CLASS
    lights = agents.lights()
    is_light = kind == TRAFFIC_LIGHT
    out[is_light] = LIGHT_UNSEEN
    if lit_ids is not None:
        is_light = is_light & np.isin(np.asarray(agents.ids), lit_ids)
    for state, code in LIGHT_CLASS.items():
        out[is_light & (lights == state)] = code
    unknown = ~np.isin(kind, (VEHICLE, PEDESTRIAN, TRAFFIC_LIGHT))
    if unknown.any():
        raise ValueError(f"agent kind {int(kind[unknown][0])} has no label class")
    return out


def frame_labels(ground: np.ndarray, paint: Paint | None, instance: np.ndarray, lit_lamp: np.ndarray,
                 agents: AgentArrays) -> np.ndarray:
    """The labels of one frame: ``ground`` (:meth:`GroundLabels.labels`, written in place) with
    the painted faces (``paint``, None when nothing was drawn) and the agents of the frame's
    ``instance`` buffer over it (``lit_lamp``: which heads show their lit lamp)."""
    out = ground
    if paint is None or len(paint.starts) < 2:
        return out
    face = paint.fb - 1                          # -1: no face
    drawn = face >= 0
    part = paint.f_part[face[drawn]]
    obj = paint.p_obj[part]
    cls = np.where(obj < paint.nb, BUILDING, POLE_CLASS).astype(np.uint8)
    role = paint.p_role[part]
    # agent faces that are not poles get their agent's class below, from the instance buffer
    keep = (obj < paint.nb) | (role == POLE)
    rows, cols = np.nonzero(drawn)
    out[rows[keep], cols[keep]] = cls[keep]
    has = instance > 0
    if has.any():
        ids = np.asarray(agents.ids)
        order = np.argsort(ids, kind="stable")
        at = order[np.searchsorted(ids, instance[has], sorter=order)]
        out[has] = agent_classes(agents, np.unique(lit_lamp[lit_lamp > 0]))[at]
    return out


__all__ = ["CLASS_NAMES", "N_CLASSES", "GROUND_CLASS", "LIGHT_CLASS", "GroundLabels", "agent_classes",
           "frame_labels"]

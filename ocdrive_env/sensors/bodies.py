"""How the camera builds road users out of boxes (prisms), with a level of detail.

A vehicle is a body plus a narrower glass cabin (a long window band for vehicles over 2.4 m
high), a pedestrian is legs, torso and head; an agent less than ``detail_px`` pixels high on
screen is one box. Each box is a row of a template (:data:`TEMPLATES`) scaled by the agent's
length, width and height, and coloured from the agent's body colour.
"""

from __future__ import annotations

import numpy as np

from ocdrive_env.world.scene import PEDESTRIAN, AgentArrays

from .raster import EX, EY, footprint_corners, prism_points

TALL_VEHICLE_M = 2.4
"""Vehicles higher than this (trucks, buses) get a long window band instead of a cabin."""

_GLASS = np.array([40.0, 48.0, 60.0])
_TROUSERS = np.array([46.0, 48.0, 64.0])
_SKIN = np.array([[224.0, 184.0, 152.0], [176, 126, 92], [122, 84, 60]])
# Colour modes of an agent's boxes: colour = A * body colour + B (mode 3, skin, set per agent).
_MIX_A = np.array([1.0, 0.25, 0.35, 0.0])
_MIX_B = np.array([[0.0, 0.0, 0.0], 0.75 * _GLASS, 0.65 * _TROUSERS, [0.0, 0.0, 0.0]])
_SKIN_MODE = 3
# Box templates per agent type: (offset along heading / L, length / L, width / W, z0 / H,
# z1 / H, side colour mode, top colour mode). Types: 0 far away (one box), 1 car (body and a
# glass cabin), 2 tall vehicle (truck, bus: long window band), 3 pedestrian (legs, torso, head).
FAR, CAR, TALL, WALKER = 0, 1, 2, 3
TEMPLATES = {
    FAR: [(0.0, 1.0, 1.0, 0.0, 1.0, 0, 0)],
    CAR: [(0.0, 1.0, 1.0, 0.0, 0.52, 0, 0), (-0.08, 0.52, 0.84, 0.52, 1.0, 1, 0)],
    TALL: [(0.0, 1.0, 1.0, 0.0, 0.62, 0, 0), (0.0, 0.92, 0.97, 0.62, 1.0, 1, 0)],
    WALKER: [(0.0, 0.7, 0.7, 0.0, 0.47, 2, 2), (0.0, 1.0, 1.0, 0.47, 0.84, 0, 0),
             (0.0, 0.6, 0.45, 0.84, 1.0, 3, 3)],
}
_TPL = np.array([r for k in range(4) for r in TEMPLATES[k]], np.float64)
_TPL_COUNT = np.array([len(TEMPLATES[k]) for k in range(4)])
_TPL_START = np.cumsum(_TPL_COUNT) - _TPL_COUNT


def _template_rows(agents: AgentArrays, sel: np.ndarray, pc: np.ndarray, fy: float, near_m: float,
                   detail_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Template rows ``float64[P, 7]`` of the boxes of the selected agents and the index ``[P]``
    (into ``sel``) of the agent each box belongs to. An agent's on-screen height decides its
    level of detail (``fy * height / depth`` against ``detail_px``)."""
    kind = np.asarray(agents.kind)[sel]
    Hh = np.asarray(agents.height, np.float64)[sel]
    depth = np.maximum(pc[:, :, 2].sum(1) * 0.125, near_m)
    detailed = fy * Hh / depth >= detail_px
    typ = np.where(~detailed, FAR, np.where(kind == PEDESTRIAN, WALKER, np.where(Hh > TALL_VEHICLE_M, TALL, CAR)))
    cnt = _TPL_COUNT[typ]
    rep = np.repeat(np.arange(len(sel)), cnt)
    first = np.cumsum(cnt) - cnt
    row = _TPL_START[typ][rep] + np.arange(len(rep)) - first[rep]
    return _TPL[row], rep


def _box_colours(agents: AgentArrays, ag: np.ndarray, tpl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Side and top colours ``float64[P, 3]`` of boxes of agents ``ag`` made from template rows ``tpl``."""
    col = np.asarray(agents.color, np.float64)[ag]
    ms, mt = tpl[:, 5].astype(np.intp), tpl[:, 6].astype(np.intp)
    side = _MIX_A[ms, None] * col + _MIX_B[ms]
    top = _MIX_A[mt, None] * col + _MIX_B[mt]
    skin = ms == _SKIN_MODE
    if skin.any():
        sk = _SKIN[np.asarray(agents.ids)[ag[skin]] % len(_SKIN)]
        side[skin] = sk
        top[skin] = sk
    return side, top


def agent_parts(agents: AgentArrays, sel: np.ndarray, pc: np.ndarray, R: np.ndarray, tvec: np.ndarray,
                first_obj: int, fy: float, near_m: float, detail_px: float) -> tuple[np.ndarray, ...]:
    """Boxes making up the selected agents.

    Args:
        sel: agent rows. pc: ``float[n, 8, 3]`` camera-frame corners of their full boxes.
        R, tvec: world -> camera rotation and translation. first_obj: object index of ``sel[0]``.
        fy: focal length (px). near_m, detail_px: the camera's near plane and level-of-detail
            threshold.
    Returns:
        footprints ``[P, 4, 2]``, camera corners ``[P, 8, 3]``, z0, z1 ``[P]``, side and
        top colours ``[P, 3]``, object index ``[P]``.
    """
    tpl, rep = _template_rows(agents, sel, pc, fy, near_m, detail_px)
    ag = sel[rep]
    hd = np.asarray(agents.heading, np.float64)[ag]
    L = np.asarray(agents.length, np.float64)[ag]
    h = np.asarray(agents.height, np.float64)[sel][rep]
    xy = np.asarray(agents.xy, np.float64)[ag]
    c, s = np.cos(hd), np.sin(hd)
    off = tpl[:, 0] * L
    xy = xy + (off * c)[:, None] * EX + (off * s)[:, None] * EY
    fp = footprint_corners(xy[:, 0], xy[:, 1], c, s, tpl[:, 1] * L,
                           tpl[:, 2] * np.asarray(agents.width, np.float64)[ag])
    z0, z1 = tpl[:, 3] * h, tpl[:, 4] * h
    side, top = _box_colours(agents, ag, tpl)
    pcs = prism_points(fp, z0, z1) @ R.T + tvec
    return fp, pcs, z0, z1, side, top, first_obj + rep

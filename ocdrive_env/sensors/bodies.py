"""How the camera builds road users and traffic lights out of boxes (prisms), with a level of detail.

A vehicle is a body plus a narrower glass cabin (a long window band for vehicles over 2.4 m
high), a pedestrian is legs, torso and head, a traffic light head (kind ``TRAFFIC_LIGHT``) is a
pole from the ground, a dark housing and three lamps standing out of its front (red top,
yellow, green bottom; the proportions of :mod:`ocdrive_env.world.signal_heads`); an agent less
than ``detail_px`` pixels high on screen is one box (a far traffic light: its housing alone,
in the lit lamp's colour). Each box is a row of a template (:data:`TEMPLATES`) scaled by the
agent's length, width and height, and coloured from the agent's body colour.

Every box also gets a *role* (:data:`BODY`, :data:`POLE`, :data:`DARK_LAMP`, :data:`LIT_LAMP`):
a pole is drawn but belongs to no box (a traffic light's box is its head, as a detector's is);
lamps are painted after their housing when the camera faces it (before it otherwise); a lit
lamp is *emissive* (its colour is not shaded, not scaled by the light of the time of day and
only lightly fogged) and marks the camera's ``lit_lamp`` buffer.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ocdrive_env.world.scene import PEDESTRIAN, TRAFFIC_LIGHT, AgentArrays
from ocdrive_env.world.signal_heads import HEAD_SIZE_M, HEAD_HEIGHT_M, LAMP_DEPTH_M, LAMP_SIZE_M, POLE_WIDTH_M
from ocdrive_env.world.signals import GREEN, RED, YELLOW

from .raster import EX, EY, footprint_corners, prism_points

TALL_VEHICLE_M = 2.4
"""Vehicles higher than this (trucks, buses) get a long window band instead of a cabin."""

BODY, POLE, DARK_LAMP, LIT_LAMP = 0, 1, 2, 3
"""Roles of a box (see the module docstring)."""
LIT_RGB = {GREEN: (40, 235, 110), YELLOW: (255, 196, 24), RED: (255, 36, 24)}
"""Emissive colour of a lit lamp, per light state."""
DARK_RGB = {GREEN: (20, 48, 30), YELLOW: (58, 50, 20), RED: (60, 22, 20)}
"""Colour of an unlit lamp (lit by the sun like any surface)."""
POLE_RGB = (92, 94, 98)
DARK_LAMP_PX = 20.0
"""Unlit lamps are drawn only on heads at least this many pixels high on screen (pole
included); smaller, they would be a pixel of nearly the housing's colour."""

_GLASS = np.array([40.0, 48.0, 60.0])
_TROUSERS = np.array([46.0, 48.0, 64.0])
_SKIN = np.array([[224.0, 184.0, 152.0], [176, 126, 92], [122, 84, 60]])
# Colour modes of an agent's boxes: colour = A * body colour + B (mode 3, skin, set per agent;
# modes 5 + state, a lamp of that state; mode 8, a far head's housing in its lit colour).
_MIX_A = np.array([1.0, 0.25, 0.35, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
_MIX_B = np.array([[0.0, 0.0, 0.0], 0.75 * _GLASS, 0.65 * _TROUSERS, [0.0, 0.0, 0.0], POLE_RGB,
                   DARK_RGB[GREEN], DARK_RGB[YELLOW], DARK_RGB[RED], [0.0, 0.0, 0.0]])
_SKIN_MODE, _POLE_MODE, _LAMP_MODE, _FAR_LIGHT_MODE = 3, 4, 5, 8
_LIT = np.array([LIT_RGB[k] for k in (GREEN, YELLOW, RED)], np.float64)   # indexed by state


def _light_templates() -> tuple[list, list]:
    """Template rows of a detailed and a far traffic light head (metres from
    :mod:`~ocdrive_env.world.signal_heads`, as fractions of the head's depth, width, height)."""
    d, w, h = HEAD_SIZE_M
    top = HEAD_HEIGHT_M + h / 2
    bottom = (HEAD_HEIGHT_M - h / 2) / top
    ld = LAMP_DEPTH_M / d
    housing = (-ld / 2, 1.0 - ld, 1.0, bottom, 1.0, 0, 0)
    pole = (-ld / 2, POLE_WIDTH_M / d, POLE_WIDTH_M / w, 0.0, bottom, _POLE_MODE, _POLE_MODE)
    lamps = []
    for k, state in enumerate((RED, YELLOW, GREEN)):        # top to bottom
        zc = top - h / 6 - k * h / 3
        lamps.append((0.5 - ld / 2, ld, LAMP_SIZE_M / w, (zc - LAMP_SIZE_M / 2) / top,
                      (zc + LAMP_SIZE_M / 2) / top, _LAMP_MODE + state, _LAMP_MODE + state))
    far = (-ld / 2, 1.0 - ld, 1.0, bottom, 1.0, _FAR_LIGHT_MODE, _FAR_LIGHT_MODE)
    return [pole, housing, *lamps], [far]


# Box templates per agent type: (offset along heading / L, length / L, width / W, z0 / H,
# z1 / H, side colour mode, top colour mode). Types: 0 far away (one box), 1 car (body and a
# glass cabin), 2 tall vehicle (truck, bus: long window band), 3 pedestrian (legs, torso, head),
# 4 traffic light (pole, housing, three lamps), 5 far traffic light (its housing).
FAR, CAR, TALL, WALKER, LIGHT, FAR_LIGHT = 0, 1, 2, 3, 4, 5
TEMPLATES = {
    FAR: [(0.0, 1.0, 1.0, 0.0, 1.0, 0, 0)],
    CAR: [(0.0, 1.0, 1.0, 0.0, 0.52, 0, 0), (-0.08, 0.52, 0.84, 0.52, 1.0, 1, 0)],
    TALL: [(0.0, 1.0, 1.0, 0.0, 0.62, 0, 0), (0.0, 0.92, 0.97, 0.62, 1.0, 1, 0)],
    WALKER: [(0.0, 0.7, 0.7, 0.0, 0.47, 2, 2), (0.0, 1.0, 1.0, 0.47, 0.84, 0, 0),
             (0.0, 0.6, 0.45, 0.84, 1.0, 3, 3)],
}
TEMPLATES[LIGHT], TEMPLATES[FAR_LIGHT] = _light_templates()
_TPL = np.array([r for k in range(len(TEMPLATES)) for r in TEMPLATES[k]], np.float64)
_TPL_COUNT = np.array([len(TEMPLATES[k]) for k in range(len(TEMPLATES))])
_TPL_START = np.cumsum(_TPL_COUNT) - _TPL_COUNT


@njit(cache=True, nogil=True)
def _boxes_of(kind: np.ndarray, height: np.ndarray, depth: np.ndarray, ids: np.ndarray, color: np.ndarray,
              light: np.ndarray, fy: float, detail_px: float, tpl_all: np.ndarray, tpl_start: np.ndarray,
              tpl_count: np.ndarray, mix_a: np.ndarray, mix_b: np.ndarray, skin: np.ndarray,
              lit: np.ndarray) -> tuple:
    """The boxes of ``n`` selected agents (their ``kind``, ``height``, ``ids [n]``, ``color
    [n, 3]``, light state ``light int8[n]`` and camera depth ``[n]``): the template rows
    ``float64[P, 7]`` and agent index ``rep [P]`` of each box (agent types by on-screen height
    ``fy * height / depth`` against ``detail_px``), its side and top colours ``[P, 3]`` and
    role ``int8[P]``; unlit lamps of heads under ``DARK_LAMP_PX`` on screen are left out."""
    n = len(kind)
    typ = np.empty(n, np.intp)
    screen_px = np.empty(n)
    total = 0
    for i in range(n):
        screen_px[i] = fy * height[i] / depth[i]
        detailed = screen_px[i] >= detail_px
        if kind[i] == TRAFFIC_LIGHT:
            t = LIGHT if detailed else FAR_LIGHT
        elif not detailed:
            t = FAR
        elif kind[i] == PEDESTRIAN:
            t = WALKER
        else:
            t = TALL if height[i] > TALL_VEHICLE_M else CAR
        typ[i] = t
        total += tpl_count[t]
    tpl = np.empty((total, 7))
    rep = np.empty(total, np.intp)
    side = np.empty((total, 3))
    top = np.empty((total, 3))
    role = np.zeros(total, np.int8)
    P = 0
    for i in range(n):
        t = typ[i]
        state = light[i]
        for r in range(tpl_start[t], tpl_start[t] + tpl_count[t]):
            ms, mt = int(tpl_all[r, 5]), int(tpl_all[r, 6])
            lamp = ms >= _LAMP_MODE and ms < _FAR_LIGHT_MODE
            lit_now = (lamp and ms - _LAMP_MODE == state) or (ms == _FAR_LIGHT_MODE and state >= 0)
            if lamp and not lit_now and screen_px[i] < DARK_LAMP_PX:
                continue
            tpl[P] = tpl_all[r]
            rep[P] = i
            for c in range(3):
                side[P, c] = mix_a[ms] * color[i, c] + mix_b[ms, c]
                top[P, c] = mix_a[mt] * color[i, c] + mix_b[mt, c]
            if ms == _SKIN_MODE:
                side[P] = top[P] = skin[ids[i] % len(skin)]
            if ms == _POLE_MODE:
                role[P] = POLE
            if lit_now:
                role[P] = LIT_LAMP
                side[P] = top[P] = lit[state]
            elif lamp:
                role[P] = DARK_LAMP
            P += 1
    return tpl[:P], rep[:P], side[:P], top[:P], role[:P]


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
        top colours ``[P, 3]``, object index ``[P]``, roles ``int8[P]`` (:data:`BODY` ...).
    """
    depth = np.maximum(pc[:, :, 2].sum(1) * 0.125, near_m)
    tpl, rep, side, top, role = _boxes_of(
        np.asarray(agents.kind)[sel], np.asarray(agents.height, np.float64)[sel], depth,
        np.asarray(agents.ids)[sel], np.asarray(agents.color, np.float64)[sel], agents.lights()[sel],
        float(fy), float(detail_px), _TPL, _TPL_START, _TPL_COUNT, _MIX_A, _MIX_B, _SKIN, _LIT)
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
    pcs = prism_points(fp, z0, z1) @ R.T + tvec
    return fp, pcs, z0, z1, side, top, first_obj + rep, role

"""The camera's light: a sun path over the day, the sky gradient and the lit ground and building colours.

Step 1 of the camera pipeline (see :mod:`ocdrive_env.sensors.camera`): a simple sun path (rises
6:00 in the east, 60 deg at 13:00, sets 20:00 in the west) gives the sun direction, a brightness
and a warm tint (darker and warmer towards the evening, slightly warm in the early morning);
every colour is multiplied by this per-channel gain, so the lighting scales the whole image. The
sky is a gradient from a horizon to a zenith colour, each interpolated between a day and a
low-sun palette by the sun elevation. The camera caches one :class:`Light` per time of day.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ocdrive_env.world.scene import (
    GROUND_CROSSWALK,
    GROUND_GRASS,
    GROUND_MARKING_WHITE,
    GROUND_MARKING_YELLOW,
    GROUND_ROAD,
    GROUND_SIDEWALK,
)

from .raster import edge_normals

# Base (noon, unlit) RGB colours of the ground layers.
GROUND_COLORS: dict[int, tuple[int, int, int]] = {
    GROUND_GRASS: (88, 118, 64),
    GROUND_SIDEWALK: (160, 156, 148),
    GROUND_ROAD: (74, 74, 78),
    GROUND_CROSSWALK: (224, 224, 218),
    GROUND_MARKING_WHITE: (228, 228, 222),
    GROUND_MARKING_YELLOW: (224, 180, 54),
}

AMBIENT, DIFFUSE = 0.6, 0.55
"""Lambert shading of object faces: ``ambient + diffuse * max(normal . sun, 0)``."""


@dataclass
class Light:
    """Everything one time of day lights (computed once per time of day)."""

    sun: np.ndarray          # float64[3] unit vector towards the sun
    ambient: float
    diffuse: float
    gain: np.ndarray         # float64[3] per-channel light (brightness and tint)
    haze: np.ndarray         # float64[3] lit colour of the horizon / fog
    background: np.ndarray   # uint8[H, W, 3] lit sky + haze rows
    haze_rows: np.ndarray    # uint8[rows, W, 3] haze over the sampled ground rows
    ground: dict             # layer -> lit RGB tuple
    b_fcol: np.ndarray       # float64[B, 5, 3] lit building face colours (sides, roof)
    key: float


def _sun(tod: float) -> tuple[np.ndarray, float, float, np.ndarray]:
    """Sun direction ``float64[3]``, sin of its elevation, warmth in [0, 1] and the light gain
    ``float64[3]`` at hour ``tod`` (clamped to 5 .. 21)."""
    t = float(np.clip(tod, 5.0, 21.0))
    elev = math.radians(60.0) * math.sin(math.pi * (t - 6.0) / 14.0)
    elev = max(elev, math.radians(2.0))
    az = -math.pi * (t - 6.0) / 14.0          # east (0) -> south (-pi/2) -> west (-pi)
    ce = math.cos(elev)
    sun = np.array([ce * math.cos(az), ce * math.sin(az), math.sin(elev)])
    se = math.sin(elev)
    warm = 1.0 - min(1.0, se / math.sin(math.radians(32.0)))
    if t < 13.0:
        warm *= 0.6
    bright = 0.5 + 0.5 * min(1.0, se / math.sin(math.radians(38.0)))
    gain = bright * np.array([1 + 0.10 * warm, 1 - 0.04 * warm, 1 - 0.24 * warm])
    return sun, se, warm, gain


def _building_face_colours(footprints: np.ndarray, side: np.ndarray, top: np.ndarray,
                           sun: np.ndarray, sin_elev: float, gain: np.ndarray) -> np.ndarray:
    """Lit colours ``float64[B, 5, 3]`` (before fog) of the 4 sides and the roof of each building:
    sides shaded by their normal relative to the ground, roofs by the sun elevation."""
    b_fcol = np.empty((len(footprints), 5, 3))
    if len(footprints):
        nrm = edge_normals(footprints)
        shade = (AMBIENT + DIFFUSE * np.maximum(nrm @ sun[:2], 0.0)) / (AMBIENT + DIFFUSE * sin_elev)
        b_fcol[:, :4] = side[:, None] * shade[..., None]
        b_fcol[:, 4] = top
    b_fcol *= gain
    return b_fcol


def sun_light(tod: float, sky_s: np.ndarray, ground_row: np.ndarray, sky_rows_end: int,
              building_fp: np.ndarray, building_side: np.ndarray, building_top: np.ndarray) -> Light:
    """The :class:`Light` of hour ``tod``.

    Args:
        sky_s: ``float64[H, W]`` position of each pixel's ray in the sky gradient (0 horizon, 1 zenith).
        ground_row: ``bool[H]`` rows whose rays hit the ground (painted with haze in the background).
        sky_rows_end: first row of sampled ground (the haze rows run from it to the bottom).
        building_fp: ``float64[B, 4, 2]`` counter-clockwise footprints; building_side,
            building_top: ``float64[B, 3]`` their unlit wall and roof colours.
    """
    sun, se, warm, gain = _sun(tod)
    zen = (1 - warm) * np.array([66.0, 126, 208]) + warm * np.array([62.0, 80, 142])
    hor = (1 - warm) * np.array([182.0, 208, 232]) + warm * np.array([238.0, 168, 116])
    s = sky_s[..., None]
    sky = (hor * (1 - s) + zen * s) * gain
    haze = hor * gain
    sky[ground_row] = haze
    bgimg = np.clip(np.round(sky), 0, 255).astype(np.uint8)
    hz = np.clip(np.round(haze), 0, 255).astype(np.uint8)
    H, W = sky_s.shape
    haze_rows = np.ascontiguousarray(np.broadcast_to(hz, (H - sky_rows_end, W, 3)))
    ground = {k: tuple(int(v) for v in np.clip(np.round(np.array(c) * gain), 0, 255))
              for k, c in GROUND_COLORS.items()}
    b_fcol = _building_face_colours(building_fp, building_side, building_top, sun, se, gain)
    return Light(sun=sun, ambient=AMBIENT, diffuse=DIFFUSE, gain=gain, haze=haze, background=bgimg,
                 haze_rows=haze_rows, ground=ground, b_fcol=b_fcol, key=tod)

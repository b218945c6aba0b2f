"""Compiled kernel of the camera's face colours: back-face visibility, sun shading, fog.

The arithmetic is the numpy pipeline's, operation for operation (no fused multiply-adds), so
the colours are bit-identical to it; the one dot product that numpy does as a matrix product
(its BLAS may fuse) stays in numpy and comes in as ``dots``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .bodies import DARK_LAMP, LIT_LAMP

EMISSIVE_FOG = 0.3
"""A lit lamp takes this share of the fog of other surfaces at the same distance."""


@njit(cache=True, nogil=True)
def face_colours(fp, nrm, dots, cam, z1, role, nb, b_fcol, a_side, a_top, ambient, diffuse, sun_z, gain,
                 haze, far):
    """Visibility ``bool[P, 5]`` and colours ``uint8[P, 5, 3]`` of the 5 faces (4 sides, top)
    of ``P`` parts: the ``nb`` buildings first (their lit colours ``b_fcol [nb, 5, 3]``), then
    the agents' boxes (side and top colours ``a_side``, ``a_top [P - nb, 3]``, roles ``role``).

    ``fp [P, 4, 2]`` footprints, ``nrm`` their unit edge normals, ``dots [P - nb, 4]`` the
    agents' normals dotted with the sun's ground direction, ``cam [3]`` the camera, ``z1 [P]``
    the tops. A side is visible when the camera is more than 1e-9 m in front of it, the top
    when the camera is above it; a lamp only by its front face. Agent sides are shaded by
    ``(ambient + diffuse * max(dot, 0)) / (ambient + diffuse * sun_z)``, tops are not; both
    are scaled by ``gain [3]``; a lit lamp keeps its own colour and takes
    :data:`EMISSIVE_FOG` of the fog. Fog: the share ``min(d / far, 1) ** 2`` of ``haze [3]``, ``d``
    the horizontal distance from the camera to the part's footprint centre."""
    P = len(fp)
    vis = np.empty((P, 5), np.bool_)
    fcol = np.empty((P, 5, 3), np.uint8)
    col = np.empty((5, 3))
    norm = ambient + diffuse * sun_z
    for i in range(P):
        for e in range(4):
            vis[i, e] = (cam[0] - fp[i, e, 0]) * nrm[i, e, 0] + (cam[1] - fp[i, e, 1]) * nrm[i, e, 1] > 1e-9
        vis[i, 4] = cam[2] > z1[i]
        px = (fp[i, 0, 0] + fp[i, 1, 0] + fp[i, 2, 0] + fp[i, 3, 0]) * 0.25
        py = (fp[i, 0, 1] + fp[i, 1, 1] + fp[i, 2, 1] + fp[i, 3, 1]) * 0.25
        fog = min(math.hypot(px - cam[0], py - cam[1]) / far, 1.0)
        fog = fog * fog
        if i < nb:
            col[:] = b_fcol[i]
        else:
            q = i - nb
            if role[i] >= DARK_LAMP:
                vis[i, 1:] = False      # a lamp is its front face, seen only from the front
            if role[i] == LIT_LAMP:     # emissive: neither shaded nor lit, lightly fogged
                for e in range(5):
                    col[e] = a_side[q]
                fog *= EMISSIVE_FOG
            else:
                for e in range(4):
                    d = dots[q, e]
                    shade = (ambient + diffuse * (d if d > 0.0 else 0.0)) / norm
                    for ch in range(3):
                        col[e, ch] = a_side[q, ch] * shade * gain[ch]
                for ch in range(3):
                    col[4, ch] = a_top[q, ch] * gain[ch]
        for e in range(5):
            for ch in range(3):
                x = col[e, ch]
                x = x + fog * (haze[ch] - x)
                fcol[i, e, ch] = np.uint8(x if x < 255.0 else 255.0)
    return vis, fcol

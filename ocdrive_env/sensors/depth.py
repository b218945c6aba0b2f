"""Per-pixel depth of a camera frame, read from the surfaces the frame is drawn from.

``Camera.render(..., depth=True)`` fills :attr:`~ocdrive_env.sensors.frame.CameraFrame.depth`,
``float32[H, W]``: the camera-frame depth (``z``, metres along the optical axis, not the length
of the pixel's ray) of the surface whose colour the pixel shows, at the pixel's centre, clipped
at :data:`DEPTH_FAR_M`. Without ``depth`` nothing here runs, so a normal frame costs what it did.
There is no z-buffer (the painter's algorithm decides occlusion); the depth follows what was
painted:

* **faces** (buildings, vehicles, pedestrians, parked cars, traffic-light poles, housings and
  lamps): the face buffer names the face that covers each pixel (the last one painted there), and
  the pixel's depth is where its ray meets that face's plane (the plane of the face's four
  camera-frame corners, also for a face clipped at the near plane), kept within the depths of the
  face's corners (OpenCV's fill takes pixels whose centre is up to half a pixel outside the
  polygon, where a face seen edge-on would give a ray far off its plane);
* **ground**: the ground is flat and the camera has no roll, so a ground pixel's depth depends on
  its row only: ``mount_height / (cos(pitch) * y + sin(pitch))`` with ``y = (row + 0.5 - cy) / fy``;
  it grows towards the horizon;
* **sky**, and the haze the ground fades into at ``far_m``: :data:`DEPTH_FAR_M`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numba import njit

from .raster import FACE_IDX

if TYPE_CHECKING:
    from .frame import Paint
    from .ground import GroundView

DEPTH_FAR_M = 80.0
"""Depths are clipped at this (the sky, the haze, anything farther): 80 m, about where a car is
5 pixels long in the default 160 x 96 frame."""


def ground_depth(ground: GroundView, fy: float, cy: float, sin_pitch: float, cos_pitch: float,
                 mount_height_m: float, far: float = DEPTH_FAR_M) -> np.ndarray:
    """``float32[H, W]``: the depth of the bare frame: the flat ground on its rows (those the
    ground view samples, ``ground.sky_rows_end`` on), ``far`` above them; clipped at ``far``."""
    H, W = ground.H, ground.W
    y = (np.arange(H) + 0.5 - cy) / fy
    down = cos_pitch * y + sin_pitch                  # the ray's downward part (ray z = 1)
    with np.errstate(divide="ignore"):
        z = np.where(down > 1e-12, mount_height_m / np.maximum(down, 1e-12), np.inf)
    z[:ground.sky_rows_end] = np.inf
    return np.ascontiguousarray(np.broadcast_to(np.minimum(z, far)[:, None], (H, W)).astype(np.float32))


def face_planes(paint: Paint) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per painted face: its camera-frame plane ``n . X = d`` (``n float64[F, 3]`` by Newell's
    method over its four corners, ``d [F]``) and the least and greatest depth of its corners
    (``[F]``; the least no nearer than 0)."""
    corners = paint.p_pc[paint.f_part[:, None], FACE_IDX[paint.f_k]]          # [F, 4, 3]
    nxt = np.roll(corners, -1, axis=1)
    n = np.cross(corners, nxt).sum(1)
    d = np.einsum("fk,fk->f", n, corners.mean(1))
    z = corners[..., 2]
    return n, d, np.maximum(z.min(1), 0.0), z.max(1)


@njit(cache=True, nogil=True)
def _face_depth(out: np.ndarray, fb: np.ndarray, n: np.ndarray, d: np.ndarray, zlo: np.ndarray, zhi: np.ndarray,
                fx: float, fy: float, cx: float, cy: float, near: float, far: float) -> None:
    """Write into ``out float32[H, W]`` the depth of every pixel the face buffer ``fb`` (1-based,
    0: none) covers: where the pixel centre's ray meets its face's plane, within the face's
    corners' depths ``[max(zlo, near), zhi]``, clipped at ``far``."""
    H, W = fb.shape
    for r in range(H):
        y = (r + 0.5 - cy) / fy
        for c in range(W):
            f = fb[r, c] - 1
            if f < 0:
                continue
            x = (c + 0.5 - cx) / fx
            lo = max(zlo[f], near)
            hi = zhi[f]
            den = n[f, 0] * x + n[f, 1] * y + n[f, 2]
            z = d[f] / den if abs(den) > 1e-12 else hi
            if not z >= lo:           # behind, nearer than its corners, or nan
                z = lo
            if z > hi:
                z = hi
            out[r, c] = min(z, far)


def frame_depth(background: np.ndarray, paint: Paint | None, intrinsics: tuple[float, float, float, float],
                near: float, far: float = DEPTH_FAR_M) -> np.ndarray:
    """The depth of one frame: a copy of ``background`` (:func:`ground_depth`) with the painted
    faces of ``paint`` (None: nothing drawn) over it."""
    out = background.copy()
    if paint is None or len(paint.starts) < 2:
        return out
    n, d, zlo, zhi = face_planes(paint)
    fx, fy, cx, cy = intrinsics
    _face_depth(out, paint.fb, n, d, zlo, zhi, float(fx), float(fy), float(cx), float(cy), float(near), float(far))
    return out


__all__ = ["DEPTH_FAR_M", "ground_depth", "face_planes", "frame_depth"]

"""Small vectorised 2D geometry: oriented-box overlap and point-in-polygon tests."""

from __future__ import annotations

import numpy as np


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Separating-axis test of one convex quad against many.

    Args:
        a: ``float[4, 2]`` corners of one box (any winding).
        b: ``float[N, 4, 2]`` corners of N boxes.
    Returns:
        ``bool[N]``, True where the interiors overlap.
    """
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4, 2)
    if len(b) == 0:
        return np.zeros(0, bool)
    ea = np.roll(a, -1, axis=0) - a                       # [4, 2]
    eb = np.roll(b, -1, axis=1) - b                       # [N, 4, 2]
    axes_a = np.broadcast_to(np.stack([-ea[:2, 1], ea[:2, 0]], -1), (len(b), 2, 2))
    axes_b = np.stack([-eb[:, :2, 1], eb[:, :2, 0]], -1)  # [N, 2, 2]
    axes = np.concatenate([axes_a, axes_b], axis=1)       # [N, 4, 2]
    pa = np.einsum("nkd,pd->nkp", axes, a)                # [N, 4 axes, 4 points]
    pb = np.einsum("nkd,npd->nkp", axes, b)
    sep = (pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))
    return ~sep.any(axis=1)


def points_in_convex(points: np.ndarray, polys: np.ndarray) -> np.ndarray:
    """Which convex polygon contains each point.

    Args:
        points: ``float[P, 2]``. polys: ``float[Q, V, 2]`` counter-clockwise convex polygons.
    Returns:
        ``bool[P, Q]``.
    """
    e = np.roll(polys, -1, axis=1) - polys                               # [Q, V, 2]
    d = points[:, None, None, :] - polys[None]                           # [P, Q, V, 2]
    cross = e[None, ..., 0] * d[..., 1] - e[None, ..., 1] * d[..., 0]    # [P, Q, V]
    return (cross >= -1e-9).all(-1)

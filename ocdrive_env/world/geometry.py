"""Small vectorised 2D geometry: oriented-box overlap, point-in-polygon tests, and the shapes
(lines, turns, rectangles, dashes) the scene generators build from."""

from __future__ import annotations

import numpy as np
from numba import njit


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
    a = np.asarray(a)
    ea = a[_NEXT] - a                                     # [4, 2] edges (in a's own precision)
    return _quads_overlap(np.asarray(a, np.float64), np.asarray(ea, np.float64), b)


@njit(cache=True, nogil=True)
def _quads_overlap(a, ea, b):
    """:func:`boxes_overlap` of quad ``a [4, 2]`` (edges ``ea``) with the quads ``b [N, 4, 2]``."""
    out = np.empty(len(b), np.bool_)
    for i in range(len(b)):
        out[i] = _quad_overlaps(a, ea, b[i])
    return out


@njit(cache=True, nogil=True)
def _quad_overlaps(a, ea, q):
    """Whether quads ``a`` (edges ``ea``) and ``q`` (``[4, 2]`` each) overlap: on each of the 4
    axes (the normals of the first two edges of either quad) the corners' projections must overlap."""
    for k in range(4):
        if k < 2:
            ax, ay = -ea[k, 1], ea[k, 0]
        else:
            ax, ay = -(q[k - 1, 1] - q[k - 2, 1]), q[k - 1, 0] - q[k - 2, 0]
        amin = amax = ax * a[0, 0] + ay * a[0, 1]
        qmin = qmax = ax * q[0, 0] + ay * q[0, 1]
        for j in range(1, 4):
            pa = ax * a[j, 0] + ay * a[j, 1]
            pq = ax * q[j, 0] + ay * q[j, 1]
            amin, amax = min(amin, pa), max(amax, pa)
            qmin, qmax = min(qmin, pq), max(qmax, pq)
        if amax < qmin or qmax < amin:
            return False
    return True


def overlapping_near(a: np.ndarray, centre: np.ndarray, reach: float, centres: np.ndarray,
                     radius: np.ndarray, quads: np.ndarray) -> np.ndarray:
    """The rows of ``quads`` (``float64[N, 4, 2]``, around ``centres [N, 2]`` within ``radius [N]``)
    that overlap the quad ``a [4, 2]`` (around ``centre [2]`` within ``reach``), ascending:
    ``int64[M]``. The same rows as culling by ``hypot(centres - centre) < reach + radius`` and
    testing the rest with :func:`boxes_overlap` (the cull here keeps a superset of those, the
    per-axis distances, and the exact test decides)."""
    a = np.asarray(a, np.float64)
    return _overlapping_near(a, a[_NEXT] - a, float(centre[0]), float(centre[1]), float(reach),
                             centres, radius, quads)


@njit(cache=True, nogil=True)
def _overlapping_near(a, ea, x, y, reach, centres, radius, quads):
    """:func:`overlapping_near` (``ea``: the edges of ``a``)."""
    out = np.empty(len(quads), np.int64)
    n = 0
    for i in range(len(quads)):
        lim = reach + radius[i]
        if abs(centres[i, 0] - x) < lim and abs(centres[i, 1] - y) < lim and _quad_overlaps(a, ea, quads[i]):
            out[n] = i
            n += 1
    return out[:n]


_NEXT = np.array([1, 2, 3, 0])
"""The next corner of each corner of a quad."""


def points_in_convex(points: np.ndarray, polys: np.ndarray, edges: np.ndarray | None = None) -> np.ndarray:
    """Which convex polygon contains each point.

    Args:
        points: ``float[P, 2]``. polys: ``float[Q, V, 2]`` counter-clockwise convex polygons.
        edges: ``float[Q, V, 2]`` their edges (:func:`polygon_edges`) when kept, or None.
    Returns:
        ``bool[P, Q]``.
    """
    e = polygon_edges(polys) if edges is None else edges                 # [Q, V, 2]
    d = points[:, None, None, :] - polys[None]                           # [P, Q, V, 2]
    cross = e[None, ..., 0] * d[..., 1] - e[None, ..., 1] * d[..., 0]    # [P, Q, V]
    return (cross >= -1e-9).all(-1)


# ------------------------------------------------------------------ shapes of the generated scenes
def polygon_edges(polys: np.ndarray) -> np.ndarray:
    """``float[Q, V, 2]``: the edge vectors of polygons ``polys [Q, V, 2]`` (corner to the next)."""
    return np.roll(polys, -1, axis=1) - polys


def line_points(p0: np.ndarray, p1: np.ndarray, step: float = 1.0) -> np.ndarray:
    """``float64[n, 2]`` points from ``p0`` to ``p1`` (both included), at most ``step`` apart."""
    n = max(2, int(np.ceil(np.linalg.norm(p1 - p0) / step)) + 1)
    t = np.linspace(0, 1, n)[:, None]
    return p0 + (p1 - p0) * t


def fillet(p0: np.ndarray, corner: np.ndarray, p1: np.ndarray, step: float = 1.0) -> np.ndarray:
    """A 90-degree turn from ``p0`` to ``p1`` whose tangents meet at ``corner``: a circular arc of
    the largest radius that fits (the shorter leg), joined by straight pieces to the longer leg.
    Constant curvature, so a car steering a fixed radius can follow it. Returns ``float64[n, 2]``."""
    a, b = corner - p0, p1 - corner
    la, lb = float(np.linalg.norm(a)), float(np.linalg.norm(b))
    ua, ub = a / la, b / lb
    r = min(la, lb)
    t0 = corner - ua * r                      # arc start, on the incoming leg
    t1 = corner + ub * r                      # arc end, on the outgoing leg
    centre = t0 + (t1 - corner)               # the corner reflected through the chord's midpoint
    a0 = np.arctan2(*(t0 - centre)[::-1])
    a1 = np.arctan2(*(t1 - centre)[::-1])
    da = (a1 - a0 + np.pi) % (2 * np.pi) - np.pi
    n = max(6, int(np.ceil(abs(da) * r / step)) + 1)
    ang = a0 + da * np.linspace(0, 1, n)
    arc = centre + r * np.stack([np.cos(ang), np.sin(ang)], -1)
    parts = []
    if la - r > 1e-6:
        parts.append(line_points(p0, t0, step)[:-1])
    parts.append(arc)
    if lb - r > 1e-6:
        parts.append(line_points(t1, p1, step)[1:])
    return np.vstack(parts)


def ccw(poly: np.ndarray) -> np.ndarray:
    """``poly`` (``float[n, 2]``) wound counter-clockwise (reversed if it was clockwise)."""
    x, y = poly[:, 0], poly[:, 1]
    area = 0.5 * np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)
    return poly if area >= 0 else poly[::-1].copy()


def oriented_rect(center: np.ndarray, u: np.ndarray, half_len: float, half_w: float) -> np.ndarray:
    """``float64[4, 2]`` counter-clockwise rectangle centred on ``center``, long axis along the
    unit vector ``u`` (half length ``half_len``), half width ``half_w``."""
    r = np.array([u[1], -u[0]])
    c = np.asarray(center, dtype=np.float64)
    q = np.array([c - u * half_len - r * half_w, c + u * half_len - r * half_w,
                  c + u * half_len + r * half_w, c - u * half_len + r * half_w])
    return ccw(q)


def aabb(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    """``float64[4, 2]`` corners of the axis-aligned box ``[x0, x1] x [y0, y1]``."""
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)


def dashes(p0: np.ndarray, p1: np.ndarray, width: float, dash: float, gap: float) -> list[np.ndarray]:
    """A dashed line from ``p0`` to ``p1``: one rectangle ``float64[4, 2]`` per ``dash`` metres
    long dash, ``gap`` metres apart (half a gap at each end), ``width`` wide."""
    d = p1 - p0
    L = float(np.linalg.norm(d))
    u = d / max(L, 1e-9)
    out = []
    s = gap / 2
    while s + dash <= L:
        c = p0 + u * (s + dash / 2)
        out.append(oriented_rect(c, u, dash / 2, width / 2))
        s += dash + gap
    return out

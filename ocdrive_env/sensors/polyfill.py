"""Compiled convex-polygon fill, pixel for pixel the same as ``cv2.fillConvexPoly`` (8-connected,
fixed-point vertices at ``shift`` fractional bits) on an ``int32`` buffer.

The camera fills about a hundred small faces a frame; one call per face through OpenCV's Python
binding costs more than the fill itself, so the faces are filled here in one compiled pass. The
algorithm is OpenCV's (``FillConvexPoly`` with its ``Line2`` outline and ``clipLine``), in the
same integer arithmetic (C division truncates toward zero, so does :func:`_tdiv`).
"""
from __future__ import annotations

import numpy as np
from numba import njit

XY_SHIFT = 16
XY_ONE = 1 << XY_SHIFT


@njit(cache=True, nogil=True, inline="always")
def _tdiv(a: int, b: int) -> int:
    """Integer division truncating toward zero (as C's ``/``)."""
    q = abs(a) // abs(b)
    return q if (a >= 0) == (b >= 0) else -q


@njit(cache=True, nogil=True)
def _clip_line(w: int, h: int, x1: int, y1: int, x2: int, y2: int):
    """OpenCV's ``clipLine`` on a ``w x h`` (fixed-point) rectangle: ``(inside, x1, y1, x2, y2)``."""
    right, bottom = w - 1, h - 1
    c1 = (x1 < 0) + (x1 > right) * 2 + (y1 < 0) * 4 + (y1 > bottom) * 8
    c2 = (x2 < 0) + (x2 > right) * 2 + (y2 < 0) * 4 + (y2 > bottom) * 8
    if (c1 & c2) == 0 and (c1 | c2) != 0:
        if c1 & 12:
            a = 0 if c1 < 8 else bottom
            x1 += np.int64(float(a - y1) * (x2 - x1) / (y2 - y1))
            y1 = a
            c1 = (x1 < 0) + (x1 > right) * 2
        if c2 & 12:
            a = 0 if c2 < 8 else bottom
            x2 += np.int64(float(a - y2) * (x2 - x1) / (y2 - y1))
            y2 = a
            c2 = (x2 < 0) + (x2 > right) * 2
        if (c1 & c2) == 0 and (c1 | c2) != 0:
            if c1:
                a = 0 if c1 == 1 else right
                y1 += np.int64(float(a - x1) * (y2 - y1) / (x2 - x1))
                x1 = a
                c1 = 0
            if c2:
                a = 0 if c2 == 1 else right
                y2 += np.int64(float(a - x2) * (y2 - y1) / (x2 - x1))
                x2 = a
                c2 = 0
    return (c1 | c2) == 0, x1, y1, x2, y2


@njit(cache=True, nogil=True)
def _put(img, x: int, y: int, value: int) -> None:
    if 0 <= x < img.shape[1] and 0 <= y < img.shape[0]:
        img[y, x] = value


@njit(cache=True, nogil=True)
def _line2(img, x1: int, y1: int, x2: int, y2: int, value: int) -> None:
    """OpenCV's ``Line2``: an 8-connected line between ``XY_SHIFT`` fixed-point end points."""
    H, W = img.shape
    inside, x1, y1, x2, y2 = _clip_line(np.int64(W) << XY_SHIFT, np.int64(H) << XY_SHIFT, x1, y1, x2, y2)
    if not inside:
        return
    dx, dy = x2 - x1, y2 - y1
    ax, ay = abs(dx), abs(dy)
    if ax > ay:
        if dx < 0:
            dy = -dy
            x1, x2, y1, y2 = x2, x1, y2, y1
        y_step = _tdiv(dy * XY_ONE, ax | 1)
        ecount = (x2 - x1) >> XY_SHIFT
    else:
        if dy < 0:
            dx = -dx
            x1, x2, y1, y2 = x2, x1, y2, y1
        x_step = _tdiv(dx * XY_ONE, ay | 1)
        ecount = (y2 - y1) >> XY_SHIFT
    x1 += XY_ONE >> 1
    y1 += XY_ONE >> 1
    _put(img, (x2 + (XY_ONE >> 1)) >> XY_SHIFT, (y2 + (XY_ONE >> 1)) >> XY_SHIFT, value)
    if ax > ay:
        x1 >>= XY_SHIFT
        while ecount >= 0:
            _put(img, x1, y1 >> XY_SHIFT, value)
            x1 += 1
            y1 += y_step
            ecount -= 1
    else:
        y1 >>= XY_SHIFT
        while ecount >= 0:
            _put(img, x1 >> XY_SHIFT, y1, value)
            x1 += x_step
            y1 += 1
            ecount -= 1


@njit(cache=True, nogil=True)
def _fill_convex(img, v, value: int, shift: int) -> None:
    """OpenCV's ``FillConvexPoly`` (line type 8) of the vertices ``v`` (``int64[n, 2]``)."""
    H, W = img.shape
    npts = v.shape[0]
    delta = (1 << shift) >> 1
    up = XY_SHIFT - shift
    imin = 0
    xmin = xmax = v[0, 0]
    ymin = ymax = v[0, 1]
    px0, py0 = v[npts - 1, 0] << up, v[npts - 1, 1] << up
    for i in range(npts):
        x, y = v[i, 0], v[i, 1]
        if y < ymin:
            ymin = y
            imin = i
        ymax = max(ymax, y)
        xmax = max(xmax, x)
        xmin = min(xmin, x)
        _line2(img, px0, py0, x << up, y << up, value)
        px0, py0 = x << up, y << up
    xmin, xmax = (xmin + delta) >> shift, (xmax + delta) >> shift
    ymin, ymax = (ymin + delta) >> shift, (ymax + delta) >> shift
    if npts < 3 or xmax < 0 or ymax < 0 or xmin >= W or ymin >= H:
        return
    ymax = min(ymax, H - 1)
    e_idx = np.array([imin, imin])
    e_di = np.array([1, npts - 1])
    e_x = np.array([-XY_ONE, -XY_ONE], np.int64)
    e_dx = np.zeros(2, np.int64)
    y = ymin
    e_ye = np.array([y, y], np.int64)
    edges = npts
    half = XY_ONE >> 1
    while True:
        for i in range(2):
            if y >= e_ye[i]:
                idx0 = e_idx[i]
                di = e_di[i]
                idx = idx0 + di
                if idx >= npts:
                    idx -= npts
                while edges > 0:
                    edges -= 1
                    ty = (v[idx, 1] + delta) >> shift
                    if ty > y:
                        xs, xe = v[idx0, 0] << up, v[idx, 0] << up
                        e_ye[i] = ty
                        e_dx[i] = _tdiv((xe - xs) * 2 + (ty - y), 2 * (ty - y))
                        e_x[i] = xs
                        e_idx[i] = idx
                        break
                    idx0 = idx
                    idx += di
                    if idx >= npts:
                        idx -= npts
                else:
                    edges -= 1
        if edges < 0:
            break
        if y >= 0:
            left, right = (1, 0) if e_x[0] > e_x[1] else (0, 1)
            xx1 = (e_x[left] + half) >> XY_SHIFT
            xx2 = (e_x[right] + half) >> XY_SHIFT
            if xx2 >= 0 and xx1 < W:
                img[y, max(xx1, 0):min(xx2, W - 1) + 1] = value
        e_x[0] += e_dx[0]
        e_x[1] += e_dx[1]
        y += 1
        if y > ymax:
            break


@njit(cache=True, nogil=True)
def fill_faces(img, verts, starts, shift: int) -> None:
    """Fill polygon ``i`` (vertices ``verts[starts[i]:starts[i + 1]]``, ``int32[V, 2]`` at
    ``shift`` fractional bits) with the value ``i + 1``, in order, onto ``img`` (``int32[H, W]``)."""
    v = verts.astype(np.int64)
    for i in range(len(starts) - 1):
        if starts[i + 1] > starts[i]:
            _fill_convex(img, v[starts[i]:starts[i + 1]], i + 1, shift)


@njit(cache=True, nogil=True)
def fill_listed(img, verts, starts, faces, value: int, shift: int) -> None:
    """Fill the polygons ``faces`` (indices into ``starts``, as in :func:`fill_faces`) with
    ``value``, in order, onto ``img`` (an integer ``[H, W]`` buffer)."""
    for i in faces:
        if starts[i + 1] > starts[i]:
            _fill_convex(img, verts[starts[i]:starts[i + 1]].astype(np.int64), value, shift)

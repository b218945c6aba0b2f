"""Rasteriser primitives of the camera: prisms, their faces, culling, near clipping, painter's order.

Every object the camera draws (a building, a vehicle's body or cabin, a pedestrian's legs) is a
*prism*: a convex ground footprint ``[4, 2]`` extruded from ``z0`` to ``z1``. Its 8 corners are
the footprint at ``z0`` (0-3) and at ``z1`` (4-7); its 5 drawable faces are the 4 sides and the
top (:data:`FACE_IDX`). Screen coordinates are drawn with OpenCV at ``SHIFT`` sub-pixel bits.

Occlusion is an exact painter's algorithm for prisms standing on the ground with disjoint
footprints (see :func:`painter_order` and the pipeline in :mod:`ocdrive_env.sensors.camera`).
"""

from __future__ import annotations

import heapq

import numpy as np

SHIFT = 4                       # sub-pixel bits for OpenCV drawing
ONE = float(1 << SHIFT)
FACE_IDX = np.array([[0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7], [4, 5, 6, 7]])
"""Corner indices of the 5 faces of a prism: the 4 sides (edge k -> k+1), then the top."""
BOX_EDGES = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4],
                      [0, 4], [1, 5], [2, 6], [3, 7]])
"""Corner index pairs of the 12 edges of a prism."""

EX = np.array([1.0, 0.0])
EY = np.array([0.0, 1.0])
_FLIP = np.array([1.0, -1.0])
_NEXT = np.array([1, 2, 3, 0])
_SF = np.array([1.0, 1.0, -1.0, -1.0])
_SL = np.array([-1.0, 1.0, 1.0, -1.0])


def prism_points(fp: np.ndarray, z0: np.ndarray, z1: np.ndarray) -> np.ndarray:
    """``float64[N, 8, 3]``: footprint ``fp[N, 4, 2]`` at ``z0`` (corners 0-3) and ``z1`` (4-7)."""
    n = len(fp)
    pts = np.empty((n, 8, 3))
    pts[:, :4, :2] = fp
    pts[:, 4:, :2] = fp
    pts[:, :4, 2] = np.asarray(z0)[:, None]
    pts[:, 4:, 2] = np.asarray(z1)[:, None]
    return pts


def footprint_corners(x: np.ndarray, y: np.ndarray, c: np.ndarray, s: np.ndarray, length: np.ndarray,
                      width: np.ndarray) -> np.ndarray:
    """Same as :func:`~ocdrive_env.world.scene.box_corners` (FR, FL, RL, RR), from cos/sin.

    Args: ``float[N]`` each. Returns ``float64[N, 4, 2]``.
    """
    hl, hw = 0.5 * length, 0.5 * width
    fx, fy = (c * hl)[:, None], (s * hl)[:, None]
    lx, ly = (-s * hw)[:, None], (c * hw)[:, None]
    out = np.empty((len(x), 4, 2))
    out[..., 0] = x[:, None] + fx * _SF + lx * _SL
    out[..., 1] = y[:, None] + fy * _SF + ly * _SL
    return out


def edge_normals(fp: np.ndarray) -> np.ndarray:
    """``float64[N, 4, 2]`` unit outward normals of the edges k -> k+1 of CCW quads ``fp``."""
    e = fp[:, (1, 2, 3, 0)] - fp
    n = np.empty_like(e)
    n[..., 0], n[..., 1] = e[..., 1], -e[..., 0]
    n /= np.maximum(np.sqrt(n[..., 0] ** 2 + n[..., 1] ** 2), 1e-12)[..., None]
    return n


def frustum_cull(pts: np.ndarray, R: np.ndarray, tvec: np.ndarray, tan_x: float, tan_y: float,
                 near: float) -> tuple[np.ndarray, np.ndarray]:
    """View-frustum test of prisms (world corners ``pts[N, 8, 3]``): an object is culled when
    all its corners are outside one of the 5 planes (near, left, right, top, bottom).

    ``R``, ``tvec``: world -> camera rotation ``[3, 3]`` and translation ``[3]``; ``tan_x``,
    ``tan_y``: half the field of view's tangents. Returns ``keep bool[N]`` and the camera-frame
    corners ``float[N, 8, 3]``."""
    P = pts @ R.T + tvec
    x, y, z = P[..., 0], P[..., 1], P[..., 2]
    tx, ty = z * tan_x, z * tan_y
    q = np.empty((len(P), 5, 8), bool)               # outside plane k, per corner
    np.less(z, near, out=q[:, 0])
    np.less(tx, x, out=q[:, 1])
    np.less(x, -tx, out=q[:, 2])
    np.less(ty, y, out=q[:, 3])
    np.less(y, -ty, out=q[:, 4])
    return ~q.all(2).any(1), P


def clip_near(poly: np.ndarray, near: float) -> np.ndarray | None:
    """Sutherland-Hodgman clip of a planar polygon ``float[k, 3]`` (camera frame) to z >= near."""
    out = []
    k = len(poly)
    for i in range(k):
        P, Q = poly[i], poly[(i + 1) % k]
        pin, qin = P[2] >= near, Q[2] >= near
        if pin:
            out.append(P)
        if pin != qin:
            t = (near - P[2]) / (Q[2] - P[2])
            out.append(P + t * (Q - P))
    if len(out) < 3:
        return None
    return np.array(out)


def merge_clipped(polys: list, f_key: np.ndarray, f_part: np.ndarray, f_k: np.ndarray, st: np.ndarray,
                  part_order: np.ndarray, vis: np.ndarray, pc: np.ndarray, near: float,
                  intrinsics: tuple[float, float, float, float]) -> tuple[list, np.ndarray, np.ndarray]:
    """Near-clip the visible faces of the straddling parts ``part_order[st]`` and merge them into
    the face list (painting order kept by the sort key ``f_key = rank * 8 + face``).

    Args:
        polys: the unclipped faces' screen polygons (``int32[4, 2]`` at ``SHIFT`` bits); f_part,
            f_k: their part and face index. vis: ``bool[P, 5]`` visible faces. pc: ``float[P, 8, 3]``
            camera-frame corners. intrinsics: ``(fx, fy, cx, cy)``.
    """
    fx, fy, cx, cy = intrinsics
    ex_polys, ex_part, ex_k, ex_key = [], [], [], []
    for j in st:
        p = part_order[j]
        for k in np.flatnonzero(vis[p]):
            poly = clip_near(pc[p, FACE_IDX[k]], near)
            if poly is None:
                continue
            pu = fx * poly[:, 0] / poly[:, 2] + cx - 0.5
            pv = fy * poly[:, 1] / poly[:, 2] + cy - 0.5
            q = np.rint(np.clip(np.stack([pu, pv], 1), -1e6, 1e6) * ONE).astype(np.int32)
            ex_polys.append(q)
            ex_part.append(p)
            ex_k.append(k)
            ex_key.append(j * 8 + k)
    if not ex_polys:
        return polys, f_part, f_k
    polys = polys + ex_polys
    f_part = np.concatenate([f_part, np.array(ex_part, np.intp)])
    f_k = np.concatenate([f_k, np.array(ex_k, np.intp)])
    f_key = np.concatenate([f_key, np.array(ex_key, np.intp)])
    o = np.argsort(f_key, kind="stable")
    return [polys[i] for i in o], f_part[o], f_k[o]


def sat_front(fp: np.ndarray, I: np.ndarray, J: np.ndarray, dist: np.ndarray, cam: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
    """Which object of each pair (I, J) of convex ground footprints ``fp[n, 4, 2]`` is in front.

    If an edge normal of either quad separates them, the one on the camera's side of the
    separating line is never behind the other along any ray from the camera (for prisms
    standing on the ground); if the camera lies between them, neither can hide the other. Pairs
    whose footprints intersect fall back to centre distance.

    Returns ``(front, back)`` index arrays, one entry per related pair.
    """
    Q = fp[np.concatenate([I, J])]                                      # (2p, 4, 2) corners
    nrm = (Q.take(_NEXT, 1) - Q)[..., ::-1] * _FLIP                     # (2p, 4, 2) normals
    p = len(I)
    Qp = np.concatenate([Q[:p], Q[p:]], 1)                              # (p, 8, 2)
    proj = np.matmul(np.concatenate([nrm[:p], nrm[p:]], 1), Qp.transpose(0, 2, 1))
    proj = proj.transpose(2, 1, 0)                                      # (corner, axis, p)
    amin = np.minimum(np.minimum(proj[0], proj[1]), np.minimum(proj[2], proj[3]))
    amax = np.maximum(np.maximum(proj[0], proj[1]), np.maximum(proj[2], proj[3]))
    bmin = np.minimum(np.minimum(proj[4], proj[5]), np.minimum(proj[6], proj[7]))
    bmax = np.maximum(np.maximum(proj[4], proj[5]), np.maximum(proj[6], proj[7]))
    c = np.concatenate([nrm[:p], nrm[p:]], 1) @ cam[:2]
    c = c.T
    a_low = amax < bmin - 1e-6
    sep = a_low | (bmax < amin - 1e-6)
    first = np.argmax(sep, 0)
    ar = np.arange(len(I))
    has, al, c_ = sep[first, ar], a_low[first, ar], c[first, ar]
    lo_max = np.where(al, amax[first, ar], bmax[first, ar])   # max of the low-side object
    hi_min = np.where(al, bmin[first, ar], amin[first, ar])   # min of the high-side object
    # +1 if the low-side object is in front, -1 if the high-side one, 0 if neither can hide
    low_front = np.where(c_ <= lo_max, 1, np.where(c_ >= hi_min, -1, 0))
    rel = np.where(has, np.where(al, low_front, -low_front), np.where(dist[I] <= dist[J], 1, -1))
    m = rel != 0
    front = np.where(rel > 0, I, J)[m]
    back = np.where(rel > 0, J, I)[m]
    return front, back


def painter_order(fp: np.ndarray, dist: np.ndarray, rad: np.ndarray, ob: np.ndarray, cam: np.ndarray,
                  box_lim: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Painting rank per object (0 first) and the screen-box overlap matrix ``bool[n, n]``.

    Objects are first ordered far to near by centre distance ``dist``. That order is right
    for every pair whose distance ranges ``dist -/+ rad`` are disjoint, so only the other
    screen-overlapping pairs are checked with :func:`sat_front`; if one of them disagrees,
    all overlapping pairs are resolved and topologically sorted.

    Args:
        fp: ``float[n, 4, 2]`` footprints. dist, rad: ``float[n]``. ob: ``float[n, 4]`` screen
            boxes (continuous xyxy). cam: camera position ``[3]``. box_lim: ``[4]`` upper clamp
            of the screen boxes (``W + 1, H + 1, W + 1, H + 1``).
    """
    n = len(fp)
    rank = np.empty(n, np.intp)
    rank[np.lexsort((np.arange(n), -dist))] = np.arange(n)
    obc = np.minimum(np.maximum(ob, -1.0), box_lim)
    x0, y0, x1, y1 = obc[:, 0], obc[:, 1], obc[:, 2], obc[:, 3]
    over = ((x0[:, None] < x1[None, :]) & (x0[None, :] < x1[:, None])
            & (y0[:, None] < y1[None, :]) & (y0[None, :] < y1[:, None]))
    np.fill_diagonal(over, False)
    I, J = np.nonzero(over)
    m = I < J
    I, J = I[m], J[m]
    lo, hi = dist - rad, dist + rad
    amb = (lo[I] < hi[J]) & (lo[J] < hi[I])
    if not amb.any():
        return rank, over
    front, back = sat_front(fp, I[amb], J[amb], dist, cam)
    if len(front) == 0 or (rank[back] < rank[front]).all():
        return rank, over
    # the other overlapping pairs keep the distance order (the nearer object is nearer along
    # every ray: what sat_front would find for them)
    Ic, Jc = I[~amb], J[~amb]
    near_i = dist[Ic] <= dist[Jc]
    front = np.concatenate([front, np.where(near_i, Ic, Jc)])
    back = np.concatenate([back, np.where(near_i, Jc, Ic)])
    _topological_rank(rank, front, back, dist)
    return rank, over


def _topological_rank(rank: np.ndarray, front: np.ndarray, back: np.ndarray, dist: np.ndarray) -> None:
    """Fill ``rank`` (in place) with a painting order in which every ``back[i]`` comes before
    ``front[i]``, the farthest first among the objects free to go next."""
    n = len(rank)
    cnt_l = np.bincount(front, minlength=n).tolist()
    by_back = np.argsort(back, kind="stable")
    cut = np.searchsorted(back[by_back], np.arange(n + 1)).tolist()
    after = front[by_back].tolist()
    succ = [after[cut[i]:cut[i + 1]] for i in range(n)]   # the objects painted after each
    dl = dist.tolist()
    heap = [(-dl[i], i) for i in range(n) if cnt_l[i] == 0]
    heapq.heapify(heap)
    done = [False] * n
    k = 0
    while k < n:
        if not heap:   # a cycle (only from conservative screen boxes): break it far first
            i = max((j for j in range(n) if not done[j]), key=lambda j: (dl[j], -j))
        else:
            _, i = heapq.heappop(heap)
            if done[i]:
                continue
        done[i] = True
        rank[i] = k
        k += 1
        for j in succ[i]:
            cnt_l[j] -= 1
            if cnt_l[j] == 0 and not done[j]:
                heapq.heappush(heap, (-dl[j], j))

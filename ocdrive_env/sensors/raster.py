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
import math

import numpy as np
from numba import njit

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


@njit(cache=True, nogil=True)
def prism_points(fp: np.ndarray, z0: np.ndarray, z1: np.ndarray) -> np.ndarray:
    """``float64[N, 8, 3]``: footprint ``fp[N, 4, 2]`` at ``z0`` (corners 0-3) and ``z1`` (4-7)."""
    pts = np.empty((len(fp), 8, 3))
    for i in range(len(fp)):
        for k in range(4):
            pts[i, k, 0] = pts[i, k + 4, 0] = fp[i, k, 0]
            pts[i, k, 1] = pts[i, k + 4, 1] = fp[i, k, 1]
            pts[i, k, 2], pts[i, k + 4, 2] = z0[i], z1[i]
    return pts


@njit(cache=True, nogil=True)
def footprint_corners(x: np.ndarray, y: np.ndarray, c: np.ndarray, s: np.ndarray, length: np.ndarray,
                      width: np.ndarray) -> np.ndarray:
    """Same as :func:`~ocdrive_env.world.scene.box_corners` (FR, FL, RL, RR), from cos/sin.

    Args: ``float[N]`` each. Returns ``float64[N, 4, 2]``.
    """
    out = np.empty((len(x), 4, 2))
    for i in range(len(x)):
        hl, hw = 0.5 * length[i], 0.5 * width[i]
        fx, fy, lx, ly = c[i] * hl, s[i] * hl, -s[i] * hw, c[i] * hw
        for k in range(4):
            out[i, k, 0] = x[i] + fx * _SF[k] + lx * _SL[k]
            out[i, k, 1] = y[i] + fy * _SF[k] + ly * _SL[k]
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
    return _in_frustum(P, float(tan_x), float(tan_y), float(near)), P


@njit(cache=True, nogil=True)
def _in_frustum(P, tan_x, tan_y, near):
    """:func:`frustum_cull`'s ``keep`` of the camera-frame corners ``P [N, 8, 3]``: not all
    corners outside any one plane."""
    keep = np.empty(len(P), np.bool_)
    for i in range(len(P)):
        o0 = o1 = o2 = o3 = o4 = True                # every corner so far outside plane k
        for k in range(8):
            x, y, z = P[i, k, 0], P[i, k, 1], P[i, k, 2]
            tx, ty = z * tan_x, z * tan_y
            o0 &= z < near
            o1 &= tx < x
            o2 &= x < -tx
            o3 &= ty < y
            o4 &= y < -ty
        keep[i] = not (o0 or o1 or o2 or o3 or o4)
    return keep


@njit(cache=True, nogil=True)
def screen_corners(pc: np.ndarray, near: float, fx: float, fy: float, cu: float, cv: float, W: int, H: int
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Screen corners and boxes of prisms (camera-frame corners ``pc[P, 8, 3]``).

    ``fx``, ``fy``: focal lengths; ``cu``, ``cv``: the principal point minus half a pixel (pixel
    centre origin). A corner nearer than ``near`` is projected as if at depth 1. Returns the
    corners ``int32[P, 8, 2]`` (at ``SHIFT`` bits, clamped to +-1e6 px), the screen boxes
    ``float64[P, 4]`` (continuous xyxy; a prism straddling the near plane covers the image,
    ``(-1, -1, W + 1, H + 1)``), ``straddle bool[P]`` (some corner nearer than ``near``) and
    ``gone bool[P]`` (every corner nearer)."""
    P = len(pc)
    lim = 1e6 * ONE
    uvi = np.empty((P, 8, 2), np.int32)
    pb = np.empty((P, 4))
    straddle = np.zeros(P, np.bool_)
    gone = np.ones(P, np.bool_)
    for p in range(P):
        u0 = v0 = np.inf
        u1 = v1 = -np.inf
        for k in range(8):
            z = pc[p, k, 2]
            if z < near:
                straddle[p] = True
                z = 1.0
            else:
                gone[p] = False
            u = fx * pc[p, k, 0] / z + cu
            v = fy * pc[p, k, 1] / z + cv
            for d, w in ((0, u), (1, v)):
                w = w * ONE
                if w < -lim:
                    w = -lim
                elif w > lim:
                    w = lim
                uvi[p, k, d] = np.int32(np.rint(w))
            u0, u1, v0, v1 = min(u0, u), max(u1, u), min(v0, v), max(v1, v)
        if straddle[p]:
            pb[p, 0], pb[p, 1], pb[p, 2], pb[p, 3] = -1.0, -1.0, W + 1.0, H + 1.0
        else:
            pb[p, 0], pb[p, 1], pb[p, 2], pb[p, 3] = u0 + 0.5, v0 + 0.5, u1 + 0.5, v1 + 0.5
    return uvi, pb, straddle, gone


@njit(cache=True, nogil=True)
def ordered_faces(z0: np.ndarray, z1: np.ndarray, cam_z: float, role: np.ndarray, obj_rank: np.ndarray,
                  vis: np.ndarray, straddle: np.ndarray, uvi: np.ndarray, lamp_role: int) -> tuple:
    """The visible faces of ``P`` parts in painting order: parts by the rank of their object
    ``obj_rank [P]``, then farthest first by height distance to the camera (``z0``, ``z1`` the
    parts' bottoms and tops, ``cam_z`` the camera height), lamps (``role >= lamp_role``) last,
    ties in part order; straddling parts (``straddle bool[P]``) are left to the near-plane clip.

    Returns the part order ``[P]``, per face its part ``f_part [F]``, its face index ``f_k [F]``
    (:data:`FACE_IDX`) and sort key ``f_key = row * 8 + face`` (row in the part order), its
    screen quad ``int32[F, 4, 2]`` (from ``uvi [P, 8, 2]``), and the rows of the part order
    that straddle."""
    P = len(z0)
    zkey = np.empty(P)
    for i in range(P):
        zkey[i] = -1.0 if role[i] >= lamp_role else (max(z0[i] - cam_z, 0.0) + max(cam_z - z1[i], 0.0))
    by_z = np.argsort(-zkey, kind="mergesort")
    order = by_z[np.argsort(obj_rank[by_z], kind="mergesort")]
    n_f = 0
    for row in range(P):
        p = order[row]
        if not straddle[p]:
            for k in range(5):
                n_f += vis[p, k]
    f_part = np.empty(n_f, np.intp)
    f_k = np.empty(n_f, np.intp)
    f_key = np.empty(n_f, np.intp)
    quads = np.empty((n_f, 4, 2), np.int32)
    st = np.empty(P, np.intp)
    n_st = 0
    f = 0
    for row in range(P):
        p = order[row]
        if straddle[p]:
            st[n_st] = row
            n_st += 1
            continue
        for k in range(5):
            if vis[p, k]:
                f_part[f], f_k[f], f_key[f] = p, k, row * 8 + k
                for c in range(4):
                    quads[f, c, 0] = uvi[p, FACE_IDX[k, c], 0]
                    quads[f, c, 1] = uvi[p, FACE_IDX[k, c], 1]
                f += 1
    return order, f_part, f_k, f_key, quads, st[:n_st]


@njit(cache=True, nogil=True)
def in_reach(ctr: np.ndarray, height: np.ndarray, rad: np.ndarray, cam: np.ndarray, c: float, s: float,
             far: float, ahead_tan: float, view: np.ndarray) -> np.ndarray:
    """Rows (``intp[m]``, ascending) of the prisms standing on the ground (footprint centre
    ``ctr [n, 2]``, ``height``, bounding radius ``rad``) that may be in view of a camera at
    ``cam [3]`` looking along ``(c, s)``, within ``far`` m; ``view = (cos pitch, sin pitch,
    tan of half the horizontal field of view, |gradient| of the side planes)``.

    ``ahead_tan < 0``: buildings, kept when their footprint circle reaches within ``far``.
    Otherwise agents, kept when not behind the camera (by their radius plus their height and
    the camera's times ``ahead_tan``, the tangent of the pitch) and their centre within
    ``far + rad``. Then both only when their bounding sphere is not wholly beyond the left or
    right plane of the view frustum (conservative: what this rejects, the frustum test of the
    corners would reject too)."""
    cp, sp, tan_x, side_norm = view[0], view[1], view[2], view[3]
    out = np.empty(len(ctr), np.intp)
    m = 0
    for i in range(len(ctr)):
        dx, dy = ctr[i, 0] - cam[0], ctr[i, 1] - cam[1]
        r = rad[i]
        if ahead_tan < 0:
            if not math.hypot(dx, dy) - r <= far:
                continue
        else:
            t = far + r
            if not (dx * c + dy * s > -(r + (cam[2] + height[i]) * ahead_tan) and dx * dx + dy * dy <= t * t):
                continue
        h = height[i]
        dz = 0.5 * h - cam[2]
        x = s * dx - c * dy                                       # camera frame, x right
        z = cp * (c * dx + s * dy) - sp * dz                      # forward
        if abs(x) - tan_x * z <= (math.sqrt(r * r + 0.25 * h * h) + 1e-3) * side_norm:
            out[m] = i
            m += 1
    return out[:m]


@njit(cache=True, nogil=True)
def object_boxes(pb: np.ndarray, p_obj: np.ndarray, n_obj: int) -> np.ndarray:
    """Screen boxes ``float64[n_obj, 4]`` of the objects: the union of their parts' boxes ``pb``
    (``[P, 4]`` xyxy; ``p_obj [P]`` the object of each part)."""
    ob = np.empty((n_obj, 4))
    ob[:, :2] = np.inf
    ob[:, 2:] = -np.inf
    for p in range(len(pb)):
        o = p_obj[p]
        ob[o, 0] = min(ob[o, 0], pb[p, 0])
        ob[o, 1] = min(ob[o, 1], pb[p, 1])
        ob[o, 2] = max(ob[o, 2], pb[p, 2])
        ob[o, 3] = max(ob[o, 3], pb[p, 3])
    return ob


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


def merge_clipped(quads: np.ndarray, f_key: np.ndarray, f_part: np.ndarray, f_k: np.ndarray, st: np.ndarray,
                  part_order: np.ndarray, vis: np.ndarray, pc: np.ndarray, near: float,
                  intrinsics: tuple[float, float, float, float]
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Near-clip the visible faces of the straddling parts ``part_order[st]`` and merge them into
    the face list (painting order kept by the sort key ``f_key = rank * 8 + face``).

    Args:
        quads: the unclipped faces' screen quads (``int32[F, 4, 2]`` at ``SHIFT`` bits); f_part,
            f_k: their part and face index. vis: ``bool[P, 5]`` visible faces. pc: ``float[P, 8, 3]``
            camera-frame corners. intrinsics: ``(fx, fy, cx, cy)``.
    Returns:
        the polygons' vertices ``int32[V, 2]`` and their bounds ``starts [F' + 1]`` (polygon ``i``
        is ``verts[starts[i]:starts[i + 1]]``), in painting order, and each one's part and face.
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
        return quads.reshape(-1, 2), np.arange(0, 4 * len(quads) + 1, 4), f_part, f_k
    count = np.concatenate([np.full(len(quads), 4), [len(q) for q in ex_polys]])
    first = np.cumsum(count) - count
    verts = np.concatenate([quads.reshape(-1, 2)] + ex_polys)
    f_part = np.concatenate([f_part, np.array(ex_part, np.intp)])
    f_k = np.concatenate([f_k, np.array(ex_k, np.intp)])
    f_key = np.concatenate([f_key, np.array(ex_key, np.intp)])
    o = np.argsort(f_key, kind="stable")
    starts = np.concatenate([[0], np.cumsum(count[o])])
    take = np.repeat(first[o] - starts[:-1], count[o]) + np.arange(starts[-1])
    return verts[take], starts, f_part[o], f_k[o]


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
    axes = np.concatenate([nrm[:p], nrm[p:]], 1)                        # (p, 8, 2)
    proj = np.matmul(axes, Qp.transpose(0, 2, 1))                       # (p, axis, corner)
    return _sat_pick(proj, axes @ cam[:2], I, J, dist)


@njit(cache=True, nogil=True)
def _sat_pick(proj: np.ndarray, c: np.ndarray, I: np.ndarray, J: np.ndarray, dist: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
    """The end of :func:`sat_front`: per pair ``q``, the first of its 8 axes along which the
    projections ``proj[q, axis, corner]`` (corners 0-3 of ``I[q]``, 4-7 of ``J[q]``) are apart by
    more than 1e-6 and the camera's projection ``c[q, axis]`` on it tell the front object; no
    such axis: the nearer centre (``dist``). Returns ``(front, back)`` of the related pairs."""
    p = len(I)
    front = np.empty(p, I.dtype)
    back = np.empty(p, I.dtype)
    m = 0
    for q in range(p):
        rel = 0
        found = False
        for ax in range(8):
            pr = proj[q, ax]
            amin = min(min(pr[0], pr[1]), min(pr[2], pr[3]))
            amax = max(max(pr[0], pr[1]), max(pr[2], pr[3]))
            bmin = min(min(pr[4], pr[5]), min(pr[6], pr[7]))
            bmax = max(max(pr[4], pr[5]), max(pr[6], pr[7]))
            a_low = amax < bmin - 1e-6
            if a_low or bmax < amin - 1e-6:
                found = True
                c_ = c[q, ax]
                lo_max = amax if a_low else bmax        # max of the low-side object
                hi_min = bmin if a_low else amin        # min of the high-side object
                # +1 if the low-side object is in front, -1 if the high-side one, 0 if neither
                low_front = 1 if c_ <= lo_max else (-1 if c_ >= hi_min else 0)
                rel = low_front if a_low else -low_front
                break
        if not found:
            rel = 1 if dist[I[q]] <= dist[J[q]] else -1
        if rel != 0:
            front[m] = I[q] if rel > 0 else J[q]
            back[m] = J[q] if rel > 0 else I[q]
            m += 1
    return front[:m], back[:m]


@njit(cache=True, nogil=True)
def _overlapping_pairs(ob: np.ndarray, box_lim: np.ndarray, dist: np.ndarray, rad: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The screen-box overlap matrix ``bool[n, n]`` of the boxes ``ob[n, 4]`` (xyxy, clamped to
    ``[-1, box_lim]``), and its pairs ``i < j`` (row-major order) split by whether their distance
    ranges ``dist -/+ rad`` overlap: ``(over, I_amb, J_amb, I_clear, J_clear)``."""
    n = len(ob)
    obc = np.empty((n, 4))
    for i in range(n):
        for k in range(4):
            v = ob[i, k]
            if v < -1.0:
                v = -1.0
            if v > box_lim[k]:
                v = box_lim[k]
            obc[i, k] = v
    over = np.zeros((n, n), np.bool_)
    pairs = np.empty((n * (n - 1) // 2 if n > 1 else 0, 2), np.intp)
    amb = np.empty(len(pairs), np.bool_)
    m = 0
    for i in range(n):
        for j in range(n):
            if i != j and (obc[i, 0] < obc[j, 2] and obc[j, 0] < obc[i, 2]
                           and obc[i, 1] < obc[j, 3] and obc[j, 1] < obc[i, 3]):
                over[i, j] = True
                if i < j:
                    pairs[m, 0], pairs[m, 1] = i, j
                    amb[m] = (dist[i] - rad[i] < dist[j] + rad[j]) and (dist[j] - rad[j] < dist[i] + rad[i])
                    m += 1
    a, c = pairs[:m][amb[:m]], pairs[:m][~amb[:m]]
    return over, a[:, 0].copy(), a[:, 1].copy(), c[:, 0].copy(), c[:, 1].copy()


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
    over, Ia, Ja, Ic, Jc = _overlapping_pairs(ob, box_lim, dist, rad)
    if not len(Ia):
        return rank, over
    front, back = sat_front(fp, Ia, Ja, dist, cam)
    if len(front) == 0 or (rank[back] < rank[front]).all():
        return rank, over
    # the other overlapping pairs keep the distance order (the nearer object is nearer along
    # every ray: what sat_front would find for them)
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

"""The compiled (numba) kernels give exactly what the plain numpy / Python computations they
replace give: the camera's pixel pass and painter's pairs, the traffic's fronts."""

from __future__ import annotations

import numpy as np

from ocdrive_env.config import WorldConfig
from ocdrive_env.locations import parse_location
from ocdrive_env.sensors.frame import _pixel_pass
from ocdrive_env.sensors.raster import _overlapping_pairs, sat_front
from ocdrive_env.world.sim import World


def test_pixel_pass_matches_lookups():
    """Colours, instance ids, lamp ids, pixel counts and extents per slot, as plain gathers."""
    rng = np.random.default_rng(0)
    H, W, F, na = 24, 40, 30, 6
    for _ in range(20):
        fb = rng.integers(0, F + 1, (H, W)).astype(np.int32)
        fb[rng.random((H, W)) < 0.4] = 0
        f_col = rng.integers(0, 256, (F, 3)).astype(np.uint8)
        slot_lut = np.zeros(F + 1, np.int32)
        slot_lut[1:] = rng.integers(0, na + 1, F)
        ids = np.concatenate([[0], rng.integers(1, 1000, na)]).astype(np.int32)
        id_lut = ids[slot_lut]
        lamp_lut = np.where(rng.random(F + 1) < 0.3, id_lut, 0).astype(np.int32)
        img = rng.integers(0, 256, (H, W, 3)).astype(np.uint8)
        want_img = img.copy()
        want_img[fb > 0] = f_col[fb[fb > 0] - 1]
        inst, lit = np.zeros((H, W), np.int32), np.zeros((H, W), np.int32)
        counts, ext = _pixel_pass(fb, f_col, slot_lut, id_lut, lamp_lut, img, inst, lit, na)
        assert np.array_equal(img, want_img)
        assert np.array_equal(inst, id_lut[fb])
        assert np.array_equal(lit, np.where(id_lut[fb] != 0, lamp_lut[fb], 0))
        sl = np.where(id_lut[fb] != 0, slot_lut[fb], 0)
        assert np.array_equal(counts[1:], np.bincount(sl.ravel(), minlength=na + 1)[1:])
        for k in range(1, na + 1):
            r, c = np.nonzero(sl == k)
            if len(r):
                assert list(ext[k]) == [r.min(), r.max(), c.min(), c.max()]


def _plain_pairs(ob, box_lim, dist, rad):
    obc = np.minimum(np.maximum(ob, -1.0), box_lim)
    x0, y0, x1, y1 = obc.T
    over = ((x0[:, None] < x1[None, :]) & (x0[None, :] < x1[:, None])
            & (y0[:, None] < y1[None, :]) & (y0[None, :] < y1[:, None]))
    np.fill_diagonal(over, False)
    I, J = np.nonzero(over)
    I, J = I[I < J], J[I < J]
    lo, hi = dist - rad, dist + rad
    amb = (lo[I] < hi[J]) & (lo[J] < hi[I])
    return over, I[amb], J[amb], I[~amb], J[~amb]


def _plain_sat_front(fp, I, J, dist, cam):
    Q = fp[np.concatenate([I, J])]
    nrm = (Q[:, [1, 2, 3, 0]] - Q)[..., ::-1] * np.array([1.0, -1.0])
    p = len(I)
    axes = np.concatenate([nrm[:p], nrm[p:]], 1)
    proj = np.matmul(axes, np.concatenate([Q[:p], Q[p:]], 1).transpose(0, 2, 1)).transpose(2, 1, 0)
    amin, amax = proj[:4].min(0), proj[:4].max(0)
    bmin, bmax = proj[4:].min(0), proj[4:].max(0)
    c = (axes @ cam[:2]).T
    a_low = amax < bmin - 1e-6
    sep = a_low | (bmax < amin - 1e-6)
    first, ar = np.argmax(sep, 0), np.arange(p)
    has, al, c_ = sep[first, ar], a_low[first, ar], c[first, ar]
    lo_max = np.where(al, amax[first, ar], bmax[first, ar])
    hi_min = np.where(al, bmin[first, ar], amin[first, ar])
    low_front = np.where(c_ <= lo_max, 1, np.where(c_ >= hi_min, -1, 0))
    rel = np.where(has, np.where(al, low_front, -low_front), np.where(dist[I] <= dist[J], 1, -1))
    m = rel != 0
    return np.where(rel > 0, I, J)[m], np.where(rel > 0, J, I)[m]


def test_painter_pairs_and_sat_match_numpy():
    rng = np.random.default_rng(1)
    box_lim = np.array([161.0, 97.0, 161.0, 97.0])
    for n in (0, 1, 2, 5, 17, 40):
        ctr = rng.uniform(-40, 40, (n, 2))
        ang = rng.uniform(0, 2 * np.pi, n)
        hl, hw = rng.uniform(1, 6, n), rng.uniform(0.5, 3, n)
        c, s = np.cos(ang), np.sin(ang)
        fp = np.stack([ctr + np.stack([c * hl * a - s * hw * b, s * hl * a + c * hw * b], 1)
                       for a, b in ((1, -1), (1, 1), (-1, 1), (-1, -1))], 1)
        cam = np.array([0.0, 0.0, 1.4])
        dist = np.hypot(ctr[:, 0], ctr[:, 1])
        rad = np.hypot(hl, hw)
        x0, y0 = rng.uniform(-20, 170, n), rng.uniform(-20, 100, n)
        ob = np.stack([x0, y0, x0 + rng.uniform(0, 60, n), y0 + rng.uniform(0, 40, n)], 1)
        got = _overlapping_pairs(ob, box_lim, dist, rad)
        want = _plain_pairs(ob, box_lim, dist, rad)
        for g, w in zip(got, want):
            assert np.array_equal(g, w)
        if len(want[1]):
            for g, w in zip(sat_front(fp, want[1], want[2], dist, cam),
                            _plain_sat_front(fp, want[1], want[2], dist, cam)):
                assert np.array_equal(g, w)


def _plain_fronts(tr, by_lane, crosswalk_busy):
    """The Python loop that :func:`~ocdrive_env.world.leaders.fronts` compiles."""
    n, p, L = len(tr.ids), tr.p, tr._lane_length
    s, half, v = tr.s.tolist(), (tr.length / 2).tolist(), tr.v.tolist()
    busy_on = tr._busy_stretches(crosswalk_busy)
    gap, lead_v, approaching, entering = [np.inf] * n, [0.0] * n, [], {}
    for k in range(n):
        lane_k, route = int(tr.lane[k]), tr.routes[k]
        g_k, v_k = np.inf, 0.0
        leader = tr._leader(k, lane_k, route, by_lane, (s, half, v), entering)
        if leader is not None and leader[0] < g_k:
            g_k, v_k = leader
        nxt = route[0] if route else -1
        if nxt >= 0 and tr._is_con[nxt] and not tr._is_con[lane_k] and tr.reserved[k] != nxt:
            to_line = L[lane_k] - s[k] - half[k]
            approaching.append((k, nxt, to_line / max(v[k], 0.5)))
            stop = to_line - tr._stop_back[lane_k]
            if stop < g_k:
                g_k, v_k = max(stop, 0.0), 0.0
        base = -s[k]
        for ln in [lane_k] + route:
            if base > p.lookahead_m:
                break
            for a, b in busy_on.get(ln, ()):
                d_front = base + a - half[k]
                if base + b + half[k] > 0 and d_front > -0.5 and d_front - 1.0 < g_k:
                    g_k, v_k = max(d_front - 1.0, 0.0), 0.0
            base += L[ln]
        gap[k], lead_v[k] = g_k, v_k
    return np.array(gap), np.array(lead_v), approaching


def test_fronts_kernel_matches_python_loop():
    """Over a few hundred ticks of town traffic (leaders, sibling connectors, stop lines, busy
    crosswalks), the compiled fronts equal the Python loop bit for bit."""
    w = World(WorldConfig(scene="urban"), parse_location("urban", "test-1"))
    w.reset(seed=3)
    tr, checked = w.traffic, 0
    for t in range(300):
        w.step(0.4, 0.0, 0.0)
        if t % 10:
            continue
        by_lane = tr._by_lane()
        busy = w.pedestrians.crosswalk_busy(len(w.geometry.crosswalks))
        got, want = tr._fronts(by_lane, busy), _plain_fronts(tr, by_lane, busy)
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
        assert got[2] == want[2]
        checked += len(tr)
    assert checked > 100


def test_corridor_kernel_matches_numpy():
    from ocdrive_env.world.leaders import corridor
    rng = np.random.default_rng(2)
    for n, m in ((1, 1), (40, 0), (40, 12), (7, 30)):
        xy, obs = rng.uniform(-50, 50, (n, 2)), rng.uniform(-50, 50, (m, 2))
        heading, r = rng.uniform(-np.pi, np.pi, n), rng.uniform(0.2, 2.5, m)
        length, width = rng.uniform(3.5, 6, n), rng.uniform(1.6, 2.4, n)
        gap, lead_v = np.where(rng.random(n) < 0.3, np.inf, rng.uniform(0, 60, n)), rng.uniform(0, 15, n)
        c, s = np.cos(heading), np.sin(heading)
        d = obs[None, :, :] - xy[:, None, :]
        lon = d[..., 0] * c[:, None] + d[..., 1] * s[:, None]
        lat = -d[..., 0] * s[:, None] + d[..., 1] * c[:, None]
        ahead = (lon > 0) & (lon < 45.0) & (np.abs(lat) < width[:, None] / 2 + r[None, :] + 0.6)
        gmin = np.where(ahead, lon - length[:, None] / 2 - r[None, :], np.inf).min(axis=1, initial=np.inf)
        closer = gmin < gap
        got = corridor(gap, lead_v, xy, c, s, length, width, obs, r, 45.0)
        assert np.array_equal(got[0], np.where(closer, np.maximum(gmin - 1.0, 0.0), gap))
        assert np.array_equal(got[1], np.where(closer, 0.0, lead_v))


def test_pedestrian_gap_and_body_kernels_match_numpy():
    from ocdrive_env.world.pedestrians import _blocked, gaps_ok
    rng = np.random.default_rng(3)
    for m, n in ((1, 1), (6, 40), (20, 3)):
        pts, vxy = rng.uniform(-30, 30, (m, 2)), rng.uniform(-30, 30, (n, 2))
        vh, vv = rng.uniform(-np.pi, np.pi, n), np.where(rng.random(n) < 0.3, 0.0, rng.uniform(0, 12, n))
        length, width = rng.uniform(3.5, 12, n), rng.uniform(1.6, 2.6, n)
        held = rng.random(n) < 0.3
        d = pts[:, None, :] - vxy[None]
        c, s = np.cos(vh), np.sin(vh)
        toward = d[..., 0] * c + d[..., 1] * s > -2.5
        near = toward & (np.hypot(d[..., 0], d[..., 1]) < np.where(vv > 0.5, vv * 3.5 + 6.0, 6.0))
        assert np.array_equal(gaps_ok(pts, vxy, vh, vv), ~near.any(axis=1))
        assert np.array_equal(gaps_ok(pts, vxy, vh, vv, held), ~(near & ~held).any(axis=1))
        lon, lat = d[..., 0] * c + d[..., 1] * s, -d[..., 0] * s + d[..., 1] * c
        want = ((np.abs(lon) < length / 2 + 0.3) & (np.abs(lat) < width / 2 + 0.3)).any(axis=1)
        assert np.array_equal(_blocked(pts, vxy, vh, (length, width)), want)


def test_screen_cull_and_face_order_kernels_match_numpy():
    from ocdrive_env.sensors.raster import (FACE_IDX, ONE, in_reach, object_boxes, ordered_faces,
                                            screen_corners)
    rng = np.random.default_rng(4)
    P, near, fx, W, H = 60, 0.3, 138.56, 160, 96
    pc = rng.normal(0, 20, (P, 8, 3))
    pc[:40, :, 2] = np.abs(pc[:40, :, 2]) + 0.5
    uvi, pb, straddle, gone = screen_corners(pc, near, fx, fx, 79.5, 47.5, W, H)
    behind = pc[..., 2] < near
    zs = np.where(behind, 1.0, pc[..., 2])
    u, v = fx * pc[..., 0] / zs + 79.5, fx * pc[..., 1] / zs + 47.5
    lim = 1e6 * ONE
    assert np.array_equal(uvi[..., 0], np.rint(np.clip(u * ONE, -lim, lim)).astype(np.int32))
    assert np.array_equal(uvi[..., 1], np.rint(np.clip(v * ONE, -lim, lim)).astype(np.int32))
    want_pb = np.stack([u.min(1) + 0.5, v.min(1) + 0.5, u.max(1) + 0.5, v.max(1) + 0.5], 1)
    want_pb[behind.any(1)] = (-1.0, -1.0, W + 1.0, H + 1.0)
    assert np.array_equal(pb, want_pb)
    assert np.array_equal(straddle, behind.any(1)) and np.array_equal(gone, behind.all(1))

    obj = np.sort(rng.integers(0, 25, P))
    ob = object_boxes(pb, obj, 25)
    for o in range(25):
        m = obj == o
        if m.any():
            assert np.array_equal(ob[o], np.r_[pb[m, :2].min(0), pb[m, 2:].max(0)])

    z0, z1 = rng.choice([0.0, 1.0, 2.5], P), rng.choice([1.0, 3.0, 8.0], P)
    role = rng.choice([0, 1, 2, 3], P).astype(np.int8)
    rank = rng.permutation(25)
    vis = rng.random((P, 5)) < 0.5
    order, f_part, f_k, f_key, quads, st = ordered_faces(z0, z1, 1.4, role, rank[obj], vis, straddle, uvi, 2)
    zkey = np.maximum(z0 - 1.4, 0.0) + np.maximum(1.4 - z1, 0.0)
    zkey[role >= 2] = -1.0
    want_order = np.lexsort((-zkey, rank[obj]))
    sel = vis[want_order]
    sel[straddle[want_order]] = False
    pi, ki = np.nonzero(sel)
    assert np.array_equal(order, want_order) and np.array_equal(f_part, want_order[pi])
    assert np.array_equal(f_k, ki) and np.array_equal(f_key, pi * 8 + ki)
    assert np.array_equal(quads, uvi[want_order[pi][:, None], FACE_IDX[ki]])
    assert np.array_equal(st, straddle[want_order].nonzero()[0])

    ctr, h, rad = rng.uniform(-200, 200, (300, 2)), rng.uniform(1, 30, 300), rng.uniform(0.3, 20, 300)
    cam, c, s, view = np.array([3.0, -4.0, 1.4]), np.cos(0.7), np.sin(0.7), np.array([1.0, 0.0, 0.577, 1.155])
    for ahead_tan in (-1.0, 0.0, 0.2):
        dx, dy = ctr[:, 0] - cam[0], ctr[:, 1] - cam[1]
        if ahead_tan < 0:
            first = np.hypot(dx, dy) - rad <= 150.0
        else:
            first = ((dx * c + dy * s > -(rad + (cam[2] + h) * ahead_tan))
                     & (dx * dx + dy * dy <= (150.0 + rad) ** 2))
        x, z = s * dx - c * dy, view[0] * (c * dx + s * dy) - view[1] * (0.5 * h - cam[2])
        beside = np.abs(x) - view[2] * z <= (np.sqrt(rad * rad + 0.25 * h * h) + 1e-3) * view[3]
        assert np.array_equal(in_reach(ctr, h, rad, cam, c, s, 150.0, ahead_tan, view),
                              np.nonzero(first & beside)[0])


def test_face_colours_kernel_matches_numpy():
    from ocdrive_env.sensors.bodies import DARK_LAMP, LIT_LAMP
    from ocdrive_env.sensors.raster import edge_normals
    from ocdrive_env.sensors.shading import EMISSIVE_FOG, face_colours
    rng = np.random.default_rng(5)
    nb, na = 30, 50
    P = nb + na
    ctr, ang, hl = rng.uniform(-120, 120, (P, 2)), rng.uniform(-np.pi, np.pi, P), rng.uniform(0.2, 8, P)
    c, s = np.cos(ang), np.sin(ang)
    fp = np.stack([ctr + np.stack([c * hl * a - s * hl * b, s * hl * a + c * hl * b], 1)
                   for a, b in ((1, -1), (1, 1), (-1, 1), (-1, -1))], 1)
    cam, z1 = np.array([1.0, 2.0, 1.4]), rng.uniform(0.5, 20, P)
    role = np.zeros(P, np.int8)
    role[nb:] = rng.choice([0, 1, DARK_LAMP, LIT_LAMP], na)
    b_fcol, a_side, a_top = rng.uniform(0, 255, (nb, 5, 3)), rng.uniform(0, 255, (na, 3)), rng.uniform(0, 255, (na, 3))
    sun, gain, haze = np.array([0.3, -0.5, 0.81]), np.array([1.05, 0.98, 0.9]), np.array([200.0, 210.0, 225.0])
    nrm = edge_normals(fp)
    dots = nrm[nb:] @ sun[:2]
    vis, fcol = face_colours(fp, nrm, dots, cam, z1, role, nb, b_fcol, a_side, a_top, 0.45, 0.6, sun[2], gain,
                             haze, 150.0)
    rel = cam[:2] - fp
    want_vis = np.empty((P, 5), bool)
    want_vis[:, :4] = rel[..., 0] * nrm[..., 0] + rel[..., 1] * nrm[..., 1] > 1e-9
    want_vis[:, 4] = cam[2] > z1
    want_vis[nb + (role[nb:] >= DARK_LAMP).nonzero()[0], 1:] = False
    want = np.empty((P, 5, 3))
    want[:nb] = b_fcol
    shade = (0.45 + 0.6 * np.maximum(dots, 0.0)) / (0.45 + 0.6 * sun[2])
    want[nb:, :4] = a_side[:, None] * shade[..., None]
    want[nb:, 4] = a_top
    want[nb:] *= gain
    pctr = (fp[:, 0] + fp[:, 1] + fp[:, 2] + fp[:, 3]) * 0.25
    fog = np.minimum(np.hypot(pctr[:, 0] - cam[0], pctr[:, 1] - cam[1]) / 150.0, 1.0) ** 2
    lit = (role[nb:] == LIT_LAMP).nonzero()[0]
    want[nb + lit] = a_side[lit, None]
    fog[nb + lit] *= EMISSIVE_FOG
    want += fog[:, None, None] * (haze - want)
    assert np.array_equal(vis, want_vis)
    assert np.array_equal(fcol, np.minimum(want, 255.0).astype(np.uint8))


def test_lane_locate_kernel_matches_numpy():
    w = World(WorldConfig(scene="urban"), parse_location("urban", "test-0"))
    w.reset(seed=0)
    lanes = w.lanes
    rng = np.random.default_rng(6)
    lane = rng.integers(0, lanes.n_lanes, 500)
    s = rng.uniform(-5, 1.1, 500) * lanes.length[lane]
    sc = np.clip(s, 0.0, lanes.length[lane])
    g = lanes.start_s[lane] + sc
    i = np.clip(np.searchsorted(lanes.cum, g, side="right") - 1, lanes.point_offset[lane],
                lanes.point_offset[lane + 1] - 2)
    seg = lanes.cum[i + 1] - lanes.cum[i]
    frac = np.clip(np.where(seg > 0, (g - lanes.cum[i]) / np.where(seg > 0, seg, 1.0), 0.0), 0.0, 1.0)
    got = lanes.locate(lane, s)
    assert np.array_equal(got[0], i) and np.array_equal(got[1], frac)
    one = lanes.locate(np.int64(lane[0]), float(s[0]))
    assert one[0].shape == () and one[0] == i[0] and one[1] == frac[0]

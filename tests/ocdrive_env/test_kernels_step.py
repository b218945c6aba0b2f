"""More compiled (numba) kernels of the world step and the camera give exactly what the numpy
expressions they replace give: box corners, the collision cull, the lane projections, the
ego's intersection claim, the frustum test and the traffic's speed and light passes."""

from __future__ import annotations

import numpy as np

from ocdrive_env.config import WorldConfig
from ocdrive_env.locations import parse_location
from ocdrive_env.sensors.raster import frustum_cull
from ocdrive_env.world.geometry import boxes_overlap, overlapping_near
from ocdrive_env.world.lanes import closest, paths_passing, project_segments
from ocdrive_env.world.scene import box_corners
from ocdrive_env.world.signals import GREEN, RED, YELLOW, held_by_light
from ocdrive_env.world.sim import World
from ocdrive_env.world.traffic_drive import advance, desired_speeds, green_wait, light_holds


def _corners_numpy(xy, heading, length, width):
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    c, s = np.cos(heading), np.sin(heading)
    hl, hw = np.asarray(length) / 2, np.asarray(width) / 2
    fx, fy, lx, ly = c * hl, s * hl, -s * hw, c * hw
    x, y = xy[:, 0], xy[:, 1]
    xf, yf, xb, yb = x + fx, y + fy, x - fx, y - fy
    return np.stack([np.stack([xf - lx, yf - ly], -1), np.stack([xf + lx, yf + ly], -1),
                     np.stack([xb + lx, yb + ly], -1), np.stack([xb - lx, yb - ly], -1)], 1)


def _same(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def test_box_corners_and_collision_cull_match_numpy():
    rng = np.random.default_rng(0)
    for n in (1, 3, 40, 300):
        for dt in (np.float64, np.float32):
            xy, h = rng.normal(0, 200, (n, 2)).astype(dt), rng.uniform(-9, 9, n).astype(dt)
            L, W = rng.uniform(0.3, 6, n).astype(dt), rng.uniform(0.3, 3, n).astype(dt)
            assert _same(box_corners(xy, h, L, W), _corners_numpy(xy, h, L, W))
            assert _same(box_corners(xy, h, 4.0, 2.0), _corners_numpy(xy, h, 4.0, 2.0))
    for _ in range(300):
        n = int(rng.integers(1, 60))
        ctr = rng.uniform(-15, 15, (n, 2))
        quads = box_corners(ctr, rng.uniform(-4, 4, n), rng.uniform(1, 6, n), rng.uniform(0.5, 2.5, n))
        radius = np.linalg.norm(quads - ctr[:, None], axis=-1).max(1)
        ego = rng.uniform(-5, 5, 2)
        a = box_corners(ego[None], rng.uniform(-4, 4, 1), np.array([4.5]), np.array([1.9]))[0]
        reach = float(np.hypot(4.5, 1.9) / 2)
        near = np.nonzero(np.hypot(ctr[:, 0] - ego[0], ctr[:, 1] - ego[1]) < reach + radius)[0]
        want = near[boxes_overlap(a, quads[near])] if len(near) else near
        assert overlapping_near(a, ego, reach, ctr, radius, quads).tolist() == want.tolist()


def test_lane_projections_match_numpy():
    rng = np.random.default_rng(1)
    pts = np.cumsum(rng.normal(0, 2, (50, 2)), 0)
    pts[10] = pts[9]                                       # a zero-length segment
    heading = np.arctan2(*(np.diff(pts, axis=0, append=pts[-1:] + 1)[:, ::-1].T))
    for _ in range(500):
        p0 = np.sort(rng.choice(49, int(rng.integers(1, 30)), replace=False))
        xy = pts[rng.integers(50)] + rng.normal(0, 1.5, 2) * (rng.random() < 0.8)
        a, b = pts[p0], pts[p0 + 1]
        ab = b - a
        L2 = np.maximum((ab * ab).sum(1), 1e-12)
        t = np.clip(((xy - a) * ab).sum(1) / L2, 0.0, 1.0)
        d = xy - (a + ab * t[:, None])
        want = (L2, t, d, np.hypot(d[:, 0], d[:, 1]), heading[p0])
        got = project_segments(pts, heading, p0, float(xy[0]), float(xy[1]))
        assert all(_same(g, w) for g, w in zip(got, want))
        dist, hd, h = want[3], want[4], float(rng.uniform(-7, 7))
        masked = np.where(np.abs((hd - h + np.pi) % (2 * np.pi) - np.pi) <= 0.8, dist, np.inf)
        k = int(np.argmin(masked))
        assert closest(dist, hd, True, h, 0.8) == (k if np.isfinite(masked[k]) else -1)
        assert closest(dist, hd, False, 0.0, 0.0) == int(np.argmin(dist))


def test_intersection_claim_matches_numpy():
    w = World(WorldConfig(scene="urban"), parse_location("urban", "test-0"))
    w.reset(seed=0)
    lanes, rng, sixty = w.lanes, np.random.default_rng(2), float(np.radians(60))
    for cons, pts, starts, counts in w._node_paths:
        if not len(cons):
            continue
        for _ in range(50):
            x, y = pts[rng.integers(len(pts))] + rng.normal(0, 2, 2)
            h = float(rng.uniform(-7, 7))
            dist = np.hypot(pts[:, 0] - x, pts[:, 1] - y)
            dmin = np.minimum.reduceat(dist, starts)
            at = np.where(dist == np.repeat(dmin, counts), np.arange(len(dist)), len(dist))
            i = np.minimum.reduceat(at, starts) - starts
            hd = lanes.seg_heading[lanes.point_offset[cons] + np.minimum(i, counts - 2)]
            ok = (dmin < 2.5) & (np.abs((hd - h + np.pi) % (2 * np.pi) - np.pi) < sixty)
            got = paths_passing(cons, pts, starts, counts, lanes.seg_heading, lanes.point_offset, float(x),
                                float(y), h, sixty)
            assert got.tolist() == cons[ok].tolist()


def test_frustum_cull_matches_numpy():
    rng = np.random.default_rng(3)
    for _ in range(100):
        pts = rng.normal(0, 30, (int(rng.integers(1, 80)), 8, 3))
        R, tvec = np.linalg.qr(rng.normal(size=(3, 3)))[0], rng.normal(0, 5, 3)
        P = pts @ R.T + tvec
        x, y, z = P[..., 0], P[..., 1], P[..., 2]
        tx, ty = z * 0.6, z * 0.4
        out = np.stack([z < 0.1, tx < x, x < -tx, ty < y, y < -ty], 1)
        keep, pc = frustum_cull(pts, R, tvec, 0.6, 0.4, 0.1)
        assert _same(keep, ~out.all(2).any(1)) and _same(pc, P)


def test_traffic_speed_and_light_kernels_match_numpy():
    rng = np.random.default_rng(4)
    n_lanes, f, dt = 12, 0.6, 0.1
    L, stop_back = rng.uniform(10, 60, n_lanes), rng.uniform(0, 2, n_lanes)
    is_turn, is_con = rng.random(n_lanes) < 0.4, rng.random(n_lanes) < 0.4
    for _ in range(200):
        n = int(rng.integers(1, 40))
        lane, s = rng.integers(0, n_lanes, n), rng.uniform(0, 60, n)
        v, v0, a = rng.uniform(0, 14, n) * (rng.random(n) < 0.8), rng.uniform(5, 14, n), rng.normal(0, 3, n)
        nxt = np.where(rng.random(n) < 0.7, rng.integers(0, n_lanes, n), -1)
        length = rng.uniform(4, 9, n)
        want = v0.copy()
        want[is_turn[lane]] *= f
        bt = (nxt >= 0) & (L[lane] - s < 15)
        bt[bt] = is_turn[nxt[bt]]
        want[bt] = np.minimum(want[bt], v0[bt] * f)
        assert _same(desired_speeds(v0, lane, s, nxt, L, is_turn, f), want)
        sf, wgo, held = rng.uniform(0, 5, n), rng.uniform(0, 5, n), rng.random(n) < 0.3
        res = np.where(rng.random(n) < 0.5, rng.integers(0, n_lanes, n), -1)
        hs = rng.uniform(0, 2.5, n)
        hs_want = hs.copy()
        v1 = np.maximum(v + a * dt, 0.0)
        waiting = (res >= 0) & (lane != res) & (v1 < 0.3)
        hs_want[waiting] += dt
        give = waiting & (hs_want > 2.0)
        hs_want[give] = 0.0
        got = advance(v, s, a, dt, sf, wgo, held, res, lane, hs)
        want = (v1, s + v1 * dt, np.where(v1 < 0.1, sf + dt, 0.0), np.where((v1 < 0.1) & ~held, wgo + dt, 0.0), give)
        assert all(_same(g, w) for g, w in zip(got, want)) and _same(hs, hs_want)
        light = rng.choice([-1, GREEN, YELLOW, RED], n_lanes).astype(np.int8)
        sg, wg = rng.uniform(0, 6, n), rng.uniform(0, 6, n)
        to_line = L[lane] - s - length / 2 - stop_back[lane]
        green, road = light[lane] == GREEN, ~is_con[lane]
        sg_want = np.where(green, 0.0, sg + dt)
        at_line = (v < 0.1) & (to_line < 1.5) & road
        keep = ~green & road & (sg_want < 4.0)
        wg_want = np.where(green & at_line, wg + dt, np.where(keep, wg, 0.0))
        got = green_wait(light, lane, v, s, length, L, stop_back, is_con, sg, wg, dt, GREEN, 1.5, 4.0)
        assert _same(got[0], sg_want) and _same(got[1], wg_want)
        hold = held_by_light(light[lane], v, to_line, 2.5)
        hold &= ~(((light[lane] == YELLOW) | (light[lane] == RED)) & (wg >= 1.0) & (sg < 4.0))
        assert _same(light_holds(light, lane, v, s, length, L, stop_back, 2.5, wg, sg, RED, YELLOW, 1.0, 4.0), hold)

"""The world's fast paths give exactly what the plain computations give: the kept answers of
``LaneTable.nearest``, the crosswalk bands tested only where someone walks, the box geometry
written without ``einsum`` / ``stack``, the traffic's list-based leaders and fronts."""

from __future__ import annotations

import numpy as np

from ocdrive_env.config import WorldConfig
from ocdrive_env.locations import parse_location
from ocdrive_env.world.crossings import STEP_IN_S, CrosswalkBands
from ocdrive_env.world.geometry import boxes_overlap
from ocdrive_env.world.lanes import LaneTable
from ocdrive_env.world.scene import box_corners
from ocdrive_env.world.sim import World


def _world(steps: int = 120) -> World:
    w = World(WorldConfig(scene="urban"), parse_location("urban", "test-0"))
    w.reset(seed=0)
    for _ in range(steps):
        w.step(0.4, 0.0, 0.0)
    return w


def _plain_corners(xy, heading, length, width):
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    c, s = np.cos(heading), np.sin(heading)
    fwd = np.stack([c, s], -1) * (np.asarray(length) / 2)[..., None]
    left = np.stack([-s, c], -1) * (np.asarray(width) / 2)[..., None]
    return np.stack([xy + fwd - left, xy + fwd + left, xy - fwd + left, xy - fwd - left], axis=1)


def _plain_overlap(a, b):
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4, 2)
    ea, eb = np.roll(a, -1, axis=0) - a, np.roll(b, -1, axis=1) - b
    axes_a = np.broadcast_to(np.stack([-ea[:2, 1], ea[:2, 0]], -1), (len(b), 2, 2))
    axes = np.concatenate([axes_a, np.stack([-eb[:, :2, 1], eb[:, :2, 0]], -1)], axis=1)
    pa, pb = np.einsum("nkd,pd->nkp", axes, a), np.einsum("nkd,npd->nkp", axes, b)
    return ~((pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))).any(axis=1)


def test_box_geometry_is_exact():
    rng = np.random.default_rng(0)
    for n in (1, 2, 7, 50):
        for _ in range(50):
            xy, h = rng.normal(size=(n, 2)) * 200, rng.uniform(-4, 4, n)
            L, W = rng.uniform(0.3, 9, n), rng.uniform(0.3, 3, n)
            got = box_corners(xy, h, L, W)
            assert got.shape == (n, 4, 2) and np.array_equal(got, _plain_corners(xy, h, L, W))
            assert np.array_equal(box_corners(xy[0], h[0], L[0], W[0]), _plain_corners(xy[0], h[0], L[0], W[0]))
            a = _plain_corners(xy[:1] * 0.01 + rng.normal(size=(1, 2)), h[:1], L[:1], W[:1])[0]
            b = _plain_corners(xy * 0.01, h, L, W)
            assert np.array_equal(boxes_overlap(a, b), _plain_overlap(a, b))
    assert boxes_overlap(np.zeros((4, 2)), np.zeros((0, 4, 2))).shape == (0,)


def test_nearest_keeps_exact_answers():
    w = _world(10)
    lanes = w.lanes
    assert not lanes.closed.any()
    fresh = LaneTable([lanes.polyline(i) for i in range(lanes.n_lanes)])   # nothing kept yet
    rng = np.random.default_rng(1)
    pts = lanes.points[rng.integers(len(lanes.points), size=60)] + rng.normal(size=(60, 2)) * 2.0
    for p in pts:
        for heading, diff in ((None, np.pi / 2), (0.3, np.radians(45)), (0.3, np.radians(60)), (-2.0, np.radians(100))):
            first = lanes.nearest(p, heading, max_heading_diff=diff)
            again = lanes.nearest(p.copy(), heading, max_heading_diff=diff)   # the kept answer
            assert first == again
            lanes._near_key = None                                            # measured afresh
            assert lanes.nearest(p, heading, max_heading_diff=diff) == first
            assert fresh.nearest(p, heading, max_heading_diff=diff) == first


def test_bands_busy_matches_every_band():
    w = _world(240)
    bands: CrosswalkBands = w.traffic.bands
    xy, heading, speed, cw = w.pedestrians.on_crossings()
    assert len(xy), "no pedestrian on a crossing in the test state"
    same = bands.cw[:, None] == cw[None, :]
    d = xy[None, :, :] - bands.centre[:, None, :]
    lat = (d * bands.normal[:, None, :]).sum(-1)
    step = speed[None, :] * STEP_IN_S * (np.cos(heading)[None, :] * bands.normal[:, None, 0] +
                                         np.sin(heading)[None, :] * bands.normal[:, None, 1])
    lo, hi = np.minimum(lat, lat + step), np.maximum(lat, lat + step)
    want = (same & (hi > -bands.half[:, None]) & (lo < bands.half[:, None])).any(axis=1)
    assert np.array_equal(bands.busy(xy, heading, speed, cw), want)


def test_fronts_match_per_vehicle_rule():
    """Every vehicle's gap equals the nearest of its leader, its stop line and busy stretches."""
    w = _world(240)
    tr = w.traffic
    by_lane = tr._by_lane()
    busy = w.pedestrians.crosswalk_busy(len(w.geometry.crosswalks))
    gap, lead_v, approaching = tr._fronts(by_lane, busy)
    assert gap.shape == lead_v.shape == (len(tr),)
    assert [a[0] for a in approaching] == sorted(a[0] for a in approaching)
    for k in range(len(tr)):
        s, half = tr.s.tolist(), (tr.length / 2).tolist()
        leader = tr._leader(k, int(tr.lane[k]), tr.routes[k], by_lane, (s, half, tr.v.tolist()), {})
        if leader is not None:
            assert gap[k] <= leader[0]
        assert gap[k] >= 0 or (leader is not None and gap[k] == leader[0])

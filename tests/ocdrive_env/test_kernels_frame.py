"""The per-frame fast paths give exactly what the numpy code they replace gives: the noisy
detector's compiled arithmetic (interpolated firing curve, selection of the output), the
world's joined agents, the traffic's lane CSR and the pedestrians' current legs."""

from __future__ import annotations

import numpy as np

from ocdrive_env.config import WorldConfig
from ocdrive_env.locations import parse_location
from ocdrive_env.sensors.detector import NoisyDetector
from ocdrive_env.sensors.detector_kernels import firing_probability, select
from ocdrive_env.world.leaders import csr
from ocdrive_env.world.scene import AgentArrays
from ocdrive_env.world.signal_heads import head_agents
from ocdrive_env.world.sim import World


def _same(a, b) -> bool:
    if a is None or b is None:
        return a is None and b is None
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def test_firing_probability_matches_np_interp():
    d = NoisyDetector(seed=0)
    rng = np.random.default_rng(1)
    x, y = d._curve_x, d._curve_y
    w = np.concatenate([rng.uniform(0, 40, 500), np.sqrt(x[[0, 1, 77, 8000, -1]]), [50.0, 0.0, 1e-9]])
    gt = np.zeros((len(w), 4))
    gt[:, 2] = w
    gt[:, 3] = w * rng.uniform(0.2, 3, len(w))
    gt[-3:, 3] = gt[-3:, 2]
    vis = rng.uniform(0, 1, len(w))
    cls = rng.integers(-1, 4, len(w))
    got = firing_probability(gt, vis, cls, d._class_factor, x, y)
    want = np.interp((gt[:, 2] - gt[:, 0]) * (gt[:, 3] - gt[:, 1]), x, y) * vis
    want *= d._class_factor.take(cls, mode="clip")
    assert _same(got, want)


def _select_numpy(cb, cs, ci, threshold, max_det, W, H):
    neg = -cs
    order = neg.argsort(kind="stable")
    neg = neg.take(order)
    n_keep = min(int(neg.searchsorted(-threshold, side="right")), max_det)
    order = order[:n_keep]
    b = cb.take(order, axis=0)
    np.maximum(b, 0.0, out=b)
    np.minimum(b, np.array([W - 1.0, H - 1.0, W, H]), out=b)
    b[:, 2:] = np.maximum(b[:, 2:], b[:, :2] + 1.0)
    meta = ci.take(order, axis=1)
    return b.astype(np.float32), meta[0], np.negative(neg[:n_keep], dtype=np.float32), meta[1], meta[2].astype(bool)


def test_select_matches_the_numpy_sort_and_clip():
    rng = np.random.default_rng(2)
    for n in (0, 1, 5, 40, 120):
        cb = rng.uniform(-20, 200, (n, 4))
        cs = np.round(rng.uniform(-1.5, 1, n), 1)   # many ties
        ci = rng.integers(-1, 50, (3, n))
        ci[2] = rng.integers(0, 2, n)
        for thr, k in ((0.3, 32), (0.0, 5), (1.0, 32), (-2.0, 200)):
            got = select(cb, cs, ci, thr, k, 160.0, 96.0)
            want = _select_numpy(cb, cs, ci, thr, k, 160.0, 96.0)
            assert all(_same(a, b) for a, b in zip(got, want))


def _agents_numpy(w: World) -> AgentArrays:
    parts = [w.traffic.arrays(copy=False)]
    if len(w.parked):
        parts.append(w.parked.arrays())
    if w.pedestrians is not None and len(w.pedestrians):
        parts.append(w.pedestrians.arrays(copy=False))
    if w.signals is not None and len(w.signals):
        parts.append(head_agents(w.signals, w.time_s))
    return AgentArrays.concat(parts, views=True)


def test_world_agents_lane_csr_and_current_legs_match_their_rebuilds():
    fields = ("ids", "kind", "xy", "heading", "length", "width", "height", "color", "speed", "light")
    for scene, frames in (("urban", 160), ("highway", 160)):
        w = World(WorldConfig(scene=scene), parse_location(scene, "test-0"))
        w.reset(seed=3)
        for t in range(frames):
            w.step(0.6 if t % 40 < 30 else 0.0, 0.05 * np.sin(t / 9), 0.0 if t % 40 < 30 else 0.5)
            a, b = w.agents(), _agents_numpy(w)
            assert all(_same(getattr(a, f), getattr(b, f)) for f in fields)
            assert not np.shares_memory(a.xy, w.traffic.xy)
            tr = w.traffic
            if len(tr):
                by = tr._by_lane()
                want = csr(list(by.values()), len(tr._lane_length), list(by))
                assert _same(tr._lane_csr[1], want[0]) and _same(tr._lane_csr[2], want[1])
            p = w.pedestrians
            if p is not None and len(p) and all(p.plan):
                legs = p._current_legs()
                goal, mode, cw, reach = zip(*(lg[0] for lg in p.plan))
                fresh = (np.concatenate(goal).astype(np.float64).reshape(-1, 2), np.array(mode, np.int64),
                         np.array(cw, np.int64), np.array(reach, np.int64))
                assert all(_same(x, y) for x, y in zip(legs, fresh))

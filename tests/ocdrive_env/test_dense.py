"""Dense scenes: parked cars along the kerbs (clear of every lane, crosswalk and intersection box;
drawn, boxed and solid; ignored by the traffic and the expert), crowds, determinism."""

from dataclasses import replace

import numpy as np
import pytest

from ocdrive_env.config import WorldConfig
from ocdrive_env.errors import OCDriveError
from ocdrive_env.expert import Expert
from ocdrive_env.locations import parse_location
from ocdrive_env.sensors.camera import Camera
from ocdrive_env.world.geometry import boxes_overlap, points_in_convex
from ocdrive_env.world.parked import CLEARANCE_M, LANE_GAP_M, PARKED_ID_BASE, ParkedCars
from ocdrive_env.world.scene import VEHICLE
from ocdrive_env.world.sim import World
from ocdrive_env.world.town import generate_town

TOWN_SEEDS = (0, 7, 50_003)


def _outline(corners: np.ndarray, step: float = 0.2) -> np.ndarray:
    """Points ``[N, M, 2]`` every ``step`` metres along the edges of footprints ``[N, 4, 2]``."""
    t = np.arange(0.0, 1.0, step / 5.0)
    a, b = corners, np.roll(corners, -1, axis=1)
    pts = a[:, :, None] + (b - a)[:, :, None] * t[None, None, :, None]
    return pts.reshape(len(corners), -1, 2)


def _segment_distance(pts: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance ``[P]`` from each point ``[P, 2]`` to the nearest of the segments ``a -> b`` ``[S, 2]``."""
    ab = b - a
    t = np.clip(((pts[:, None] - a[None]) * ab[None]).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12)[None], 0, 1)
    q = a[None] + t[..., None] * ab[None]
    return np.hypot(*(pts[:, None] - q).transpose(2, 0, 1)).min(1)


def _aabb_distance(pts: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Distance ``[P, R]`` from points ``[P, 2]`` to axis-aligned rectangles ``[R, 2]`` (0 inside)."""
    d = np.maximum(np.maximum(lo[None] - pts[:, None], pts[:, None] - hi[None]), 0.0)
    return np.hypot(d[..., 0], d[..., 1])


def _all_parked(town) -> ParkedCars:
    return ParkedCars.place(town.parking, 1.0, np.random.default_rng(0))


@pytest.mark.parametrize("seed", TOWN_SEEDS)
def test_parked_cars_never_reach_into_a_lane(seed):
    """Every slot filled: every parked footprint keeps LANE_GAP_M off every lane's corridor (road
    lanes and connectors), stays on the asphalt and never touches another parked car."""
    town = generate_town(seed)
    pk = _all_parked(town)
    assert len(pk) > 150
    corners = pk.corners()
    outline = _outline(corners)
    half = town.layout.lane_width_m / 2
    L = town.lanes
    for lane in range(len(town.lane_info)):
        p = L.polyline(lane)
        lo, hi = p.min(0) - 6.0, p.max(0) + 6.0
        near = np.nonzero(((pk.xy >= lo) & (pk.xy <= hi)).all(1))[0]
        if len(near) == 0:
            continue
        d = _segment_distance(outline[near].reshape(-1, 2), p[:-1], p[1:])
        assert d.min() > half + LANE_GAP_M - 0.05, f"a parked car reaches into lane {lane}"
    drivable = np.array(town.drivable)
    assert points_in_convex(corners.reshape(-1, 2), drivable).any(1).all(), "a parked car off the asphalt"
    for k in range(len(pk)):
        others = np.delete(corners, k, axis=0)
        assert not boxes_overlap(corners[k], others).any()
    assert not any(boxes_overlap(c, town.scene.building_footprints).any() for c in corners)


@pytest.mark.parametrize("seed", TOWN_SEEDS)
def test_parked_cars_keep_clear_of_crosswalks_stop_lines_and_boxes(seed):
    town = generate_town(seed)
    pk = _all_parked(town)
    pts = _outline(pk.corners()).reshape(-1, 2)
    cw = np.array([c.quad for c in town.crosswalks])
    d_cw = _aabb_distance(pts, cw.min(1), cw.max(1)).min()
    assert d_cw >= CLEARANCE_M - 0.5, d_cw          # the stop line is 0.5 m before the crosswalk
    d_box = _aabb_distance(pts, town.nodes - town.extent, town.nodes + town.extent).min()
    assert d_box >= CLEARANCE_M + town.layout.crosswalk_length_m - 0.5, d_box
    # driveways: gaps that stay free whatever the fill
    assert 0.03 < town.parking.driveway.mean() < 0.25
    assert not np.isin(pk.slot, np.nonzero(town.parking.driveway)[0]).any()


def test_parked_fraction_and_sizes_vary_and_the_layout_is_seeded():
    town = generate_town(3)
    a = ParkedCars.place(town.parking, 0.5, np.random.default_rng(1))
    b = ParkedCars.place(town.parking, 0.5, np.random.default_rng(1))
    c = ParkedCars.place(town.parking, 0.5, np.random.default_rng(2))
    assert np.array_equal(a.xy, b.xy) and np.array_equal(a.color, b.color)
    assert not np.array_equal(a.slot, c.slot)
    free = (~town.parking.driveway).sum()
    assert 0.4 < len(a) / free < 0.6
    assert np.ptp(a.length) > 0.5 and len(np.unique(a.color, axis=0)) > 5
    assert len(ParkedCars.place(town.parking, 0.0, np.random.default_rng(1))) == 0
    with pytest.raises(OCDriveError):
        WorldConfig(parked_fraction=1.5)


def _world(fraction: float = 0.8, **kw) -> World:
    w = World(WorldConfig(scene="urban", parked_fraction=fraction, **kw), parse_location("urban", 50_001))
    w.reset(seed=1)
    return w


def test_parked_cars_are_vehicles_at_rest_drawn_and_boxed():
    w = _world()
    ag = w.agents()
    rows = np.isin(ag.ids, w.parked.ids)
    assert rows.sum() == len(w.parked) > 100
    assert (ag.kind[rows] == VEHICLE).all() and (ag.speed[rows] == 0).all()
    assert len(np.unique(ag.ids)) == len(ag.ids), "ids are unique among all agents"
    cam = Camera(w.scene)
    boxed = set()
    for _ in range(120):
        f = cam.render(w.ego.x, w.ego.y, w.ego.heading, w.agents(), w.time_of_day_h)
        boxed |= {int(i) for i in f.box_ids if PARKED_ID_BASE <= i < PARKED_ID_BASE + len(w.geometry.parking)}
        w.step(0.4, 0.0, 0.0)
    assert len(boxed) >= 3
    assert np.isin(list(boxed), w.parked.ids).all()


def test_hitting_a_parked_car_is_a_vehicle_collision_and_recovery_keeps_it():
    w = _world()
    k = int(np.argmin(np.hypot(*(w.parked.xy - w.ego.xy).T)))
    pid, n = int(w.parked.ids[k]), len(w.parked)
    # the ego 6 m (centre to centre) behind the parked car, in the strip, driving into it
    h = w.parked.heading[k]
    w.ego.x, w.ego.y = w.parked.xy[k] - 6.0 * np.array([np.cos(h), np.sin(h)])
    w.ego.heading, w.ego.speed = float(h), 4.0
    events = [w.step(0.5, 0.0, 0.0) for _ in range(12)]
    hit = [e for e in events if e.collision != "none"]
    assert hit and hit[0].collision == "vehicle" and hit[0].new_collision
    assert set(hit[0].collided_ids) <= set(w.parked.ids.tolist()) and any(pid in e.collided_ids for e in hit)
    assert w.contact() == "vehicle"
    w.clear_collision()
    assert w.contact() == "none" and len(w.parked) == n and pid in w.parked.ids
    assert not w.step(0.0, 0.0, 1.0).offroad


def test_traffic_and_expert_ignore_parked_cars():
    """Parked cars are outside every corridor: the same episode with and without them drives the
    expert and the traffic identically (nothing brakes for them, nothing hits them)."""
    runs = []
    for fraction in (0.0, 1.0):
        w = _world(fraction)
        ex = Expert()
        ex.reset(w, 1)
        poses = []
        for _ in range(360):
            ev = w.step(*ex.command(w))
            assert ev.collision == "none"
            poses.append((ev.x, ev.y, ev.speed, len(w.traffic), float(w.traffic.xy.sum())))
        runs.append(np.array(poses))
    assert np.array_equal(runs[0], runs[1])
    assert runs[1][:, 2].max() > 3.0, "the expert drives"


def test_dense_town_is_deterministic_and_crowded():
    a, b = _world(), _world()
    for _ in range(60):
        a.step(0.3, 0.0, 0.0)
        b.step(0.3, 0.0, 0.0)
    x, y = a.agents(), b.agents()
    assert np.array_equal(x.ids, y.ids) and np.array_equal(x.xy, y.xy)
    cfg = WorldConfig(scene="urban")
    assert cfg.n_pedestrians >= 80 and cfg.parked_fraction > 0.5
    # a share of the pedestrians start near a crossing's corner
    w = World(replace(cfg, corner_pedestrian_share=1.0), parse_location("urban", 50_001))
    w.reset(seed=2)
    landings = np.array([e for cw in w.geometry.crosswalks for e in cw.ends])
    d = np.hypot(*(w.pedestrians.xy[:, None] - landings[None]).transpose(2, 0, 1)).min(1)
    assert np.median(d) < 12.0

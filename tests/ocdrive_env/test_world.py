"""The world: scene generation, locations, traffic, pedestrians, events, determinism."""

import numpy as np
import pytest

from ocdrive_env.config import WorldConfig
from ocdrive_env.errors import OCDriveError
from ocdrive_env.locations import TEST_SEED_BASE, TRAIN_SEEDS, parse_location, held_out_locations
from ocdrive_env.world.geometry import boxes_overlap, points_in_convex
from ocdrive_env.world.highway import generate_highway
from ocdrive_env.world.pedestrians import CROSS, CROSS_MID
from ocdrive_env.world.scene import box_corners
from ocdrive_env.world.sim import World
from ocdrive_env.world.town import generate_town


def _segments_cross(p1, p2, q1, q2):
    """Proper crossings between two sets of segments ([N,2] each)."""
    def orient(a, b, c):
        return np.sign((b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (c[..., 0] - a[..., 0]))
    A, B = p1[:, None], p2[:, None]
    C, D = q1[None], q2[None]
    return ((orient(A, B, C) * orient(A, B, D) < 0) & (orient(C, D, A) * orient(C, D, B) < 0))


@pytest.mark.parametrize("seed", list(range(0, 40, 4)) + [TEST_SEED_BASE["urban"] + k for k in range(6)])
def test_town_lanes_do_not_cross_outside_intersections_and_buildings_stay_off_roads(seed):
    town = generate_town(seed)
    assert len(town.nodes) >= 9
    degrees = {len(a) for a in town.arms}
    assert {3, 4} <= degrees, "a town has both T and 4-way intersections"
    roads = [li.index for li in town.lane_info if li.kind == "road"]
    segs = []
    for r in roads:
        p = town.lanes.polyline(r)
        segs.append((p[:-1], p[1:]))
    a = np.concatenate([s[0] for s in segs])
    b = np.concatenate([s[1] for s in segs])
    assert not _segments_cross(a, b, a, b).any(), "road lanes cross each other between intersections"
    # parallel lanes keep at least a lane width apart
    mids = (a + b) / 2
    owner = np.concatenate([np.full(len(s[0]), i) for i, s in enumerate(segs)])
    d = np.linalg.norm(mids[:, None] - mids[None], axis=-1)
    d[owner[:, None] == owner[None]] = np.inf
    assert d.min() > town.layout.lane_width_m * 0.9
    # buildings never touch asphalt or sidewalks
    fps = town.scene.building_footprints
    assert len(fps) > 20
    ground = np.array([p for p in town.scene.roads + town.scene.sidewalks if len(p) == 4])
    for fp in fps:
        assert not boxes_overlap(fp, ground).any()
    # every connector joins a lane ending at its node to one starting there
    for li in town.lane_info:
        if li.kind == "connector":
            (nxt,) = li.successors
            assert town.lane_info[nxt].start_node == li.node
            assert np.linalg.norm(town.lanes.polyline(li.index)[-1] - town.lanes.polyline(nxt)[0]) < 1e-6


def test_town_has_major_and_minor_roads_with_right_of_way():
    town = generate_town(7)
    lanes_per_dir = {len([li for li in town.lane_info if li.kind == "road" and li.key[:2] == k])
                     for k in {li.key[:2] for li in town.lane_info if li.kind == "road"}}
    assert lanes_per_dir == {1, 2}
    prios = {li.priority for li in town.lane_info if li.kind == "connector"}
    assert len(prios) >= 3
    # left turns conflict with the oncoming straight movement at 4-way nodes
    some_conflict = any(town.conflicts[li.index] for li in town.lane_info if li.turn == "left")
    assert some_conflict
    assert len(town.crosswalks) > 20 and len(town.scene.crosswalk_stripes) > 100


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 17, TEST_SEED_BASE["highway"], TEST_SEED_BASE["highway"] + 1])
def test_highway_circuit_is_long_gentle_and_has_two_to_four_lanes(seed):
    hw = generate_highway(seed)
    assert 2 <= hw.n_lanes <= 4
    assert hw.length_m > 2000.0
    assert all(hw.lanes.closed), "a circuit: a drive never runs out of road"
    assert all(li.successors == [li.index] for li in hw.lane_info)
    c = hw.centre
    d1 = np.roll(c, -1, 0) - np.roll(c, 1, 0)
    d2 = np.roll(c, -1, 0) - 2 * c + np.roll(c, 1, 0)
    step = np.linalg.norm(d1, axis=1) / 2
    curvature = np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]) / (np.linalg.norm(d1, axis=1) ** 3) * 2
    assert 1 / curvature.max() > 100.0, "curves are gentle (radius > 100 m)"
    assert step.std() < 0.05
    # offset lanes do not fold over themselves: outermost lane keeps the point order
    lane = hw.lanes.polyline(hw.n_lanes - 1)
    seg = np.diff(lane, axis=0)
    assert (np.einsum("ij,ij->i", seg[:-1], seg[1:]) > 0).all()
    fps = hw.scene.building_footprints
    assert len(fps) > 0
    lanes_xy = hw.lanes.points
    for fp in fps[len(hw.barriers):]:
        inside = points_in_convex(lanes_xy, fp[None])
        assert not inside.any()


def test_locations_held_out_are_disjoint_from_training_and_bad_names_are_rejected():
    names = held_out_locations()
    assert names == [f"urban/test-{k}" for k in range(6)] + ["highway/test-0", "highway/test-1"]
    seeds = {parse_location(n.split("/")[0], n).seed for n in names}
    assert len(seeds) == 8 and not seeds & set(TRAIN_SEEDS)
    assert parse_location("urban", "test-3").name == "urban/test-3"
    assert parse_location("urban", 123456).kind == "fresh"
    assert parse_location("urban", 12).kind == "train"
    for bad in ("test-6", "highway/test-0", "nowhere", -1, 3.5):
        with pytest.raises(OCDriveError, match="location"):
            parse_location("urban", bad)
    with pytest.raises(OCDriveError, match="test-0 .. test-1"):
        parse_location("highway", "test-2")


def test_bad_config_values_name_the_value():
    with pytest.raises(OCDriveError, match="scene='city'"):
        WorldConfig(scene="city")
    with pytest.raises(OCDriveError, match="n_vehicles=-3"):
        WorldConfig(n_vehicles=-3)
    with pytest.raises(OCDriveError, match="speed_limit_kmh=0"):
        WorldConfig(speed_limit_kmh=0)
    with pytest.raises(OCDriveError, match="time_of_day_h=22"):
        WorldConfig(time_of_day_h=22)
    assert isinstance(OCDriveError("x"), ValueError)


def _world(scene="urban", location="test-0", seed=0, **kw):
    w = World(WorldConfig(scene=scene, **kw), parse_location(scene, location))
    w.reset(seed=seed)
    return w


def test_same_seed_same_world_bit_for_bit():
    for scene in ("urban", "highway"):
        a, b = _world(scene, seed=5), _world(scene, seed=5)
        for t in range(240):
            cmd = (0.6, 0.2 * np.sin(t / 20), 0.0)
            ea, eb = a.step(*cmd), b.step(*cmd)
            assert ea == eb
        A, B = a.agents(), b.agents()
        for f in ("ids", "xy", "heading", "speed", "color"):
            np.testing.assert_array_equal(getattr(A, f), getattr(B, f))
        assert a.time_of_day_h == b.time_of_day_h
        c = _world(scene, seed=6)
        assert not np.array_equal(c.agents().xy, A.xy) or c.time_of_day_h != a.time_of_day_h


def test_default_density_and_speed_limit():
    w = _world("urban")
    assert len(w.traffic) >= 20 and len(w.pedestrians) >= 20
    h = _world("highway")
    assert len(h.traffic) >= 20
    w2 = _world("urban", speed_limit_kmh=30.0)
    for _ in range(120):
        w2.step(0, 0, 1)
    assert w2.traffic.v.max() <= 30 / 3.6 + 1e-6
    for _ in range(120):
        w.step(0, 0, 1)
    assert w.traffic.v.max() <= 20 / 3.6 + 1e-6


@pytest.mark.slow
@pytest.mark.parametrize("scene,seed", [("urban", 1), ("urban", 2), ("highway", 1)])
def test_ten_minutes_of_traffic_without_collisions_among_traffic(scene, seed):
    w = _world(scene, location=seed, seed=seed)
    if scene == "urban":
        w.ego.x, w.ego.y = 1e4, 1e4      # park the ego far away: traffic only
    crossings = 0
    for t in range(12 * 600):
        w.step(0.0, 0.0, 1.0) if scene == "urban" else w.step(0.35, 0.0, 0.0)
        assert w.traffic_collisions() == 0, f"traffic vehicles collided at frame {t}"
        if scene == "highway" and t % 12 == 0:
            # keep the ego in its lane so that traffic stays around it
            lane, s, lat, h = w.nearest_lane()
            xy, hh = w.lanes.pose(np.array([lane]), np.array([s]))
            w.ego.x, w.ego.y, w.ego.heading = float(xy[0, 0]), float(xy[0, 1]), float(hh[0])
        if w.pedestrians is not None:
            crossings += int(w.pedestrians.crossing_mask().sum())
    assert w.traffic.v.mean() > 1.0, "traffic keeps moving"
    assert len(w.traffic) >= 20
    if scene == "urban":
        assert crossings > 0


def test_pedestrians_cross_and_vehicles_stop_for_them():
    w = _world("urban", location=3, seed=3)
    w.ego.x, w.ego.y = 1e4, 1e4
    stopped_for_ped = 0
    crossed = set()
    for t in range(12 * 180):
        w.step(0, 0, 1)
        p, tr = w.pedestrians, w.traffic
        on_road = p.crossing_mask()
        crossed |= set(p.ids[p.state == CROSS].tolist())
        crossed |= set(p.ids[p.state == CROSS_MID].tolist())
        if on_road.any() and len(tr):
            # a vehicle standing still with a crossing pedestrian just ahead of it
            for xy in p.xy[on_road]:
                d = xy - tr.xy
                lon = d[:, 0] * np.cos(tr.heading) + d[:, 1] * np.sin(tr.heading)
                lat = -d[:, 0] * np.sin(tr.heading) + d[:, 1] * np.cos(tr.heading)
                stopped_for_ped += int(np.any((tr.v < 0.2) & (lon > 0) & (lon < 12) & (np.abs(lat) < 4)))
        # no traffic vehicle ever runs into a pedestrian
        bp = box_corners(p.xy, p.heading, np.full(len(p), 0.45), np.full(len(p), 0.55))
        bt = box_corners(tr.xy, tr.heading, tr.length, tr.width)
        for k in np.nonzero(on_road)[0]:
            assert not boxes_overlap(bp[k], bt).any()
    assert len(crossed) >= 5
    assert stopped_for_ped > 0


def _drive_into(w, target_xy, frames=240):
    """Steer the ego straight at a point at a steady 4 m/s; returns the events."""
    events = []
    for _ in range(frames):
        d = np.asarray(target_xy) - w.ego.xy
        err = (np.arctan2(d[1], d[0]) - w.ego.heading + np.pi) % (2 * np.pi) - np.pi
        thr = 0.5 if w.ego.speed < 4 else 0.0
        events.append(w.step(thr, float(np.clip(-2 * err, -1, 1)), 0.0))
        if events[-1].collision != "none":
            break
    return events


def test_collisions_with_each_kind_of_object_are_reported_and_can_be_cleared():
    w = _world("urban", location="test-1", seed=0, n_pedestrians=0)
    v = w.traffic
    k = int(np.argmin(np.hypot(*(v.xy - w.ego.xy).T)))
    target = int(v.ids[k])
    ev = _drive_into(w, v.xy[k], frames=600)
    hit = [e for e in ev if e.collision != "none"]
    assert hit and hit[0].collision == "vehicle" and hit[0].new_collision
    w.clear_collision()
    assert target not in set(hit[0].collided_ids) or target not in w.traffic.ids.tolist()
    assert w.step(0, 0, 1).collision == "none"

    w = _world("urban", location="test-1", seed=0, n_vehicles=0, parked_fraction=0.0)   # nothing parked in the way
    p = w.pedestrians
    k = int(np.argmin(np.hypot(*(p.xy - w.ego.xy).T)))
    p.plan[k] = []
    p.speed[k] = 0.0
    ev = _drive_into(w, p.xy[k].copy(), frames=600)
    assert ev[-1].collision == "pedestrian"

    w = _world("urban", location="test-1", seed=0, n_vehicles=0, n_pedestrians=0, parked_fraction=0.0)
    fp = w.scene.building_footprints
    k = int(np.argmin(np.hypot(*(fp.mean(1) - w.ego.xy).T)))
    ev = _drive_into(w, fp[k].mean(0), frames=900)
    assert ev[-1].collision == "static"
    assert any(e.offroad for e in ev)
    w.clear_collision()
    e = w.step(0, 0, 1)
    assert e.collision == "none" and not e.offroad

    h = _world("highway", location="test-0", seed=0, n_vehicles=0)
    bar = h.geometry.barriers
    k = int(np.argmin(np.hypot(*(bar.mean(1) - h.ego.xy).T)))
    ev = _drive_into(h, bar[(k + 3) % len(bar)].mean(0), frames=900)
    assert ev[-1].collision == "static"


def test_progress_counts_metres_along_the_road():
    w = _world("highway", location="test-1", seed=0, n_vehicles=0)
    total = 0.0
    x0 = w.ego.xy
    for _ in range(120):
        lane, s, lat, h = w.nearest_lane()
        err = (h - w.ego.heading + np.pi) % (2 * np.pi) - np.pi
        e = w.step(0.4, float(np.clip(-3 * err + 0.3 * lat, -1, 1)), 0.0)
        total += e.progress_m
        assert not e.offroad
    straight = np.linalg.norm(w.ego.xy - x0)
    assert total == pytest.approx(straight, rel=0.02)
    assert total > 30

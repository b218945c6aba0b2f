"""Tests of the software front camera (``ocdrive_env.sensors.camera``) on small synthetic scenes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ocdrive_env.sensors.camera import Camera, CameraConfig, CameraFrame
from experiments.bench_render import make_demo_agents, make_demo_scene
from ocdrive_env.world.scene import PEDESTRIAN, VEHICLE, AgentArrays, StaticScene

H, W = 96, 160


def rect(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], np.float64)


def road_scene(buildings: list[tuple[float, float, float, float, float]] = ()) -> StaticScene:
    """A straight road along +x (y in [-7, 7]) with markings and sidewalks; optional buildings
    given as (x0, y0, x1, y1, height)."""
    fps = np.array([rect(*b[:4]) for b in buildings]).reshape(-1, 4, 2)
    return StaticScene(
        bounds=(-100.0, -30.0, 300.0, 30.0),
        roads=[rect(-100, -7, 300, 7)],
        sidewalks=[rect(-100, 7, 300, 10), rect(-100, -10, 300, -7)],
        markings_white=[rect(x, -3.57, x + 3, -3.43) for x in range(-100, 300, 9)],
        markings_yellow=[rect(-100, -0.1, 300, 0.1)],
        crosswalk_stripes=[rect(40, y - 0.25, 43, y + 0.25) for y in np.arange(-6, 6.1, 1.0)],
        building_footprints=fps,
        building_heights=np.array([b[4] for b in buildings], np.float64),
        building_colors=np.full((len(buildings), 3), 170, np.uint8),
    )


def agents(rows: list[dict]) -> AgentArrays:
    """Agents from dicts with x, y and optional kind, heading, length, width, height, id."""
    def col(key: str, default: float) -> np.ndarray:
        return np.array([r.get(key, default) for r in rows], np.float64)

    kind = np.array([r.get("kind", VEHICLE) for r in rows], np.int64)
    is_ped = kind == PEDESTRIAN
    return AgentArrays(
        ids=np.array([r.get("id", i + 1) for i, r in enumerate(rows)], np.int64),
        kind=kind,
        xy=np.array([[r["x"], r["y"]] for r in rows], np.float64).reshape(-1, 2),
        heading=col("heading", 0.0),
        length=np.where(is_ped, col("length", 0.4), col("length", 4.5)),
        width=np.where(is_ped, col("width", 0.5), col("width", 1.8)),
        height=np.where(is_ped, col("height", 1.75), col("height", 1.5)),
        color=np.array([r.get("color", (200, 30, 30)) for r in rows], np.uint8).reshape(-1, 3),
        speed=np.zeros(len(rows)),
    )


def boxes_inside(fr: CameraFrame) -> None:
    b = fr.boxes
    assert b.dtype == np.float32 and b.shape[1] == 4
    assert np.all(b[:, 0] >= 0) and np.all(b[:, 1] >= 0)
    assert np.all(b[:, 2] <= W) and np.all(b[:, 3] <= H)
    assert np.all(b[:, 2] > b[:, 0]) and np.all(b[:, 3] > b[:, 1])
    assert len(fr.box_ids) == len(fr.box_class) == len(fr.visible_fraction) == len(b)


@pytest.fixture(scope="module")
def cam() -> Camera:
    return Camera(road_scene())


def test_frame_types_and_shapes(cam: Camera) -> None:
    fr = cam.render(0.0, -1.75, 0.0, agents([{"x": 20, "y": -1.75}]), 12.0)
    assert fr.image.shape == (H, W, 3) and fr.image.dtype == np.uint8
    assert fr.instance.shape == (H, W) and fr.instance.dtype == np.int32
    assert fr.box_ids.dtype == np.int64 and fr.box_class.dtype == np.int64
    assert fr.visible_fraction.dtype == np.float32
    # sky on top, bluish and brighter than the road below the horizon
    top, bottom = fr.image[:10].reshape(-1, 3).mean(0), fr.image[-10:].reshape(-1, 3).mean(0)
    assert top[2] > top[0] and top.mean() > bottom.mean()
    K = cam.intrinsics
    assert K.shape == (3, 3) and K[0, 2] == W / 2 and K[1, 2] == H / 2
    assert K[0, 0] == pytest.approx((W / 2) / math.tan(math.radians(30)))


def test_world_to_camera_and_project(cam: Camera) -> None:
    T = cam.world_to_camera(10.0, 5.0, math.pi / 2)          # facing north
    assert T.shape == (4, 4)
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3))
    ahead = np.array([10.0, 5.0 + 0.5 + 20.0, 1.4])          # 20 m ahead at camera height
    uv, depth = cam.project(ahead[None], (10.0, 5.0, math.pi / 2))
    assert depth[0] == pytest.approx(20.0)
    assert uv[0] == pytest.approx([W / 2, H / 2])
    right = np.array([[10.0 + 3.0, 5.5 + 20.0, 1.4]])          # east = right when facing north
    uv_r, _ = cam.project(right, (10.0, 5.0, math.pi / 2))
    assert uv_r[0, 0] > W / 2
    below = np.array([[10.0, 25.5, 0.0]])                      # on the ground: below the centre
    assert cam.project(below, (10.0, 5.0, math.pi / 2))[0][0, 1] > H / 2
    behind = np.array([[10.0, 0.0, 1.0]])
    uv_b, d_b = cam.project(behind, (10.0, 5.0, math.pi / 2))
    assert d_b[0] < 0 and np.isnan(uv_b).all()


def test_boxes_inside_image_many_poses() -> None:
    scene = make_demo_scene()
    c = Camera(scene)
    ag = make_demo_agents(40, x_min=3.0)
    n_boxes = 0
    for x, y, h in [(0, -1.75, 0.0), (20, -5.0, 0.3), (40, 1.75, -0.4), (10, -1.75, 1.2),
                    (60, 0.0, math.pi / 2), (30, -1.75, math.pi)]:
        fr = c.render(x, y, h, ag, 10.0)
        boxes_inside(fr)
        n_boxes += len(fr.boxes)
        # every box is the tight box of its id's pixels in the instance buffer
        for b, i in zip(fr.boxes.astype(int), fr.box_ids):
            rr, cc = np.nonzero(fr.instance == i)
            assert (cc.min(), rr.min(), cc.max() + 1, rr.max() + 1) == tuple(b)
        assert np.all(np.diff(fr.box_distance) >= 0)   # nearest first
        assert np.all((fr.visible_fraction > 0) & (fr.visible_fraction <= 1))
    assert n_boxes > 10


@pytest.mark.parametrize("x,y,heading", [(15.0, -1.75, 0.0), (25.0, 1.75, math.pi),
                                         (12.0, -5.25, 0.2), (40.0, 2.0, 1.0)])
def test_unoccluded_vehicle_box_matches_projection(cam: Camera, x: float, y: float,
                                                   heading: float) -> None:
    ag = agents([{"x": x, "y": y, "heading": heading, "id": 7}])
    fr = cam.render(0.0, -1.75, 0.0, ag, 12.0)
    assert list(fr.box_ids) == [7]
    assert fr.visible_fraction[0] == pytest.approx(1.0)
    proj = cam.project_box(0.0, -1.75, 0.0, ag, 0)
    assert proj is not None
    assert np.abs(fr.boxes[0] - proj).max() <= 2.0, (fr.boxes[0], proj)


def test_object_hidden_behind_building_gets_no_box() -> None:
    # a wide, tall building across the view 30..40 m ahead; a car behind it at 50 m
    scene = road_scene([(30.0, -20.0, 40.0, 20.0, 15.0)])
    c = Camera(scene)
    hidden = agents([{"x": 50, "y": -1.75, "id": 3}])
    fr = c.render(0.0, -1.75, 0.0, hidden, 12.0)
    assert len(fr.boxes) == 0 and not np.any(fr.instance == 3)
    empty = c.render(0.0, -1.75, 0.0, AgentArrays.empty(), 12.0)
    assert np.array_equal(fr.image, empty.image)
    # the same car in front of the building is seen
    fr2 = c.render(0.0, -1.75, 0.0, agents([{"x": 20, "y": -1.75, "id": 3}]), 12.0)
    assert list(fr2.box_ids) == [3]


def test_partial_occlusion_by_nearer_vehicle(cam: Camera) -> None:
    ag = agents([{"x": 12, "y": -1.75, "id": 1}, {"x": 22, "y": -1.0, "id": 2, "height": 2.0}])
    fr = cam.render(0.0, -1.75, 0.0, ag, 12.0)
    boxes_inside(fr)
    assert list(fr.box_ids) == [1, 2]                  # nearest first
    vf = dict(zip(fr.box_ids.tolist(), fr.visible_fraction.tolist()))
    assert vf[1] == pytest.approx(1.0)
    assert 0.15 <= vf[2] < 0.9
    # the near car is painted over the far one where they overlap
    alone = cam.render(0.0, -1.75, 0.0, agents([{"x": 12, "y": -1.75, "id": 1}]), 12.0)
    assert np.array_equal(fr.instance == 1, alone.instance == 1)


def test_objects_behind_or_beside_camera_leave_no_trace(cam: Camera) -> None:
    base = cam.render(0.0, -1.75, 0.0, AgentArrays.empty(), 12.0)
    out_of_view = agents([
        {"x": -10, "y": -1.75, "id": 1},                 # behind
        {"x": -3, "y": 1.75, "id": 2, "length": 12.0, "height": 3.5},  # behind, beside
        {"x": 2, "y": 25.0, "id": 3},                     # far to the left, outside the fov
        {"x": 5, "y": -30.0, "id": 4, "kind": PEDESTRIAN},  # far to the right
        {"x": 400, "y": -1.75, "id": 5},                  # beyond far_m
    ])
    fr = cam.render(0.0, -1.75, 0.0, out_of_view, 12.0)
    assert len(fr.boxes) == 0
    assert np.array_equal(fr.image, base.image)
    assert not fr.instance.any()


def test_pedestrian_and_vehicle_classes(cam: Camera) -> None:
    ag = agents([{"x": 18, "y": -1.75, "id": 10},
                 {"x": 14, "y": -8.5, "id": 11, "kind": PEDESTRIAN, "heading": 1.5,
                  "color": (40, 90, 170)}])
    fr = cam.render(0.0, -1.75, 0.0, ag, 12.0)
    boxes_inside(fr)
    cls = dict(zip(fr.box_ids.tolist(), fr.box_class.tolist()))
    assert cls == {10: VEHICLE, 11: PEDESTRIAN}
    b = dict(zip(fr.box_ids.tolist(), fr.boxes.tolist()))
    ped = b[11]
    assert ped[3] - ped[1] > 1.8 * (ped[2] - ped[0])   # upright figure: taller than wide
    assert ped[0] > W / 2                              # on the right sidewalk


def test_time_of_day_changes_image_only(cam: Camera) -> None:
    ag = agents([{"x": 18, "y": -1.75}])
    day = cam.render(0.0, -1.75, 0.0, ag, 8.0)
    eve = cam.render(0.0, -1.75, 0.0, ag, 18.5)
    assert not np.array_equal(day.image, eve.image)
    assert np.abs(day.image.astype(int) - eve.image.astype(int)).mean() > 5
    assert eve.image.mean() < cam.render(0.0, -1.75, 0.0, ag, 13.0).image.mean()
    assert np.array_equal(day.instance, eve.instance)
    assert np.array_equal(day.boxes, eve.boxes)


def test_deterministic_and_history_free() -> None:
    scene = make_demo_scene()
    ag = make_demo_agents(30)
    c1 = Camera(scene)
    a = c1.render(5.0, -1.75, 0.05, ag, 17.0)
    b = c1.render(5.0, -1.75, 0.05, ag, 17.0)
    assert np.array_equal(a.image, b.image) and np.array_equal(a.instance, b.instance)
    assert np.array_equal(a.boxes, b.boxes)
    # after driving elsewhere (ground texture windows moved) and changing the time, same frame
    for x in np.arange(5.0, 200.0, 7.0):
        c1.render(float(x), -1.75, 0.05, ag, 9.0)
    c = c1.render(5.0, -1.75, 0.05, ag, 17.0)
    d = Camera(scene).render(5.0, -1.75, 0.05, ag, 17.0)
    for other in (c, d):
        assert np.array_equal(a.image, other.image)
        assert np.array_equal(a.instance, other.instance)
        assert np.array_equal(a.box_ids, other.box_ids)


@pytest.mark.parametrize("x,y,length,height,seen", [
    (3.5, 1.75, 10.0, 3.2, True),     # truck in the left lane from 2 m behind to 8 m ahead
    (3.5, -5.25, 10.0, 1.5, True),    # long car in the right lane
    (0.2, -3.0, 5.0, 1.5, True),      # car right beside the windshield (0.35 m away)
    (1.0, 1.75, 5.0, 1.5, False),     # beside, but outside the field of view
])
def test_vehicle_straddling_near_plane(cam: Camera, x: float, y: float, length: float,
                                       height: float, seen: bool) -> None:
    """A vehicle beside the windshield, partly behind the camera plane: clipped, no artefacts."""
    ag = agents([{"x": x, "y": y, "id": 9, "length": length, "height": height}])
    fr = cam.render(0.0, -1.75, 0.0, ag, 12.0)
    boxes_inside(fr)
    mask = fr.instance == 9
    assert mask.any() == seen
    if y > -1.75:     # on the left: its pixels stay on the left side of the image
        assert not mask[:, W // 2:].any()
    else:
        assert not mask[:, :W // 2].any()
    if seen:
        assert list(fr.box_ids) == [9]
        assert fr.boxes[0, 0] == 0 or fr.boxes[0, 2] == W     # cut by the image border
        assert fr.boxes[0, 3] > H / 2                          # reaches below the horizon
        proj = cam.project_box(0.0, -1.75, 0.0, ag, 0)
        assert proj is not None and np.all(proj >= 0) and proj[2] <= W and proj[3] <= H
        # the 3-D box contains the drawn (narrower, detailed) shape
        assert np.all(fr.boxes[0, :2] >= proj[:2] - 1) and np.all(fr.boxes[0, 2:] <= proj[2:] + 1)
    else:
        assert len(fr.boxes) == 0
        base = cam.render(0.0, -1.75, 0.0, AgentArrays.empty(), 12.0)
        assert np.array_equal(fr.image, base.image)


def test_building_straddling_near_plane_is_clipped() -> None:
    # a long building starting behind the ego, right beside the road
    c = Camera(road_scene([(-30.0, -20.0, 60.0, -10.5, 12.0)]))
    fr = c.render(0.0, -7.0, 0.0, AgentArrays.empty(), 12.0)
    left_half = fr.image[:, : W // 2 - 5].astype(int)
    # the building is on the right; the left half equals the scene without it
    ref = Camera(road_scene()).render(0.0, -7.0, 0.0, AgentArrays.empty(), 12.0)
    assert np.array_equal(left_half, ref.image[:, : W // 2 - 5].astype(int))
    assert not np.array_equal(fr.image, ref.image)


def test_min_box_and_visible_fraction_thresholds() -> None:
    far_ped = agents([{"x": 120, "y": -8.5, "kind": PEDESTRIAN, "id": 4}])
    c = Camera(road_scene())
    fr = c.render(0.0, -1.75, 0.0, far_ped, 12.0)
    assert np.any(fr.instance == 4)        # drawn ...
    assert len(fr.boxes) == 0              # ... but too small for a box (< 4 px wide)
    loose = Camera(road_scene(), CameraConfig(min_box_px=1))
    assert list(loose.render(0.0, -1.75, 0.0, far_ped, 12.0).box_ids) == [4]


def test_large_scene_texture_memory_is_bounded() -> None:
    big = StaticScene(bounds=(-800.0, -500.0, 800.0, 500.0),
                      roads=[rect(-800, -7, 800, 7)], markings_yellow=[rect(-800, -0.1, 800, 0.1)])
    c = Camera(big)
    for x in (-700.0, 0.0, 700.0):
        fr = c.render(x, -1.75, 0.0, AgentArrays.empty(), 12.0)
        assert fr.image.shape == (H, W, 3)
    total = sum(lv.tex.nbytes for lv in c._ground.levels if lv.tex is not None)
    assert total <= 16 * 2 ** 20


def test_other_image_sizes_and_pitch() -> None:
    cfg = CameraConfig(height_px=64, width_px=64, fov_deg=90.0, pitch_deg=10.0)
    c = Camera(road_scene(), cfg)
    fr = c.render(0.0, -1.75, 0.0, agents([{"x": 10, "y": -1.75}]), 12.0)
    assert fr.image.shape == (64, 64, 3) and len(fr.boxes) == 1
    assert np.all(fr.boxes[:, 2:] <= 64)


@pytest.mark.parametrize("kwargs,bad", [
    ({"height_px": 4}, "4"), ({"width_px": 4096}, "4096"), ({"fov_deg": 5.0}, "5.0"),
    ({"fov_deg": 175.0}, "175.0"), ({"near_m": 0.0}, "0.0"), ({"near_m": 200.0}, "200.0"),
    ({"min_visible_fraction": 1.5}, "1.5"), ({"mount_height_m": -1.0}, "-1.0"),
    ({"min_box_px": 0}, "0"), ({"far_m": float("nan")}, "nan"),
])
def test_config_validation(kwargs: dict, bad: str) -> None:
    with pytest.raises(ValueError) as e:
        CameraConfig(**kwargs)
    msg = str(e.value)
    assert bad in msg and list(kwargs)[0] in msg and "accepted" in msg


def test_bad_agent_ids_rejected(cam: Camera) -> None:
    with pytest.raises(ValueError):
        cam.render(0.0, 0.0, 0.0, agents([{"x": 10, "y": 0, "id": 0}]), 12.0)


def _ray_cast_instance(c: Camera, pose: tuple[float, float, float], scene: StaticScene,
                       ag: AgentArrays) -> np.ndarray:
    """Brute-force reference: for every pixel centre, the nearest box hit by its ray (slabs)."""
    T = c.world_to_camera(*pose)
    R, t = T[:3, :3], T[:3, 3]
    origin = -R.T @ t
    uu, vv = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    rays = np.stack([(uu - W / 2) / c.intrinsics[0, 0], (vv - H / 2) / c.intrinsics[1, 1],
                     np.ones_like(uu)], -1).reshape(-1, 3) @ R      # camera depth = ray param
    quads = np.concatenate([scene.building_footprints, ag.corners()])
    tops = np.concatenate([scene.building_heights, ag.height])
    ids = np.concatenate([np.zeros(len(scene.building_heights), np.int64), ag.ids])
    best = np.full(len(rays), np.inf)
    who = np.zeros(len(rays), np.int64)
    for q, top, i in zip(quads, tops, ids):
        ex, ey = q[1] - q[2], q[0] - q[1]          # rectangle axes (works for both orders)
        lx, ly = np.linalg.norm(ex), np.linalg.norm(ey)
        ex, ey = ex / lx, ey / ly
        ctr = q.mean(0)
        tmin, tmax = np.zeros(len(rays)), np.full(len(rays), np.inf)
        for o, d, lo, hi in (((origin[:2] - ctr) @ ex, rays[:, :2] @ ex, -lx / 2, lx / 2),
                             ((origin[:2] - ctr) @ ey, rays[:, :2] @ ey, -ly / 2, ly / 2),
                             (origin[2], rays[:, 2], 0.0, top)):
            with np.errstate(divide="ignore", invalid="ignore"):
                t1, t2 = (lo - o) / d, (hi - o) / d
            flat = np.abs(d) < 1e-12
            inside = lo <= o <= hi
            big = np.inf if inside else -np.inf            # a ray parallel to the slab
            tmin = np.maximum(tmin, np.where(flat, -big, np.minimum(t1, t2)))
            tmax = np.minimum(tmax, np.where(flat, big, np.maximum(t1, t2)))
        hit = (tmin <= tmax) & (tmin >= c.config.near_m) & (tmin < best)
        best[hit], who[hit] = tmin[hit], i
    return who.reshape(H, W)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_occlusion_matches_ray_casting_reference(seed: int) -> None:
    """The painter's order gives the same visible object per pixel as a ray caster (away from
    object edges, where the rasteriser's half-pixel rule differs)."""
    rng = np.random.default_rng(seed)
    # long buildings right behind the sidewalks: their centres are often nearer than the
    # pedestrians in front of their facades, so a plain distance sort would be wrong
    blds = []
    for side in (1, -1):
        x = -30.0
        while x < 130:
            length = rng.uniform(20, 60)
            y0, y1 = sorted((side * 10.5, side * rng.uniform(20, 30)))
            blds.append((x, y0, x + length, y1, rng.uniform(5, 20)))
            x += length + rng.uniform(2, 8)
    blds.append((70.0, -9.8, 76.0, -9.0, 3.0))     # a low wall on the sidewalk
    scene = road_scene(blds)
    # agents on a grid (no two footprints intersect), random headings, mixed kinds and sizes
    rows = []
    for k, (x, y) in enumerate([(x, y) for x in np.arange(8.0, 90.0, 7.0)
                                for y in (-5.25, -1.75, 1.75, 5.25, -8.3, 8.3)]):
        if rng.random() < 0.45:
            continue
        ped = abs(y) > 8 or rng.random() < 0.2
        rows.append({"x": x + rng.uniform(-1, 1), "y": y + rng.uniform(-0.3, 0.3),
                     "heading": rng.uniform(-0.4, 0.4) + (math.pi if y > 0 else 0.0),
                     "kind": PEDESTRIAN if ped else VEHICLE, "id": 100 + k,
                     "height": rng.uniform(1.5, 1.9) if ped else rng.choice([1.45, 1.6, 3.2]),
                     "length": 0.45 if ped else rng.uniform(4.0, 6.0)})
    ag = agents(rows)
    c = Camera(scene, CameraConfig(detail_px=float("inf")))    # plain boxes, like the reference
    pose = (0.0, rng.uniform(-6, 0), rng.uniform(-0.15, 0.15))
    got = c.render(*pose, ag, 12.0).instance
    ref = _ray_cast_instance(c, pose, scene, ag)

    def edges(a: np.ndarray) -> np.ndarray:
        pad = np.pad(a, 1, mode="edge")
        nb = [pad[1 + dy:1 + dy + H, 1 + dx:1 + dx + W] for dy in (-1, 0, 1) for dx in (-1, 0, 1)]
        return np.any([n != a for n in nb], axis=0)

    mismatch = got != ref
    assert mismatch.mean() < 0.05
    assert not (mismatch & ~edges(got) & ~edges(ref)).any()
    assert len(np.unique(ref)) > 8                  # the scene really has many visible agents

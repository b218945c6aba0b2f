"""Traffic lights seen by the camera: heads as agents, lit lamps legible over the approach,
colours, boxes of class 2 in both box streams, the top-down map, determinism."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import ocdrive_env  # noqa: F401
from ocdrive_env.config import WorldConfig
from ocdrive_env.locations import parse_location
from ocdrive_env.sensors.bodies import LIT_RGB
from ocdrive_env.sensors.camera import Camera
from ocdrive_env.sensors.detector import NoisyDetector
from ocdrive_env.sensors.detector_eval import evaluate
from ocdrive_env.sensors.legibility import APPROACH_M, _ego_pose, lamp_block_px, sweep_town
from ocdrive_env.sensors.topdown import TopDownMap
from ocdrive_env.world.geometry import boxes_overlap
from ocdrive_env.world.scene import KIND_NAMES, TRAFFIC_LIGHT, AgentArrays
from ocdrive_env.world.signal_heads import HEAD_ID_BASE, head_table, signal_bars
from ocdrive_env.world.signals import GREEN, LIGHT_NAMES, RED, YELLOW
from ocdrive_env.world.sim import World


def _world(location="test-0", lights="major", seed=0, **kw) -> World:
    w = World(WorldConfig(scene="urban", traffic_lights=lights, **kw), parse_location("urban", location))
    w.reset(seed=seed)
    return w


@pytest.fixture(scope="module")
def town() -> World:
    return _world()


def _heads_lit(world: World, state: int) -> AgentArrays:
    heads = head_table(world.signals).agents
    return AgentArrays(**{**heads.__dict__, "light": np.full(len(heads), state, np.int8)})


# ----------------------------------------------------------------------------- heads as agents
def test_heads_are_static_agents_with_their_signal_state(town: World) -> None:
    a = town.agents()
    tl = a.kind == TRAFFIC_LIGHT
    tab = head_table(town.signals)
    assert tl.sum() == len(tab.agents) == sum(len(s.heads_yaw) for s in town.signals.signals) > 0
    assert np.array_equal(a.ids[tl], HEAD_ID_BASE + np.arange(tl.sum()))
    assert a.ids[~tl].max() < HEAD_ID_BASE and a.ids.max() < 2 ** 31 and len(np.unique(a.ids)) == len(a)
    assert np.all(a.speed[tl] == 0) and np.all(a.light[~tl] == -1)
    for _ in range(30):                              # the state follows the signals, the rest stays
        town.step(0.0, 0.0, 1.0)
    b = town.agents()
    tl_b = b.kind == TRAFFIC_LIGHT
    assert np.array_equal(b.ids[tl_b], a.ids[tl]) and np.array_equal(b.xy[tl_b], a.xy[tl])
    assert np.array_equal(b.light[tl_b], town.signals.states(town.time_s)[tab.signal])
    assert KIND_NAMES[TRAFFIC_LIGHT] == "traffic_light"


def test_highway_and_no_lights_have_no_heads() -> None:
    hw = World(WorldConfig(scene="highway"), parse_location("highway", "test-0"))
    hw.reset(seed=0)
    assert not np.any(hw.agents().kind == TRAFFIC_LIGHT)
    assert not np.any(_world(lights="none").agents().kind == TRAFFIC_LIGHT)


@pytest.mark.parametrize("location,lights", [("test-0", "major"), ("train-2", "major"), (123456, "all")])
def test_poles_stand_off_the_asphalt_apart(location, lights) -> None:
    """Head footprints are disjoint from the drivable surface and from each other, so the
    painter's order stays exact against vehicles."""
    w = _world(location, lights)
    h = head_table(w.signals).agents
    fp = h.corners()
    drivable = np.array(w.geometry.drivable)
    for k in range(len(h)):
        assert not boxes_overlap(fp[k], drivable).any(), k
        others = np.delete(fp, k, axis=0)
        assert not boxes_overlap(fp[k], others).any(), k


# ----------------------------------------------------------------------------- legibility
@pytest.mark.parametrize("location,lights", [("test-0", "major"), ("train-1", "major"), (123456, "all")])
def test_lit_lamp_legible_over_the_whole_approach(location, lights) -> None:
    """The lit lamp of one of the governing signal's heads covers a 2 x 2 pixel block from 30 m
    before the stop line to the line, in every lane of every signalised approach, every state."""
    approaches = sweep_town(location, lights)
    assert len(approaches) >= 10
    blocks = np.stack([a.block for a in approaches])
    measured = blocks >= 0
    assert measured.mean() > 0.95 and measured[:, :, :APPROACH_M // 2].all()
    worst = blocks[measured].min()
    assert worst >= 2, [(a.signal, a.lane, a.block.min(0)) for a in approaches if a.block[a.block >= 0].min() < 2]


def test_lamp_block() -> None:
    m = np.zeros((8, 8), bool)
    assert lamp_block_px(m) == 0
    m[2:4, 3:6] = True
    assert lamp_block_px(m) == 2
    m[4, 3:6] = True
    assert lamp_block_px(m) == 3
    m[3, 4] = False
    assert lamp_block_px(m) == 1


# ----------------------------------------------------------------------------- colours
@pytest.mark.parametrize("hour", [8.0, 13.0, 19.0])
def test_lit_colour_matches_state_day_and_evening(town: World, hour: float) -> None:
    sig = town.signals.signals[0]
    tab = head_table(town.signals)
    near = int(tab.agents.ids[tab.signal == sig.index][0])
    cam = Camera(town.scene)
    pose = _ego_pose(town, sig.lanes[0], 15.0)
    rows = {}
    for state in (GREEN, YELLOW, RED):
        fr = cam.render(*pose, _heads_lit(town, state), hour)
        lamp = fr.lit_lamp == near
        assert lamp_block_px(lamp) >= 2, LIGHT_NAMES[state]
        assert np.all(fr.instance[lamp] == near)
        col = fr.image[lamp].astype(float).mean(0)
        assert np.abs(col - LIT_RGB[state]).max() < 12, (LIGHT_NAMES[state], col)   # emissive: as lit at noon
        rows[state] = np.nonzero(lamp)[0].mean()
    assert rows[RED] < rows[YELLOW] < rows[GREEN]            # red on top, green at the bottom
    dark = cam.render(*pose, head_table(town.signals).agents, hour)
    assert not dark.lit_lamp.any() and np.any(dark.instance == near)


def test_lamps_hidden_from_behind(town: World) -> None:
    """Seen from behind, a head shows its housing, not its lamps."""
    sig = town.signals.signals[0]
    tab = head_table(town.signals)
    near = int(tab.agents.ids[tab.signal == sig.index][0])
    i = int(np.nonzero(tab.agents.ids == near)[0][0])
    yaw = tab.agents.heading[i]
    back = tab.agents.xy[i] - 12.0 * np.array([np.cos(yaw), np.sin(yaw)])     # behind, facing it
    only = AgentArrays(**{k: v[i:i + 1] for k, v in _heads_lit(town, RED).__dict__.items()})
    fr = Camera(town.scene).render(back[0], back[1], yaw, only, 13.0)
    assert np.count_nonzero(fr.instance == near) > 20 and not fr.lit_lamp.any()


def test_head_box_is_the_housing_not_the_pole(town: World) -> None:
    sig = town.signals.signals[0]
    cam = Camera(town.scene)
    fr = cam.render(*_ego_pose(town, sig.lanes[0], 12.0), _heads_lit(town, GREEN), 13.0)
    tl = fr.box_class == TRAFFIC_LIGHT
    assert tl.any()
    b = fr.boxes[tl][0]
    # a 2.25 m housing on a pole of 2.5 m: the box stays well above the ground line
    assert (b[3] - b[1]) < 1.6 * (b[2] - b[0]) * 2.25 / 0.9 + 2
    bottom = int(np.floor(b[3]))
    col = slice(int(b[0]), int(np.ceil(b[2])))
    assert not np.any(fr.instance[bottom + 1:, col] == fr.box_ids[tl][0])
    assert np.any(fr.image[bottom + 2, col] != fr.image[bottom + 2, 0])       # the pole is drawn


# ----------------------------------------------------------------------------- both box streams
def test_traffic_lights_in_both_box_streams() -> None:
    seen = {}
    for boxes in ("gt", "noisy"):
        env = gym.make("OCDrive-Urban-v0", boxes=boxes, location="test-2", time_of_day_h=13.0)
        assert env.observation_space["box_class"].high.max() == len(KIND_NAMES) - 1 == TRAFFIC_LIGHT
        env.reset(seed=0)
        n_tl, n_gt = 0, 0
        for _ in range(36):
            obs, _, _, _, info = env.step(4)
            n_tl += int(np.sum((obs["box_class"] == TRAFFIC_LIGHT) & (obs["box_mask"] == 1)))
            n_gt += int(np.sum(info["gt_boxes"]["class"] == TRAFFIC_LIGHT))
        seen[boxes] = (n_tl, n_gt)
        env.close()
    assert seen["gt"][0] == seen["gt"][1] > 0
    assert 0 < seen["noisy"][0] < seen["noisy"][1]          # found, and missed sometimes


def test_noisy_detector_misses_and_jitters_small_heads(town: World) -> None:
    """Over an approach the detector finds traffic lights (class kept), misses small ones more
    often than large ones and jitters their boxes; evaluate() reports the class."""
    sig = town.signals.signals[0]
    cam = Camera(town.scene)
    heads = _heads_lit(town, RED)
    det = NoisyDetector(seed=3)
    gts, dets = [], []
    for _ in range(4):
        for d in range(APPROACH_M, -1, -1):
            fr = cam.render(*_ego_pose(town, sig.lanes[0], float(d)), heads, 13.0)
            gts.append({"boxes": fr.boxes, "box_class": fr.box_class, "box_ids": fr.box_ids,
                        "visible_fraction": fr.visible_fraction})
            dets.append(det.detect(fr.boxes, fr.box_ids, fr.box_class, fr.visible_fraction, fr.image.shape[:2]))
    r = evaluate(gts, dets)
    tl = r["by_class"]["traffic_light"]
    assert tl["n_gt"] > 50 and 0.2 < tl["recall"] < 0.95
    assert r["small"]["n_gt"] > 0 and r["small"]["recall"] < r["medium"]["recall"]
    assert all(np.all(d.box_class[d.source_id >= HEAD_ID_BASE] == TRAFFIC_LIGHT) for d in dets)
    moved = []                                   # each true positive against its own GT box
    for d, g in zip(dets, gts):
        for box, sid in zip(d.boxes[~d.is_duplicate], d.source_id[~d.is_duplicate]):
            if sid >= HEAD_ID_BASE:
                moved.append(np.abs(box - g["boxes"][g["box_ids"] == sid][0]).max())
    assert len(moved) > 10 and np.mean(np.array(moved) > 0.05) > 0.8      # jittered


# ----------------------------------------------------------------------------- map, determinism
def test_topdown_draws_stop_lines_in_their_state(town: World) -> None:
    m = TopDownMap(town.scene, px_per_m=3.0)
    segs, states = signal_bars(town)
    img = m.draw(town.agents(), town.ego_corners(), stop_lines=(segs, states))
    for seg, st in zip(segs[:6], states[:6]):
        c = m.to_px(seg.mean(0))
        assert tuple(img[c[1], c[0]]) == LIT_RGB[int(st)]
    tl = town.agents()
    k = int(np.nonzero(tl.kind == TRAFFIC_LIGHT)[0][0])
    c = m.to_px(tl.xy[k])
    assert tuple(img[c[1], c[0]]) == LIT_RGB[int(tl.light[k])]


def test_deterministic_frames_with_lights() -> None:
    frames = []
    for _ in range(2):
        w = _world("test-2", seed=0)
        cam = Camera(w.scene)
        out = []
        for _ in range(24):
            w.step(0.3, 0.0, 0.0)
            fr = cam.render(w.ego.x, w.ego.y, w.ego.heading, w.agents(), w.time_of_day_h)
            out.append((fr.image, fr.instance, fr.lit_lamp, fr.boxes, fr.box_class))
        frames.append(out)
    for a, b in zip(*frames):
        for x, y in zip(a, b):
            assert np.array_equal(x, y)
    assert any((f[4] == TRAFFIC_LIGHT).any() for f in frames[0])

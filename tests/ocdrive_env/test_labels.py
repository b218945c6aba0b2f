"""Per-pixel labels (``Camera.render(..., labels=True)``): they agree with the instance buffer, the
boxes and the lit lamps, leave the colours as they were, and mark the ground and the sky."""

from __future__ import annotations

import numpy as np
import pytest

from ocdrive_env.config import WorldConfig
from ocdrive_env.locations import parse_location
from ocdrive_env.sensors.camera import Camera, CameraConfig
from ocdrive_env.sensors.labels import (BUILDING, CLASS_NAMES, LIGHT_CLASS, LIGHT_UNSEEN, MARKING, PEDESTRIAN_CLASS,
                                        POLE_CLASS, ROAD, SKY, VEHICLE_CLASS, agent_classes)
from ocdrive_env.world.scene import PEDESTRIAN, TRAFFIC_LIGHT, VEHICLE
from ocdrive_env.world.sim import World

AGENT_CLASSES = (VEHICLE_CLASS, PEDESTRIAN_CLASS, *LIGHT_CLASS.values(), LIGHT_UNSEEN)


@pytest.fixture(scope="module")
def frames():
    """Frames of a held-out town with lights, crowds and parked cars: the world after 0..3 s of
    its own traffic, each rendered without and with labels by one camera."""
    w = World(WorldConfig(scene="urban", traffic_lights="major"), parse_location("urban", "test-2"))
    w.reset(seed=3)
    cam = Camera(w.scene, CameraConfig())
    out = []
    for _ in range(4):
        e, agents = w.ego, w.agents()
        plain = cam.render(e.x, e.y, e.heading, agents, 13.0)
        out.append((plain, cam.render(e.x, e.y, e.heading, agents, 13.0, labels=True), agents))
        for _ in range(12):
            w.step(0.3, 0.0, 0.0)
    return out


def test_labels_leave_the_frame_as_it_was(frames):
    for plain, labelled, _ in frames:
        assert plain.labels is None
        assert labelled.labels.shape == plain.image.shape[:2] and labelled.labels.dtype == np.uint8
        np.testing.assert_array_equal(labelled.image, plain.image)
        np.testing.assert_array_equal(labelled.instance, plain.instance)
        np.testing.assert_array_equal(labelled.boxes, plain.boxes)


def test_agent_classes_are_exactly_the_instance_buffers_agents(frames):
    for _, f, agents in frames:
        lab = f.labels
        is_agent = np.isin(lab, AGENT_CLASSES)
        np.testing.assert_array_equal(is_agent, f.instance > 0)
        ids, kind = np.asarray(agents.ids), np.asarray(agents.kind)
        for aid in np.unique(f.instance[f.instance > 0]):
            k = kind[ids == aid][0]
            got = set(np.unique(lab[f.instance == aid]).tolist())
            if k == VEHICLE:
                assert got == {VEHICLE_CLASS}
            elif k == PEDESTRIAN:
                assert got == {PEDESTRIAN_CLASS}
            else:
                assert len(got) == 1 and got <= set(LIGHT_CLASS.values()) | {LIGHT_UNSEEN}


def test_boxes_hold_their_class_and_lit_heads_their_state(frames):
    seen_states = set()
    for _, f, agents in frames:
        for box, aid, cls in zip(f.boxes.astype(int), f.box_ids, f.box_class):
            inside = f.instance[box[1]:box[3], box[0]:box[2]] == aid
            labels = f.labels[box[1]:box[3], box[0]:box[2]][inside]
            assert len(labels) > 0
            want = {VEHICLE: {VEHICLE_CLASS}, PEDESTRIAN: {PEDESTRIAN_CLASS}}.get(int(cls))
            if int(cls) == TRAFFIC_LIGHT:
                state = int(agents.lights()[np.asarray(agents.ids) == aid][0])
                lit = (f.lit_lamp == aid).any()
                want = {LIGHT_CLASS[state]} if lit else {LIGHT_UNSEEN}
                if lit:
                    seen_states.add(state)
            assert set(np.unique(labels).tolist()) == want
    assert seen_states                     # the test saw a light's state


def test_ground_buildings_poles_and_sky(frames):
    counts = np.zeros(len(CLASS_NAMES), int)
    for _, f, _ in frames:
        counts += np.bincount(f.labels.ravel(), minlength=len(CLASS_NAMES))
        assert (f.labels[0] == SKY).mean() > 0.0 or (f.labels[0] == BUILDING).all()
        assert (f.labels[-1] == ROAD).mean() > 0.5      # the car drives on a road
        assert not np.isin(f.labels[f.instance == 0], AGENT_CLASSES).any()
    for cls in (SKY, ROAD, MARKING, BUILDING, POLE_CLASS, VEHICLE_CLASS):
        assert counts[cls] > 0, CLASS_NAMES[cls]


def test_agent_classes_by_kind_and_light_state():
    from ocdrive_env.world.scene import AgentArrays
    n = 5
    agents = AgentArrays(ids=np.arange(1, n + 1), kind=np.array([VEHICLE, PEDESTRIAN, TRAFFIC_LIGHT, TRAFFIC_LIGHT,
                                                                 TRAFFIC_LIGHT]),
                         xy=np.zeros((n, 2)), heading=np.zeros(n), length=np.ones(n), width=np.ones(n),
                         height=np.ones(n), color=np.zeros((n, 3), np.uint8), speed=np.zeros(n),
                         light=np.array([-1, -1, 0, 2, 1], np.int8))
    got = agent_classes(agents, lit_ids=np.array([3, 4]))
    assert [CLASS_NAMES[c] for c in got] == ["vehicle", "pedestrian", "light_green", "light_red", "light_unseen"]

"""Per-pixel depth (``Camera.render(..., depth=True)``): it leaves the frame as it was, the ground's
grows towards the horizon as the flat ground's should, an agent's pixels lie within its box, the
sky is far."""

from __future__ import annotations

import numpy as np
import pytest

from ocdrive_env.config import WorldConfig
from ocdrive_env.locations import parse_location
from ocdrive_env.sensors.camera import Camera, CameraConfig
from ocdrive_env.sensors.depth import DEPTH_FAR_M
from ocdrive_env.sensors.labels import GRASS, MARKING, SKY
from ocdrive_env.world.sim import World


@pytest.fixture(scope="module")
def frames():
    """Frames of a held-out town with traffic, lights and pedestrians, each rendered plain and with
    labels and depth by one camera (pitched a little, so that the pitch's terms count)."""
    w = World(WorldConfig(scene="urban", traffic_lights="major"), parse_location("urban", "test-2"))
    w.reset(seed=3)
    cam = Camera(w.scene, CameraConfig(pitch_deg=2.0))
    out = []
    for _ in range(3):
        e, agents = w.ego, w.agents()
        plain = cam.render(e.x, e.y, e.heading, agents, 13.0)
        full = cam.render(e.x, e.y, e.heading, agents, 13.0, labels=True, depth=True)
        alone = cam.render(e.x, e.y, e.heading, agents, 13.0, depth=True)
        assert alone.labels is None
        np.testing.assert_array_equal(alone.depth, full.depth)       # depth does not need the labels
        out.append((plain, full, agents, cam.world_to_camera(e.x, e.y, e.heading)))
        for _ in range(12):
            w.step(0.3, 0.0, 0.0)
    return cam, out


def test_depth_leaves_the_frame_as_it_was(frames):
    cam, out = frames
    for plain, full, _, _ in out:
        assert plain.depth is None
        assert full.depth.shape == plain.image.shape[:2] and full.depth.dtype == np.float32
        np.testing.assert_array_equal(full.image, plain.image)
        np.testing.assert_array_equal(full.instance, plain.instance)
        np.testing.assert_array_equal(full.lit_lamp, plain.lit_lamp)
        np.testing.assert_array_equal(full.boxes, plain.boxes)
        assert np.isfinite(full.depth).all()
        assert full.depth.min() >= cam.config.near_m and full.depth.max() <= DEPTH_FAR_M


def test_ground_depth_is_the_flat_grounds_and_grows_towards_the_horizon(frames):
    cam, out = frames
    cfg = cam.config
    sp, cp = np.sin(np.radians(cfg.pitch_deg)), np.cos(np.radians(cfg.pitch_deg))
    for _, f, _, _ in out:
        ground = (f.labels >= GRASS) & (f.labels <= MARKING)
        rows = np.flatnonzero(ground.any(1))
        assert len(rows) > 20
        per_row = []
        for r in rows:
            d = f.depth[r][ground[r]]
            assert np.ptp(d) == 0                          # no roll: one depth per row
            y = (r + 0.5 - cam.cy) / cam.fy
            expect = min(cfg.mount_height_m / (cp * y + sp), DEPTH_FAR_M)
            assert d[0] == pytest.approx(expect, rel=1e-5)
            per_row.append(d[0])
        per_row = np.array(per_row)
        assert (np.diff(per_row) <= 0).all()               # nearer down the image
        assert per_row[-1] < 5.0 and per_row[0] > 30.0


def test_an_agents_pixels_have_the_depth_of_its_box(frames):
    _, out = frames
    checked = 0
    for _, f, agents, T in out:
        ids = np.asarray(agents.ids)
        for aid in np.unique(f.instance[f.instance > 0]):
            i = np.flatnonzero(ids == aid)[0]
            L, W, H = agents.length[i], agents.width[i], agents.height[i]
            centre = T[:3, :3] @ np.array([*agents.xy[i], H / 2]) + T[:3, 3]
            reach = 0.5 * np.sqrt(L ** 2 + W ** 2 + H ** 2) + 1e-3
            if centre[2] + reach >= DEPTH_FAR_M:
                continue
            d = f.depth[f.instance == aid]
            assert d.min() >= centre[2] - reach and d.max() <= centre[2] + reach, (aid, centre[2], d.min(), d.max())
            checked += 1
    assert checked >= 5


def test_the_sky_is_at_the_clip_and_agents_nearer(frames):
    _, out = frames
    for _, f, _, _ in out:
        assert (f.depth[f.labels == SKY] == DEPTH_FAR_M).all()
        assert (f.depth[f.instance > 0] < DEPTH_FAR_M).any()


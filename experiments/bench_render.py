"""A demo scene and demo traffic for the camera, and its render benchmark (outside the library).

``python -m experiments.bench_render`` prints :func:`benchmark_render`'s result; the camera's
tests draw the demo scene.
"""

from __future__ import annotations

import math
import time

import cv2
import numpy as np

from ocdrive_env.spec import FRAME_HZ
from ocdrive_env.world.geometry import aabb
from ocdrive_env.world.scene import PEDESTRIAN, VEHICLE, AgentArrays, StaticScene

from ocdrive_env.sensors.camera import Camera, CameraConfig

__all__ = ["make_demo_scene", "make_demo_agents", "benchmark_render"]

DEMO_SPEED_KMH = 20.0
"""The ego's speed in :func:`benchmark_render`."""


def make_demo_scene(length_m: float = 400.0, seed: int = 0) -> StaticScene:
    """A straight east-west road (two lanes each way, markings, a zebra crossing at x = 60 m),
    sidewalks, and a row of buildings on each side. The road runs from x = -50 to ``length_m``."""
    rng = np.random.default_rng(seed)
    x0, x1 = -50.0, length_m
    lw = 3.5
    roads = [aabb(x0, -2 * lw, x1, 2 * lw)]
    sidewalks = [aabb(x0, 2 * lw, x1, 2 * lw + 3), aabb(x0, -2 * lw - 3, x1, -2 * lw)]
    yellow = [aabb(x0, 0.06, x1, 0.2), aabb(x0, -0.2, x1, -0.06)]
    white = [aabb(x0, 2 * lw - 0.3, x1, 2 * lw - 0.15),
             aabb(x0, -2 * lw + 0.15, x1, -2 * lw + 0.3)]
    for x in np.arange(x0, x1, 9.0):
        for y in (lw, -lw):
            white.append(aabb(x, y - 0.07, x + 3.0, y + 0.07))
    stripes = [aabb(58.0, y - 0.25, 62.0, y + 0.25) for y in np.arange(-6.5, 6.6, 1.0)]
    fps, hts, cols = [], [], []
    palette = np.array([[176, 164, 148], [150, 120, 100], [190, 190, 180], [120, 110, 120],
                        [200, 180, 150], [140, 150, 160], [170, 100, 80]])
    for side in (1, -1):
        x = x0
        while x < x1 - 10:
            w = rng.uniform(10, 24)
            dpt = rng.uniform(10, 16)
            y_in = side * (2 * lw + 3 + 1.5)
            y_out = y_in + side * dpt
            fps.append(aabb(x, min(y_in, y_out), x + w, max(y_in, y_out)))
            hts.append(rng.uniform(6, 25))
            cols.append(palette[rng.integers(len(palette))])
            x += w + rng.uniform(2, 6)
    return StaticScene(
        bounds=(x0, -40.0, x1, 40.0), sidewalks=sidewalks, roads=roads, crosswalk_stripes=stripes,
        markings_white=white, markings_yellow=yellow, building_footprints=np.array(fps),
        building_heights=np.array(hts), building_colors=np.array(cols, np.uint8),
    )


def make_demo_agents(n: int = 40, x_min: float = 10.0, x_max: float = 110.0, seed: int = 0,
                     ped_fraction: float = 0.35) -> AgentArrays:
    """``n`` agents ahead of an ego at ``(0, -1.75)`` heading east on :func:`make_demo_scene`
    (all inside its field of view): vehicles in the four lanes between ``x_min`` and ``x_max``,
    pedestrians on the sidewalks (from 20 m) and on the zebra crossing."""
    rng = np.random.default_rng(seed)
    n_ped = int(round(n * ped_fraction))
    n_veh = n - n_ped
    lanes = np.array([-5.25, -1.75, 1.75, 5.25])
    vx = np.sort(rng.uniform(x_min, x_max, n_veh))
    vy = lanes[rng.integers(0, 4, n_veh)] + rng.uniform(-0.3, 0.3, n_veh)
    vh = np.where(vy > 0, math.pi, 0.0) + rng.uniform(-0.05, 0.05, n_veh)
    big = rng.random(n_veh) < 0.15
    vl = np.where(big, rng.uniform(8, 11, n_veh), rng.uniform(4.0, 5.0, n_veh))
    vw = np.where(big, 2.5, rng.uniform(1.7, 2.0, n_veh))
    vhh = np.where(big, rng.uniform(3.0, 3.5, n_veh), rng.uniform(1.4, 1.7, n_veh))
    px = rng.uniform(max(x_min, 20.0), max(x_max * 0.8, 21.0), n_ped)
    py = rng.choice([8.5, -8.5], n_ped) + rng.uniform(-1, 1, n_ped)
    cross = rng.random(n_ped) < 0.25
    px = np.where(cross, rng.uniform(58.5, 61.5, n_ped), px)
    py = np.where(cross, rng.uniform(-6.5, 6.5, n_ped), py)
    ph = rng.uniform(-math.pi, math.pi, n_ped)
    veh_cols = np.array([[200, 30, 30], [30, 60, 180], [230, 230, 230], [30, 30, 30],
                         [150, 150, 155], [220, 180, 30], [40, 130, 70]], np.uint8)
    ped_cols = np.array([[180, 40, 40], [40, 90, 170], [230, 200, 60], [60, 160, 90],
                         [200, 200, 200], [150, 60, 160]], np.uint8)
    return AgentArrays(
        ids=np.arange(1, n + 1, dtype=np.int64),
        kind=np.r_[np.full(n_veh, VEHICLE), np.full(n_ped, PEDESTRIAN)].astype(np.int64),
        xy=np.column_stack([np.r_[vx, px], np.r_[vy, py]]),
        heading=np.r_[vh, ph],
        length=np.r_[vl, rng.uniform(0.3, 0.45, n_ped)],
        width=np.r_[vw, rng.uniform(0.45, 0.6, n_ped)],
        height=np.r_[vhh, rng.uniform(1.55, 1.9, n_ped)],
        color=np.concatenate([veh_cols[rng.integers(len(veh_cols), size=n_veh)],
                              ped_cols[rng.integers(len(ped_cols), size=n_ped)]]),
        speed=np.r_[rng.uniform(3, 6, n_veh), rng.uniform(0.8, 1.5, n_ped)],
    )


def benchmark_render(n_frames: int = 200, config: CameraConfig = CameraConfig(),
                     single_thread: bool = True) -> dict:
    """Median render time on the demo scene, 40 agents in view, the ego driving at 20 km/h.

    The traffic (25 vehicles, 15 pedestrians, 10 to 110 m ahead) moves with the ego, so all 40
    agents stay inside the field of view while the ground and buildings scroll by.

    Returns a dict: ``median_ms``, ``p90_ms``, ``mean_ms``, ``mean_boxes`` (boxes per frame),
    ``agents_in_view`` (mean agents inside the frustum), ``frames``, ``size`` (H, W). With
    ``single_thread`` OpenCV runs on one thread meanwhile (restored afterwards).
    """
    scene = make_demo_scene(length_m=600.0)
    agents = make_demo_agents(40)
    cam = Camera(scene, config)
    old = cv2.getNumThreads()
    if single_thread:
        cv2.setNumThreads(1)
    try:
        cam.render(0.0, -1.75, 0.0, agents, 10.0)
        times, nbox, inview = [], [], []
        dx = (DEMO_SPEED_KMH / 3.6) / FRAME_HZ
        for i in range(n_frames):
            a = AgentArrays(**{**agents.__dict__, "xy": agents.xy + [i * dx, 0.0]})
            t0 = time.perf_counter()
            fr = cam.render(i * dx, -1.75, 0.0, a, 10.0)
            times.append(time.perf_counter() - t0)
            nbox.append(len(fr.boxes))
            _, ok = cam.project_boxes(i * dx, -1.75, 0.0, a)
            inview.append(int(ok.sum()))
    finally:
        cv2.setNumThreads(old)
    ms = np.array(times) * 1e3
    return {"median_ms": float(np.median(ms)), "p90_ms": float(np.percentile(ms, 90)),
            "mean_ms": float(ms.mean()), "mean_boxes": float(np.mean(nbox)),
            "agents_in_view": float(np.mean(inview)), "frames": n_frames,
            "size": (config.height_px, config.width_px)}


if __name__ == "__main__":
    print(benchmark_render())

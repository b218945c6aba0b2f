"""The compiled convex fill (:mod:`ocdrive_env.sensors.polyfill`) paints exactly the pixels
``cv2.fillConvexPoly`` paints, for on-screen, clipped, far off-screen and degenerate polygons."""

from __future__ import annotations

import cv2
import numpy as np

from ocdrive_env.sensors.polyfill import fill_faces, fill_listed
from ocdrive_env.sensors.raster import SHIFT


def _random_polys(rng: np.random.Generator, n: int) -> list[np.ndarray]:
    """Convex polygons of 3-7 vertices at ``SHIFT`` bits around a 160 x 96 screen."""
    polys = []
    for _ in range(n):
        k = int(rng.integers(3, 8))
        c = rng.uniform(-60, 220, 2)
        r = rng.exponential(30) + 0.01
        ang = np.sort(rng.uniform(0, 2 * np.pi, k))
        pts = np.stack([c[0] + r * np.cos(ang), c[1] + r * np.sin(ang)], 1)
        if rng.random() < 0.1:
            pts *= rng.uniform(1, 1e4)          # far off screen: clipped outlines
        if rng.random() < 0.05:
            pts[1] = pts[0]                     # a repeated vertex
        polys.append(np.rint(pts * (1 << SHIFT)).astype(np.int32))
    return polys


def test_fill_faces_matches_opencv():
    rng = np.random.default_rng(0)
    H, W = 96, 160
    for _ in range(200):
        polys = _random_polys(rng, int(rng.integers(1, 12)))
        want = np.zeros((H, W), np.int32)
        for i, p in enumerate(polys, 1):
            cv2.fillConvexPoly(want, p, i, cv2.LINE_8, SHIFT)
        got = np.zeros((H, W), np.int32)
        starts = np.cumsum([0] + [len(p) for p in polys])
        fill_faces(got, np.concatenate(polys), starts, SHIFT)
        np.testing.assert_array_equal(got, want)


def test_fill_listed_matches_opencv_on_uint8():
    rng = np.random.default_rng(1)
    polys = _random_polys(rng, 40)
    starts = np.cumsum([0] + [len(p) for p in polys])
    verts = np.concatenate(polys)
    for _ in range(20):
        faces = np.sort(rng.choice(len(polys), int(rng.integers(1, 6)), replace=False))
        want = np.zeros((96, 160), np.uint8)
        for f in faces:
            cv2.fillConvexPoly(want, polys[f], 1, cv2.LINE_8, SHIFT)
        got = np.zeros((96, 160), np.uint8)
        fill_listed(got, verts, starts, faces, 1, SHIFT)
        np.testing.assert_array_equal(got, want)

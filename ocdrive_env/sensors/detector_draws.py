"""The noisy detector's random numbers, drawn ahead in blocks and consumed in order.

Everything random that does not depend on the frame (jitter and duplicate geometry as corner
coefficients, score noise, false-positive boxes) is drawn for many objects / frames at once, so
a frame of :meth:`~ocdrive_env.sensors.detector.NoisyDetector.detect` costs a few small numpy
operations and compiled calls. The order of the draws is part of the detector's determinism: the
same seed and inputs give bit-identical detections.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ocdrive_env.world.scene import PEDESTRIAN, VEHICLE

if TYPE_CHECKING:
    from .detector import DetectorConfig

OBJ_BLOCK = 4096  # objects' worth of random numbers drawn at once
FP_BLOCK = 1024  # frames' worth of false positives drawn at once


def logit(p: float) -> float:
    return math.log(p / (1.0 - p))


@dataclass
class ObjectDraws:
    """Per-object randomness for the next ``n`` ground-truth objects.

    Attributes:
        u: ``(3, n)`` u_keep, u_new (flicker), score factor exp(-logit noise - logit(score_tp_min)).
        c, d: ``(n, 4)`` the jittered box and its duplicate as corner coefficients,
            ``box = (x1, y1, x1, y1) + (w, h, w, h) * coef``.
        dupc: ``bool (n,)`` gets a duplicate if detected.
        dq: ``(2, n)`` duplicate score ratio (0 if no duplicate) and offset (-2 if no duplicate,
            so its score is negative).
    """

    u: np.ndarray
    c: np.ndarray
    d: np.ndarray
    dupc: np.ndarray
    dq: np.ndarray

    def __len__(self) -> int:
        return int(self.u.shape[1])


def draw_objects(rng: np.random.Generator, c: DetectorConfig, m: int) -> ObjectDraws:
    """Randomness for the next ``max(OBJ_BLOCK, m)`` objects (steps 2-5 of the model)."""
    n = max(OBJ_BLOCK, m)
    u = rng.random((n, 6))
    z = rng.standard_normal((n, 5))
    ctr = 0.5 + c.jitter_center_frac * z[:, :2]  # centre in units of w, h from x1, y1
    half = 0.5 * np.exp(c.jitter_log_size * z[:, 2:4])  # half size in units of w, h
    coef = np.concatenate([ctr - half, ctr + half], axis=1)
    # Duplicates (only for the ~duplicate_prob of rows that may get one): IoU uniform in
    # range; kind 0/1 = same-size shift along x/y by size * (1 - iou) / (1 + iou) (either
    # sign), 2/3 = scale about the centre by 1/sqrt(iou) / sqrt(iou).
    dupc = u[:, 2] < c.duplicate_prob
    di = np.flatnonzero(dupc)
    ud = u[di]
    iou = c.duplicate_iou_min + (c.duplicate_iou_max - c.duplicate_iou_min) * ud[:, 3]
    mode = np.minimum((ud[:, 4] * 8.0).astype(np.int64), 7)
    kind = mode >> 1
    shift = np.where(mode & 1, 2.0, -2.0) * (1.0 - iou) / (1.0 + iou)
    hd = half[di]
    dctr = ctr[di] + hd * np.stack([np.where(kind == 0, shift, 0.0),
                                    np.where(kind == 1, shift, 0.0)], axis=1)
    k = np.where(kind == 2, 1.0 / np.sqrt(iou), np.where(kind == 3, np.sqrt(iou), 1.0))
    hd *= k[:, None]
    dcoef = np.zeros((n, 4))  # rows without a duplicate are never output
    dcoef[di] = np.concatenate([dctr - hd, dctr + hd], axis=1)
    ratio = c.duplicate_score_min + (c.duplicate_score_max - c.duplicate_score_min) * ud[:, 5]
    dq = np.stack([np.zeros(n), np.full(n, -2.0)])
    dq[0, di] = ratio
    dq[1, di] = 0.0
    uu = np.stack([u[:, 0], u[:, 1], np.exp(-c.score_logit_sigma * z[:, 4] - logit(c.score_tp_min))])
    return ObjectDraws(u=uu, c=coef, d=dcoef, dupc=dupc, dq=dq)


@dataclass
class FalsePositiveDraws:
    """False positives for the next ``FP_BLOCK`` frames (step 6 of the model).

    Attributes:
        counts: per frame, how many. geom: ``(n, 4)`` per false positive centre x, y (fractions
        of W, H), half width, half height (px). score: ``(n,)``. meta: ``(3, n)`` class,
        source id -1, not duplicate.
    """

    counts: list[int]
    geom: np.ndarray
    score: np.ndarray
    meta: np.ndarray
    _hw: tuple[float, float] = (-1.0, -1.0)
    _xyxy: np.ndarray | None = None

    def boxes(self, W: float, H: float) -> np.ndarray:
        """The block's false-positive boxes ``(n, 4)`` xyxy px for this image size (cached)."""
        if self._hw != (W, H):
            g = self.geom
            cx, cy = g[:, 0] * W, g[:, 1] * H
            self._xyxy = np.stack([cx - g[:, 2], cy - g[:, 3], cx + g[:, 2], cy + g[:, 3]], axis=1)
            self._hw = (W, H)
        return self._xyxy


def draw_false_positives(rng: np.random.Generator, c: DetectorConfig) -> FalsePositiveDraws:
    """Poisson counts per frame; boxes of plausible shape, log-uniform size, low scores."""
    counts = rng.poisson(c.fp_rate, FP_BLOCK).tolist()
    n = sum(counts)
    r = rng.random((n, 5))
    z = rng.standard_normal(n)
    log_smin = math.log(c.fp_size_min_px)
    size = np.exp(log_smin + (math.log(c.fp_size_max_px) - log_smin) * r[:, 2])
    ped = r[:, 4] < c.fp_pedestrian_frac
    sa = np.sqrt(np.where(ped, 0.3 + 0.3 * r[:, 3], 1.0 + r[:, 3]))  # sqrt(w / h)
    geom = np.stack([r[:, 0], c.fp_top_frac + (1.0 - c.fp_top_frac) * r[:, 1],
                     0.5 * size * sa, 0.5 * size / sa], axis=1)
    score = 1.0 / (1.0 + np.exp(-logit(c.fp_score_median) - c.fp_score_logit_sigma * z))
    meta = np.stack([np.where(ped, PEDESTRIAN, VEHICLE).astype(np.int64), np.full(n, -1, np.int64),
                     np.zeros(n, np.int64)])
    return FalsePositiveDraws(counts=counts, geom=geom, score=score, meta=meta)

"""A noisy object detector made from ground-truth boxes (``boxes="noisy"``).

The camera gives, each frame, the exact boxes of the visible objects. A policy trained on those
learns to trust them completely, which a policy fed by a real detector cannot do. This module
turns the ground truth into what a COCO-trained two-stage detector (Faster R-CNN / Detectron,
vehicle and person classes) would plausibly output on our small synthetic frames, with every
failure mode such a detector has: misses that depend on object size and occlusion, frame to
frame flicker, localisation jitter, background false positives, duplicate boxes and confidence
scores. It is made from the ground truth, not learned, so it is cheap (well under a
millisecond a frame: about 0.1 ms for 20 boxes on a slow shared CPU), seeded and exactly
reproducible. Input: the camera's GT boxes with stable object ids, classes and visible
fractions; output: :class:`Detections`. :func:`evaluate` scores any detections (these, or a
real detector's) against GT by size bucket.

Units and sizes
---------------
All boxes are ``xyxy`` in pixels of the camera image (default 96 x 160, H x W). The *size* of a
box is ``sqrt(area)`` in pixels. COCO measures object size the same way (area ranges small
< 32^2, medium < 96^2, large otherwise) on images about 640 px wide; our images are 160 px
wide, so the COCO ranges scaled by 160/640 = 1/4 give our buckets (used by :func:`evaluate`):

    small   sqrt(area) <  8 px     (COCO small,  < 32 px at COCO resolution)
    medium  8 <= sqrt(area) < 24   (COCO medium, < 96 px)
    large   sqrt(area) >= 24 px    (COCO large)

The model, step by step (defaults in brackets, all in :class:`DetectorConfig`)
------------------------------------------------------------------------------
1. **Firing probability** of each ground-truth object::

       p = [recall_min + (recall_max - recall_min) * sigmoid((size - recall_size_mid_px)
                                                              / recall_size_scale_px)]
           * visible_fraction ** occlusion_exponent
           * (pedestrian_recall_factor if pedestrian else 1)

   A logistic curve in ``sqrt(area)``: [0.95] on large objects, falling to a floor of [0.2]
   on tiny ones, with the midpoint at [9 px] (the small/medium boundary of our buckets, where
   COCO detectors' recall collapses) and a width of [2.5 px]; so a 4 px object fires with
   p ~ 0.29, a 9 px one 0.58, 16 px 0.91, >= 24 px 0.95. This is the typical shape of a
   COCO detector's recall against size (AR_small << AR_medium < AR_large). Occlusion multiplies
   by ``visible_fraction ** 1.0`` [occlusion_exponent 1], so a half-hidden object is found half
   as often (pedestrian benchmarks report miss rates rising sharply with occlusion);
   pedestrians are a little harder than vehicles [x 0.9] (thin, articulated, fewer pixels).

2. **Flicker** (temporal correlation of misses). A detector run on consecutive, nearly
   identical video frames makes nearly the same mistakes, so misses come in runs, not i.i.d.
   Each object id carries a persistent latent "detectability" ``u`` in [0, 1); each frame it
   is kept with probability ``flicker_persistence`` [0.7] or redrawn uniformly, and the object
   fires iff ``u < p``. Since ``u`` is always marginally uniform, the per-frame firing rate is
   exactly ``p`` whatever the persistence, while for constant ``p`` the fire/miss indicator is
   a two-state Markov chain with ``P(miss | miss before) = rho + (1 - rho)(1 - p)`` (rho the
   persistence) instead of ``1 - p``: mean run of misses ``1 / ((1 - rho) p)`` frames, about
   3.5 frames (0.3 s at 12 fps) for a large object and 6 for a 9 px one. An object unseen for
   ``g`` frames keeps its state with probability ``rho ** g``; state is forgotten once that is
   below 1e-3 (~20 frames) and cleared by :meth:`NoisyDetector.reset`.

3. **Localisation jitter** in proportion to box size: Gaussian noise on the centre with sigma
   [0.05] of the box width / height, and on log-width and log-height with sigma [0.08].
   A COCO detector's true positives have a median IoU of about 0.8 with their ground truth;
   these values give a similar IoU spread.

4. **Confidence scores** of true positives: ``sigmoid(L + score_logit_sigma * N(0, 1))``
   [logit sigma 0.5] with the median's logit ``L`` linear in the firing probability, from
   ``logit(score_tp_min)`` at p = 0 to ``logit(score_tp_max)`` at p = recall_max [0.4, 0.95]:
   large unoccluded objects score ~0.95, a 9 px one ~0.84, a 4 px one ~0.65, a heavily
   occluded one ~0.5, as real detectors' scores fall with size and visibility. The scores
   are drawn independently each frame (the flicker is in the firing, step 2).

5. **Duplicates**: with probability [0.05] a detection gets a second, overlapping box of the
   same class and source id (a failure of non-maximum suppression), built to have an IoU drawn
   uniformly in [0.5, 0.8] with the first (shifted along x or y, or scaled about the centre),
   scored lower (the first one's score times U[0.5, 0.9]).

6. **False positives** on background: a Poisson number per frame [mean 1.0, before the score
   threshold], boxes of plausible shape (size log-uniform in [3, 24] px; width/height
   U[1, 2] for a "vehicle", U[0.3, 0.6] for a "pedestrian", [30 %] pedestrians) with centres
   uniform over the image below its top [30 %] (the sky rarely fires), low scores
   (logit-normal, median [0.25], logit sigma [0.6]); about 34 % of them survive the default
   threshold, i.e. ~0.34 false positives per frame. ``source_id`` is -1.

7. **Output**: every box clipped to the image and made at least 1 px wide and high, scores
   below ``score_threshold`` [0.3, the usual visualisation/deployment threshold of Detectron
   models] dropped, the rest sorted by score, highest first, and capped to
   ``max_detections`` [32, the observation's K].

Note the firing probability (step 1) is before the score threshold, which removes a further
share of weak true positives: < 1 % of unoccluded ones with the defaults, up to ~20 % of the
most occluded. The measured table (``python -m ocdrive_env.detector``,
:func:`benchmark_detector`) gives the end-to-end recall and precision per size bucket; the
closed forms are :meth:`DetectorConfig.firing_probability` and
:meth:`DetectorConfig.expected_fp_per_frame`.

Inputs are trusted (they come from the camera): ids must be unique within a frame, visible
fractions in [0, 1]; an invalid GT box (x2 < x1) yields at most a 1 px detection.

Determinism: a detector's random numbers come only from its own ``numpy.random.Generator``;
the same seed and the same sequence of inputs give bit-identical outputs.

API
---
``DetectorConfig(...)`` (frozen, validated), ``NoisyDetector(config, seed)`` with
``reset(seed=None)`` and ``detect(boxes, box_ids, box_class, visible_fraction, image_hw) ->
Detections`` (``boxes``, ``box_class``, ``box_score``, ``source_id``, ``is_duplicate``;
``Detections.padded(k)`` gives the observation layout), ``evaluate(gt_frames, det_frames,
iou=0.5) -> dict``, ``format_table(result) -> str``, ``benchmark_detector(n_frames=2000,
seed=0) -> dict`` (``python -m ocdrive_env.detector`` prints its table).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, fields
from typing import Any, Mapping, Sequence

import numpy as np

__all__ = [
    "VEHICLE",
    "PEDESTRIAN",
    "SIZE_EDGES_PX",
    "DetectorConfig",
    "Detections",
    "NoisyDetector",
    "box_iou",
    "evaluate",
    "format_table",
    "benchmark_detector",
]

VEHICLE = 0
PEDESTRIAN = 1

#: small / medium / large boundaries on sqrt(box area) in pixels: COCO's 32 and 96 px scaled by
#: 160 / 640 (our image width over COCO's typical width).
SIZE_EDGES_PX: tuple[float, float] = (8.0, 24.0)
_BUCKETS = ("small", "medium", "large")


# --------------------------------------------------------------------------------------------
# Config
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DetectorConfig:
    """Every parameter of the noisy detector; defaults mimic a COCO-trained detector.

    See the module docstring for the model and why each default was chosen. Sizes are
    ``sqrt(box area)`` in pixels; probabilities and scores are in [0, 1].
    """

    # -- recall (firing probability) --
    recall_max: float = 0.95
    """Firing probability of a large, unoccluded vehicle (asymptote of the size curve), [0, 1]."""
    recall_min: float = 0.2
    """Firing probability as the object size goes to 0 (floor of the size curve), [0, recall_max]."""
    recall_size_mid_px: float = 9.0
    """Midpoint of the logistic size curve, sqrt(area) in px, > 0."""
    recall_size_scale_px: float = 2.5
    """Width (logistic scale) of the size curve in px, > 0."""
    occlusion_exponent: float = 1.0
    """Firing probability is multiplied by visible_fraction ** this (unitless, >= 0; 0 = no effect)."""
    pedestrian_recall_factor: float = 0.9
    """Extra factor on the firing probability of pedestrians, [0, 1]."""
    flicker_persistence: float = 0.7
    """Per-frame probability an object keeps its latent detectability (0 = i.i.d. misses), [0, 1)."""

    # -- localisation --
    jitter_center_frac: float = 0.05
    """Std of the box-centre noise as a fraction of box width (x) / height (y), >= 0."""
    jitter_log_size: float = 0.08
    """Std of the noise on log(width) and log(height) (unitless), >= 0."""

    # -- scores of true positives --
    score_tp_min: float = 0.4
    """Median true-positive score at firing probability 0 (tiny / hidden objects), (0, 1)."""
    score_tp_max: float = 0.95
    """Median true-positive score at firing probability recall_max (logit-linear between), (0, 1)."""
    score_logit_sigma: float = 0.5
    """Std of the true-positive score noise in logit space, >= 0."""

    # -- duplicates --
    duplicate_prob: float = 0.05
    """Probability that a true positive gets a second overlapping box, [0, 1]."""
    duplicate_iou_min: float = 0.5
    """Lowest IoU of a duplicate with its primary box, (0, duplicate_iou_max]."""
    duplicate_iou_max: float = 0.8
    """Highest IoU of a duplicate with its primary box, [duplicate_iou_min, 1)."""
    duplicate_score_min: float = 0.5
    """Lowest ratio of a duplicate's score to its primary's, [0, duplicate_score_max]."""
    duplicate_score_max: float = 0.9
    """Highest ratio of a duplicate's score to its primary's, [duplicate_score_min, 1]."""

    # -- false positives --
    fp_rate: float = 1.0
    """Mean number of background false positives per frame before the score threshold, >= 0."""
    fp_size_min_px: float = 3.0
    """Smallest false-positive size, sqrt(area) in px, >= 1."""
    fp_size_max_px: float = 24.0
    """Largest false-positive size, sqrt(area) in px (log-uniform between), >= fp_size_min_px."""
    fp_pedestrian_frac: float = 0.3
    """Fraction of false positives labelled pedestrian (the rest vehicle), [0, 1]."""
    fp_top_frac: float = 0.3
    """False-positive centres lie below this fraction of the image height from the top, [0, 1)."""
    fp_score_median: float = 0.25
    """Median false-positive score (logit-normal), (0, 1)."""
    fp_score_logit_sigma: float = 0.6
    """Std of the false-positive score in logit space, >= 0."""

    # -- output --
    score_threshold: float = 0.3
    """Detections scoring below this are dropped, [0, 1]."""
    max_detections: int = 32
    """At most this many detections (highest scores) are returned, the observation's K, >= 1."""

    def __post_init__(self) -> None:
        inf = math.inf

        def check(name: str, lo: float, hi: float, lo_open: bool = False, hi_open: bool = False):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
                raise ValueError(f"DetectorConfig.{name} must be a number, got {v!r}")
            v = float(v)
            ok = math.isfinite(v) or (v == inf and hi == inf and not hi_open)
            ok = ok and (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)
            if not ok:
                rng = f"{'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
                raise ValueError(f"DetectorConfig.{name}={v!r} is out of range; allowed {rng}")

        check("recall_max", 0.0, 1.0)
        check("recall_min", 0.0, float(self.recall_max))
        check("recall_size_mid_px", 0.0, inf, lo_open=True, hi_open=True)
        check("recall_size_scale_px", 0.0, inf, lo_open=True, hi_open=True)
        check("occlusion_exponent", 0.0, inf, hi_open=True)
        check("pedestrian_recall_factor", 0.0, 1.0)
        check("flicker_persistence", 0.0, 1.0, hi_open=True)
        check("jitter_center_frac", 0.0, inf, hi_open=True)
        check("jitter_log_size", 0.0, inf, hi_open=True)
        check("score_tp_min", 0.0, 1.0, lo_open=True, hi_open=True)
        check("score_tp_max", 0.0, 1.0, lo_open=True, hi_open=True)
        check("score_logit_sigma", 0.0, inf, hi_open=True)
        check("duplicate_prob", 0.0, 1.0)
        check("duplicate_iou_max", 0.0, 1.0, lo_open=True, hi_open=True)
        check("duplicate_iou_min", 0.0, float(self.duplicate_iou_max), lo_open=True)
        check("duplicate_score_max", 0.0, 1.0)
        check("duplicate_score_min", 0.0, float(self.duplicate_score_max))
        check("fp_rate", 0.0, inf, hi_open=True)
        check("fp_size_min_px", 1.0, inf, hi_open=True)
        check("fp_size_max_px", float(self.fp_size_min_px), inf, hi_open=True)
        check("fp_pedestrian_frac", 0.0, 1.0)
        check("fp_top_frac", 0.0, 1.0, hi_open=True)
        check("fp_score_median", 0.0, 1.0, lo_open=True, hi_open=True)
        check("fp_score_logit_sigma", 0.0, inf, hi_open=True)
        check("score_threshold", 0.0, 1.0)
        k = self.max_detections
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
            raise ValueError(
                f"DetectorConfig.max_detections={k!r} is out of range; allowed integers [1, inf)"
            )

    # Closed forms, for documentation and tests.
    def firing_probability(self, size_px, visible_fraction=1.0, box_class=VEHICLE) -> np.ndarray:
        """Step 1 of the model: probability the detector fires on an object (before flicker
        state, scores and threshold), vectorised over ``size_px = sqrt(area)`` in px."""
        size = np.asarray(size_px, dtype=np.float64)
        v = np.clip(np.asarray(visible_fraction, dtype=np.float64), 0.0, 1.0)
        z = (size - self.recall_size_mid_px) / self.recall_size_scale_px
        p = self.recall_min + (self.recall_max - self.recall_min) / (1.0 + np.exp(-z))
        if self.occlusion_exponent != 0.0:
            p = p * v**self.occlusion_exponent
        return np.where(np.asarray(box_class) == PEDESTRIAN, p * self.pedestrian_recall_factor, p)

    def fp_survival(self) -> float:
        """Fraction of false positives whose score passes ``score_threshold``."""
        t = self.score_threshold
        if t <= 0.0:
            return 1.0
        if t >= 1.0:
            return 0.0
        if self.fp_score_logit_sigma == 0.0:
            return 1.0 if self.fp_score_median >= t else 0.0
        z = (_logit(t) - _logit(self.fp_score_median)) / self.fp_score_logit_sigma
        return 0.5 * math.erfc(z / math.sqrt(2.0))

    def expected_fp_per_frame(self) -> float:
        """Mean false positives per output frame (before the max_detections cap)."""
        return self.fp_rate * self.fp_survival()

    def describe(self) -> str:
        """One line per field: ``name = value``."""
        return "\n".join(f"{f.name} = {getattr(self, f.name)!r}" for f in fields(self))


def _logit(p: float) -> float:
    return math.log(p / (1.0 - p))


# --------------------------------------------------------------------------------------------
# Detections and the detector
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Detections:
    """One frame of detector output, sorted by score, highest first (D <= max_detections).

    ``boxes`` float32[D, 4] xyxy px inside the image, each at least 1 px wide and high;
    ``box_class`` int64[D] (0 vehicle, 1 pedestrian); ``box_score`` float32[D] in [0, 1];
    ``source_id`` int64[D], the ground-truth id a detection came from or -1 for a false positive
    (duplicates carry their source's id); ``is_duplicate`` bool[D].
    """

    boxes: np.ndarray
    box_class: np.ndarray
    box_score: np.ndarray
    source_id: np.ndarray
    is_duplicate: np.ndarray

    def __len__(self) -> int:
        return int(self.boxes.shape[0])

    def padded(self, k: int) -> dict[str, np.ndarray]:
        """The observation layout: ``boxes`` float32[k, 4], ``box_mask`` float32[k] 0/1,
        ``box_class`` int64[k], ``box_score`` float32[k]; rows past the detections are zero."""
        d = min(len(self), int(k))
        boxes = np.zeros((k, 4), np.float32)
        mask = np.zeros((k,), np.float32)
        cls = np.zeros((k,), np.int64)
        score = np.zeros((k,), np.float32)
        boxes[:d] = self.boxes[:d]
        mask[:d] = 1.0
        cls[:d] = self.box_class[:d]
        score[:d] = self.box_score[:d]
        return {"boxes": boxes, "box_mask": mask, "box_class": cls, "box_score": score}

    @staticmethod
    def empty() -> "Detections":
        return Detections(
            boxes=np.zeros((0, 4), np.float32),
            box_class=np.zeros((0,), np.int64),
            box_score=np.zeros((0,), np.float32),
            source_id=np.zeros((0,), np.int64),
            is_duplicate=np.zeros((0,), bool),
        )


_OBJ_BLOCK = 4096  # objects' worth of random numbers drawn at once
_FP_BLOCK = 1024  # frames' worth of false positives drawn at once
_IDX_LO = np.array([0, 1, 0, 1])
_IDX_HI = np.array([2, 3, 2, 3])


class NoisyDetector:
    """Turns ground-truth boxes into noisy detections, frame by frame (see the module docstring).

    Keeps a per-object temporal state (the flicker), so call :meth:`detect` once per frame in
    order and :meth:`reset` at the start of each episode.

    Speed: the random numbers, and everything derived from them that does not depend on the
    frame (jitter and duplicate geometry as corner coefficients, score noise, false-positive
    boxes), are drawn in blocks and consumed in order, so a frame costs a few dozen small numpy
    operations; the firing-probability curve is tabulated (error < 1e-5).
    """

    def __init__(self, config: DetectorConfig = DetectorConfig(), seed: int | None = None):
        if not isinstance(config, DetectorConfig):
            raise TypeError(f"config must be a DetectorConfig, got {type(config).__name__}")
        self.config = config
        c = config
        # Step 1's size curve, tabulated against area on a grid uniform in sqrt(area) up to
        # the midpoint plus 40 scales (saturated there; np.interp holds the last value).
        s_max = c.recall_size_mid_px + 40.0 * c.recall_size_scale_px
        s = np.linspace(0.0, s_max, 8193)
        self._curve_x = s * s
        self._curve_y = c.recall_min + (c.recall_max - c.recall_min) / (
            1.0 + np.exp((c.recall_size_mid_px - s) / c.recall_size_scale_px))
        self._class_factor = np.array([1.0, c.pedestrian_recall_factor])
        l0, l1 = _logit(c.score_tp_min), _logit(c.score_tp_max)
        self._score_slope = -(l1 - l0) / c.recall_max if c.recall_max > 0.0 else 0.0
        self._rho = float(c.flicker_persistence)
        if self._rho > 0.0:
            # Forget an id once the chance its state survived the gap is below 1e-3.
            self._max_gap = max(1, int(math.ceil(math.log(1e-3) / math.log(self._rho))))
        else:
            self._max_gap = 1
        self._hi_wh = (-1.0, -1.0)
        self._rng = np.random.default_rng(seed)
        self._clear_state()

    # -- state --
    def _clear_state(self) -> None:
        self._t = 0
        self._state: dict[int, tuple[float, int]] = {}  # id -> (latent u, frame last seen)
        self._obj_n = 0
        self._obj_i = 0
        self._fp_n: list[int] = []
        self._fp_i = 0
        self._fp_row = 0
        self._fp_hw = (-1.0, -1.0)

    def reset(self, seed: int | None = None) -> None:
        """Forget every object's temporal state; reseed the generator when ``seed`` is given
        (``None`` keeps the current random stream, as in gymnasium)."""
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self._clear_state()

    @property
    def n_tracked(self) -> int:
        """Number of object ids with a remembered detectability state."""
        return len(self._state)

    # -- random blocks --
    def _refill_objects(self, m: int) -> None:
        """Per-object randomness for the next objects:

        ``_obj_u`` (3, n): u_keep, u_new (flicker), score factor exp(-logit noise - logit(
        score_tp_min)); ``_obj_dupc`` bool (n,): gets a duplicate if detected; ``_obj_dq``
        (2, n): duplicate score ratio (0 if no duplicate) and offset (-2 if no duplicate, so
        its score is negative); ``_obj_c`` and ``_obj_d`` (n, 4): the jittered box and its
        duplicate as corner coefficients, ``box = (x1, y1, x1, y1) + (w, h, w, h) * coef``.
        """
        c = self.config
        n = max(_OBJ_BLOCK, m)
        rng = self._rng
        u = rng.random((n, 6))
        z = rng.standard_normal((n, 5))
        ctr = 0.5 + c.jitter_center_frac * z[:, :2]  # centre in units of w, h from x1, y1
        half = 0.5 * np.exp(c.jitter_log_size * z[:, 2:4])  # half size in units of w, h
        self._obj_c = np.concatenate([ctr - half, ctr + half], axis=1)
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
        self._obj_d = np.zeros((n, 4))  # rows without a duplicate are never output
        self._obj_d[di] = np.concatenate([dctr - hd, dctr + hd], axis=1)
        ratio = c.duplicate_score_min + (c.duplicate_score_max - c.duplicate_score_min) * ud[:, 5]
        self._obj_dupc = dupc
        self._obj_dq = np.stack([np.zeros(n), np.full(n, -2.0)])
        self._obj_dq[0, di] = ratio
        self._obj_dq[1, di] = 0.0
        self._obj_u = np.stack([u[:, 0], u[:, 1],
                                np.exp(-c.score_logit_sigma * z[:, 4] - _logit(c.score_tp_min))])
        self._obj_n = n
        self._obj_i = 0

    def _refill_fp(self) -> None:
        """False positives for the next _FP_BLOCK frames: counts ``_fp_n``, and per false
        positive ``_fp_geom`` (n, 4) centre x, y (fractions of W, H), half width, half height
        (px), ``_fp_score`` (n,), ``_fp_meta`` (3, n) class, source id -1, not duplicate."""
        c = self.config
        rng = self._rng
        self._fp_n = rng.poisson(c.fp_rate, _FP_BLOCK).tolist()
        n = sum(self._fp_n)
        r = rng.random((n, 5))
        z = rng.standard_normal(n)
        log_smin = math.log(c.fp_size_min_px)
        size = np.exp(log_smin + (math.log(c.fp_size_max_px) - log_smin) * r[:, 2])
        ped = r[:, 4] < c.fp_pedestrian_frac
        sa = np.sqrt(np.where(ped, 0.3 + 0.3 * r[:, 3], 1.0 + r[:, 3]))  # sqrt(w / h)
        self._fp_geom = np.stack([r[:, 0], c.fp_top_frac + (1.0 - c.fp_top_frac) * r[:, 1],
                                  0.5 * size * sa, 0.5 * size / sa], axis=1)
        self._fp_score = 1.0 / (1.0 + np.exp(-_logit(c.fp_score_median)
                                             - c.fp_score_logit_sigma * z))
        self._fp_meta = np.stack([ped.astype(np.int64), np.full(n, -1, np.int64),
                                  np.zeros(n, np.int64)])
        self._fp_i = 0
        self._fp_row = 0
        self._fp_hw = (-1.0, -1.0)

    def _fp_boxes(self, W: float, H: float) -> np.ndarray:
        """The block's false-positive boxes (n, 4) xyxy px for this image size."""
        if self._fp_hw != (W, H):
            g = self._fp_geom
            cx, cy = g[:, 0] * W, g[:, 1] * H
            self._fp_xyxy = np.stack([cx - g[:, 2], cy - g[:, 3], cx + g[:, 2], cy + g[:, 3]],
                                     axis=1)
            self._fp_hw = (W, H)
        return self._fp_xyxy

    def _hi(self, W: float, H: float) -> np.ndarray:
        """Upper clip bounds (W - 1, H - 1, W, H), cached per image size."""
        if self._hi_wh != (W, H):
            self._hi_arr = np.array([W - 1.0, H - 1.0, W, H])
            self._hi_wh = (W, H)
        return self._hi_arr

    def _latent(self, ids: np.ndarray, r_keep: np.ndarray, r_new: np.ndarray, t: int) -> np.ndarray:
        """Step 2: each object's persistent latent detectability (updates the state)."""
        rho = self._rho
        if rho <= 0.0:
            return r_new
        st = self._state
        il = ids.tolist()
        rl = r_new.tolist()
        if st:
            get = st.get
            for k, (i, a) in enumerate(zip(il, r_keep.tolist())):
                s = get(i)
                if s is not None and a < rho ** (t - s[1]):
                    rl[k] = s[0]
            u = np.array(rl)
        else:
            u = r_new
        st.update(zip(il, zip(rl, [t] * len(il))))
        if t % self._max_gap == 0 and len(st) > len(il):
            self._prune(t)
        return u

    def _prune(self, t: int) -> None:
        gap = self._max_gap
        self._state = {k: v for k, v in self._state.items() if t - v[1] < gap}

    # -- the model --
    def detect(
        self,
        boxes: np.ndarray,
        box_ids: np.ndarray,
        box_class: np.ndarray,
        visible_fraction: np.ndarray,
        image_hw: tuple[int, int],
    ) -> Detections:
        """One frame: ground truth ``boxes`` float[M, 4] xyxy px, ``box_ids`` int[M] (stable,
        unique within a frame), ``box_class`` int[M] (0 vehicle, 1 pedestrian),
        ``visible_fraction`` float[M] in [0, 1], ``image_hw = (H, W)`` px -> :class:`Detections`.
        M may be 0."""
        c = self.config
        H, W = float(image_hw[0]), float(image_hw[1])
        if not (H >= 1.0 and W >= 1.0):
            raise ValueError(f"image_hw must be at least (1, 1) px, got {image_hw!r}")
        gt = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
        M = gt.shape[0]
        ids = np.asarray(box_ids, dtype=np.int64).reshape(-1)
        cls = np.asarray(box_class, dtype=np.int64).reshape(-1)
        vis = np.asarray(visible_fraction, dtype=np.float64).reshape(-1)
        if ids.shape[0] != M or cls.shape[0] != M or vis.shape[0] != M:
            raise ValueError(
                f"boxes ({M}), box_ids ({ids.shape[0]}), box_class ({cls.shape[0]}) and "
                f"visible_fraction ({vis.shape[0]}) must have the same length"
            )
        t = self._t
        self._t = t + 1
        n_fp = 0  # 6. false positives (pre-drawn)
        if c.fp_rate > 0.0:
            if self._fp_i >= len(self._fp_n):
                self._refill_fp()
            n_fp = self._fp_n[self._fp_i]
            self._fp_i += 1
            j0 = self._fp_row
            self._fp_row = j0 + n_fp

        n_dup = 0
        if M:
            i0 = self._obj_i
            if i0 + M > self._obj_n:
                self._refill_objects(M)
                i0 = 0
            i1 = self._obj_i = i0 + M
            U = self._obj_u[:, i0:i1]
            lo = gt.take(_IDX_LO, axis=1)
            wh = gt.take(_IDX_HI, axis=1)
            wh -= lo  # (w, h, w, h); an invalid GT box (x2 < x1) gives a 1 px detection
            # 1. firing probability
            p = np.interp(wh[:, 0] * wh[:, 1], self._curve_x, self._curve_y)
            if c.occlusion_exponent == 1.0:
                p *= vis
            elif c.occlusion_exponent != 0.0:
                p *= np.clip(vis, 0.0, 1.0) ** c.occlusion_exponent
            if c.pedestrian_recall_factor != 1.0:
                p *= self._class_factor.take(cls, mode="clip")
            # 2. flicker
            miss = self._latent(ids, U[0], U[1], t) >= p
            # 4. scores: sigmoid(logit mean + noise), logit mean linear in p
            s = p * self._score_slope
            np.exp(s, out=s)
            s *= U[2]
            s += 1.0
            np.reciprocal(s, out=s)  # in (0, 1)
            s -= miss  # a missed object's score is negative: never output
            # 5. duplicates (decided here, built below)
            dup = self._obj_dupc[i0:i1] > miss
            if np.count_nonzero(dup):
                n_dup = M
        n_c = M + n_dup + n_fp
        if n_c == 0:
            if self._state and t % self._max_gap == 0:
                self._prune(t)
            return Detections.empty()

        # Candidates: M primaries, then M duplicates (if any), then false positives.
        cb = np.empty((n_c, 4))
        cs = np.empty(n_c)
        ci = np.zeros((3, n_c), np.int64)  # rows: class, source id, is duplicate
        if M:
            # 3. jitter (precomputed corner coefficients)
            b = wh * self._obj_c[i0:i1]
            b += lo
            cb[:M] = b
            cs[:M] = s
            ci[0, :M] = cls
            ci[1, :M] = ids
            if n_dup:
                b = wh * self._obj_d[i0:i1]
                b += lo
                cb[M:2 * M] = b
                dq = self._obj_dq[:, i0:i1]
                s *= dq[0]
                s += dq[1]  # negative unless this object fired and has a duplicate
                cs[M:2 * M] = s
                ci[:2, M:2 * M] = ci[:2, :M]
                ci[2, M:2 * M] = 1
        if n_fp:
            k = M + n_dup
            j1 = j0 + n_fp
            cb[k:] = self._fp_boxes(W, H)[j0:j1]
            cs[k:] = self._fp_score[j0:j1]
            ci[:, k:] = self._fp_meta[:, j0:j1]

        # 7. threshold (disabled candidates have negative scores), sort, cap, clip
        neg = -cs
        order = neg.argsort(kind="stable")
        neg = neg.take(order)
        n_keep = min(int(neg.searchsorted(-c.score_threshold, side="right")), c.max_detections)
        order = order[:n_keep]
        b = cb.take(order, axis=0)
        np.maximum(b, 0.0, out=b)
        np.minimum(b, self._hi(W, H), out=b)
        b[:, 2:] = np.maximum(b[:, 2:], b[:, :2] + 1.0)
        meta = ci.take(order, axis=1)
        return Detections(
            boxes=b.astype(np.float32),
            box_class=meta[0],
            box_score=np.negative(neg[:n_keep], dtype=np.float32),
            source_id=meta[1],
            is_duplicate=meta[2].astype(bool),
        )


# --------------------------------------------------------------------------------------------
# Evaluation
# --------------------------------------------------------------------------------------------


def box_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU matrix float64[len(a), len(b)] of xyxy boxes."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4)
    ix = np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0])
    iy = np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1])
    inter = np.maximum(ix, 0.0) * np.maximum(iy, 0.0)
    area_a = np.maximum(a[:, 2] - a[:, 0], 0.0) * np.maximum(a[:, 3] - a[:, 1], 0.0)
    area_b = np.maximum(b[:, 2] - b[:, 0], 0.0) * np.maximum(b[:, 3] - b[:, 1], 0.0)
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0.0, inter / np.where(union > 0.0, union, 1.0), 0.0)


def _field(frame: Any, name: str):
    if isinstance(frame, Mapping):
        return frame.get(name)
    return getattr(frame, name, None)


def _unpack(frame: Any, with_score: bool):
    """(boxes[N,4], class[N], score[N] or None, visible[N] or None) from a frame given as a
    Detections, a mapping / object with ``boxes`` (+ optional ``box_class``, ``box_score``,
    ``box_mask``, ``visible_fraction``), or a bare box array."""
    if isinstance(frame, np.ndarray) or isinstance(frame, (list, tuple)):
        boxes = np.asarray(frame, dtype=np.float64).reshape(-1, 4)
        return boxes, np.zeros(len(boxes), np.int64), None, None
    boxes = np.asarray(_field(frame, "boxes"), dtype=np.float64).reshape(-1, 4)
    n = len(boxes)
    cls = _field(frame, "box_class")
    cls = np.zeros(n, np.int64) if cls is None else np.asarray(cls, dtype=np.int64).reshape(-1)
    score = _field(frame, "box_score") if with_score else None
    score = None if score is None else np.asarray(score, dtype=np.float64).reshape(-1)
    vis = _field(frame, "visible_fraction")
    vis = None if vis is None else np.asarray(vis, dtype=np.float64).reshape(-1)
    mask = _field(frame, "box_mask")
    if mask is not None:
        sel = np.asarray(mask).reshape(-1) > 0
        boxes, cls = boxes[sel], cls[sel]
        score = None if score is None else score[sel]
        vis = None if vis is None else vis[sel]
    return boxes, cls, score, vis


def _size_bucket(boxes: np.ndarray, edges: tuple[float, float]) -> np.ndarray:
    w = np.maximum(boxes[:, 2] - boxes[:, 0], 0.0)
    h = np.maximum(boxes[:, 3] - boxes[:, 1], 0.0)
    return np.searchsorted(np.asarray(edges, dtype=np.float64), np.sqrt(w * h), side="right")


def _ratio(a: float, b: float) -> float:
    return float(a) / float(b) if b > 0 else float("nan")


def evaluate(
    gt_frames: Sequence[Any],
    det_frames: Sequence[Any],
    iou: float = 0.5,
    size_edges: tuple[float, float] = SIZE_EDGES_PX,
    class_aware: bool = True,
) -> dict:
    """Recall and precision by size bucket over a sequence of frames.

    Each GT frame is a mapping or object with ``boxes`` xyxy px (and optionally ``box_class``,
    ``box_mask`` to select valid rows, ``visible_fraction``) or a bare ``[N, 4]`` array; each
    detection frame is a :class:`Detections`, or the same kind of mapping with ``box_score``
    (an observation dict works: its ``box_mask`` is honoured). Per frame, detections in
    descending score order are greedily matched to the unmatched GT box (of the same class when
    ``class_aware``) with the highest IoU, if that IoU >= ``iou``; everything unmatched,
    duplicates included, is a false positive.

    Buckets are on sqrt(box area) in px: small < size_edges[0] <= medium < size_edges[1] <=
    large (default 8 and 24: COCO's 32 and 96 px scaled to our 160 px-wide images). A true
    positive counts in its GT box's bucket, a false positive in its own box's bucket, so per
    bucket ``recall = tp / n_gt`` and ``precision = tp / (tp + fp)`` (NaN when undefined).

    Returns a dict: ``"small"``, ``"medium"``, ``"large"``, ``"all"``: each ``{"n_gt", "n_det",
    "tp", "fp", "recall", "precision"}``; ``"by_class"``: ``{"vehicle"|"pedestrian": {"n_gt",
    "tp", "recall"}}``; ``"by_visibility"`` (only when the GT frames carry ``visible_fraction``):
    ``{"full" (>= 0.95) | "partial" ([0.5, 0.95)) | "heavy" (< 0.5): {"n_gt", "tp", "recall",
    "recall_small", "recall_medium", "recall_large"}}``; ``"mean_iou_tp"``, ``"fp_per_frame"``,
    ``"n_frames"``, ``"iou"``, ``"size_edges_px"``.
    """
    if len(gt_frames) != len(det_frames):
        raise ValueError(f"{len(gt_frames)} GT frames but {len(det_frames)} detection frames")
    nb = len(_BUCKETS)
    # counts[visibility bucket, size bucket]; visibility bucket 2 ("full") when unknown
    n_gt = np.zeros((3, nb), np.int64)
    tp = np.zeros((3, nb), np.int64)
    fp = np.zeros(nb, np.int64)
    cls_gt = np.zeros(2, np.int64)
    cls_tp = np.zeros(2, np.int64)
    vis_edges = np.array([0.5, 0.95])
    have_vis = False
    iou_sum = 0.0
    for gframe, dframe in zip(gt_frames, det_frames):
        g, gc, _, gv = _unpack(gframe, with_score=False)
        d, dc, ds, _ = _unpack(dframe, with_score=True)
        gb = _size_bucket(g, size_edges)
        db = _size_bucket(d, size_edges)
        if gv is not None:
            have_vis = True
            gvb = np.searchsorted(vis_edges, gv, side="right")
        else:
            gvb = np.full(len(g), 2, np.int64)
        gcc = np.clip(gc, 0, 1)
        np.add.at(n_gt, (gvb, gb), 1)
        cls_gt += np.bincount(gcc, minlength=2)
        is_tp = np.zeros(len(d), bool)
        if len(g) and len(d):
            m = box_iou(d, g)
            if class_aware:
                m = np.where(dc[:, None] == gc[None, :], m, -1.0)
            order = np.argsort(-ds, kind="stable") if ds is not None else np.arange(len(d))
            matched = np.zeros(len(g), bool)
            for i in order:
                row = np.where(matched, -1.0, m[i])
                j = int(np.argmax(row))
                if row[j] >= iou:
                    matched[j] = True
                    is_tp[i] = True
                    iou_sum += float(row[j])
                    tp[gvb[j], gb[j]] += 1
                    cls_tp[gcc[j]] += 1
        fp += np.bincount(db[~is_tp], minlength=nb)
    n_frames = len(gt_frames)
    out: dict[str, Any] = {}
    tps, gts = tp.sum(axis=0), n_gt.sum(axis=0)
    for k, name in enumerate(_BUCKETS):
        out[name] = {
            "n_gt": int(gts[k]),
            "n_det": int(tps[k] + fp[k]),
            "tp": int(tps[k]),
            "fp": int(fp[k]),
            "recall": _ratio(tps[k], gts[k]),
            "precision": _ratio(tps[k], tps[k] + fp[k]),
        }
    T, F, N = int(tps.sum()), int(fp.sum()), int(gts.sum())
    out["all"] = {"n_gt": N, "n_det": T + F, "tp": T, "fp": F,
                  "recall": _ratio(T, N), "precision": _ratio(T, T + F)}
    out["by_class"] = {
        name: {"n_gt": int(cls_gt[k]), "tp": int(cls_tp[k]), "recall": _ratio(cls_tp[k], cls_gt[k])}
        for k, name in enumerate(("vehicle", "pedestrian"))
    }
    if have_vis:
        out["by_visibility"] = {}
        for v, name in ((2, "full"), (1, "partial"), (0, "heavy")):
            r = {"n_gt": int(n_gt[v].sum()), "tp": int(tp[v].sum()),
                 "recall": _ratio(tp[v].sum(), n_gt[v].sum())}
            for k, b in enumerate(_BUCKETS):
                r[f"recall_{b}"] = _ratio(tp[v, k], n_gt[v, k])
            out["by_visibility"][name] = r
    out["mean_iou_tp"] = _ratio(iou_sum, T)
    out["fp_per_frame"] = _ratio(F, n_frames)
    out["n_frames"] = n_frames
    out["iou"] = float(iou)
    out["size_edges_px"] = tuple(float(e) for e in size_edges)
    return out


def format_table(result: dict) -> str:
    """A plain-text table of an :func:`evaluate` result (and of :func:`benchmark_detector`'s
    timing, when present)."""
    e0, e1 = result["size_edges_px"]
    ranges = {"small": f"< {e0:g} px", "medium": f"{e0:g}-{e1:g} px", "large": f">= {e1:g} px",
              "all": "any"}
    lines = [f"IoU >= {result['iou']:g}, {result['n_frames']} frames",
             f"{'bucket':<8} {'sqrt(area)':<12} {'n_gt':>6} {'n_det':>7} {'recall':>7} "
             f"{'precision':>10}"]
    for name in (*_BUCKETS, "all"):
        r = result[name]
        lines.append(f"{name:<8} {ranges[name]:<12} {r['n_gt']:>6} {r['n_det']:>7} "
                     f"{r['recall']:>7.3f} {r['precision']:>10.3f}")
    lines.append("recall by class: " + ", ".join(
        f"{name} {r['recall']:.3f} (n={r['n_gt']})" for name, r in result["by_class"].items()))
    if "by_visibility" in result:
        lines.append(f"{'visibility':<19} {'n_gt':>6} {'recall':>7} {'small':>7} {'medium':>7} "
                     f"{'large':>7}")
        bounds = {"full": ">= 0.95", "partial": "0.5-0.95", "heavy": "< 0.5"}
        for name, r in result["by_visibility"].items():
            lines.append(f"{name:<8} {bounds[name]:<10} {r['n_gt']:>6} {r['recall']:>7.3f} "
                         f"{r['recall_small']:>7.3f} {r['recall_medium']:>7.3f} "
                         f"{r['recall_large']:>7.3f}")
    lines.append(f"mean IoU of true positives {result['mean_iou_tp']:.3f}; "
                 f"false positives per frame {result['fp_per_frame']:.3f}")
    if "us_per_frame" in result:
        lines.append(f"detect(): {result['us_per_frame']:.1f} us per frame "
                     f"(mean {result['gt_per_frame']:.1f} GT boxes per frame)")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# Benchmark on synthetic ground truth
# --------------------------------------------------------------------------------------------


def _synthetic_gt(n_frames: int, rng: np.random.Generator, image_hw=(96, 160),
                  episode_len: int = 60) -> list[dict[str, np.ndarray]]:
    """Frames of tracked objects with a realistic spread of sizes and occlusions: per episode
    of ``episode_len`` frames, ~20 objects (70 % vehicles; ~6 in view per frame), each in view
    for a random span, of size sqrt(area) log-uniform in [3, 64] px and drifting (approaching /
    receding), centres mostly in the lower part of the image, half fully visible and the rest
    with a slowly varying visible fraction in [0.1, 1]; boxes clipped to the image, those under
    2 px or 10 % visible dropped (as the camera does)."""
    H, W = image_hw
    frames: list[dict[str, np.ndarray]] = []
    next_id = 0
    while len(frames) < n_frames:
        L = min(episode_len, n_frames - len(frames))
        n = int(rng.poisson(20)) + 1
        ids = next_id + np.arange(n)
        next_id += n
        cls = (rng.random(n) < 0.3).astype(np.int64)
        start = rng.integers(0, L, n)
        dur = rng.integers(5, L + 1, n)
        log_s = rng.uniform(np.log(3.0), np.log(64.0), n)
        dlog_s = rng.normal(0.0, 0.02, n)
        aspect = np.where(cls == PEDESTRIAN, rng.uniform(0.3, 0.5, n), rng.uniform(1.0, 2.2, n))
        cx = rng.uniform(0.0, W, n)
        cy = rng.uniform(0.35 * H, 0.9 * H, n)
        vcx = rng.normal(0.0, 0.8, n)
        occluded = rng.random(n) < 0.5
        v = np.where(occluded, rng.uniform(0.1, 1.0, n), 1.0)
        for f in range(L):
            alive = (f >= start) & (f < start + dur)
            s = np.exp(log_s)
            sa = np.sqrt(aspect)
            b = np.stack([cx - 0.5 * s * sa, cy - 0.5 * s / sa, cx + 0.5 * s * sa, cy + 0.5 * s / sa], 1)
            b[:, [0, 2]] = np.clip(b[:, [0, 2]], 0, W)
            b[:, [1, 3]] = np.clip(b[:, [1, 3]], 0, H)
            ok = alive & ((b[:, 2] - b[:, 0]) >= 2) & ((b[:, 3] - b[:, 1]) >= 2) & (v >= 0.1)
            frames.append({
                "boxes": b[ok].astype(np.float32),
                "box_ids": ids[ok].astype(np.int64),
                "box_class": cls[ok],
                "visible_fraction": v[ok].astype(np.float32),
            })
            log_s = np.clip(log_s + dlog_s, np.log(2.0), np.log(90.0))
            cx = cx + vcx
            v = np.where(occluded, np.clip(v + rng.normal(0.0, 0.03, n), 0.05, 1.0), 1.0)
    return frames


def benchmark_detector(n_frames: int = 2000, seed: int = 0,
                       config: DetectorConfig | None = None, image_hw=(96, 160),
                       verbose: bool = True) -> dict:
    """Runs the detector on synthetic GT frames (see ``_synthetic_gt``) and returns the
    :func:`evaluate` result plus ``us_per_frame`` and ``gt_per_frame``; prints the table when
    ``verbose``."""
    rng = np.random.default_rng(seed)
    gt = _synthetic_gt(n_frames, rng, image_hw)
    det = NoisyDetector(config or DetectorConfig(), seed=seed + 1)
    dets = []
    t0 = time.perf_counter()
    for g in gt:
        dets.append(det.detect(g["boxes"], g["box_ids"], g["box_class"], g["visible_fraction"],
                               image_hw))
    dt = time.perf_counter() - t0
    res = evaluate(gt, dets)
    res["us_per_frame"] = 1e6 * dt / max(1, len(gt))
    res["gt_per_frame"] = float(np.mean([len(g["boxes"]) for g in gt])) if gt else 0.0
    if verbose:
        print(format_table(res))
    return res


if __name__ == "__main__":
    benchmark_detector()

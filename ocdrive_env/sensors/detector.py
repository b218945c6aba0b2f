"""A noisy object detector made from ground-truth boxes (``boxes="noisy"``).

The camera gives, each frame, the exact boxes of the visible objects. A policy trained on those
learns to trust them completely, which a policy fed by a real detector cannot do. This module
turns the ground truth into what a COCO-trained two-stage detector (Faster R-CNN / Detectron,
vehicle, person and traffic light classes) would plausibly output on our small synthetic frames, with every
failure mode such a detector has: misses that depend on object size and occlusion, frame to
frame flicker, localisation jitter, background false positives, duplicate boxes and confidence
scores. It is made from the ground truth, not learned, so it is cheap (well under a
millisecond a frame: about 0.1 ms for 20 boxes on a slow shared CPU), seeded and exactly
reproducible. Input: the camera's GT boxes with stable object ids, classes and visible
fractions; output: :class:`Detections`. :func:`ocdrive_env.sensors.detector_eval.evaluate`
scores any detections (these, or a real detector's) against GT by size bucket.

Units and sizes
---------------
All boxes are ``xyxy`` in pixels of the camera image (default 96 x 160, H x W). The *size* of a
box is ``sqrt(area)`` in pixels. COCO measures object size the same way (area ranges small
< 32^2, medium < 96^2, large otherwise) on images about 640 px wide; our images are 160 px
wide, so the COCO ranges scaled by 160/640 = 1/4 give our buckets (used by
:func:`~ocdrive_env.sensors.detector_eval.evaluate`):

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
   Traffic lights (class 2) follow the same size curve with no extra factor: their heads are
   small boxes (a few pixels wide until close), so the curve alone makes them the most often
   missed and flickering class, as COCO detectors' traffic-light AP is among their lowest.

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
   threshold, i.e. ~0.34 false positives per frame. ``source_id`` is -1. (None is labelled
   traffic light: they would mostly land in the sky, which this model keeps clear.)

7. **Output**: every box clipped to the image and made at least 1 px wide and high, scores
   below ``score_threshold`` [0.3, the usual visualisation/deployment threshold of Detectron
   models] dropped, the rest sorted by score, highest first, and capped to
   ``max_detections`` [32, the observation's K].

Note the firing probability (step 1) is before the score threshold, which removes a further
share of weak true positives: < 1 % of unoccluded ones with the defaults, up to ~20 % of the
most occluded. The measured table (``python -m ocdrive_env.sensors.detector_eval``,
:func:`~ocdrive_env.sensors.detector_eval.benchmark_detector`) gives the end-to-end recall and precision per size bucket; the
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
``Detections.padded(k)`` gives the observation layout). Scoring detections against ground
truth (``evaluate``, ``format_table``, ``benchmark_detector``) is
:mod:`ocdrive_env.sensors.detector_eval`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
import numpy as np

from ocdrive_env.spec import MAX_BOXES
from ocdrive_env.world.scene import KIND_NAMES, PEDESTRIAN, VEHICLE

from .detector_draws import FalsePositiveDraws, ObjectDraws, draw_false_positives, draw_objects, logit
from .detector_kernels import candidates, firing_probability, select

__all__ = ["VEHICLE", "PEDESTRIAN", "DetectorConfig", "Detections", "NoisyDetector"]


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
    max_detections: int = MAX_BOXES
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
        z = (logit(t) - logit(self.fp_score_median)) / self.fp_score_logit_sigma
        return 0.5 * math.erfc(z / math.sqrt(2.0))

    def expected_fp_per_frame(self) -> float:
        """Mean false positives per output frame (before the max_detections cap)."""
        return self.fp_rate * self.fp_survival()

    def describe(self) -> str:
        """One line per field: ``name = value``."""
        return "\n".join(f"{f.name} = {getattr(self, f.name)!r}" for f in fields(self))


# --------------------------------------------------------------------------------------------
# Detections and the detector
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Detections:
    """One frame of detector output, sorted by score, highest first (D <= max_detections).

    ``boxes`` float32[D, 4] xyxy px inside the image, each at least 1 px wide and high;
    ``box_class`` int64[D] (:data:`~ocdrive_env.world.scene.KIND_NAMES`); ``box_score`` float32[D] in [0, 1];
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


class NoisyDetector:
    """Turns ground-truth boxes into noisy detections, frame by frame (see the module docstring).

    Keeps a per-object temporal state (the flicker), so call :meth:`detect` once per frame in
    order and :meth:`reset` at the start of each episode.

    Speed: the random numbers, and everything derived from them that does not depend on the
    frame, are drawn in blocks and consumed in order (:mod:`~ocdrive_env.sensors.detector_draws`),
    and the per-frame arithmetic is compiled (:mod:`~ocdrive_env.sensors.detector_kernels`; the
    exponential stays in numpy), so a frame costs a few calls; the firing-probability curve is
    tabulated (error < 1e-5).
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
        self._class_factor = np.ones(len(KIND_NAMES))   # per box class
        self._class_factor[PEDESTRIAN] = c.pedestrian_recall_factor
        l0, l1 = logit(c.score_tp_min), logit(c.score_tp_max)
        self._score_slope = -(l1 - l0) / c.recall_max if c.recall_max > 0.0 else 0.0
        self._rho = float(c.flicker_persistence)
        if self._rho > 0.0:
            # Forget an id once the chance its state survived the gap is below 1e-3.
            self._max_gap = max(1, int(math.ceil(math.log(1e-3) / math.log(self._rho))))
        else:
            self._max_gap = 1
        self._rng = np.random.default_rng(seed)
        self._clear_state()

    # -- state --
    def _clear_state(self) -> None:
        self._t = 0
        self._state: dict[int, tuple[float, int]] = {}  # id -> (latent u, frame last seen)
        self._obj: ObjectDraws | None = None   # drawn anew at the first object after a reset
        self._obj_i = 0
        self._fp: FalsePositiveDraws | None = None
        self._fp_i = 0
        self._fp_row = 0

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
        unique within a frame), ``box_class`` int[M] (:data:`~ocdrive_env.world.scene.KIND_NAMES`),
        ``visible_fraction`` float[M] in [0, 1], ``image_hw = (H, W)`` px -> :class:`Detections`.
        M may be 0."""
        H, W = float(image_hw[0]), float(image_hw[1])
        if not (H >= 1.0 and W >= 1.0):
            raise ValueError(f"image_hw must be at least (1, 1) px, got {image_hw!r}")
        gt, ids, cls, vis = _frame_arrays(boxes, box_ids, box_class, visible_fraction)
        M = gt.shape[0]
        t = self._t
        self._t = t + 1
        n_fp, j0 = self._take_false_positives()                     # 6. (pre-drawn)
        if M == 0 and n_fp == 0:
            if self._state and t % self._max_gap == 0:
                self._prune(t)
            return Detections.empty()
        obj, i0, p, u, e = self._score_objects(gt, ids, cls, vis, t)
        fp = self._fp if n_fp else _NO_FALSE_POSITIVES
        cb, cs, ci = candidates(gt, ids, cls, p, u, e, i0, obj.u, obj.c, obj.d, obj.dq, obj.dupc,
                                j0, n_fp, fp.boxes(W, H), fp.score, fp.meta)
        c = self.config
        boxes, box_class, score, source, dup = select(cb, cs, ci, c.score_threshold, c.max_detections, W, H)
        return Detections(boxes=boxes, box_class=box_class, box_score=score, source_id=source, is_duplicate=dup)

    def _take_false_positives(self) -> tuple[int, int]:
        """Step 6: this frame's number of false positives and the row of the first in the block."""
        if self.config.fp_rate <= 0.0:
            return 0, 0
        if self._fp is None or self._fp_i >= len(self._fp.counts):
            self._fp = draw_false_positives(self._rng, self.config)
            self._fp_i = 0
            self._fp_row = 0
        n_fp = self._fp.counts[self._fp_i]
        self._fp_i += 1
        j0 = self._fp_row
        self._fp_row = j0 + n_fp
        return n_fp, j0

    def _score_objects(self, gt: np.ndarray, ids: np.ndarray, cls: np.ndarray, vis: np.ndarray, t: int
                       ) -> tuple[ObjectDraws, int, np.ndarray, np.ndarray, np.ndarray]:
        """Steps 1, 2 and the exponential of step 4 for the M ground-truth objects of frame ``t``:
        the object draws and this frame's first row in them, the firing probabilities ``p``, the
        latent detectabilities ``u`` and ``exp(p * score_slope)`` (each ``[M]``). With M = 0 no
        draws are consumed."""
        c = self.config
        M = gt.shape[0]
        if M == 0:
            return _NO_OBJECTS, 0, _EMPTY, _EMPTY, _EMPTY
        i0 = self._obj_i
        if self._obj is None or i0 + M > len(self._obj):
            self._obj = draw_objects(self._rng, c, M)
            i0 = 0
        self._obj_i = i0 + M
        U = self._obj.u
        if c.occlusion_exponent == 1.0:
            vis_term = vis
        elif c.occlusion_exponent != 0.0:
            vis_term = np.clip(vis, 0.0, 1.0) ** c.occlusion_exponent
        else:
            vis_term = np.ones(M)
        p = firing_probability(gt, vis_term, cls, self._class_factor, self._curve_x, self._curve_y)
        u = self._latent(ids, U[0, i0:i0 + M], U[1, i0:i0 + M], t)   # 2. flicker
        return self._obj, i0, p, u, np.exp(p * self._score_slope)


_EMPTY = np.zeros(0)
_NO_OBJECTS = ObjectDraws(u=np.zeros((3, 0)), c=np.zeros((0, 4)), d=np.zeros((0, 4)), dupc=np.zeros(0, bool),
                          dq=np.zeros((2, 0)))
_NO_FALSE_POSITIVES = FalsePositiveDraws(counts=[], geom=np.zeros((0, 4)), score=np.zeros(0),
                                         meta=np.zeros((3, 0), np.int64))


def _frame_arrays(boxes, box_ids, box_class, visible_fraction
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The inputs of :meth:`NoisyDetector.detect` as ``float64[M, 4]``, ``int64[M]``, ``int64[M]``
    and ``float64[M]``; raises ``ValueError`` when their lengths differ."""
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
    return gt, ids, cls, vis

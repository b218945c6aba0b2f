"""Scoring detections against ground truth by size bucket, and the noisy detector's benchmark.

:func:`evaluate` scores any detections (the :class:`~ocdrive_env.sensors.detector.NoisyDetector`'s,
or a real detector's) against ground-truth boxes: recall and precision per size bucket, per class
and per visibility. :func:`format_table` prints a result; :func:`benchmark_detector` runs the
noisy detector on synthetic ground truth and scores it (``python -m ocdrive_env.sensors.detector_eval``
prints its table).

Size buckets are on ``sqrt(box area)`` in pixels: COCO's small / medium / large boundaries (32
and 96 px at COCO's ~640 px width) scaled by 160 / 640 to our 160 px-wide images, i.e. 8 and 24 px.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from ocdrive_env.spec import IMAGE_SIZE
from ocdrive_env.world.scene import KIND_NAMES, PEDESTRIAN, VEHICLE

from .detector import DetectorConfig, NoisyDetector

__all__ = ["SIZE_EDGES_PX", "box_iou", "evaluate", "format_table", "format_class_table", "average_precision",
           "benchmark_detector"]

#: small / medium / large boundaries on sqrt(box area) in pixels: COCO's 32 and 96 px scaled by
#: 160 / 640 (our image width over COCO's typical width).
SIZE_EDGES_PX: tuple[float, float] = (8.0, 24.0)
_BUCKETS = ("small", "medium", "large")
_VIS_EDGES = np.array([0.5, 0.95])
_VIS_BUCKETS = ((2, "full"), (1, "partial"), (0, "heavy"))   # (visibility bucket, name)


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
    detection frame is a :class:`~ocdrive_env.sensors.detector.Detections`, or the same kind of
    mapping with ``box_score`` (an observation dict works: its ``box_mask`` is honoured). Per
    frame, detections in descending score order are greedily matched to the unmatched GT box (of
    the same class when ``class_aware``) with the highest IoU, if that IoU >= ``iou``;
    everything unmatched, duplicates included, is a false positive.

    Buckets are on sqrt(box area) in px: small < size_edges[0] <= medium < size_edges[1] <=
    large (default 8 and 24: COCO's 32 and 96 px scaled to our 160 px-wide images). A true
    positive counts in its GT box's bucket, a false positive in its own box's bucket, so per
    bucket ``recall = tp / n_gt`` and ``precision = tp / (tp + fp)`` (NaN when undefined).

    Returns a dict: ``"small"``, ``"medium"``, ``"large"``, ``"all"``: each ``{"n_gt", "n_det",
    "tp", "fp", "recall", "precision"}``; ``"by_class"``: per name of
    :data:`~ocdrive_env.world.scene.KIND_NAMES` (``"vehicle"``, ``"pedestrian"``,
    ``"traffic_light"``) ``{"n_gt", "tp", "recall"}``; ``"by_visibility"`` (only when the GT frames carry ``visible_fraction``):
    ``{"full" (>= 0.95) | "partial" ([0.5, 0.95)) | "heavy" (< 0.5): {"n_gt", "tp", "recall",
    "recall_small", "recall_medium", "recall_large"}}``; ``"mean_iou_tp"``, ``"fp_per_frame"``,
    ``"n_frames"``, ``"iou"``, ``"size_edges_px"``.

    Per class also ``"n_det"``, ``"fp"``, ``"precision"`` and ``"ap"`` in ``"by_class"``, and
    ``"by_class_size"``: per class and size bucket (``"small"``, ``"medium"``, ``"large"``,
    and ``"medium+large"``, objects of at least ``size_edges[0]`` px) ``{"n_gt", "n_det", "tp",
    "fp", "recall", "precision", "ap"}``; ``"ap"``: per size bucket and ``"all"``, the mean
    over the classes that have ground truth there (mAP). AP is the area under the
    precision-recall curve of the detections as given, ranked by score (COCO's 101-point
    interpolation) at the one IoU ``iou`` (AP50 by default); detections below a detector's own
    score threshold cannot count, so give a real detector's output at a low threshold to
    measure its AP. With ``class_aware=False`` class figures are of the GT's class for true
    positives and the detection's for false positives.
    """
    if len(gt_frames) != len(det_frames):
        raise ValueError(f"{len(gt_frames)} GT frames but {len(det_frames)} detection frames")
    counts = _Counts()
    for gframe, dframe in zip(gt_frames, det_frames):
        counts.add_frame(gframe, dframe, iou, size_edges, class_aware)
    return counts.summary(len(gt_frames), iou, size_edges)


def _zeros(*shape: int):
    return field(default_factory=lambda: np.zeros(shape, np.int64))


@dataclass
class _Counts:
    """Running counts of :func:`evaluate`: ``n_gt`` and ``tp`` per [visibility bucket, size
    bucket] (visibility bucket 2, "full", when unknown), ``fp`` per size bucket, GT and true
    positives per class, the IoU sum of the true positives."""

    n_gt: np.ndarray = _zeros(3, len(_BUCKETS))
    tp: np.ndarray = _zeros(3, len(_BUCKETS))
    fp: np.ndarray = _zeros(len(_BUCKETS))
    cls_gt: np.ndarray = _zeros(len(KIND_NAMES))
    cls_tp: np.ndarray = _zeros(len(KIND_NAMES))
    have_vis: bool = False
    iou_sum: float = 0.0
    cs_gt: np.ndarray = _zeros(len(KIND_NAMES), len(_BUCKETS))
    cs_tp: np.ndarray = _zeros(len(KIND_NAMES), len(_BUCKETS))
    cs_fp: np.ndarray = _zeros(len(KIND_NAMES), len(_BUCKETS))
    ranked: list = field(default_factory=list)     # per frame (score, is_tp, class, bucket) of each detection

    def add_frame(self, gframe: Any, dframe: Any, iou: float, size_edges: tuple[float, float],
                  class_aware: bool) -> None:
        """Match one frame's detections to its ground truth (greedily, by score) and count."""
        g, gc, _, gv = _unpack(gframe, with_score=False)
        d, dc, ds, _ = _unpack(dframe, with_score=True)
        gb = _size_bucket(g, size_edges)
        db = _size_bucket(d, size_edges)
        if gv is not None:
            self.have_vis = True
            gvb = np.searchsorted(_VIS_EDGES, gv, side="right")
        else:
            gvb = np.full(len(g), 2, np.int64)
        gcc = np.clip(gc, 0, len(KIND_NAMES) - 1)
        np.add.at(self.n_gt, (gvb, gb), 1)
        np.add.at(self.cs_gt, (gcc, gb), 1)
        dcc = np.clip(dc, 0, len(KIND_NAMES) - 1)
        d_cls, d_bucket = dcc.copy(), db.copy()         # a true positive counts in its GT's class and bucket
        self.cls_gt += np.bincount(gcc, minlength=len(KIND_NAMES))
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
                    self.iou_sum += float(row[j])
                    self.tp[gvb[j], gb[j]] += 1
                    self.cls_tp[gcc[j]] += 1
                    d_cls[i], d_bucket[i] = gcc[j], gb[j]
        self.fp += np.bincount(db[~is_tp], minlength=len(_BUCKETS))
        np.add.at(self.cs_tp, (d_cls[is_tp], d_bucket[is_tp]), 1)
        np.add.at(self.cs_fp, (d_cls[~is_tp], d_bucket[~is_tp]), 1)
        score = np.ones(len(d)) if ds is None else ds
        self.ranked.append(np.stack([score, is_tp, d_cls, d_bucket], 1).reshape(-1, 4))

    def summary(self, n_frames: int, iou: float, size_edges: tuple[float, float]) -> dict:
        """The result dict of :func:`evaluate`."""
        n_gt, tp, fp = self.n_gt, self.tp, self.fp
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
        ranked = np.concatenate(self.ranked) if self.ranked else np.zeros((0, 4))
        order = np.argsort(-ranked[:, 0], kind="stable")
        ranked = ranked[order]

        def cell(c: int, buckets: tuple[int, ...]) -> dict:
            gt_n = int(self.cs_gt[c, list(buckets)].sum())
            t, f = int(self.cs_tp[c, list(buckets)].sum()), int(self.cs_fp[c, list(buckets)].sum())
            sel = (ranked[:, 2] == c) & np.isin(ranked[:, 3], buckets)
            return {"n_gt": gt_n, "n_det": t + f, "tp": t, "fp": f, "recall": _ratio(t, gt_n),
                    "precision": _ratio(t, t + f), "ap": average_precision(ranked[sel, 1] > 0, gt_n)}

        every = tuple(range(len(_BUCKETS)))
        out["by_class"] = {}
        out["by_class_size"] = {}
        for k, name in enumerate(KIND_NAMES):
            c = cell(k, every)
            out["by_class"][name] = {"n_gt": int(self.cls_gt[k]), "tp": int(self.cls_tp[k]),
                                     "recall": _ratio(self.cls_tp[k], self.cls_gt[k]), "n_det": c["n_det"],
                                     "fp": c["fp"], "precision": c["precision"], "ap": c["ap"]}
            per = {b: cell(k, (j,)) for j, b in enumerate(_BUCKETS)}
            per["medium+large"] = cell(k, (1, 2))
            out["by_class_size"][name] = per
        out["ap"] = {}
        for b in (*_BUCKETS, "medium+large", "all"):
            aps = [out["by_class_size"][n][b]["ap"] if b != "all" else out["by_class"][n]["ap"] for n in KIND_NAMES]
            aps = [a for a in aps if a == a]
            out["ap"][b] = float(np.mean(aps)) if aps else float("nan")
        if self.have_vis:
            out["by_visibility"] = {}
            for v, name in _VIS_BUCKETS:
                r = {"n_gt": int(n_gt[v].sum()), "tp": int(tp[v].sum()),
                     "recall": _ratio(tp[v].sum(), n_gt[v].sum())}
                for k, b in enumerate(_BUCKETS):
                    r[f"recall_{b}"] = _ratio(tp[v, k], n_gt[v, k])
                out["by_visibility"][name] = r
        out["mean_iou_tp"] = _ratio(self.iou_sum, T)
        out["fp_per_frame"] = _ratio(F, n_frames)
        out["n_frames"] = n_frames
        out["iou"] = float(iou)
        out["size_edges_px"] = tuple(float(e) for e in size_edges)
        return out


def average_precision(is_tp: np.ndarray, n_gt: int) -> float:
    """AP of detections ranked by descending score (``is_tp`` in that order) against ``n_gt``
    ground-truth objects: COCO's 101-point interpolated area under the precision-recall curve
    (NaN without ground truth)."""
    if n_gt <= 0:
        return float("nan")
    is_tp = np.asarray(is_tp, bool)
    if not is_tp.size:
        return 0.0
    tp = np.cumsum(is_tp)
    fp = np.cumsum(~is_tp)
    recall = tp / n_gt
    precision = tp / np.maximum(tp + fp, 1)
    envelope = np.maximum.accumulate(precision[::-1])[::-1]
    points = np.linspace(0.0, 1.0, 101)
    at = np.searchsorted(recall, points, side="left")
    return float(np.mean(np.where(at < len(envelope), envelope[np.minimum(at, len(envelope) - 1)], 0.0)))


def format_class_table(result: dict) -> str:
    """A plain-text table of an :func:`evaluate` result per class and size bucket: recall,
    precision and AP."""
    lines = [f"{'class':<14} {'bucket':<13} {'n_gt':>6} {'n_det':>7} {'recall':>7} {'precision':>10} {'AP':>6}"]
    for name, per in result["by_class_size"].items():
        for b, r in per.items():
            lines.append(f"{name:<14} {b:<13} {r['n_gt']:>6} {r['n_det']:>7} {r['recall']:>7.3f} "
                         f"{r['precision']:>10.3f} {r['ap']:>6.3f}")
    lines.append("mAP (mean over classes): " + ", ".join(f"{b} {v:.3f}" for b, v in result["ap"].items()))
    return "\n".join(lines)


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


def _synthetic_gt(n_frames: int, rng: np.random.Generator, image_hw=IMAGE_SIZE,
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
        cls = np.where(rng.random(n) < 0.3, PEDESTRIAN, VEHICLE).astype(np.int64)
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
                       config: DetectorConfig | None = None, image_hw=IMAGE_SIZE,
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

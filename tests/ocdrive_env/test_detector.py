"""Tests of the noisy detector (ocdrive_env.sensors.detector) and its evaluation
(ocdrive_env.sensors.detector_eval): statistics measured on real outputs."""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest

from ocdrive_env.sensors.detector import DetectorConfig, Detections, NoisyDetector
from ocdrive_env.sensors.detector_eval import benchmark_detector, box_iou, evaluate
from ocdrive_env.world.scene import PEDESTRIAN, VEHICLE

HW = (96, 160)
H, W = HW


def _grid_boxes(n: int, w: float, h: float, hw=HW) -> np.ndarray:
    """n boxes of size w x h spread over the image interior (clear of the borders)."""
    rng = np.random.default_rng(123)
    x1 = rng.uniform(4.0, hw[1] - w - 4.0, n)
    y1 = rng.uniform(4.0, hw[0] - h - 4.0, n)
    return np.stack([x1, y1, x1 + w, y1 + h], axis=1).astype(np.float32)


def _frame(boxes, ids=None, cls=None, vis=None):
    m = len(boxes)
    ids = np.arange(m, dtype=np.int64) if ids is None else np.asarray(ids, np.int64)
    cls = np.zeros(m, np.int64) if cls is None else np.asarray(cls, np.int64)
    vis = np.ones(m, np.float32) if vis is None else np.asarray(vis, np.float32)
    return np.asarray(boxes, np.float32).reshape(-1, 4), ids, cls, vis


def _run(det: NoisyDetector, frame, n: int) -> list[Detections]:
    return [det.detect(*frame, HW) for _ in range(n)]


def _fired(dets: list[Detections], ids: np.ndarray) -> np.ndarray:
    """bool[n_frames, len(ids)]: a non-duplicate detection came from that id."""
    return np.stack([np.isin(ids, d.source_id[~d.is_duplicate]) for d in dets])


def _no_fp(**kw) -> DetectorConfig:
    return DetectorConfig(fp_rate=0.0, duplicate_prob=0.0, **kw)


# --------------------------------------------------------------------------------------------
# Determinism
# --------------------------------------------------------------------------------------------


def _sequence(n=60):
    rng = np.random.default_rng(7)
    frames = []
    for t in range(n):
        m = int(rng.integers(0, 12))
        xy = rng.uniform(0, 140, (m, 2))
        wh = rng.uniform(2, 40, (m, 2))
        boxes = np.concatenate([xy, xy + wh], axis=1)
        ids = rng.choice(30, m, replace=False)
        frames.append(_frame(boxes, ids, rng.integers(0, 2, m), rng.uniform(0.1, 1.0, m)))
    return frames


def _outputs(det, frames):
    out = []
    for f in frames:
        d = det.detect(*f, HW)
        out.append((d.boxes.copy(), d.box_class.copy(), d.box_score.copy(), d.source_id.copy(),
                    d.is_duplicate.copy()))
    return out


def _same(a, b) -> bool:
    return len(a) == len(b) and all(
        all(np.array_equal(x, y) for x, y in zip(fa, fb)) for fa, fb in zip(a, b))


def test_same_seed_same_detections_different_seed_differs():
    frames = _sequence()
    a = _outputs(NoisyDetector(seed=3), frames)
    b = _outputs(NoisyDetector(seed=3), frames)
    c = _outputs(NoisyDetector(seed=4), frames)
    assert sum(len(f[0]) for f in a) > 50
    assert _same(a, b)
    assert not _same(a, c)


def test_reset_with_seed_replays_and_clears_state():
    frames = _sequence()
    det = NoisyDetector(seed=11)
    a = _outputs(det, frames)
    assert det.n_tracked > 0
    det.reset(seed=11)
    assert det.n_tracked == 0
    assert _same(a, _outputs(det, frames))
    det.reset()  # no seed: the stream goes on, so the outputs differ
    assert not _same(a, _outputs(det, frames))


# --------------------------------------------------------------------------------------------
# Recall: size, occlusion, class
# --------------------------------------------------------------------------------------------


def test_recall_high_on_large_low_on_tiny():
    det = NoisyDetector(DetectorConfig(), seed=0)
    large = _frame(_grid_boxes(10, 40, 30))  # sqrt(area) ~ 35 px
    rec_large = _fired(_run(det, large, 400), large[1]).mean()
    det.reset(seed=1)
    tiny = _frame(_grid_boxes(10, 4, 3))  # sqrt(area) ~ 3.5 px
    rec_tiny = _fired(_run(det, tiny, 400), tiny[1]).mean()
    assert rec_large > 0.85
    assert rec_tiny < 0.5
    assert rec_tiny > 0.1  # poor, not blind


def test_recall_matches_the_documented_curve():
    """The per-frame firing rate equals DetectorConfig.firing_probability despite the flicker."""
    cfg = _no_fp(score_threshold=0.0)
    for size in (5.0, 9.0, 14.0):
        det = NoisyDetector(cfg, seed=int(size))
        f = _frame(_grid_boxes(20, size, size))
        rate = _fired(_run(det, f, 1000), f[1]).mean()
        assert rate == pytest.approx(float(cfg.firing_probability(size)), abs=0.04)


def test_occlusion_and_class_lower_recall():
    cfg = _no_fp()
    boxes = _grid_boxes(10, 20, 16)
    ids = np.arange(10)
    rec = {}
    for name, vis, cls in [("visible", 1.0, VEHICLE), ("half", 0.5, VEHICLE),
                           ("mostly_hidden", 0.2, VEHICLE), ("pedestrian", 1.0, PEDESTRIAN)]:
        det = NoisyDetector(cfg, seed=5)
        f = _frame(boxes, ids, np.full(10, cls), np.full(10, vis))
        rec[name] = _fired(_run(det, f, 600), ids).mean()
    assert rec["visible"] > rec["half"] + 0.25 > rec["mostly_hidden"] + 0.25
    assert rec["half"] == pytest.approx(0.5 * rec["visible"], abs=0.06)
    assert rec["pedestrian"] < rec["visible"]


# --------------------------------------------------------------------------------------------
# Localisation jitter
# --------------------------------------------------------------------------------------------


def _corner_error(size_w, size_h, seed):
    det = NoisyDetector(_no_fp(score_threshold=0.0), seed=seed)
    f = _frame(_grid_boxes(10, size_w, size_h))
    errs = []
    for d in _run(det, f, 300):
        gt = f[0][d.source_id]
        errs.append(np.abs(d.boxes - gt).ravel())
    return float(np.concatenate(errs).mean())


def test_jitter_grows_in_proportion_to_box_size():
    small = _corner_error(8, 6, seed=0)
    large = _corner_error(40, 30, seed=1)
    assert large > small > 0.0
    assert large / small == pytest.approx(5.0, rel=0.2)  # the size ratio
    # and relative to the box it is a few percent, as documented (~0.05 of w on the centre)
    assert 0.01 < large / 35.0 < 0.1


def test_true_positives_overlap_their_ground_truth():
    det = NoisyDetector(_no_fp(), seed=2)
    f = _frame(_grid_boxes(10, 30, 20))
    ious = [np.diag(box_iou(d.boxes, f[0][d.source_id])) for d in _run(det, f, 200)]
    ious = np.concatenate(ious)
    assert np.median(ious) == pytest.approx(0.83, abs=0.07)
    assert np.mean(ious >= 0.5) > 0.99


# --------------------------------------------------------------------------------------------
# False positives and duplicates
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("rate", [1.0, 3.0])
def test_false_positive_rate_before_threshold(rate):
    det = NoisyDetector(DetectorConfig(fp_rate=rate, score_threshold=0.0), seed=int(rate))
    empty = _frame(np.zeros((0, 4)))
    dets = _run(det, empty, 4000)
    counts = np.array([len(d) for d in dets])
    assert counts.mean() == pytest.approx(rate, abs=4 * math.sqrt(rate / 4000))
    assert counts.var() == pytest.approx(rate, rel=0.15)  # Poisson
    sid = np.concatenate([d.source_id for d in dets])
    cls = np.concatenate([d.box_class for d in dets])
    assert np.all(sid == -1)
    assert not np.concatenate([d.is_duplicate for d in dets]).any()
    assert np.mean(cls == PEDESTRIAN) == pytest.approx(0.3, abs=0.05)
    scores = np.concatenate([d.box_score for d in dets])
    assert np.median(scores) == pytest.approx(0.25, abs=0.03)  # low scores


def test_false_positive_rate_after_default_threshold():
    cfg = DetectorConfig()
    det = NoisyDetector(cfg, seed=9)
    dets = _run(det, _frame(np.zeros((0, 4))), 4000)
    mean = np.mean([len(d) for d in dets])
    assert 0.2 < cfg.expected_fp_per_frame() < 0.5
    assert mean == pytest.approx(cfg.expected_fp_per_frame(), abs=0.04)
    assert all(np.all(d.box_score >= cfg.score_threshold - 1e-6) for d in dets)


def test_false_positives_among_objects_have_source_minus_one():
    cfg = DetectorConfig(fp_rate=2.0, duplicate_prob=0.0, score_threshold=0.0)
    det = NoisyDetector(cfg, seed=4)
    f = _frame(_grid_boxes(5, 30, 20), ids=[10, 11, 12, 13, 14])
    n_fp = 0
    for d in _run(det, f, 500):
        assert set(d.source_id.tolist()) <= {-1, 10, 11, 12, 13, 14}
        n_fp += int(np.sum(d.source_id == -1))
    assert n_fp / 500 == pytest.approx(2.0, abs=0.25)


def test_duplicates_overlap_their_source_in_the_configured_range():
    cfg = DetectorConfig(fp_rate=0.0, duplicate_prob=0.3, duplicate_iou_min=0.5,
                         duplicate_iou_max=0.8, score_threshold=0.0)
    det = NoisyDetector(cfg, seed=6)
    f = _frame(_grid_boxes(10, 30, 24))
    n_primary = n_dup = 0
    ious = []
    for d in _run(det, f, 500):
        prim = ~d.is_duplicate
        n_primary += int(prim.sum())
        for i in np.flatnonzero(d.is_duplicate):
            n_dup += 1
            j = np.flatnonzero(prim & (d.source_id == d.source_id[i]))
            assert len(j) == 1  # a duplicate always comes with its primary detection
            j = j[0]
            assert d.box_class[i] == d.box_class[j]
            assert d.box_score[i] < d.box_score[j]
            assert j < i  # sorted by score
            ious.append(box_iou(d.boxes[i:i + 1], d.boxes[j:j + 1])[0, 0])
    ious = np.array(ious)
    assert n_dup / n_primary == pytest.approx(0.3, abs=0.03)
    assert ious.min() >= 0.5 - 1e-4 and ious.max() <= 0.8 + 1e-4
    assert ious.std() > 0.05  # spread over the range, not one value


def test_no_duplicates_or_fps_when_disabled():
    det = NoisyDetector(_no_fp(), seed=0)
    f = _frame(_grid_boxes(10, 30, 24))
    for d in _run(det, f, 200):
        assert not d.is_duplicate.any()
        assert np.all(d.source_id >= 0)
        assert len(np.unique(d.source_id)) == len(d)


# --------------------------------------------------------------------------------------------
# Flicker
# --------------------------------------------------------------------------------------------


def _miss_stats(persistence, seed):
    cfg = _no_fp(flicker_persistence=persistence, score_threshold=0.0)
    det = NoisyDetector(cfg, seed=seed)
    f = _frame(_grid_boxes(4, 9, 9))  # sqrt(area) 9 px: p ~ 0.58
    miss = ~_fired(_run(det, f, 3000), f[1])  # [t, object]
    p_miss = miss.mean()
    p_miss_after_miss = (miss[1:] & miss[:-1]).sum() / miss[:-1].sum()
    return p_miss, p_miss_after_miss, float(cfg.firing_probability(9.0))


def test_misses_come_in_runs():
    rho = 0.7
    p_miss, p_mm, p = _miss_stats(rho, seed=1)
    assert p_miss == pytest.approx(1.0 - p, abs=0.05)
    assert p_mm > p_miss + 0.15
    assert p_mm == pytest.approx(rho + (1.0 - rho) * (1.0 - p), abs=0.05)  # the Markov chain


def test_no_persistence_gives_independent_misses():
    p_miss, p_mm, _ = _miss_stats(0.0, seed=2)
    assert p_mm == pytest.approx(p_miss, abs=0.04)


def test_state_is_forgotten_for_objects_gone_long_ago():
    det = NoisyDetector(DetectorConfig(), seed=0)
    for t in range(400):  # 5 new ids every frame
        det.detect(*_frame(_grid_boxes(5, 20, 20), ids=np.arange(5) + 5 * t), HW)
    # ids unseen for ~20 frames (rho ** gap < 1e-3) are dropped, pruned every ~20 frames
    assert det.n_tracked <= 5 * 40


# --------------------------------------------------------------------------------------------
# Output format
# --------------------------------------------------------------------------------------------


def _check_well_formed(d: Detections, cfg: DetectorConfig, hw=HW):
    n = len(d)
    assert d.boxes.shape == (n, 4) and d.boxes.dtype == np.float32
    assert d.box_class.shape == (n,) and d.box_class.dtype == np.int64
    assert d.box_score.shape == (n,) and d.box_score.dtype == np.float32
    assert d.source_id.shape == (n,) and d.source_id.dtype == np.int64
    assert d.is_duplicate.shape == (n,) and d.is_duplicate.dtype == np.bool_
    assert n <= cfg.max_detections
    b = d.boxes
    assert np.all(b[:, 0] >= 0) and np.all(b[:, 1] >= 0)
    assert np.all(b[:, 2] <= hw[1]) and np.all(b[:, 3] <= hw[0])
    assert np.all(b[:, 2] - b[:, 0] >= 1.0 - 1e-4) and np.all(b[:, 3] - b[:, 1] >= 1.0 - 1e-4)
    assert np.all(np.isfinite(b))
    assert np.all((d.box_score >= 0) & (d.box_score <= 1))
    assert np.all(d.box_score >= cfg.score_threshold - 1e-6)
    assert np.all(np.diff(d.box_score) <= 0)  # sorted, highest first
    assert np.all(np.isin(d.box_class, [VEHICLE, PEDESTRIAN]))


def test_boxes_well_formed_including_edges_and_tiny_boxes():
    rng = np.random.default_rng(0)
    cfg = DetectorConfig(fp_rate=3.0, duplicate_prob=0.3, fp_size_min_px=1.0)
    det = NoisyDetector(cfg, seed=0)
    for _ in range(500):
        m = int(rng.integers(0, 25))
        xy = rng.uniform([-10, -10], [W + 5, H + 5], (m, 2))
        wh = np.exp(rng.uniform(np.log(0.3), np.log(80), (m, 2)))
        boxes = np.concatenate([xy, xy + wh], axis=1)
        boxes[:, [0, 2]] = boxes[:, [0, 2]].clip(0, W)  # the camera clips GT to the image
        boxes[:, [1, 3]] = boxes[:, [1, 3]].clip(0, H)
        f = _frame(boxes, rng.permutation(100)[:m], rng.integers(0, 2, m),
                   rng.uniform(0, 1, m))
        _check_well_formed(det.detect(*f, HW), cfg)


def test_other_image_size():
    cfg = DetectorConfig(fp_rate=2.0)
    det = NoisyDetector(cfg, seed=0)
    f = _frame(_grid_boxes(10, 30, 20, hw=(240, 320)))
    for _ in range(50):
        _check_well_formed(det.detect(*f, (240, 320)), cfg, hw=(240, 320))
    for _ in range(50):  # and back, with the same detector
        _check_well_formed(det.detect(*_frame(_grid_boxes(5, 8, 8)), HW), cfg)


def test_empty_input():
    empty = (np.zeros((0, 4), np.float32), np.zeros(0, np.int64), np.zeros(0, np.int64),
             np.zeros(0, np.float32))
    det = NoisyDetector(DetectorConfig(fp_rate=0.0), seed=0)
    d = det.detect(*empty, HW)
    assert len(d) == 0
    _check_well_formed(d, det.config)
    det = NoisyDetector(DetectorConfig(fp_rate=2.0, score_threshold=0.0), seed=0)
    dets = [det.detect(*empty, HW) for _ in range(50)]
    assert sum(len(d) for d in dets) > 50  # only false positives
    for d in dets:
        _check_well_formed(d, det.config)
    # plain lists work too
    assert len(NoisyDetector(DetectorConfig(fp_rate=0.0)).detect([], [], [], [], HW)) == 0


def test_output_capped_and_sorted():
    boxes = _grid_boxes(100, 30, 24)
    f = _frame(boxes)
    d = NoisyDetector(DetectorConfig(), seed=0).detect(*f, HW)
    assert len(d) == 32  # default K
    _check_well_formed(d, DetectorConfig())
    cfg = DetectorConfig(max_detections=5, fp_rate=5.0)
    det = NoisyDetector(cfg, seed=0)
    for _ in range(20):
        d = det.detect(*f, HW)
        assert len(d) == 5
        _check_well_formed(d, cfg)
        assert d.box_score.min() > 0.8  # the top scores were kept


def test_padded_layout():
    d = NoisyDetector(DetectorConfig(), seed=0).detect(*_frame(_grid_boxes(6, 30, 24)), HW)
    obs = d.padded(32)
    n = len(d)
    assert obs["boxes"].shape == (32, 4) and obs["box_mask"].shape == (32,)
    assert obs["box_mask"].sum() == n and np.all(obs["box_mask"][:n] == 1)
    np.testing.assert_array_equal(obs["boxes"][:n], d.boxes)
    assert np.all(obs["boxes"][n:] == 0)


def test_mismatched_inputs_raise():
    det = NoisyDetector()
    with pytest.raises(ValueError, match="same length"):
        det.detect(np.zeros((2, 4)), [0], [0, 0], [1.0, 1.0], HW)
    with pytest.raises(ValueError, match="image_hw"):
        det.detect(np.zeros((0, 4)), [], [], [], (0, 160))


def test_detect_is_fast():
    cfg = DetectorConfig()
    det = NoisyDetector(cfg, seed=0)
    rng = np.random.default_rng(0)
    xy = rng.uniform(0, 120, (20, 2))
    f = _frame(np.concatenate([xy, xy + rng.uniform(3, 30, (20, 2))], axis=1),
               cls=rng.integers(0, 2, 20), vis=rng.uniform(0.3, 1, 20))
    for _ in range(50):
        det.detect(*f, HW)
    t0 = time.perf_counter()
    for _ in range(1000):
        det.detect(*f, HW)
    per_frame = (time.perf_counter() - t0) / 1000
    assert per_frame < 1e-3  # target 0.1 ms; generous for loaded CI machines


# --------------------------------------------------------------------------------------------
# Config validation
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "field, value",
    [
        ("recall_max", 1.5),
        ("recall_min", 0.99),  # above recall_max
        ("recall_size_mid_px", 0.0),
        ("recall_size_scale_px", -1.0),
        ("occlusion_exponent", -0.5),
        ("pedestrian_recall_factor", 1.2),
        ("flicker_persistence", 1.0),
        ("jitter_center_frac", -0.01),
        ("jitter_log_size", float("nan")),
        ("score_tp_min", 0.0),
        ("score_tp_max", 1.0),
        ("duplicate_prob", 2.0),
        ("duplicate_iou_min", 0.9),  # above duplicate_iou_max
        ("duplicate_iou_max", 1.0),
        ("duplicate_score_max", 1.5),
        ("fp_rate", -1.0),
        ("fp_rate", float("inf")),
        ("fp_size_min_px", 0.5),
        ("fp_size_max_px", 2.0),  # below fp_size_min_px
        ("fp_pedestrian_frac", -0.1),
        ("fp_top_frac", 1.0),
        ("fp_score_median", 1.0),
        ("score_threshold", 1.1),
        ("max_detections", 0),
        ("max_detections", 3.5),
        ("recall_max", "high"),
    ],
)
def test_config_validation_names_the_field(field, value):
    with pytest.raises(ValueError, match=field) as info:
        DetectorConfig(**{field: value})
    assert "allowed" in str(info.value) or "must be" in str(info.value)


def test_default_config_is_valid_and_documented():
    cfg = DetectorConfig()
    assert cfg.recall_max == 0.95 and cfg.score_threshold == 0.3 and cfg.max_detections == 32
    assert 8.0 <= cfg.recall_size_mid_px <= 10.0
    p = cfg.firing_probability(np.array([3.0, 9.0, 40.0]))
    assert p[0] < 0.35 and 0.45 < p[1] < 0.7 and p[2] > 0.94
    assert cfg.firing_probability(40.0, box_class=PEDESTRIAN) < p[2]
    assert cfg.firing_probability(40.0, visible_fraction=0.5) == pytest.approx(0.5 * p[2])
    for f in dataclasses.fields(DetectorConfig):
        assert f.name in cfg.describe()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.recall_max = 0.5  # type: ignore[misc]


# --------------------------------------------------------------------------------------------
# evaluate() and the benchmark
# --------------------------------------------------------------------------------------------


def _gt_frames(n=30):
    rng = np.random.default_rng(1)
    frames = []
    for _ in range(n):
        m = int(rng.integers(0, 8))
        size = np.exp(rng.uniform(np.log(3), np.log(50), m))
        xy = rng.uniform(0, 100, (m, 2))
        boxes = np.concatenate([xy, xy + size[:, None]], axis=1)
        frames.append({"boxes": boxes, "box_class": rng.integers(0, 2, m),
                       "visible_fraction": rng.uniform(0, 1, m)})
    return frames


def test_evaluate_perfect_detections():
    gt = _gt_frames()
    dets = [{"boxes": g["boxes"], "box_class": g["box_class"],
             "box_score": np.ones(len(g["boxes"]))} for g in gt]
    r = evaluate(gt, dets)
    for b in ("small", "medium", "large", "all"):
        assert r[b]["n_gt"] > 0
        assert r[b]["recall"] == 1.0 and r[b]["precision"] == 1.0
    assert r["fp_per_frame"] == 0.0
    assert r["mean_iou_tp"] == pytest.approx(1.0)
    assert r["by_class"]["vehicle"]["recall"] == 1.0
    assert r["by_visibility"]["heavy"]["recall"] == 1.0


def test_evaluate_counts_duplicates_misses_and_class_errors():
    gt = [{"boxes": np.array([[10, 10, 50, 40], [100, 50, 104, 54]], float),
           "box_class": np.array([0, 1])}]
    # a true positive, its duplicate, a poorly localised box on the small one, a wrong class
    det = [{"boxes": np.array([[11, 10, 50, 41], [14, 12, 54, 42], [102, 52, 106, 56],
                               [10, 10, 50, 40]], float),
            "box_class": np.array([0, 0, 1, 1]), "box_score": np.array([0.9, 0.5, 0.8, 0.7])}]
    r = evaluate(gt, det)
    assert r["large"]["tp"] == 1 and r["large"]["n_gt"] == 1
    assert r["small"]["tp"] == 0 and r["small"]["recall"] == 0.0
    assert r["all"]["fp"] == 3 and r["all"]["precision"] == 0.25
    assert r["fp_per_frame"] == 3.0
    # class-agnostic: the wrong-class box would match, but the higher-scored TP took that GT
    r2 = evaluate(gt, det, class_aware=False)
    assert r2["all"]["tp"] == 1
    # an observation dict with box_mask works; the masked-out rows are ignored
    obs = Detections(boxes=det[0]["boxes"].astype(np.float32), box_class=det[0]["box_class"],
                     box_score=det[0]["box_score"].astype(np.float32),
                     source_id=np.zeros(4, np.int64), is_duplicate=np.zeros(4, bool)).padded(8)
    obs["box_mask"][1:] = 0
    r3 = evaluate(gt, [obs])
    assert r3["all"]["tp"] == 1 and r3["all"]["fp"] == 0


def test_evaluate_on_detector_output_agrees_with_the_model():
    gt = [_frame(_grid_boxes(10, 40, 30))] * 300
    det = NoisyDetector(_no_fp(), seed=3)
    dets = [det.detect(*g, HW) for g in gt]
    r = evaluate([{"boxes": g[0], "box_class": g[2]} for g in gt], dets)
    assert r["large"]["recall"] > 0.85 and r["large"]["precision"] > 0.99
    with pytest.raises(ValueError):
        evaluate(gt[:2], dets[:1])


def test_benchmark_detector_table(capsys):
    r = benchmark_detector(n_frames=300, seed=0)
    out = capsys.readouterr().out
    assert "small" in out and "large" in out and "recall" in out
    assert r["n_frames"] == 300
    assert r["large"]["recall"] > r["medium"]["recall"] > r["small"]["recall"]
    assert r["by_visibility"]["full"]["recall_large"] > 0.85
    assert r["by_visibility"]["full"]["recall"] > r["by_visibility"]["heavy"]["recall"]
    assert r["us_per_frame"] > 0

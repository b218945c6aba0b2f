"""Per-class precision, the class x size table and AP of detector_eval.evaluate."""

from __future__ import annotations

import numpy as np
import pytest

from ocdrive_env.sensors.detector_eval import average_precision, evaluate, format_class_table

GT = [{"boxes": np.array([[0, 0, 10, 10], [20, 20, 50, 50], [60, 0, 64, 4]], np.float32),
       "box_class": np.array([0, 1, 2])}]


def test_perfect_detections_score_one_everywhere_there_is_ground_truth():
    det = [{**GT[0], "box_score": np.array([0.9, 0.8, 0.7], np.float32)}]
    r = evaluate(GT, det)
    assert r["by_class"]["vehicle"]["precision"] == 1.0 and r["by_class"]["pedestrian"]["ap"] == 1.0
    assert r["by_class_size"]["vehicle"]["medium"]["ap"] == 1.0          # a 10 px box
    assert r["by_class_size"]["pedestrian"]["large"]["recall"] == 1.0    # a 30 px box
    assert r["by_class_size"]["traffic_light"]["small"]["tp"] == 1       # a 4 px box
    assert np.isnan(r["by_class_size"]["vehicle"]["large"]["ap"])        # no ground truth there
    assert r["ap"]["all"] == 1.0 and r["ap"]["medium+large"] == 1.0
    assert "traffic_light" in format_class_table(r)


def test_a_false_positive_and_a_miss_count_in_their_class_and_bucket():
    det = [{"boxes": np.array([[0, 0, 10, 10], [100, 50, 112, 62]], np.float32), "box_class": np.array([0, 0]),
            "box_score": np.array([0.5, 0.9], np.float32)}]
    r = evaluate(GT, det)
    v = r["by_class_size"]["vehicle"]["medium"]
    assert (v["tp"], v["fp"], v["precision"]) == (1, 1, 0.5)
    assert r["by_class"]["pedestrian"]["recall"] == 0.0 and r["by_class"]["pedestrian"]["ap"] == 0.0
    assert v["ap"] == pytest.approx(0.5)          # the false positive ranks first: precision 1/2 at recall 1


def test_average_precision_is_cocos_101_point_interpolation():
    assert average_precision(np.array([True, False, True]), 2) == pytest.approx((51 * 1.0 + 50 * 2 / 3) / 101)
    assert average_precision(np.array([], bool), 3) == 0.0 and np.isnan(average_precision(np.array([True]), 0))

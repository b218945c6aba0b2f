"""The shipped learned detector (``boxes="detector"``): it loads, it finds what is plainly in
view on a held-out town, it gives the same boxes for the same frame, and the other streams
never import torch for it."""

from __future__ import annotations

import subprocess
import sys

import gymnasium as gym
import numpy as np

import ocdrive_env  # noqa: F401
from ocdrive_env.sensors.detector_eval import evaluate
from ocdrive_env.sensors.learned_detector import WEIGHTS_PATH, LearnedDetector


def test_the_shipped_detector_finds_the_objects_of_a_held_out_town():
    env = gym.make("OCDrive-Urban-v0", boxes="detector", location="test-2", time_of_day_h=11.0, episode_s=30.0)
    obs, _ = env.reset(seed=0)
    gts, dets = [], []
    for _ in range(24):
        obs, *_ = env.step(4)                                   # straight, slow
        st = env.unwrapped.box_streams(("gt", "detector"))
        gts.append(st["gt"])
        dets.append(st["detector"])
    res = evaluate(gts, dets)
    n = res["medium"]["n_gt"] + res["large"]["n_gt"]
    tp = res["medium"]["tp"] + res["large"]["tp"]
    assert n >= 24 and tp / n >= 0.7                           # objects of 8 px or more (measured: far above)
    det = LearnedDetector()
    a, b = det.detect(obs["image"]), det.detect(obs["image"].copy())
    assert np.array_equal(a.boxes, b.boxes) and np.array_equal(a.box_score, b.box_score)
    assert WEIGHTS_PATH.stat().st_size < 2 << 20 and det.score_threshold == 0.4


def test_the_other_streams_do_not_load_torch():
    code = ("import sys, gymnasium as gym, ocdrive_env; e = gym.make('OCDrive-Urban-v0', boxes='noisy'); "
            "e.reset(seed=0); e.step(4); e.unwrapped.box_streams(); assert 'torch' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


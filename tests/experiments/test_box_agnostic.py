"""The study trains and drives the models that see only pixels once, for both box streams
(experiments.study.own_stream). That is only sound if what such a model does does not depend on
the box stream: checked here on a real rollout of the shipped baseline, and that an object
model's does (so the check can fail)."""

from __future__ import annotations

import pytest

from experiments.study import eval_dir, own_stream, run_dir
from ocdrive_agents.drivers import load_agent
from ocdrive_agents.evaluation.protocol import Protocol, run_rollout
from ocdrive_env.errors import OCDriveError

pytestmark = pytest.mark.usefixtures("one_thread")
PROTOCOL = Protocol(rollouts=1, minutes=0.2)


def _drive(model: str, boxes: str) -> dict:
    agent = load_agent(model, run_dir_of_shipped(model), "urban", boxes)
    rec = run_rollout(agent, "urban", "test-1", boxes, 7, PROTOCOL)
    return {k: v for k, v in rec.items() if k != "boxes"}


def test_a_pixels_only_model_drives_the_same_on_either_box_stream():
    gt, noisy = _drive("baseline", "gt"), _drive("baseline", "noisy")
    assert gt == noisy and gt["distance_m"] > 1.0
    sparse_gt = _drive("sparse", "gt")
    sparse_noisy = _drive_any_boxes("sparse", "noisy")
    assert sparse_gt != sparse_noisy                 # an object model's does depend on them


def _drive_any_boxes(model: str, boxes: str) -> dict:
    agent = load_agent(model, run_dir_of_shipped(model), "urban", boxes, allow_other_boxes=True)
    rec = run_rollout(agent, "urban", "test-1", boxes, 7, PROTOCOL)
    return {k: v for k, v in rec.items() if k != "boxes"}


def test_the_study_names_one_run_for_both_streams_of_a_pixels_only_model(tmp_path):
    assert own_stream("baseline", "noisy") == own_stream("pixel_attention", "noisy") == "gt"
    assert own_stream("sparse", "noisy") == "noisy"
    assert run_dir(tmp_path, "urban", "baseline", "noisy") == run_dir(tmp_path, "urban", "baseline", "gt")
    assert eval_dir(tmp_path, "pixel_attention", "noisy", 1) == eval_dir(tmp_path, "pixel_attention", "gt", 1)
    assert run_dir(tmp_path, "urban", "sparse", "noisy") != run_dir(tmp_path, "urban", "sparse", "gt")


def test_an_object_model_trained_on_gt_is_still_refused_on_noisy_boxes():
    with pytest.raises(OCDriveError, match="trained on gt boxes"):
        load_agent("sparse", run_dir_of_shipped("sparse"), "urban", "noisy")
    assert load_agent("baseline", run_dir_of_shipped("baseline"), "urban", "noisy") is not None


def run_dir_of_shipped(model: str):
    from ocdrive_agents.names import shipped_checkpoint

    return shipped_checkpoint("urban", model, "gt")

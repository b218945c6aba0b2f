"""The commands that take --boxes take the learned detector's stream."""

from __future__ import annotations

import json

import pytest

pytestmark = pytest.mark.usefixtures("one_thread")


def test_a_rollout_drives_on_the_detector_stream(tmp_path):
    from ocdrive_agents.evaluation.rollout import main
    from ocdrive_agents.names import shipped_checkpoint

    out = tmp_path / "eval"
    argv = ["--model", "sparse", "--env", "OCDrive-Urban-v0", "--locations", "urban/test-0", "--boxes", "detector",
            "--checkpoint", str(shipped_checkpoint("urban", "sparse", "gt")), "--rollouts", "1", "--minutes", "0.05",
            "--workers", "1", "--out", str(out), "--no-report", "-q"]
    assert main(argv) == 1                                        # trained on gt: refused without --any-boxes
    assert main(argv + ["--any-boxes"]) == 0
    (record,) = [json.loads(p.read_text()) for p in (out / "rollouts").glob("*.json")]
    assert record["boxes"] == "detector" and record["distance_m"] > 0
